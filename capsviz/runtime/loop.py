"""The CAPS control loop: B environments stepped together, one batched CAPS decision per chunk boundary.

It knows nothing about viewers: it emits ``capsviz.runtime.events`` to the sinks it is given (any callable
taking an event). With no sink it builds no events, which keeps evaluation cheap.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict

import numpy as np
import torch

from capsviz.caps import CapsConfig, ChunkDecision
from capsviz.envs import CapsEnv, make_env
from capsviz.runtime.events import ChunkDecided, EpisodeEnded, EpisodeStarted, Event, StepTaken

Sink = Callable[[Event], None]


def chunk_seed(episode_seed: int, chunk: int) -> int:
    """Seed of one chunk decision: a function of the episode's seed and the chunk index only, so an
    episode decides identically whatever else runs in its batch."""
    return (episode_seed * 1_000_003 + chunk * 7919 + 1) % (1 << 62)


def run_episodes(
    task: str,
    policy,  # CapsTokenPolicy
    config: CapsConfig,
    seeds: Sequence[int],
    *,
    sinks: Sequence[Sink] = (),
    method: str = "custom",
    policy_name: str = "",
    batch_size: int = 64,
    lookahead: bool = False,
    cameras: bool = False,
    progress: Callable[[int], None] | None = None,
) -> list[EpisodeEnded]:
    """Run one episode per seed, ``batch_size`` environments at a time; returns their summaries.

    Args:
        lookahead: roll every proposal out in scratch MuJoCo data for ghost paths (needs sinks to matter).
        cameras: render the env's camera into every ``StepTaken`` (MUJOCO_GL must work).
        progress: called with the number of episodes just finished.
    """
    results: list[EpisodeEnded] = []
    for start in range(0, len(seeds), batch_size):
        group = list(seeds[start : start + batch_size])
        results += _run_group(task, policy, config, group, start, sinks, method, policy_name, lookahead, cameras, progress)
    return results


def _run_group(task, policy, config, seeds, first_index, sinks, method, policy_name, lookahead, cameras, progress):
    emit = bool(sinks)
    envs: list[CapsEnv] = [make_env(task, render_camera=cameras) for _ in seeds]
    obs = [env.reset(seed=seed)[0] for env, seed in zip(envs, seeds)]
    n = len(envs)
    episode_ids = list(range(first_index, first_index + n))
    looker = None
    if lookahead and emit:
        from capsviz.sim import Lookahead

        looker = [Lookahead(env) for env in envs]
    t0 = time.perf_counter()
    if emit:
        for i, env in enumerate(envs):
            names = tuple(env.model.body(b).name for b in range(env.model.nbody))
            _send(sinks, EpisodeStarted(episode_ids[i], seeds[i], task, env.instruction, method, asdict(config),
                                        policy_name, str(env.scene_file), env.control_dt, names))  # fmt: skip
    queue: list[list[np.ndarray]] = [[] for _ in range(n)]
    done = [False] * n
    stats = [dict(steps=0, chunks=0, gated=0, proposals=0, accepted=0, changed=0, decision_ms=0.0, success=False) for _ in range(n)]
    tokenizer = policy.action_tokenizer
    while not all(done):
        need = [i for i in range(n) if not done[i] and not queue[i]]
        if need:
            batch = {"observation.state": torch.as_tensor(np.stack([obs[i]["state"] for i in need])),
                     "task": [envs[i].instruction for i in need]}  # fmt: skip
            seeds_t = torch.tensor([chunk_seed(seeds[i], stats[i]["chunks"]) for i in need], dtype=torch.int64)
            decision = policy.decide(batch, config, seeds=seeds_t)
            actions = tokenizer.decode(decision.tokens).numpy()
            changed = decision.changed.tolist()  # once per decision, not per item
            for j, i in enumerate(need):
                queue[i] = list(actions[j])
                s = stats[i]
                fired = bool(decision.gate_fired[j])
                s["gated"] += fired
                ran = decision.system2.cut[:, j] >= 0
                s["proposals"] += int(ran.sum())
                s["accepted"] += int(decision.system2.accepted[:, j].sum())
                s["changed"] += changed[j]
                s["decision_ms"] += 1e3 * (decision.system1_seconds + decision.system2_seconds) / len(need)
                if emit:
                    _send(sinks, _chunk_event(episode_ids[i], s["steps"], s["chunks"], decision, j, actions[j], config, tokenizer,
                                              envs[i], looker[i] if looker else None))  # fmt: skip
                s["chunks"] += 1
        for i in range(n):
            if done[i]:
                continue
            action = queue[i].pop(0)
            state_before = obs[i]["state"]
            obs[i], _, terminated, truncated, info = envs[i].step(action)
            s = stats[i]
            if emit:
                env = envs[i]
                _send(sinks, StepTaken(
                    episode_ids[i], s["steps"], float(env.data.time), np.asarray(action, np.float32), state_before,
                    env.data.site_xpos[env.physics.ee_site].copy(), env.data.xpos.copy(), env.data.xquat.copy(),
                    info["subgoal"], int(info["subgoal_index"]), float(info["subgoal_distance"]), float(info["progress"]),
                    obs[i].get("image"),
                ))  # fmt: skip
            s["steps"] += 1
            if terminated or truncated:
                done[i] = True
                s["success"] = bool(info["success"])
                if progress:
                    progress(1)
    wall = time.perf_counter() - t0
    results = []
    for i, env in enumerate(envs):
        s = stats[i]
        end = EpisodeEnded(episode_ids[i], seeds[i], s["success"], s["steps"], s["chunks"], s["gated"], s["proposals"],
                           s["accepted"], s["changed"], s["decision_ms"], wall / n)  # fmt: skip
        if emit:
            _send(sinks, end)
        results.append(end)
        env.close()
    return results


def _chunk_event(episode, step, chunk, decision: ChunkDecision, j, actions, config, tokenizer, env, looker) -> ChunkDecided:
    fired = bool(decision.gate_fired[j])
    trace = decision.system2
    ran = (trace.cut[:, j] >= 0).numpy() if fired else np.zeros(trace.cut.shape[0], bool)
    proposals = trace.proposal[:, j].numpy()[ran]
    greedy_actions = tokenizer.decode(decision.greedy_tokens[j : j + 1])[0].numpy()
    proposal_actions = tokenizer.decode(torch.as_tensor(proposals)).numpy() if len(proposals) else np.zeros((0, *actions.shape), np.float32)
    ghost = executed = greedy = None
    if looker is not None:
        paths = looker(env.data, np.concatenate([actions[None], greedy_actions[None], proposal_actions])).ee_path
        executed, greedy, ghost = paths[0], paths[1], paths[2:]
    pick = lambda x: x[:, j].numpy()[ran]  # noqa: E731
    return ChunkDecided(
        episode, step, chunk, decision.tokens[j].numpy(), decision.greedy_tokens[j].numpy(), actions, greedy_actions,
        decision.entropy[j].numpy(), float(decision.gate_value[j]), fired, float(config.gamma), proposals,
        proposal_actions, pick(trace.cut), pick(trace.logp_new), pick(trace.logp_old), pick(trace.logq_fwd),
        pick(trace.logq_rev), pick(trace.accept_prob), pick(trace.accepted), 1e3 * decision.system1_seconds,
        1e3 * decision.system2_seconds, ghost, executed, greedy,
    )  # fmt: skip


def _send(sinks: Sequence[Sink], event: Event) -> None:
    for sink in sinks:
        sink(event)
