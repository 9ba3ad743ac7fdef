"""Where the entropy gate fires against where episodes are lost, from the traces of greedy and gated CAPS.

Run: ``python -m capsviz.explain.gate_drift --task sort --seeds 200 [--gamma G]``. Runs seeds 0 .. N-1 under
greedy and gated CAPS (N = 10, alpha = 2, the mean-entropy gate with gamma calibrated as ``capsviz eval``
does unless ``--gamma`` is given) and reports, per method:

- the failures by end reason and by the stage (the subgoal index at the end reason's step) they were lost in;
- the gate's trigger rate per stage over all chunks, and its rate in successful and in failed episodes;
- **caught**: the failed episodes in which the gate was above gamma on the chunk that took the losing step
  (the end reason's step: a release in the wrong place, a wrong grasp) or on one of the ``WINDOW`` chunks
  before it, against **chance**: the same window placed at a random chunk of the same episode.

Under greedy the gate does not run; its value is recomputed from the chunk's recorded token entropies (the
mean-entropy gate is their mean), so greedy's column says whether the gate *would* have fired where greedy
lost the episode. The per-episode rows go to ``--jsonl``.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

WINDOW = 2
"""Chunks before the losing chunk that count as catching it (the decision that set up a wrong release)."""


def episode_row(trace: Any, gamma: float, *, rng: np.random.Generator) -> dict[str, Any]:
    """One episode's outcome, where it was lost and where the gate (mean entropy > ``gamma``) was above threshold."""
    ended, chunks = trace.ended, trace.chunks
    stage_at = {s.step: s.subgoal_index for s in trace.steps}
    above = [float(np.mean(c.entropy)) > gamma for c in chunks]
    fired = [bool(c.gate_fired) for c in chunks]
    row: dict[str, Any] = {
        "seed": ended.seed, "success": bool(ended.success), "steps": ended.steps, "end_reason": ended.reason.code.value,
        "end_step": ended.reason.step, "end_subject": ended.reason.subject,
        "final_subgoal": trace.steps[-1].subgoal_index if trace.steps else 0,
        "chunk_stages": [stage_at.get(c.step, 0) for c in chunks], "above_gamma": above, "gate_fired": fired,
    }  # fmt: skip
    if not ended.success:
        step = ended.reason.step if ended.reason.step >= 0 else ended.steps - 1
        lost = max((i for i, c in enumerate(chunks) if c.step <= step), default=0)
        random_chunk = int(rng.integers(len(chunks))) if chunks else 0
        row |= {"lost_chunk": lost, "lost_stage": stage_at.get(step, row["final_subgoal"]),
                "caught": any(above[max(0, lost - WINDOW) : lost + 1]),
                "chance": any(above[max(0, random_chunk - WINDOW) : random_chunk + 1])}  # fmt: skip
    return row


def summary(method: str, rows: list[dict[str, Any]], gamma: float) -> list[str]:
    """Plain-text lines of the per-method report."""
    failed = [r for r in rows if not r["success"]]
    lines = [f"{method}: {len(rows) - len(failed)}/{len(rows)} succeeded; gamma {gamma:.3f} (mean entropy, nats)"]
    lines.append("  failures by end reason: " + (", ".join(f"{k} {v}" for k, v in Counter(r["end_reason"] for r in failed).most_common()) or "none"))
    lines.append("  failures by stage lost in (subgoal index): " + (", ".join(f"{k}: {v}" for k, v in sorted(Counter(r["lost_stage"] for r in failed).items())) or "none"))
    stages: dict[int, list[bool]] = {}
    for r in rows:
        for stage, up in zip(r["chunk_stages"], r["above_gamma"], strict=True):
            stages.setdefault(stage, []).append(up)
    lines.append("  gate above gamma per stage: " + ", ".join(f"{s}: {np.mean(v):.1%} of {len(v)}" for s, v in sorted(stages.items())))
    for name, group in (("successful", [r for r in rows if r["success"]]), ("failed", failed)):
        flags = [up for r in group for up in r["above_gamma"]]
        if flags:
            lines.append(f"  gate above gamma in {name} episodes: {np.mean(flags):.1%} of {len(flags)} chunks")
    if failed:
        caught, chance = sum(r["caught"] for r in failed), sum(r["chance"] for r in failed)
        lines.append(f"  caught (above gamma on the losing chunk or the {WINDOW} before it): {caught}/{len(failed)} "
                     f"({caught / len(failed):.0%}); chance (same window at a random chunk): {chance}/{len(failed)} "
                     f"({chance / len(failed):.0%})")  # fmt: skip
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", required=True, help="a bundled task with a shipped checkpoint")
    parser.add_argument("--seeds", type=int, default=200, help="seeds 0..N-1 are run (default 200)")
    parser.add_argument("--gamma", type=float, default=None, help="gate threshold (default: calibrated as capsviz eval does)")
    parser.add_argument("--methods", nargs="+", default=["greedy", "caps"])
    parser.add_argument("--jsonl", type=Path, default=None, help="write one JSON line per episode here")
    parser.add_argument("--batch", type=int, default=64)
    args = parser.parse_args(argv)

    import torch

    from capsviz.apps.evaluate import CALIBRATION_EPISODES, TARGET_RATE, calibrate, method_config
    from capsviz.policy.checkpoints import load_policy
    from capsviz.runtime import ControlLoop
    from capsviz.trace.episode import TraceCollector

    torch.set_num_threads(1)
    policy = load_policy(args.task)
    gamma = args.gamma if args.gamma is not None else calibrate(args.task, policy, CALIBRATION_EPISODES, TARGET_RATE)[0]
    out = args.jsonl.open("w") if args.jsonl else None
    for method in args.methods:
        config = method_config(method, 10, 2.0, gamma)
        rows, rng = [], np.random.default_rng(0)
        for first in range(0, args.seeds, args.batch):
            seeds = list(range(first, min(first + args.batch, args.seeds)))
            collector = TraceCollector()
            loop = ControlLoop(args.task, policy, config, seeds, sinks=[collector], method=method)
            while not loop.done:
                loop.step()
            rows += [episode_row(collector.traces[i], gamma, rng=rng) for i in range(len(seeds))]
        for line in summary(method, rows, gamma):
            print(line, flush=True)
        if out is not None:
            for r in rows:
                out.write(json.dumps({"method": method} | r) + "\n")
    if out is not None:
        out.close()
    print(f"(seeds 0..{args.seeds - 1}; {args.task})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
