"""Cost of ``capsviz.Recorder`` in a user's own loop, against the same loop without it (``capsviz bench
recording --own-loop``).

The loop is gymnasium's ``Reacher-v5`` (an env capsviz did not write) with a small bin policy, decoded by
CAPS at batch 1: the bare variant calls ``decode_chunk`` and the detokenizer itself, the instrumented ones
call ``Recorder.decide`` and ``Recorder.step`` (which make the same decisions: same seeds, same chunks) and
write an ``.rrd`` per episode in this process. The variants take turns in blocks of episodes on the same
seeds, the order rotating each round, for ``--seconds``; the figures are per control step, side by side.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from capsviz.caps import CapsConfig, decode_chunk
from capsviz.runtime.loop import chunk_seed

ENV_ID = "Reacher-v5"
N_BINS = 21


class _BinPolicy:
    """A fixed random linear read-out of the observation into ``N_BINS`` logits per token: ``[B, S]`` float32
    context, 2 tokens (one 2-dim action) a chunk."""

    vocab_size, chunk_len = N_BINS, 2

    def __init__(self, obs_dim: int) -> None:
        self.weights = torch.randn(obs_dim, self.chunk_len, N_BINS, generator=torch.Generator().manual_seed(0))

    def next_logits(self, context: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        return torch.einsum("bs,slv->blv", context, self.weights)[:, prefix.shape[1]]


def _episode(env: Any, policy: _BinPolicy, decode: Any, config: CapsConfig, seed: int, recorder: Any | None) -> int:
    """One episode; returns its steps. ``recorder`` None: the bare loop."""
    obs, info = env.reset(seed=seed)
    if recorder is not None:
        recorder.start_episode(seed=seed, obs=obs)
    steps, chunk, done, terminated = 0, 0, False, False
    while not done:
        context = torch.as_tensor(obs, dtype=torch.float32)[None]
        if recorder is None:
            seeds = torch.tensor([chunk_seed(seed, chunk)], dtype=torch.int64)
            with torch.no_grad():
                actions = decode(decode_chunk(policy, context, config, seeds=seeds).tokens).numpy()[0]
        else:
            actions = recorder.decide(context)
        chunk += 1
        for action in actions:
            obs, _, terminated, truncated, info = env.step(action)
            steps += 1
            if recorder is not None:
                recorder.step(action, obs=obs, info=info)
            if done := terminated or truncated:
                break
    if recorder is not None:
        recorder.end_episode(terminated=terminated, info=info)
    return steps


def _calibrated(env: Any, policy: _BinPolicy, config: CapsConfig, target: float = 0.25) -> CapsConfig:
    """``config`` with gamma at ``target`` trigger rate over 3 greedy episodes' gate values (as ``capsviz record``
    calibrates), when it gates on a threshold."""
    from capsviz.caps import calibrate_gamma
    from capsviz.caps.gate_metrics import THRESHOLDED_GATES

    if config.method == "greedy" or config.gate not in THRESHOLDED_GATES:
        return config
    greedy, values = config.with_(method="greedy"), []
    for seed in range(100_000, 100_003):
        obs, done = env.reset(seed=seed)[0], False
        while not done:
            with torch.no_grad():
                decision = decode_chunk(policy, torch.as_tensor(obs, dtype=torch.float32)[None], greedy)
            values.append(float(decision.gate_value[0]))
            obs, _, terminated, truncated, _ = env.step(np.zeros(2, np.float32))
            done = terminated or truncated
    return config.with_(gamma=float(calibrate_gamma(torch.tensor(values), target, config.gate)))


def bench_own_loop(config: CapsConfig, *, seconds: float, block: int, method: str) -> dict[str, float]:
    """Print the side-by-side table; returns microseconds per step by variant."""
    import gymnasium

    import capsviz
    from capsviz.policy.tokenizer import ActionTokenizer

    load = os.getloadavg()[0]
    env = gymnasium.make(ENV_ID)
    policy = _BinPolicy(int(env.observation_space.shape[0]))
    decode = ActionTokenizer(N_BINS, action_dim=2, actions_per_chunk=1).decode
    config = _calibrated(env, policy, config)
    tmp = tempfile.TemporaryDirectory()
    root = Path(tmp.name)
    recorders = {
        "Recorder, .rrd + ghost paths": capsviz.Recorder(env, policy, decode, config, out=root / "ghosts", task=ENV_ID, method=method),
        "Recorder, .rrd, no ghost paths": capsviz.Recorder(env, policy, decode, config, out=root / "plain", task=ENV_ID,
                                                           method=method, lookahead=False),
    }  # fmt: skip
    names = ["bare loop (decode_chunk + detokenize)", *recorders]
    wall = {n: 0.0 for n in names}
    steps = {n: 0 for n in names}
    for name in names:  # warm-up: first decisions, first files
        _episode(env, policy, decode, config, 10_000, recorders.get(name))
    deadline, rounds = time.perf_counter() + seconds, 0
    while rounds < 3 or time.perf_counter() < deadline:
        seeds = [rounds * block + k for k in range(block)]
        for name in names[rounds % len(names) :] + names[: rounds % len(names)]:
            start = time.perf_counter()
            steps[name] += sum(_episode(env, policy, decode, config, s, recorders.get(name)) for s in seeds)
            wall[name] += time.perf_counter() - start
        rounds += 1
    event_us = {n: 1e6 * r.event_seconds for n, r in recorders.items()}
    for r in recorders.values():
        r.close()
    rrd = sum(p.stat().st_size for p in (root / "ghosts").glob("episode_*.rrd"))
    rrd_steps = steps[names[1]] + 50  # the warm-up episode is in the files too
    tmp.cleanup()
    env.close()
    base = names[0]
    per_step = {n: 1e6 * wall[n] / steps[n] for n in names}
    print(f"own-loop bench: {ENV_ID} (gymnasium), method {method} (gamma {config.gamma:.4g}, N {config.n_mcmc}), "
          f"{rounds} rounds of {block} episodes per variant, {steps[base]} steps each, batch 1; {os.cpu_count()} cores, "
          f"load average {load:.2f} at the start, {os.getloadavg()[0]:.2f} at the end")  # fmt: skip
    print(f"  {'variant':<40} {'us/step':>9} {'x bare':>7} {'+us/step':>9} {'events+sinks us/step':>21}")
    for n in names:
        extra = per_step[n] - per_step[base]
        events = f"{event_us[n] / steps[n]:21.1f}" if n in event_us else ""
        print(f"  {n:<40} {per_step[n]:9.1f} {per_step[n] / per_step[base]:7.2f} {extra if n != base else 0.0:+9.1f} {events}")
    print("  +us/step: the Recorder's cost per control step over the bare loop (same decisions, same seeds); events+sinks:")
    print("  its own seconds building events (ghost roll-outs included) and writing the recording; the rest of the")
    print(f"  difference is its bookkeeping around each decision. .rrd size: {rrd / max(rrd_steps, 1):.0f} bytes/step")
    print()
    return per_step


def main(argv: list[str] | None = None) -> int:
    from capsviz.caps import preset

    parser = argparse.ArgumentParser(prog="capsviz bench recording --own-loop", description=__doc__.splitlines()[0])
    parser.add_argument("--method", default="caps")
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--block", type=int, default=2)
    args = parser.parse_args(argv)
    bench_own_loop(preset(args.method), seconds=args.seconds, block=args.block, method=args.method)
    return 0
