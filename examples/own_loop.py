"""capsviz.Recorder in your own gymnasium loop: the README's example (``python -m examples.own_loop`` from the
repository root writes ``runs/own-loop/`` and prints how to open it)."""

import gymnasium
import torch

import capsviz
from capsviz.caps import preset
from capsviz.policy.tokenizer import ActionTokenizer
from examples.gym_token_policy import make_policy  # a small TokenModel: 21 bins, 2 tokens a chunk

env = gymnasium.make("InvertedPendulum-v5", max_episode_steps=60)  # gymnasium's own MuJoCo task
policy = make_policy()
bins = ActionTokenizer(policy.vocab_size, action_dim=1, actions_per_chunk=policy.chunk_len)
detokenize = lambda tokens: 3.0 * bins.decode(tokens)  # [B, L] tokens -> [B, A, 1] forces in [-3, 3]

with capsviz.Recorder(env, policy, detokenize, preset("caps", gamma=0.5), out="runs/own-loop",
                      task="InvertedPendulum-v5") as rec:
    for seed in range(2):
        obs, info = env.reset(seed=seed)
        rec.start_episode(seed=seed, instruction="keep the pole upright", obs=obs)
        done = terminated = False
        while not done:
            context = torch.as_tensor(obs, dtype=torch.float32)[None]  # [1, 4]: your model's context
            for action in rec.decide(context):                         # [A, 1]: one CAPS decision
                obs, reward, terminated, truncated, info = env.step(action)
                rec.step(action, obs=obs, info=info)
                if done := terminated or truncated:
                    break
        rec.end_episode(terminated=terminated, info=info)

print(rec.report())  # the .rrd files written, and the commands that open them
