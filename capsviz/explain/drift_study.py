"""How well drift events find the pivotal window: precision and recall against ``capsviz explain``.

Run: ``python -m capsviz.explain.drift_study --task fork --pivots docs/explain-fork-greedy.jsonl`` or
``python -m capsviz.explain.drift_study --task sequential --seeds 400 --samples 8``. Runs seeds 0 .. N-1
under greedy (batched), keeps the failed episodes, takes each one's pivotal window from ``--pivots`` (the
per-episode lines of ``capsviz.explain.fork_study``, whose ``pivotal`` is a chunk index) or else explains
it, and scores three detectors on the same traces:

- **before**: ``capsviz/inspect/drift.py`` as of commit ``BEFORE_COMMIT`` (stall and regress on progress),
  read from git history;
- **today**: ``find_drift_events`` without an explanation (stall, regress, and the failure step);
- **with explain**: ``find_drift_events`` given the explanation (adds the value-based ``pivotal`` event).

An event **hits** when its first step is within ``WINDOW_STEPS`` steps of the pivotal chunk's first step.
Precision: hitting events / all events, over the episodes that have a pivotal window. Recall: those
episodes with at least one hitting event / all of them.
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
    module = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    sys.modules[spec.name] = module  # type: ignore[union-attr]  # dataclasses look their module up
    spec.loader.exec_module(module)  # type: ignore[union-attr]
    return module.find_drift_events


def _fmt(s: dict[str, Any]) -> str:
    p = "n/a (no events)" if s["precision"] is None else f"{s['precision']:.2f}"
    r = "n/a" if s["recall"] is None else f"{s['recall']:.2f}"
    return f"precision {p} ({s['hits']}/{s['events']} events), recall {r} ({s['found']}/{s['episodes']} episodes)"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="fork", choices=("fork", "sequential", "stack", "sort"))
    parser.add_argument("--seeds", type=int, default=400, help="seeds 0..N-1 are run (default 400)")
    parser.add_argument("--pivots", type=Path, default=None, help="per-episode JSON lines with seed and pivotal chunk")
    parser.add_argument("--samples", type=int, default=8, help="explain's S when there is no --pivots")
    parser.add_argument("--batch", type=int, default=50)
    args = parser.parse_args(argv)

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
    failed = []
    for first in range(0, args.seeds, args.batch):
        seeds = list(range(first, min(first + args.batch, args.seeds)))
        collector = TraceCollector()
        loop = ControlLoop(args.task, policy, preset("greedy"), seeds, sinks=[collector], method="greedy", scene=scene)
        while not loop.done:
            loop.step()
        failed += [(seed, t) for seed, t in zip(seeds, (collector.traces[i] for i in range(len(seeds)))) if not t.ended.success]
    print(f"{args.task}, greedy: {len(failed)} failed of {args.seeds} seeds (0..{args.seeds - 1})", file=sys.stderr)
    rows: dict[str, list[tuple[int, list[int]]]] = {"before": [], "today": [], "with explain": []}
    unexplained = []
    for seed, trace in failed:
        if pivots is not None:
            if seed not in pivots:
                unexplained.append(seed)
                continue
            chunk = pivots[seed]
            doc = None if chunk is None else {"recording_id": trace.recording_id,
                                               "pivotal": {"chunk": chunk, "step": trace.chunks[chunk].step, "regret": None},
                                               "chunks": []}  # fmt: skip
        else:
            x = explain_episode(Recorded(Path(f"{args.task}-seed-{seed}"), trace, scene), policy, samples=args.samples)
            doc = as_json(x)
        if doc is None or doc["pivotal"] is None:
            continue
        pivot = doc["pivotal"]["step"]
        rows["before"].append((pivot, [e.step for e in before(trace)]))
        rows["today"].append((pivot, [e.step for e in find_drift_events(trace)]))
        rows["with explain"].append((pivot, [e.step for e in find_drift_events(trace, explanation=doc)]))
        print(json.dumps({"seed": seed, "steps": trace.n_steps, "pivotal_step": pivot} |
                         {name: eps[-1][1] for name, eps in rows.items()}), file=sys.stderr, flush=True)  # fmt: skip
    if unexplained:
        print(f"  {len(unexplained)} failed seed(s) not in --pivots, left out: {unexplained[:10]}", file=sys.stderr)
    print(f"{args.task}: {len(rows['today'])} failed greedy episodes with a pivotal window; "
          f"a drift event within {WINDOW_STEPS} steps of its first step:")
    for name, eps in rows.items():
        print(f"  {name:<13} {_fmt(score(eps))}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
