"""Cost of ``capsviz explain`` on fork episodes, against recording them.

Run: ``capsviz bench explain [--samples 32] [--scaling 4 8 16 32] [--episodes 4] [--length-samples 8] [--seeds 30]``.
Records greedy fork episodes (seeds 0 .. --seeds - 1, and on until one failed) one at a time into .rrd files as ``capsviz record --recorder loop`` does,
timing each (after one untimed warm-up recording), then explains them from the files. Prints:
explain of the first failed episode at ``--samples`` (seconds, and the ratio to recording it, target <= 30 s);
then side by side the cost as S grows (same episode) and as the episode grows (same S, successful episodes
too). Explain scans own success at every one of an episode's T chunks (S branches each, stepped together) and
values the three chunks of largest drop, every branch running to the episode's end, so its cost grows linearly
in S and as T^2 in steps simulated (in T decisions batched over every running branch); the last column divides
the ratio to recording (linear in length) by log2 T, as it did for the bisection before, to show the growth.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    from capsviz.cli import CommandParser  # bad input: one line, exit 2

    parser = CommandParser(prog="capsviz bench explain", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=32, help="S of the headline run (default 32; target <= 30 s)")
    parser.add_argument("--scaling", type=int, nargs="*", default=[4, 8, 16, 32], help="S values of the S rows")
    parser.add_argument("--episodes", type=int, default=4, help="episodes of different lengths for the length rows")
    parser.add_argument("--length-samples", type=int, default=8, help="S of the length rows (default 8)")
    parser.add_argument("--seeds", type=int, default=30, help="seeds recorded to find episodes of many lengths (default 30)")
    args = parser.parse_args(argv)
    if not (1 <= args.samples <= 10_000 and all(1 <= s <= 10_000 for s in args.scaling) and 1 <= args.length_samples <= 10_000
            and 1 <= args.episodes <= 20 and 1 <= args.seeds <= 200):  # fmt: skip
        parser.error("S values must be in 1..10000, --episodes in 1..20 and --seeds in 1..200")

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
    # the first recording of a process pays one-off costs: time the later ones
    record("fork", policy, preset("greedy"), [0], prepare_run_dir(root / "warm-up", False), method="greedy", policy_name="fork",
           progress=False, recorder="loop")  # fmt: skip
    failed: list[tuple[Path, float]] = []  # (recording, seconds to record it)
    lengths: dict[int, tuple[Path, float]] = {}  # steps -> a recording of that length (failed or not) and its time
    seed = 0
    while (not failed or seed < args.seeds) and seed < 200:
        out = prepare_run_dir(root / f"seed{seed}", False)
        start = time.perf_counter()
        results, _ = record("fork", policy, preset("greedy"), [seed], out, method="greedy", policy_name="fork", progress=False,
                            recorder="loop")  # fmt: skip
        seconds = time.perf_counter() - start
        row = results["per_episode"][0]
        if not row["success"]:
            failed.append((out / "episode_0000.rrd", seconds))
        lengths.setdefault(row["steps"], (out / "episode_0000.rrd", seconds))
        seed += 1
    rec, record_seconds = load_recorded(failed[0][0]), failed[0][1]
    spread = sorted(lengths)
    picks = dict.fromkeys(spread[round(i * (len(spread) - 1) / max(args.episodes - 1, 1))] for i in range(args.episodes))
    # the shortest to the longest episode seen, evenly spread
    x = explain_episode(rec, policy, samples=args.samples)
    print(f"fork greedy seed {rec.seed} (failed): {rec.trace.n_steps} steps, {x.total_chunks} chunks; recorded in "
          f"{record_seconds:.2f} s (record --recorder loop, lookahead on)")  # fmt: skip
    print(f"explain S = {args.samples}: {x.seconds:.1f} s, {len(x.chunks)} of {x.total_chunks} chunks probed, {x.branches} "
          f"branches; {x.seconds / record_seconds:.1f}x the recording; target <= 30 s: {'met' if x.seconds <= 30 else 'NOT met'}")  # fmt: skip

    s_rows = [f"{'S':>4} {'seconds':>8} {'branches':>8} {'s per S':>8} {'x record':>8}"]
    for s in args.scaling:
        y = x if s == args.samples else explain_episode(rec, policy, samples=s)
        s_rows.append(f"{s:>4} {y.seconds:>8.2f} {y.branches:>8} {y.seconds / s:>8.3f} {y.seconds / record_seconds:>8.1f}")
    n = args.length_samples
    t_rows = [f"{'seed':>4} {'steps':>5} {'chunks':>6} {'probed':>6} {'outcome':>7} {'record s':>8} {'seconds':>8} "
              f"{'x record':>8} {'x rec / log2 T':>14}"]  # fmt: skip
    for steps in picks:
        path, rec_s = lengths[steps]
        r = load_recorded(path)
        y = explain_episode(r, policy, samples=n)
        assert r.trace.ended is not None  # a recording made to its end
        outcome = "success" if r.trace.ended.success else "failure"
        log_t = max(math.log2(max(y.total_chunks, 2)), 1.0)
        t_rows.append(f"{r.seed:>4} {r.trace.n_steps:>5} {y.total_chunks:>6} {len(y.chunks):>6} {outcome:>7} {rec_s:>8.2f} "
                      f"{y.seconds:>8.2f} {y.seconds / rec_s:>8.1f} {y.seconds / rec_s / log_t:>14.2f}")  # fmt: skip
    width = max(len(r) for r in s_rows) + 4
    print(f"\n{'cost as S grows (same episode)':<{width}}cost as the episode grows (S = {n})")
    for i in range(max(len(s_rows), len(t_rows))):
        left = s_rows[i] if i < len(s_rows) else ""
        print(f"{left:<{width}}{t_rows[i] if i < len(t_rows) else ''}")
    return 0
