"""Where explain puts the pivotal window of failed fork episodes, against the task's known structure.

Run: ``python -m capsviz.explain.fork_study --failures 100 --samples 8 [--method greedy|caps]``. Runs seeds
0, 1, ... under the method (gated CAPS: gamma calibrated as ``capsviz eval`` does, n_mcmc 10) until that many
episodes failed, explains each (from the live trace: no files), and prints where each pivotal window lies:

- **route choice**: the puck is below the barrier (y < -0.075 m) between the start and the channel's mouth
  (-0.1 <= x < 0.08 m): the decision between the channel and the wide passage is still open;
- **channel mouth**: below the barrier, under the channel (x >= 0.08 m): committed to the channel;
- **in the channel**: inside the gusty channel's zone;
- **elsewhere**: anywhere else (on the way round, in the wide passage, past the barrier);

and whether the gate (at the calibrated gamma) fired there. One JSON line per episode goes to ``--log``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any


def _place(x: float, y: float) -> str:
    from capsviz.envs.fork import BARRIER_TOP, CHANNEL_ZONE

    x0, x1, y0, y1 = CHANNEL_ZONE
    if x0 <= x <= x1 and y0 <= y <= y1:
        return "in the channel"
    if y < -BARRIER_TOP and -0.1 <= x < x0:
        return "route choice"
    if y < -BARRIER_TOP and x >= x0:
        return "channel mouth"
    return "elsewhere"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--failures", type=int, default=100)
    parser.add_argument("--samples", type=int, default=8)
    parser.add_argument("--method", default="greedy", choices=("greedy", "caps"))
    parser.add_argument("--max-seeds", type=int, default=1000)
    parser.add_argument("--log", type=Path, default=None)
    args = parser.parse_args(argv)

    import torch

    from capsviz.apps.evaluate import with_calibrated_gamma
    from capsviz.caps import preset
    from capsviz.envs import make_env
    from capsviz.explain import explain_episode
    from capsviz.policy.checkpoints import load_policy
    from capsviz.replay import Recorded
    from capsviz.runtime import ControlLoop
    from capsviz.trace.episode import TraceCollector

    torch.set_num_threads(1)
    policy = load_policy("fork")
    calibrated, _ = with_calibrated_gamma("fork", policy, preset("caps", n_mcmc=10))
    gamma = calibrated.gamma
    config = preset("greedy", gamma=gamma) if args.method == "greedy" else calibrated
    scene = make_env("fork").scene_file
    print(f"fork, {args.method}, calibrated gamma {gamma:.4f}; explaining {args.failures} failures with S = {args.samples}",
          file=sys.stderr)  # fmt: skip
    log = args.log.open("w") if args.log else None
    rows: list[dict[str, Any]] = []
    start = time.perf_counter()
    for seed in range(args.max_seeds):
        if len(rows) >= args.failures:
            break
        collector = TraceCollector()
        loop = ControlLoop("fork", policy, config, [seed], sinks=[collector], method=args.method, scene=scene)
        while not loop.done:
            loop.step()
        trace = collector.traces[0]
        assert trace.ended is not None  # the loop ran the episode to its end
        if trace.ended.success:
            continue
        x = explain_episode(Recorded(Path(f"fork-seed-{seed}"), trace, scene), policy, samples=args.samples)
        pivot = x.pivotal_chunk
        row: dict[str, Any] = {"seed": seed, "steps": trace.n_steps, "chunks": len(trace.chunks), "seconds": x.seconds,
               "pivotal": None if pivot is None else pivot.chunk}  # fmt: skip
        if pivot is not None:
            px, py = (float(v) for v in trace.steps[pivot.step].state[:2])
            row |= {"place": _place(px, py), "x": px, "y": py, "gate_value": pivot.gate_value,
                    "gate_fires": pivot.gate_value > gamma, "system2_ran": pivot.gate_fired, "regret": pivot.regret,
                    "executed": pivot.executed.value.p, "best": pivot.best.value.p, "best_label": pivot.best.label,
                    "system2_forced": pivot.system2.p, "rank": pivot.executed_rank, "logp": pivot.executed.logp,
                    "route": getattr(loop.envs[0], "route", None)}  # fmt: skip
        fired = [c.chunk for c in trace.chunks if c.gate_value > gamma]
        row["gate_fires_at"] = fired
        rows.append(row)
        print(json.dumps(row), file=log or sys.stderr, flush=True)
    places = Counter(r.get("place", "none") for r in rows)
    print(f"{len(rows)} failed {args.method} fork episodes (seeds 0..{seed}), S = {args.samples}, {time.perf_counter() - start:.0f} s")
    for place, n in places.most_common():
        at = [r for r in rows if r.get("place", "none") == place]
        fires = sum(bool(r.get("gate_fires")) for r in at)
        ran = sum(bool(r.get("system2_ran")) for r in at)
        forced = [r["system2_forced"] for r in at if "system2_forced" in r]
        mean_forced = f", System 2 forced there succeeds {sum(forced) / len(forced):.2f}" if forced else ""
        print(f"  {place:<15} {n:>3}  gate above gamma there: {fires}/{n}, System 2 ran there: {ran}/{n}{mean_forced}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
