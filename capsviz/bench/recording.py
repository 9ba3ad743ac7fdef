"""Cost of full Rerun instrumentation, as ``capsviz record`` runs it, against the un-instrumented loop.

Run: ``capsviz bench recording [--task T ...] [--method caps] [--seconds 60] [--block 4] [--detail]``;
``--own-loop`` times ``capsviz.Recorder`` in a user's own gymnasium loop instead (``capsviz.bench.own_loop``).

This machine is shared and noisy: the same episode takes 80 ms or 220 ms from one second to the next, so
two runs of a few seconds each differ by more than the cost to be measured. So:

- The variants take turns in blocks of ``--block`` episodes, for ``--seconds`` per task; the order rotates
  every round. In a round every variant runs the same seeds; the seeds change from round to round.
- The recording variant is ``capsviz record``'s own ``RecordingRun``, one for the whole task: the same
  recording process (its start-up is printed apart), with the ghost paths rolled out and the results
  table kept there.
- Each block starts with one untimed episode of the same variant, so that when the timed episodes start
  the recording process is busy with the episode before, as it is in a long run. After a block the bench
  waits, untimed, until every file of the block is complete (the "tail"), so that the next block starts
  on a quiet machine. Counting every tail in full gives an upper bound: a long run has one tail, at its end.
- Overhead: the variant's timed seconds over the un-instrumented ones, summed over the rounds, minus 1,
  with a 95% interval by bootstrap over the rounds.

Also printed: microseconds per control step, the loop process's CPU seconds, the loop's own seconds
spent building events and handing them over (``ControlLoop.event_seconds``), the sink's own cost per step
(captured events replayed into a fresh recorder in this process), and .rrd bytes per step.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from capsviz.caps import CapsInputError, preset
from capsviz.runtime import ControlLoop
from capsviz.runtime.events import Event, StepTaken

Sink = Callable[[Event], None]
TARGET = 0.05
"""Issue 4: full instrumentation costs at most 5% of the un-instrumented loop's wall time."""


def _policy(task: str) -> tuple[Any, str]:
    """The shipped checkpoint, else an untrained policy of the right shape (timings only)."""
    from capsviz.policy.checkpoints import CheckpointError, load_policy

    try:
        return load_policy(task), f"checkpoint {task}"
    except CheckpointError:
        from capsviz.envs import env_class
        from capsviz.policy.token_policy import TokenPolicy, TokenPolicyConfig
        from capsviz.policy.tokenizer import InstructionTokenizer

        env = env_class(task)
        vocabulary = InstructionTokenizer.from_instructions(env.INSTRUCTIONS).vocabulary
        config = TokenPolicyConfig(task=task, state_dim=env.state_dim, action_dim=env.action_dim, vocabulary=vocabulary)
        return TokenPolicy(config).eval(), "untrained policy (no checkpoint shipped yet)"


class _Discard:
    """A picklable factory of a sink that drops every event (the recording process of "pipe only")."""

    def __call__(self) -> Sink:
        return lambda event: None


@dataclass
class _Variant:
    name: str
    sinks: list[Sink]
    lookahead: bool = False
    """Roll the ghost paths out in the loop's process."""
    wait: Callable[[int], float] | None = None
    """Blocks until the recording of an episode index is complete; returns the seconds waited."""
    blocks: list[_Block] = field(default_factory=list)


@dataclass
class _Block:
    wall: float
    """Seconds of the timed episodes."""
    cpu: float
    """CPU seconds of this (the loop's) process meanwhile, all its threads."""
    events: float
    """Seconds the loop spent building events and in its sinks' calls."""
    tail: float
    """Seconds waited afterwards for the block's recordings to be complete."""
    steps: int
    chunks: int
    gated: int


_NONE = "no sink (un-instrumented)"
_RECORD = "record (recording process)"


def main(argv: list[str] | None = None) -> int:
    from capsviz.envs import TASKS

    parser = argparse.ArgumentParser(prog="capsviz bench recording", description=__doc__.splitlines()[0])
    parser.add_argument("--task", action="append", choices=TASKS, default=None,
                        help="bundled task to time (repeat for several; default: every bundled task)")  # fmt: skip
    parser.add_argument("--method", default="caps",
                        help="method preset (default caps: gated, with gamma calibrated as `capsviz record` does)")  # fmt: skip
    parser.add_argument("--n-mcmc", type=int, default=None, help="System-2 budget N (default: the preset's)")
    parser.add_argument("--seconds", type=float, default=60.0, help="timed rounds per task, seconds (default 60)")
    parser.add_argument("--block", type=int, default=4, help="timed episodes per block (default 4)")
    parser.add_argument("--detail", action="store_true",
                        help="also time where the cost comes from: a recording process that drops the events (the "
                             "hand-over alone), the recorder in the loop's process, and the ghost paths in the loop")  # fmt: skip
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 keeps small-batch timings stable)")
    parser.add_argument("--own-loop", action="store_true",
                        help="time capsviz.Recorder in a plain gymnasium loop (Reacher-v5) against the same loop "
                             "without it, instead of the bundled tasks (unless --task is given too)")  # fmt: skip
    args = parser.parse_args(argv)
    if args.block < 1 or args.seconds <= 0:
        parser.error("--block must be >= 1 and --seconds > 0")
    torch.set_num_threads(args.threads)
    try:
        config = preset(args.method, **({"n_mcmc": args.n_mcmc} if args.n_mcmc is not None else {}))
    except CapsInputError as exc:
        parser.error(str(exc))
    if args.own_loop:
        from capsviz.bench.own_loop import bench_own_loop

        bench_own_loop(config, seconds=args.seconds, block=args.block, method=args.method)
        if not args.task:
            return 0
    verdicts = [_bench_task(task, config, args) for task in (args.task or TASKS)]
    print(f"target (issue 4): full instrumentation, as `capsviz record` runs it, <= {100 * TARGET:.0f}% of the "
          f"un-instrumented wall time ({os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} at the end):")  # fmt: skip
    for task, (overhead, low, high, upper) in verdicts:
        within = "within the target too" if high <= TARGET else f"above {100 * TARGET:.0f}%: not certain"
        print(f"  {task:<11} {100 * overhead:+5.1f}% (95% interval {100 * low:+.1f}% to {100 * high:+.1f}%: {within}; "
              f"every tail counted {100 * upper:+.1f}%)  {'met' if overhead <= TARGET else 'NOT met'}")  # fmt: skip
    return 0


def _bench_task(task: str, config: Any, args: argparse.Namespace) -> tuple[str, tuple[float, float, float, float]]:
    """Time the variants on ``task`` and print its table; returns (task, record's overhead, its 95%
    interval, and the overhead with every tail counted)."""
    from capsviz.apps.evaluate import with_calibrated_gamma
    from capsviz.sinks.run_dir import RecordingRun, RunRecorder
    from capsviz.sinks import ProcessSink
    from capsviz.sinks.provenance import new_run_id

    policy, where = _policy(task)
    config, _ = with_calibrated_gamma(task, policy, config)  # what `capsviz record` does without --gamma
    print(f"recording bench: task {task}, method {args.method} (gamma {config.gamma:.4g}, N {config.n_mcmc}), blocks of "
          f"{args.block} episodes for {args.seconds:g} s, batch 1, torch threads {args.threads}, {where}")  # fmt: skip
    tmp = tempfile.TemporaryDirectory()
    root = Path(tmp.name)
    runs: list[RecordingRun] = []
    startups: list[float] = []

    def recording_run(name: str, recorder: str = "process", ghosts: bool = True) -> RecordingRun:
        out = root / name
        out.mkdir()
        run_id = new_run_id()
        run = RecordingRun(RunRecorder(out, run_id, ghosts=ghosts, results={"run_id": run_id, "task": task, "bench": name}), recorder)
        if isinstance(run.sink, ProcessSink):
            startups.append(run.sink.wait_ready())
        runs.append(run)
        return run

    def discard(event: Event) -> None:
        """The loop builds the events (and the MuJoCo states) for nothing."""

    record = recording_run("record")
    variants = [
        _Variant(_NONE, []),
        _Variant("events built, then dropped", [discard]),
        _Variant(_RECORD, record.sinks, wait=record.sink.wait_finalised),
    ]
    if args.detail:
        pipe = ProcessSink(_Discard())
        startups.append(pipe.wait_ready())
        in_loop = recording_run("in_loop", recorder="loop")
        ghosts_here = recording_run("ghosts_here", ghosts=False)
        variants += [
            _Variant("pipe only (the process drops them)", [pipe], wait=pipe.wait_finalised),
            _Variant("recorder in the loop's process", in_loop.sinks),
            _Variant("ghost paths in the loop's process", ghosts_here.sinks, lookahead=True, wait=ghosts_here.sink.wait_finalised),
        ]
    index = [0]

    def episode(seed: int, v: _Variant) -> ControlLoop:
        loop = ControlLoop(task, policy, config, [seed], first_index=index[0], sinks=v.sinks, method=args.method,
                           lookahead=v.lookahead)  # fmt: skip
        while not loop.done:
            loop.step()
        index[0] += 1
        return loop

    def block(v: _Variant, seeds: list[int]) -> _Block:
        episode(seeds[-1], v)  # untimed lead-in: the recording process is now busy, as in a long run
        start, cpu = time.perf_counter(), time.process_time()
        loops = [episode(seed, v) for seed in seeds]
        wall, cpu = time.perf_counter() - start, time.process_time() - cpu
        tail = v.wait(index[0] - 1) if v.wait else 0.0
        ends = [loop.results[0] for loop in loops]
        return _Block(wall, cpu, sum(loop.event_seconds for loop in loops), tail, sum(e.steps for e in ends),
                      sum(e.chunks for e in ends), sum(e.gated_chunks for e in ends))  # fmt: skip

    try:
        for v in variants:  # warm-up: first forward passes, first files
            block(v, [0])
        deadline, rounds = time.perf_counter() + args.seconds, 0
        while rounds < 3 or time.perf_counter() < deadline:
            seeds = [rounds * args.block + k for k in range(args.block)]
            for v in variants[rounds % len(variants) :] + variants[: rounds % len(variants)]:
                v.blocks.append(block(v, seeds))
            rounds += 1
        replay = _replay_cost(task, policy, config, args.method, root)
    finally:
        tables = [run.close("bench ended") for run in runs]
        if args.detail:
            pipe.close("bench ended")
    rrd = sum(p.stat().st_size for p in record.out.glob("episode_*.rrd"))
    recorded_steps = sum(r["steps"] for r in tables[runs.index(record)].rows)
    tmp.cleanup()

    base = variants[0]
    none_wall = np.array([b.wall for b in base.blocks])
    steps = sum(b.steps for b in base.blocks)
    chunks, gated = sum(b.chunks for b in base.blocks), sum(b.gated for b in base.blocks)
    print(f"  {rounds} rounds of {args.block} episodes per variant ({steps} steps, {chunks} chunks, System 2 on "
          f"{100 * gated / max(chunks, 1):.0f}% of them)")  # fmt: skip
    print(f"  {'variant':<36} {'s/round':>8} {'us/step':>8} {'overhead':>9} {'95% interval':>17} {'loop CPU':>9} "
          f"{'in-loop events':>15} {'tail ms':>8}")  # fmt: skip
    rng = np.random.default_rng(0)
    picks = rng.integers(0, rounds, (2000, rounds))
    result = (0.0, 0.0, 0.0, 0.0)
    for v in variants:
        wall = np.array([b.wall for b in v.blocks])
        cpu, base_cpu = sum(b.cpu for b in v.blocks), sum(b.cpu for b in base.blocks)
        events = sum(b.events for b in v.blocks)
        tail = sum(b.tail for b in v.blocks)
        per_step = 1e6 * wall.sum() / steps
        if v is base:
            print(f"  {v.name:<36} {wall.mean():8.3f} {per_step:8.1f}")
            continue
        overhead = wall.sum() / none_wall.sum() - 1
        low, high = np.percentile(wall[picks].sum(1) / none_wall[picks].sum(1) - 1, [2.5, 97.5])
        tail_ms = f"{1e3 * tail / rounds:8.1f}" if v.wait else ""
        print(f"  {v.name:<36} {wall.mean():8.3f} {per_step:8.1f} {100 * overhead:+8.1f}% {100 * low:+7.1f}% .. {100 * high:+5.1f}% "
              f"{100 * (cpu / base_cpu - 1):+8.1f}% {100 * events / none_wall.sum():12.1f}%   {tail_ms}")  # fmt: skip
        if v.name == _RECORD:
            result = (overhead, float(low), float(high), (wall.sum() + tail) / none_wall.sum() - 1)
    print("  overhead: the variant's timed seconds over the un-instrumented ones, all rounds; 95% interval: bootstrap over")
    print("  rounds. loop CPU: this process's CPU seconds against the un-instrumented blocks' (a recording process's are")
    print("  not in it). in-loop events: the loop's own seconds building events and handing them over, as a share of the")
    print("  un-instrumented time. tail: the wait after a block until its files were complete (not in the overhead).")
    print(f"  recording process start (once per run, not in the times above): median {statistics.median(startups):.2f} s")
    print(f"  sink alone (captured events replayed into a recorder in this process, ghost paths included): {replay:.1f} us/step")
    print(f"  .rrd size: {rrd / max(recorded_steps, 1):.0f} bytes/step ({rrd / 1e6:.1f} MB, {recorded_steps} steps recorded)")
    print()
    return task, result


def _replay_cost(task: str, policy: Any, config: Any, method: str, root: Path) -> float:
    """Microseconds per control step of the recorder alone (ghost paths and results table included): 8
    episodes' events replayed into it."""
    from capsviz.sinks.run_dir import RunRecorder

    events: list[Event] = []
    for seed in range(8):
        loop = ControlLoop(task, policy, config, [seed], first_index=seed, sinks=[events.append], method=method)
        while not loop.done:
            loop.step()
    out = root / "replay"
    out.mkdir()
    sink = RunRecorder(out, "replay", ghosts=True, results={"run_id": "replay"})()
    start = time.perf_counter()
    for event in events:
        sink(event)
    sink.close("replay ended")
    return 1e6 * (time.perf_counter() - start) / sum(isinstance(e, StepTaken) for e in events)


if __name__ == "__main__":
    raise SystemExit(main())
