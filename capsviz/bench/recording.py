"""Cost of full Rerun instrumentation (``RerunSink`` writing an .rrd) against the un-instrumented loop.

Run: ``capsviz bench recording [--task T ...] [--method caps] [--episodes 8] [--repeats 5] [--detail]``. Prints,
for every bundled task (or each ``--task``), side by side from one run: wall seconds of the loop with no sink
and with full instrumentation as ``capsviz record`` runs it (and, with ``--detail``, each part of it; median
over interleaved repeats), the overhead in percent, the loop's own time spent building and handing over
events (measured inside the same runs), the sink's own cost in microseconds per control step (replaying
the captured events into a fresh sink), and .rrd bytes per step. Ghost paths (``lookahead``) are a
simulation cost: they are timed on their own lines; ``capsviz record`` rolls them out in the recording
process (``GhostPaths``).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from capsviz.caps import preset
from capsviz.runtime import ControlLoop
from capsviz.runtime.events import Event, StepTaken


def _policy(task: str) -> tuple[Any, str]:
    """The shipped checkpoint, else an untrained policy of the right shape (timings only)."""
    from capsviz.policy.checkpoints import CheckpointError, load_policy

    try:
        return load_policy(task), f"checkpoint {task}"
    except CheckpointError:
        from capsviz.envs import env_class
        from capsviz.policy.configuration_caps_token import CapsTokenConfig
        from capsviz.policy.modeling_caps_token import CapsTokenPolicy
        from capsviz.policy.tokenizer import InstructionTokenizer

        env = env_class(task)
        vocabulary = InstructionTokenizer.from_instructions(env.INSTRUCTIONS).vocabulary
        config = CapsTokenConfig(task=task, state_dim=env.state_dim, action_dim=env.action_dim, vocabulary=vocabulary, device="cpu")
        return CapsTokenPolicy(config).eval(), "untrained policy (no checkpoint shipped yet)"


def _file_sink(folder: Path) -> Callable[[Event], None]:
    """What ``capsviz record`` runs in its recording process, here in the loop's own process."""
    from capsviz.apps.record import RunRecorder

    return RunRecorder(_fresh(folder), "bench")()


def _process_sink(folder: Path, startups: list[float], ghosts: bool = True) -> Callable[[Event], None]:
    """What ``capsviz record`` uses: the same sink in a child process, behind the ``GhostPaths`` stage
    that rolls the ghost paths out there (started, and waited for, here)."""
    from capsviz.apps.record import RunRecorder
    from capsviz.sinks import ProcessSink

    sink = ProcessSink(RunRecorder(_fresh(folder), "bench", ghosts=ghosts))
    startups.append(sink.wait_ready())
    return sink


def _fresh(folder: Path) -> Path:
    path = folder / uuid.uuid4().hex[:8]
    path.mkdir()
    return path


@dataclass
class _Run:
    wall: float
    """Seconds until every episode ran and every recording is finalised on disk."""
    cpu: float
    """CPU seconds of this (the loop's) process meanwhile, all its threads."""
    events: float
    """Seconds the loop spent building events and in its sinks' calls (``ControlLoop.event_seconds``)."""
    close: float
    """Seconds of the sinks' ``close`` after the last episode (the recording process finishing its file)."""
    steps: int


_NONE = "no sink (un-instrumented)"
_RECORD = "both in a child process (record)"
_CORE = (_NONE, "events built, then dropped", _RECORD)
"""The variants timed on every task; ``--detail`` adds the others (where the cost comes from)."""


def main(argv: list[str] | None = None) -> int:
    from capsviz.envs import TASKS

    parser = argparse.ArgumentParser(prog="capsviz bench recording", description=__doc__.splitlines()[0])
    parser.add_argument("--task", action="append", choices=TASKS, default=None,
                        help="bundled task to time (repeat for several; default: every bundled task)")  # fmt: skip
    parser.add_argument("--method", default="caps", help="method preset (default caps, gated)")
    parser.add_argument("--n-mcmc", type=int, default=None)
    parser.add_argument("--episodes", type=int, default=8, help="seeds per timed run (default 8)")
    parser.add_argument("--repeats", type=int, default=5, help="interleaved repeats of each variant (default 5)")
    parser.add_argument("--detail", action="store_true",
                        help="also time the sink and the ghost paths in the loop's own process, and the sink in a "
                             "child with the ghosts in the loop (where the cost comes from)")  # fmt: skip
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 keeps small-batch timings stable)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    config = preset(args.method, **({"n_mcmc": args.n_mcmc} if args.n_mcmc is not None else {}))
    verdicts = [_bench_task(task, config, args) for task in (args.task or TASKS)]
    print(f"target (issue 4): full instrumentation, as `capsviz record` runs it, <= 5% of the un-instrumented wall time, "
          f"from this run ({os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} at the end):")  # fmt: skip
    for task, overhead in verdicts:
        print(f"  {task:<11} {100 * overhead:+6.1f}%  {'met' if overhead <= 0.05 else 'NOT met'}")
    return 0


def _bench_task(task: str, config: Any, args: argparse.Namespace) -> tuple[str, float]:
    """Time the variants on ``task``, print its table; returns (task, record's paired overhead)."""
    policy, where = _policy(task)
    seeds = list(range(args.episodes))
    print(f"recording bench: task {task}, method {args.method}, {args.episodes} episodes x {args.repeats} repeats, "
          f"batch 1, torch threads {args.threads}, {where}")  # fmt: skip

    def run(sinks: list[Callable[[Event], None]], lookahead: bool = False, sim_states: bool = False) -> _Run:
        """The episodes one at a time, as ``capsviz record`` runs them (``run_episodes`` with batch 1)."""
        start, cpu, events, steps = time.perf_counter(), time.process_time(), 0.0, 0
        for index, seed in enumerate(seeds):
            loop = ControlLoop(task, policy, config, [seed], first_index=index, sinks=sinks, method=args.method,
                               lookahead=lookahead, sim_states=sim_states)  # fmt: skip
            while not loop.done:
                loop.step()
            events += loop.event_seconds
            steps += loop.results[0].steps
        closing = time.perf_counter()
        for sink in sinks:
            if hasattr(sink, "close"):
                sink.close("run ended")
        end = time.perf_counter()
        return _Run(end - start, time.process_time() - cpu, events, end - closing, steps)

    def discard(event: Event) -> None:
        """A sink that drops every event: the loop builds them (and rolls out ghosts) for nothing."""

    every: dict[str, Callable[[], _Run]] = {
        _NONE: lambda: run([]),
        "events built, then dropped": lambda: run([discard]),
        "events + ghost paths, dropped": lambda: run([discard], lookahead=True),
        "RerunSink, in the loop's process": lambda: run([_file_sink(folder)]),
        "RerunSink + ghost paths (lookahead)": lambda: run([_file_sink(folder)], lookahead=True),
        "sink in a child, ghosts in the loop": lambda: run([_process_sink(folder, startups, ghosts=False)], lookahead=True),
        _RECORD: lambda: run([_process_sink(folder, startups)], sim_states=True),
    }
    variants = {name: v for name, v in every.items() if args.detail or name in _CORE}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        startups: list[float] = []
        run([])  # warm-up (allocators, first forward passes)
        runs: dict[str, list[_Run]] = {name: [] for name in variants}
        for _ in range(args.repeats):
            for name, variant in variants.items():
                runs[name].append(variant())
        steps = runs[_NONE][0].steps
        files = sorted(folder.glob("*/*.rrd"))
        rrd_bytes = sum(p.stat().st_size for p in files) / max(len(files), 1) * args.episodes  # per run of the episodes
        # The sink's own cost, free of decoder noise: replay captured events into a fresh sink.
        events: list[Event] = []
        run([events.append], lookahead=True)
        sink = _file_sink(folder)
        start = time.perf_counter()
        for event in events:
            sink(event)
        replay = time.perf_counter() - start
        n_steps = sum(isinstance(e, StepTaken) for e in events)

    def median(name: str, field: str) -> float:
        return statistics.median(getattr(r, field) for r in runs[name])

    def least(name: str, field: str) -> float:
        return min(getattr(r, field) for r in runs[name])

    def paired(name: str, field: str) -> float:
        """Median over rounds of this variant's run against the un-instrumented run of the same round."""
        return statistics.median(getattr(a, field) / getattr(b, field) - 1.0 for a, b in zip(runs[name], runs[_NONE], strict=True))

    base = median(_NONE, "wall")
    print(f"  {'variant':<36} {'wall s':>7} {'vs none':>8} {'min':>7} {'us/step':>8} {'loop CPU':>9} {'vs none':>8} "
          f"{'in-loop events':>15} {'close s':>8}")  # fmt: skip
    for name in variants:
        w, c, e, close = (median(name, f) for f in ("wall", "cpu", "events", "close"))
        own = f"{100 * e / (w - e):+6.1f}% of loop" if e else ""
        if name == _NONE:
            print(f"  {name:<36} {w:7.3f} {'':>8} {'':>7} {1e6 * w / steps:8.1f} {c:9.3f} {'':>8} {own:>15} {close:8.3f}")
        else:
            print(f"  {name:<36} {w:7.3f} {100 * paired(name, 'wall'):+7.1f}% {100 * (least(name, 'wall') / least(_NONE, 'wall') - 1):+6.1f}% "
                  f"{1e6 * (w - base) / steps:+8.1f} {c:9.3f} {100 * paired(name, 'cpu'):+7.1f}% {own:>15} {close:8.3f}")  # fmt: skip
    print("  vs none: median over rounds of each run against the un-instrumented run of the same round (min: the")
    print("  fastest run against the fastest), so machine noise (often +-5% here) is in them. in-loop events: the")
    print("  loop's own seconds spent building events and calling its sinks, against the rest of the same runs (no")
    print("  noise from other runs). loop CPU: this process's CPU seconds, all threads; a child's are not in it.")
    print("  close: waiting for the recordings after the last episode (included in wall).")
    print(f"  recording process start (once per run, not in the times above): median {statistics.median(startups):.2f} s")
    print(f"  sink alone (replayed events, with ghosts): {1e6 * replay / n_steps:.1f} us/step over {n_steps} steps")
    print(f"  .rrd size: {rrd_bytes / steps:.0f} bytes/step ({rrd_bytes / 1e3:.0f} kB per {args.episodes} episodes, {steps} steps)")
    print()
    return task, paired(_RECORD, "wall")


if __name__ == "__main__":
    raise SystemExit(main())
