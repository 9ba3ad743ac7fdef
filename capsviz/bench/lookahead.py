"""Cost of one ``Lookahead`` call (K candidate chunks rolled out from the live state) per task.

Run: ``capsviz bench lookahead [--k 10] [--steps 4] [--repeats 20] [--horizon 16]``. Prints ms per call, for K
independent random chunks and for K chunks that share leading actions as one System-2 call's proposals do
(``Lookahead`` simulates each shared prefix once); each for the chunk alone and rolled out to the ghost
horizon (the chunk, then its last action held), timed in turns, and their ratio.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from capsviz.envs import TASKS, make_env
from capsviz.sim import GHOST_HORIZON, Lookahead


def bench(task: str, k: int, steps: int, repeats: int, bodies: bool, proposals: bool = False,
          horizons: tuple[int | None, ...] = (None,)) -> tuple[list[float], int]:  # fmt: skip
    """(median ms per call for each of ``horizons``, substeps per control step), from ten expert steps into
    seed 0's episode; the horizons take turns, call by call, so load hits them alike.

    ``proposals``: chunks shaped like one System-2 call's, each keeping the actions of a base chunk before
    a uniform cut (as an MH proposal keeps the current chunk's prefix), so that they share leading actions;
    otherwise K independent random chunks."""
    env = make_env(task)
    obs, _ = env.reset(seed=0)
    expert = env.expert()
    expert.reset(0)
    for _ in range(10):
        obs, *_ = env.step(expert.act(obs))
    look = Lookahead(env)
    rng = np.random.default_rng(0)
    chunks = rng.uniform(-1, 1, (k, steps, env.action_dim))
    if proposals:
        for chunk, cut in zip(chunks, rng.integers(0, steps, k)):
            chunk[:cut] = chunks[0, :cut]
    times: list[list[float]] = [[] for _ in horizons]
    for horizon in horizons:
        look(env.data, chunks, bodies=bodies, horizon=horizon)  # warm-up
    for _ in range(repeats):
        for i, horizon in enumerate(horizons):
            start = time.perf_counter()
            look(env.data, chunks, bodies=bodies, horizon=horizon)
            times[i].append(time.perf_counter() - start)
    return [1e3 * float(np.median(t)) for t in times], env.physics.n_substeps


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="capsviz bench lookahead", description=__doc__.splitlines()[0])
    parser.add_argument("--k", type=int, default=10, help="candidate chunks per call")
    parser.add_argument("--steps", type=int, default=4, help="actions per chunk")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--bodies", action="store_true", help="also collect every body's position")
    parser.add_argument("--horizon", type=int, default=GHOST_HORIZON,
                        help=f"control steps a ghost path covers (default {GHOST_HORIZON}: what the viewers draw)")  # fmt: skip
    args = parser.parse_args(argv)
    horizons = (None, args.horizon)
    print(f"lookahead K={args.k} steps={args.steps} bodies={args.bodies}: the chunk alone vs rolled out to "
          f"{args.horizon} control steps (last action held), timed in turns")  # fmt: skip
    for task in TASKS:
        (alone, long), substeps = bench(task, args.k, args.steps, args.repeats, args.bodies, horizons=horizons)
        (shared, shared_long), _ = bench(task, args.k, args.steps, args.repeats, args.bodies, proposals=True, horizons=horizons)
        print(f"  {task:<11} independent chunks {alone:6.2f} -> {long:6.2f} ms/call ({long / alone:.2f}x); "
              f"proposal-like chunks (shared prefixes) {shared:6.2f} -> {shared_long:6.2f} ms/call "
              f"({shared_long / shared:.2f}x); {alone / (args.k * args.steps):.3f} ms per control step, {substeps} substeps")  # fmt: skip
    return 0
