"""How well drift events find the pivotal window: precision and recall against ``capsviz explain``.

Run: ``python -m capsviz.explain.drift_study --task fork --pivots docs/explain-fork-greedy.jsonl`` or
``python -m capsviz.explain.drift_study --task sequential --method sample --failures 100 --samples 4 --log FILE``.
Runs seeds 0, 1, ... under the method (greedy, or ``sample``: temperature 1 at every chunk, which fails far
more often than greedy where the shipped policies rarely fail greedily), batched, until ``--failures``
episodes failed (or ``--seeds`` seeds ran); takes each failed episode's pivotal window from ``--pivots``
(the per-episode lines of ``capsviz.explain.fork_study``, whose ``pivotal`` is a chunk index) or else
explains it, and scores three detectors on the same traces:

- **before**: ``capsviz/inspect/drift.py`` as of commit ``BEFORE_COMMIT`` (stall and regress on progress),
  read from git history;
- **today**: ``find_drift_events`` without an explanation (stall, regress, and the failure step);
- **with explain**: ``find_drift_events`` given the explanation (adds the value-based ``pivotal`` event).

An event **hits** when its first step is within ``WINDOW_STEPS`` steps of the pivotal chunk's first step.
Precision: hitting events / all events, over the episodes that have a pivotal window. Recall: those
episodes with at least one hitting event / all of them. ``--log`` writes one JSON line per failed episode
(seed, end reason, pivotal step, each detector's event steps); ``--score LOG`` scores such a file again
(also one cut short); ``--resume`` continues one cut short, from the seed after its last episode.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

BEFORE_COMMIT = "83af2aa"
"""The drift detector before it learnt failure and pivotal events."""
WINDOW_STEPS = 8


def score(episodes: Sequence[tuple[int, Sequence[int]]], window: int = WINDOW_STEPS) -> dict[str, Any]:
    """``episodes``: (pivotal step, event first steps) per episode that has a pivotal window.
    Returns events, hits, precision (None without events), episodes found, recall (None without episodes)."""
    events = sum(len(steps) for _, steps in episodes)
    hits = sum(abs(s - pivot) <= window for pivot, steps in episodes for s in steps)
    found = sum(any(abs(s - pivot) <= window for s in steps) for pivot, steps in episodes)
    return {"episodes": len(episodes), "events": events, "hits": hits, "precision": hits / events if events else None,
            "found": found, "recall": found / len(episodes) if episodes else None}  # fmt: skip


def load_detector_at(commit: str) -> Callable[..., list[Any]]:
    """``find_drift_events`` of ``capsviz/inspect/drift.py`` as it was at ``commit`` (read with ``git show``)."""
    root = Path(__file__).resolve().parents[2]
    source = subprocess.run(["git", "-C", str(root), "show", f"{commit}:capsviz/inspect/drift.py"],
                            check=True, capture_output=True, text=True).stdout  # fmt: skip
    path = Path(tempfile.mkdtemp()) / f"drift_{commit}.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location(f"drift_{commit}", path)
    assert spec is not None and spec.loader is not None  # a .py file always has a loader
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module.find_drift_events


def _fmt(s: dict[str, Any]) -> str:
    p = "n/a (no events)" if s["precision"] is None else f"{s['precision']:.2f}"
    r = "n/a" if s["recall"] is None else f"{s['recall']:.2f}"
    return f"precision {p} ({s['hits']}/{s['events']} events), recall {r} ({s['found']}/{s['episodes']} episodes)"


def score_log(path: Path) -> dict[str, dict[str, Any]]:
    """Per detector, ``score`` over the lines of a ``--log`` file that have a pivotal window."""
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    rows = [r for r in rows if r.get("pivotal_step") is not None]
    return {name: score([(r["pivotal_step"], r[name]) for r in rows]) for name in DETECTORS}


DETECTORS = ("before", "today", "with explain")


def _print_scores(header: str, scores: dict[str, dict[str, Any]]) -> None:
    print(header)
    for name in DETECTORS:
        print(f"  {name:<13} {_fmt(scores[name])}")


def main(argv: list[str] | None = None) -> int:
    from capsviz.cli import CommandParser  # bad input: one line, exit 2
    from capsviz.envs import TASKS

    parser = CommandParser(prog="python -m capsviz.explain.drift_study", description=__doc__,
                           formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument("--task", default="fork", choices=TASKS)
    parser.add_argument("--method", default="greedy", choices=("greedy", "sample"), help="the recorded method (default greedy)")
    parser.add_argument("--seeds", type=int, default=400, help="at most seeds 0..N-1 are run (default 400)")
    parser.add_argument("--failures", type=int, default=None, help="stop once this many episodes failed (default: all seeds)")
    parser.add_argument("--pivots", type=Path, default=None, help="per-episode JSON lines with seed and pivotal chunk")
    parser.add_argument("--samples", type=int, default=8, help="explain's S when there is no --pivots")
    parser.add_argument("--batch", type=int, default=50)
    parser.add_argument("--log", type=Path, default=None, help="write one JSON line per failed episode here")
    parser.add_argument("--score", type=Path, default=None, metavar="LOG", help="only score a --log file again")
    parser.add_argument("--resume", action="store_true", help="continue the --log file: its episodes count, seeds start after its last one")
    args = parser.parse_args(argv)
    if args.score is not None:
        if not args.score.is_file():
            parser.error(f"--score {args.score}: no such file")
        logged = [json.loads(line) for line in args.score.read_text().splitlines() if line.strip()]
        _print_scores(f"{args.score}: {len(logged)} failed episodes, {sum(r.get('pivotal_step') is not None for r in logged)} with a "
                      f"pivotal window; a drift event within {WINDOW_STEPS} steps of its first step:", score_log(args.score))  # fmt: skip
        return 0
    if args.seeds < 1 or (args.failures is not None and args.failures < 1) or not 1 <= args.samples <= 10_000 or args.batch < 1:
        parser.error("--seeds, --failures, --samples and --batch must be positive (--samples at most 10000)")
    if args.resume and (args.log is None or not args.log.is_file()):
        parser.error("--resume continues a --log file: pass --log FILE of an earlier run")
    if args.log is not None and args.log.exists() and not args.resume:
        parser.error(f"--log {args.log} exists; pass a new file, or --resume to continue it")
    if args.pivots is not None and not args.pivots.is_file():
        parser.error(f"--pivots {args.pivots}: no such file")

    import collections

    import torch

    from capsviz.caps import preset
    from capsviz.envs import make_env
    from capsviz.explain import explain_episode
    from capsviz.explain.report import as_json
    from capsviz.inspect.drift import find_drift_events
    from capsviz.policy.checkpoints import load_policy
    from capsviz.replay import Recorded
    from capsviz.runtime import ControlLoop
    from capsviz.trace.episode import TraceCollector

    torch.set_num_threads(1)
    before = load_detector_at(BEFORE_COMMIT)
    pivots = None
    if args.pivots is not None:
        pivots = {r["seed"]: r["pivotal"] for r in map(json.loads, filter(str.strip, args.pivots.read_text().splitlines()))}
    policy = load_policy(args.task)
    scene = make_env(args.task).scene_file
    wanted = args.failures or args.seeds
    rows: dict[str, list[tuple[int, list[int]]]] = {name: [] for name in DETECTORS}
    unexplained: list[int] = []
    reasons: collections.Counter[str] = collections.Counter()
    failed, ran, start = 0, 0, 0
    if args.resume:
        # The log holds the first failures in seed order, so the seeds after its last one are all still to run.
        earlier = [json.loads(line) for line in args.log.read_text().splitlines() if line.strip()]
        for row in earlier:
            reasons[row["end_reason"].split("@")[0]] += 1
            for name in DETECTORS if row.get("pivotal_step") is not None else ():
                rows[name].append((row["pivotal_step"], row[name]))
        failed, start = len(earlier), max((row["seed"] for row in earlier), default=-1) + 1
        ran = start
        print(f"--resume: {failed} failed episodes in {args.log}; running seeds from {start}", file=sys.stderr)
    log = args.log.open("a" if args.resume else "w") if args.log is not None else None
    for first in range(start, args.seeds, args.batch):
        if failed >= wanted:
            break
        seeds = list(range(first, min(first + args.batch, args.seeds)))
        collector = TraceCollector()
        loop = ControlLoop(args.task, policy, preset(args.method), seeds, sinks=[collector], method=args.method, scene=scene)
        while not loop.done:
            loop.step()
        ran = seeds[-1] + 1
        for i, seed in enumerate(seeds):
            trace, ended = collector.traces[i], collector.traces[i].ended
            assert ended is not None  # the loop ran every episode to its end
            if ended.success or failed >= wanted:
                continue
            failed += 1
            reasons[ended.reason.code.value] += 1
            if pivots is not None:
                if seed not in pivots:
                    unexplained.append(seed)
                    continue
                chunk = pivots[seed]
                doc: dict[str, Any] | None = None if chunk is None else {"recording_id": trace.recording_id,
                                                   "pivotal": {"chunk": chunk, "step": trace.chunks[chunk].step, "regret": None},
                                                   "chunks": []}  # fmt: skip
            else:
                x = explain_episode(Recorded(Path(f"{args.task}-seed-{seed}"), trace, scene), policy, samples=args.samples)
                doc = as_json(x)
            pivotal = None if doc is None else doc["pivotal"]
            pivot = None if pivotal is None else pivotal["step"]
            events = {"before": [e.step for e in before(trace)], "today": [e.step for e in find_drift_events(trace)],
                      "with explain": [e.step for e in find_drift_events(trace, explanation=doc)]}  # fmt: skip
            line = {"seed": seed, "steps": trace.n_steps, "end_reason": ended.reason.short(), "pivotal_step": pivot,
                    "pivotal_chunk": None if pivotal is None else pivotal["chunk"],
                    "seconds": None if pivots is not None else round(x.seconds, 2)} | events  # fmt: skip
            print(json.dumps(line), file=log or sys.stderr, flush=True)
            if pivot is None:
                continue
            for name in DETECTORS:
                rows[name].append((pivot, events[name]))
    if log is not None:
        log.close()
    print(f"{args.task}, {args.method}: {failed} failed episodes in seeds 0..{ran - 1} "
          f"({', '.join(f'{k} {v}' for k, v in reasons.most_common())})")  # fmt: skip
    if unexplained:
        print(f"  {len(unexplained)} failed seed(s) not in --pivots, left out: {unexplained[:10]}")
    _print_scores(f"{len(rows['today'])} of them with a pivotal window (S = {args.samples}); a drift event within "
                  f"{WINDOW_STEPS} steps of its first step:", {name: score(eps) for name, eps in rows.items()})  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
