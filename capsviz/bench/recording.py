"""Cost of full Rerun instrumentation (``RerunSink`` writing an .rrd) against the un-instrumented loop.

Run: ``capsviz bench recording [--task fork] [--method caps] [--episodes 4] [--repeats 3]``. Prints, side by
side from one run: wall seconds of the loop with no sink and with the sink (median over interleaved
repeats), the overhead in percent, the sink's own cost in microseconds per control step (replaying the
captured events into a fresh sink), and .rrd bytes per step. Ghost paths (``lookahead``) are a simulation
cost, not a logging one: they are timed on their own line.
"""

from __future__ import annotations

import argparse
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


def _file_sink(folder: Path, cameras: bool = False) -> Callable[[Event], None]:
    import rerun as rr

    from capsviz.sinks import APPLICATION_ID, RerunSink, build_blueprint

    blueprint = build_blueprint(cameras=cameras)

    def open_recording(e) -> rr.RecordingStream:
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=str(uuid.uuid4()))
        rec.save(folder / f"episode_{uuid.uuid4().hex[:8]}.rrd", default_blueprint=blueprint)
        return rec

    return RerunSink(open_recording)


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

    def run(sinks: list[Callable[[Event], None]], lookahead: bool = False) -> tuple[float, int]:
        """Wall seconds until every episode ran and every recording is finalised on disk."""
        start = time.perf_counter()
        ends = run_episodes(args.task, policy, config, seeds, sinks=sinks, method=args.method, batch_size=1, lookahead=lookahead)
        for sink in sinks:
            if hasattr(sink, "close"):
                sink.close("run ended")
        return time.perf_counter() - start, sum(e.steps for e in ends)

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        run([])  # warm-up (allocators, first forward passes)
        base, inst, look = [], [], []
        steps = 0
        for _ in range(args.repeats):
            seconds, steps = run([])
            base.append(seconds)
            inst.append(run([_file_sink(folder)])[0])
            look.append(run([_file_sink(folder)], lookahead=True)[0])
        rrd_bytes = sum(p.stat().st_size for p in folder.glob("*.rrd")) / (2 * args.repeats)
        # The sink's own cost, free of decoder noise: replay captured events into a fresh sink.
        events: list[Event] = []
        run([events.append], lookahead=True)
        sink = _file_sink(folder / "replay")
        (folder / "replay").mkdir()
        start = time.perf_counter()
        for event in events:
            sink(event)
        replay = time.perf_counter() - start
        n_steps = sum(isinstance(e, StepTaken) for e in events)
    b, i, g = statistics.median(base), statistics.median(inst), statistics.median(look)
    print(f"  {'variant':<34} {'wall s':>8} {'vs none':>9} {'us/step':>9}")
    print(f"  {'no sink (un-instrumented)':<34} {b:8.3f} {'':>9} {1e6 * b / steps:9.1f}")
    print(f"  {'RerunSink to .rrd':<34} {i:8.3f} {100 * (i - b) / b:+8.1f}% {1e6 * (i - b) / steps:+9.1f}")
    print(f"  {'RerunSink + ghost paths (lookahead)':<34} {g:8.3f} {100 * (g - b) / b:+8.1f}% {1e6 * (g - b) / steps:+9.1f}")
    print(f"  sink alone (replayed events, with ghosts): {1e6 * replay / n_steps:.1f} us/step over {n_steps} steps")
    print(f"  .rrd size: {rrd_bytes / steps:.0f} bytes/step ({rrd_bytes / 1e3:.0f} kB per {args.episodes} episodes, {steps} steps)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
