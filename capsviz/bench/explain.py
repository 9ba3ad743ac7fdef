"""Cost of ``capsviz explain`` as a user runs it: the CLI in fresh processes with its defaults, beside the cost
of recording the same episodes with ``capsviz record``.

Run: ``capsviz bench explain [--fork-samples 32] [--sort-samples 8] [--sort-failures 100] [--seeds 40]``.

Records greedy episodes with ``capsviz record --method greedy`` (seeds 0 .. --seeds - 1 of fork and of sort,
timed), then times ``capsviz explain`` in a fresh process on: the first failed fork episode at S =
--fork-samples (target <= 10 s), the first failed sort episode at S = --sort-samples (target <= 60 s), and
with --sort-failures N, N failed sort episodes in one command (recording more sort seeds until there are N;
target <= 1 h for 100). Each time is the command's wall clock, process start and policy loading included, as a
user waits for it; beside it the explanation's own seconds (its JSON) and the time recording those episodes
took. Run it with nothing else on the machine: the targets are for a quiet one.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

TARGETS = {"fork": 10.0, "sort": 60.0, "sort-many": 3600.0}
"""Seconds: one fork failure at S = 32, one sort failure at S = 8, 100 sort failures at S = 8."""


@dataclass(frozen=True)
class Run:
    """A timed ``capsviz record`` of greedy episodes."""

    out: Path
    seconds: float
    failures: list[Path]
    """The failed episodes' files, in seed order."""
    episodes: int


def capsviz_command() -> list[str]:
    """The installed console script beside this interpreter, else ``python -m capsviz``."""
    script = Path(sys.executable).with_name("capsviz")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "capsviz"]


def run_cli(args: list[str]) -> tuple[float, str]:
    """(wall seconds, stdout) of ``capsviz ARGS`` in a fresh process with this environment.

    Raises:
        RuntimeError: the command failed (its last stderr line).
    """
    start = time.perf_counter()
    done = subprocess.run([*capsviz_command(), *args], capture_output=True, text=True, env=dict(os.environ))
    seconds = time.perf_counter() - start
    if done.returncode != 0:
        raise RuntimeError(f"capsviz {' '.join(args)} exited {done.returncode}: {(done.stderr.strip().splitlines() or [''])[-1]}")
    return seconds, done.stdout


def record_greedy(task: str, seed: int, episodes: int, out: Path) -> Run:
    """``capsviz record --task TASK --method greedy`` of ``episodes`` seeds from ``seed``, timed."""
    seconds, _ = run_cli(["record", "--task", task, "--method", "greedy", "--seed", str(seed), "--episodes", str(episodes),
                          "--out", str(out), "--quiet"])  # fmt: skip
    rows = json.loads((out / "results.json").read_text())["per_episode"]
    failures = [out / f"episode_{i:04d}.rrd" for i, row in enumerate(rows) if not row["success"]]
    return Run(out, seconds, failures, len(rows))


def explain_cli(target: Path, samples: int) -> tuple[float, float, int]:
    """(wall seconds, the explanations' own seconds, episodes explained) of ``capsviz explain TARGET --json``."""
    wall, stdout = run_cli(["explain", str(target), "--samples", str(samples), "--json", "--quiet"])
    doc = json.loads(stdout)
    docs = doc if isinstance(doc, list) else [doc]
    return wall, sum(float(d["seconds"]) for d in docs), len(docs)


def verdict(seconds: float, target: float) -> str:
    return f"<= {target:g} s: {'met' if seconds <= target else 'NOT met'}"


def main(argv: list[str] | None = None) -> int:
    from capsviz.cli import CommandParser  # bad input: one line, exit 2

    parser = CommandParser(prog="capsviz bench explain", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--fork-samples", type=int, default=32, metavar="S", help="S of the fork failure (default 32; target <= 10 s)")
    parser.add_argument("--sort-samples", type=int, default=8, metavar="S", help="S of the sort failures (default 8; target <= 60 s each)")
    parser.add_argument("--sort-failures", type=int, default=0, metavar="N",
                        help="also explain N failed sort episodes in one command (default 0: skipped; target <= 1 h for 100)")  # fmt: skip
    parser.add_argument("--seeds", type=int, default=40, help="greedy episodes recorded per task to find failures (default 40)")
    args = parser.parse_args(argv)
    if not (1 <= args.fork_samples <= 10_000 and 1 <= args.sort_samples <= 10_000 and 0 <= args.sort_failures <= 1000
            and 1 <= args.seeds <= 2000):  # fmt: skip
        parser.error("--fork-samples and --sort-samples must be in 1..10000, --sort-failures in 0..1000, --seeds in 1..2000")

    root = Path(tempfile.mkdtemp(prefix="capsviz-bench-explain-"))
    print(f"capsviz explain from the CLI in fresh processes (recordings in {root}; {os.cpu_count()} CPUs, load "
          f"{os.getloadavg()[0]:.1f} at the start)")  # fmt: skip
    rows = [f"{'what':<34} {'S':>4} {'episodes':>8} {'explain s':>9} {'of it JSON s':>12} {'record s':>8}  target"]
    for task, samples in (("fork", args.fork_samples), ("sort", args.sort_samples)):
        run = record_greedy(task, 0, args.seeds, root / task)
        if not run.failures:
            rows.append(f"{task + ', one failure':<34} {samples:>4}  no failure in {run.episodes} greedy episodes: pass more --seeds")
            continue
        wall, own, _ = explain_cli(run.failures[0], samples)
        per_episode = run.seconds / run.episodes
        rows.append(f"{task + ', one failure (' + run.failures[0].stem + ')':<34} {samples:>4} {1:>8} {wall:>9.1f} {own:>12.1f} "
                    f"{per_episode:>8.1f}  {verdict(wall, TARGETS[task])}")  # fmt: skip
    if args.sort_failures:
        many = root / "sort-many"
        runs: list[Run] = []
        seed = 0
        while sum(len(r.failures) for r in runs) < args.sort_failures and seed < 20 * args.sort_failures:
            batch = max(2 * (args.sort_failures - sum(len(r.failures) for r in runs)), 10)
            runs.append(record_greedy("sort", seed, batch, many / f"seeds-{seed}"))
            seed += batch
        files = [f for r in runs for f in r.failures][: args.sort_failures]
        chosen = many / "failures"  # one directory of N failed episodes, as a user's run directory would hold
        chosen.mkdir()
        for i, f in enumerate(files):
            os.link(f, chosen / f"episode_{i:04d}.rrd")
        wall, own, n = explain_cli(chosen, args.sort_samples)
        record_seconds = sum(r.seconds for r in runs) * len(files) / max(sum(r.episodes for r in runs), 1)
        target = TARGETS["sort-many"] * n / 100
        rows.append(f"{f'sort, {n} failures':<34} {args.sort_samples:>4} {n:>8} {wall:>9.1f} {own:>12.1f} {record_seconds:>8.1f}  "
                    f"{verdict(wall, target)}")  # fmt: skip
    print("\n".join(rows))
    print("explain s: the command's wall clock (process start and policy loading included); of it JSON s: the explanations' "
          "own seconds; record s: what recording those episodes took (capsviz record, per episode for one)")  # fmt: skip
    return 0
