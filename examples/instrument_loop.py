"""Your own control loop, instrumented: gymnasium's InvertedPendulum-v5 (not a capsviz env) and a small
action-token policy, decoded by CAPS and recorded to runs/instrumented/ (one .rrd per episode).

    python -m examples.instrument_loop
    capsviz inspect runs/instrumented --summary
"""

import gymnasium
import torch

import capsviz
from capsviz.caps import preset
from capsviz.policy.tokenizer import ActionTokenizer
from examples.gym_token_policy import make_policy


def main(out: str = "runs/instrumented", episodes: int = 2, max_steps: int = 60) -> None:
    env = gymnasium.make("InvertedPendulum-v5", max_episode_steps=max_steps)
    policy = make_policy()  # a capsviz.caps.TokenModel: vocab_size bins, chunk_len tokens
    bins = ActionTokenizer(policy.vocab_size, action_dim=1, actions_per_chunk=policy.chunk_len)
    detokenize = lambda tokens: 3.0 * bins.decode(tokens)  # [B, L] tokens -> [B, A, 1] forces in [-3, 3]
    with capsviz.Recorder(env, policy, detokenize, preset("caps", gamma=0.5), out=out, task="InvertedPendulum-v5") as rec:
        for seed in range(episodes):
            obs, info = env.reset(seed=seed)
            rec.start_episode(seed=seed, instruction="keep the pole upright", obs=obs)
            done = terminated = False
            while not done:
                context = torch.as_tensor(obs, dtype=torch.float32)[None]  # [1, 4]: the policy's context
                for action in rec.decide(context):  # [A, 1] actions of one CAPS decision
                    obs, reward, terminated, truncated, info = env.step(action)
                    rec.step(action, obs=obs, info=info)
                    if done := terminated or truncated:
                        break
            rec.end_episode(terminated=terminated, info=info)
    env.close()


if __name__ == "__main__":
    main()
