"""Cost of ``capsviz explain`` on failed fork episodes, against recording them.

Run: ``capsviz bench explain [--samples 32] [--scaling 4 8 16 32] [--episodes 3]``. Records greedy fork episodes
(seeds 0, 1, ...) one at a time into .rrd files as ``capsviz record --recorder loop`` does, timing each,
until one failed and ``--episodes`` lengths were seen, then explains them from the files. Prints: explain of the first failed episode at ``--samples``
(seconds, and the ratio to recording it); the cost as S grows on that episode (seconds per branch should stay
flat: linear in S); and the cost over episodes of different lengths (successful ones too) at the smallest S (ms
per chunk x step, flat if the cost grows as chunks x steps, i.e. with the square of the length).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="capsviz bench explain", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument("--samples", type=int, default=32, help="S of the headline run (default 32; target <= 30 s)")
    parser.add_argument("--scaling", type=int, nargs="*", default=[4, 8, 16, 32], help="S values of the scaling rows")
    parser.add_argument("--episodes", type=int, default=3, help="failed episodes of different lengths for the length rows")
    args = parser.parse_args(argv)

    import torch

    from capsviz.apps.record import record
    from capsviz.sinks.run_dir import prepare_run_dir
    from capsviz.caps import preset
    from capsviz.explain import explain_episode
    from capsviz.policy.checkpoints import load_policy
    from capsviz.replay import load_recorded

    torch.set_num_threads(1)
    policy = load_policy("fork")
    root = Path(tempfile.mkdtemp(prefix="capsviz-bench-explain-"))
    failed: list[tuple[Path, float]] = []  # (recording, seconds to record it)
    lengths: dict[int, Path] = {}  # steps -> a recording of that length (failed or not), for the length rows
    seed = 0
    while (not failed or len(lengths) < args.episodes) and seed < 40:
        out = prepare_run_dir(root / f"seed{seed}", False)
        start = time.perf_counter()
        results, _ = record("fork", policy, preset("greedy"), [seed], out, method="greedy", policy_name="fork", progress=False,
                            recorder="loop")  # fmt: skip
        seconds = time.perf_counter() - start
        row = results["per_episode"][0]
        if not row["success"]:
            failed.append((out / "episode_0000.rrd", seconds))
        lengths.setdefault(row["steps"], out / "episode_0000.rrd")
        seed += 1
    rec, record_seconds = load_recorded(failed[0][0]), failed[0][1]
    spread = sorted(lengths)
    picks = [spread[round(i * (len(spread) - 1) / max(args.episodes - 1, 1))] for i in range(args.episodes)]
    recs = [load_recorded(lengths[n]) for n in dict.fromkeys(picks)]
    x = explain_episode(rec, policy, samples=args.samples)
    print(f"fork greedy seed {rec.seed}: {rec.trace.n_steps} steps, {len(rec.chunks)} chunks; recorded in {record_seconds:.2f} s "
          f"(record --recorder loop, lookahead on)")  # fmt: skip
    print(f"explain S = {args.samples}: {x.seconds:.1f} s, {x.branches} branches ({1e3 * x.seconds / x.branches:.1f} ms per "
          f"branch); {x.seconds / record_seconds:.1f}x the recording; target <= 30 s: {'met' if x.seconds <= 30 else 'NOT met'}")  # fmt: skip
    print("\ncost as S grows (same episode):")
    print(f"{'S':>4} {'seconds':>8} {'branches':>8} {'ms/branch':>9} {'s per S':>8}")
    for s in args.scaling:
        y = x if s == args.samples else explain_episode(rec, policy, samples=s)
        print(f"{s:>4} {y.seconds:>8.2f} {y.branches:>8} {1e3 * y.seconds / y.branches:>9.1f} {y.seconds / s:>8.3f}")
    small = min(args.scaling)
    print(f"\ncost as the episode grows (S = {small}):")
    print(f"{'seed':>4} {'steps':>5} {'chunks':>6} {'outcome':>7} {'seconds':>8} {'branches':>8} {'s/chunk':>8} {'ms/(chunk*step)':>15}")
    for r in recs:
        y = explain_episode(r, policy, samples=small)
        outcome = "success" if r.trace.ended.success else "failure"
        print(f"{r.seed:>4} {r.trace.n_steps:>5} {len(r.chunks):>6} {outcome:>7} {y.seconds:>8.2f} {y.branches:>8} {y.seconds / len(r.chunks):>8.2f} "
              f"{1e3 * y.seconds / (len(r.chunks) * r.trace.n_steps):>15.2f}")  # fmt: skip
    return 0
