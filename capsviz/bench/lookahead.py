"""Cost of one ``Lookahead`` call (K candidate chunks rolled out from the live state) per task.

Run: ``capsviz bench lookahead [--k 10] [--steps 4] [--repeats 20]``. Prints ms per call, for K independent
random chunks and for K chunks that share leading actions as one System-2 call's proposals do (``Lookahead``
simulates each shared prefix once).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from capsviz.envs import TASKS, make_env
from capsviz.sim import Lookahead


def bench(task: str, k: int, steps: int, repeats: int, bodies: bool, proposals: bool = False) -> tuple[float, int]:
    """(median ms per call, substeps per control step), from ten expert steps into seed 0's episode.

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
    look(env.data, chunks, bodies=bodies)  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        look(env.data, chunks, bodies=bodies)
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times)), env.physics.n_substeps


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="capsviz bench lookahead", description=__doc__.splitlines()[0])
    parser.add_argument("--k", type=int, default=10, help="candidate chunks per call")
    parser.add_argument("--steps", type=int, default=4, help="actions per chunk")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--bodies", action="store_true", help="also collect every body's position")
    args = parser.parse_args(argv)
    print(f"lookahead K={args.k} steps={args.steps} bodies={args.bodies}")
    for task in TASKS:
        ms, substeps = bench(task, args.k, args.steps, args.repeats, args.bodies)
        shared, _ = bench(task, args.k, args.steps, args.repeats, args.bodies, proposals=True)
        per_step = ms / (args.k * args.steps)
        print(f"  {task:<11} {ms:7.2f} ms/call  ({per_step:.3f} ms per control step, {substeps} substeps); "
              f"proposal-like chunks (shared prefixes): {shared:.2f} ms/call")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
