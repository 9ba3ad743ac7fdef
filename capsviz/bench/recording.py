"""Cost of full Rerun instrumentation (``RerunSink`` writing an .rrd) against the un-instrumented loop.

Run: ``capsviz bench recording [--task fork] [--method caps] [--episodes 4] [--repeats 3]``. Prints, side by
side from one run: wall seconds of the loop with no sink and with the sink (median over interleaved
repeats), the overhead in percent, the sink's own cost in microseconds per control step (replaying the
captured events into a fresh sink), and .rrd bytes per step. Ghost paths (``lookahead``) are a simulation
cost, not a logging one: they are timed on their own line.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from capsviz.caps import preset
from capsviz.runtime import run_episodes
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


def _process_sink(folder: Path, startups: list[float]) -> Callable[[Event], None]:
    """What ``capsviz record`` uses: the same sink in a child process (started, and waited for, here)."""
    from capsviz.apps.record import RunRecorder
    from capsviz.sinks import ProcessSink

    sink = ProcessSink(RunRecorder(_fresh(folder), "bench"))
    startups.append(sink.wait_ready())
    return sink


def _fresh(folder: Path) -> Path:
    path = folder / uuid.uuid4().hex[:8]
    path.mkdir()
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="capsviz bench recording", description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="fork")
    parser.add_argument("--method", default="caps", help="method preset (default caps, gated)")
    parser.add_argument("--n-mcmc", type=int, default=None)
    parser.add_argument("--episodes", type=int, default=4, help="seeds per timed run")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved repeats of each variant")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 keeps small-batch timings stable)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    policy, where = _policy(args.task)
    config = preset(args.method, **({"n_mcmc": args.n_mcmc} if args.n_mcmc is not None else {}))
    seeds = list(range(args.episodes))
    print(f"recording bench: task {args.task}, method {args.method}, {args.episodes} episodes x {args.repeats} repeats, "
          f"batch 1, torch threads {args.threads}, {where}")  # fmt: skip

    def run(sinks: list[Callable[[Event], None]], lookahead: bool = False) -> tuple[float, float, int]:
        """Wall seconds until every episode ran and every recording is finalised on disk, the CPU seconds
        of this (the loop's) process meanwhile, all its threads, and the control steps."""
        start, cpu = time.perf_counter(), time.process_time()
        ends = run_episodes(args.task, policy, config, seeds, sinks=sinks, method=args.method, batch_size=1, lookahead=lookahead)
        for sink in sinks:
            if hasattr(sink, "close"):
                sink.close("run ended")
        return time.perf_counter() - start, time.process_time() - cpu, sum(e.steps for e in ends)

    variants: dict[str, Callable[[], tuple[float, float, int]]] = {
        "no sink (un-instrumented)": lambda: run([]),
        "no sink, ghost paths computed": lambda: run([], lookahead=True),
        "RerunSink, in the loop's process": lambda: run([_file_sink(folder)]),
        "RerunSink + ghost paths (lookahead)": lambda: run([_file_sink(folder)], lookahead=True),
        "... in a child process (record)": lambda: run([_process_sink(folder, startups)], lookahead=True),
    }
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        startups: list[float] = []
        run([])  # warm-up (allocators, first forward passes)
        walls: dict[str, list[float]] = {name: [] for name in variants}
        cpus: dict[str, list[float]] = {name: [] for name in variants}
        steps = 0
        for _ in range(args.repeats):
            for name, variant in variants.items():
                wall, cpu, steps = variant()
                walls[name].append(wall)
                cpus[name].append(cpu)
        rrd_bytes = sum(p.stat().st_size for p in folder.glob("*/*.rrd")) / (3 * args.repeats)
        # The sink's own cost, free of decoder noise: replay captured events into a fresh sink.
        events: list[Event] = []
        run([events.append], lookahead=True)
        sink = _file_sink(folder)
        start = time.perf_counter()
        for event in events:
            sink(event)
        replay = time.perf_counter() - start
        n_steps = sum(isinstance(e, StepTaken) for e in events)
    wall = {name: statistics.median(t) for name, t in walls.items()}
    cpu = {name: statistics.median(t) for name, t in cpus.items()}
    b, bc = wall["no sink (un-instrumented)"], cpu["no sink (un-instrumented)"]
    load = os.getloadavg()[0]
    print(f"  {'variant':<36} {'wall s':>8} {'vs none':>9} {'us/step':>9} {'loop CPU s':>11} {'vs none':>9}")
    for name in variants:
        w, c = wall[name], cpu[name]
        cells = f"{w:8.3f} {'':>9} {1e6 * w / steps:9.1f}" if name.startswith("no sink") else \
            f"{w:8.3f} {100 * (w - b) / b:+8.1f}% {1e6 * (w - b) / steps:+9.1f}"
        cpu_cells = f"{c:11.3f} {'':>9}" if name.startswith("no sink") else f"{c:11.3f} {100 * (c - bc) / bc:+8.1f}%"
        print(f"  {name:<36} {cells} {cpu_cells}")
    print("  loop CPU: this process's CPU seconds, all threads (rerun's encoder threads too); the child's are not in it.")
    print(f"  The child variant needs a core to itself: {os.cpu_count()} cores here, load average {load:.2f} when the runs ended.")
    print(f"  recording process start (once per run, not in the times above): median {statistics.median(startups):.2f} s")
    print(f"  sink alone (replayed events, with ghosts): {1e6 * replay / n_steps:.1f} us/step over {n_steps} steps")
    print(f"  .rrd size: {rrd_bytes / steps:.0f} bytes/step ({rrd_bytes / 1e3:.0f} kB per {args.episodes} episodes, {steps} steps)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
