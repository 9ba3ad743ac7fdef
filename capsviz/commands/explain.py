"""``capsviz explain REC.rrd|RUN_DIR``: why did the episode fail? The value of every recorded decision,
measured by branching from its chunk, and the pivotal window (the chunk of largest regret; see
docs/evaluation.md). For a run directory: every failed episode (all of them with --all).

Writes nothing unless --out is given: then explain_<episode>.json, .png (success probability against step,
the gate and the pivotal chunk marked) and .rrd (a sidecar with the episode's recording id: open it next
to the episode in Rerun) per episode. The recordings are only read.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from pathlib import Path
from typing import Any

from capsviz.commands._options import add_redecide_options, path_arg


MAX_SAMPLES = 10_000


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``explain``; cheap (no rerun, torch or mujoco import)."""
    parser = subparsers.add_parser(
        "explain",
        help="find the pivotal window of recorded episodes: the decision that lost the most success probability",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("target", type=path_arg, metavar="REC.rrd|RUN_DIR", help="a schema 3 episode recording or a run directory")
    parser.add_argument("--samples", type=int, default=32, metavar="S", help="branches per chunk and estimate (default 32)")
    parser.add_argument("--summary", action="store_true", help="print the per-chunk table (the default output)")
    parser.add_argument("--json", action="store_true", help="print the explanation as JSON instead of the table")
    parser.add_argument("--out", type=path_arg, default=None, help="write explain_<episode>.json/.png/.rrd into this directory")
    parser.add_argument("--all", action="store_true", help="with a run directory: explain successful episodes too")
    parser.add_argument("--quiet", action="store_true", help="no progress bar (episodes done, the phase of the current one)")
    parser.add_argument("--policy", default=None, help="checkpoint (default: the one each recording names)")
    add_redecide_options(parser)
    parser.set_defaults(run=run)
    return parser


def run(args: argparse.Namespace) -> int:
    from capsviz.commands._options import OptionError, restore_decided_with  # one line, exit 2 (capsviz.cli)

    if not 1 <= args.samples <= MAX_SAMPLES:  # every sample is an environment stepped at once
        raise OptionError(f"--samples must be in 1..{MAX_SAMPLES:,}, got {args.samples}")
    if args.out is not None and args.out.exists() and not args.out.is_dir():
        raise OptionError(f"--out {args.out} exists and is not a directory")
    from capsviz.replay import ReplayError, load_recorded
    from capsviz.trace.rrd import RecordingError, episode_files

    try:
        files = episode_files(args.target)
        recs = [load_recorded(f) for f in files]
    except (RecordingError, ReplayError) as exc:
        raise OptionError(str(exc))
    if args.target.is_dir() and not args.all:
        recs = [r for r in recs if r.trace.ended is not None and not r.trace.ended.success]
        if not recs:
            raise OptionError(f"{args.target}: no failed episode to explain; pass --all to explain the successful ones")
    if args.out is not None:
        from capsviz.commands._options import check_output_dir

        check_output_dir(args.out, "--out")  # a read-only or missing-parent --out fails now, not after the work
        _refuse_taken(args.out, recs)
    from capsviz.policy.checkpoints import CheckpointError, load_policy

    device, _ = restore_decided_with("explain", args, recs[0].trace.started.decided_with, compared=False)  # a run's episodes share them
    policies: dict[str, Any] = {}
    for r in recs:
        name = args.policy or r.trace.started.policy or r.task
        try:
            with contextlib.redirect_stdout(sys.stderr):  # lerobot prints on loading; stdout may be --json
                policies.setdefault(name, load_policy(name, task=r.task, device=device))
        except CheckpointError as exc:
            raise OptionError(str(exc))
    from capsviz.explain import explain_episode
    from capsviz.explain.report import as_json, plot, summary_table, write_sidecar
    from capsviz.sinks.run_dir import RunDirError, RunLock, make_writable

    lock = None
    if args.out is not None:  # one explain writing into --out at a time (a second is refused, naming the first)
        try:
            make_writable(args.out)
            lock = RunLock(args.out)
            lock.acquire()
        except RunDirError as exc:
            raise OptionError(str(exc)) from None
        _refuse_taken(args.out, recs)  # again, under the lock

    from tqdm import tqdm

    docs = []
    bar = tqdm(total=len(recs), unit="episode", desc="explain", file=sys.stderr, disable=args.quiet, dynamic_ncols=True)
    for r in recs:
        bar.set_postfix_str(f"{r.path.name}: loading", refresh=True)
        say = lambda line, name=r.path.name: bar.set_postfix_str(f"{name}: {line}", refresh=True)  # noqa: E731
        x = explain_episode(r, policies[args.policy or r.trace.started.policy or r.task], samples=args.samples, progress=say)
        bar.update(1)
        doc = as_json(x)
        docs.append(doc)
        if not args.json:
            tqdm.write(summary_table(x), file=sys.stdout)
        if args.out is not None:
            data, png, sidecar = _outputs(args.out, r.path)
            data.write_text(json.dumps(doc, indent=2))
            plot(x, png)
            write_sidecar(x, sidecar)
    bar.close()
    if lock is not None:
        lock.release()
    if args.json:
        print(json.dumps(docs[0] if len(docs) == 1 and not args.target.is_dir() else docs, indent=2))
    return 0


def _outputs(out: Path, recording: Path) -> tuple[Path, Path, Path]:
    stem = recording.stem.removeprefix("episode_")
    return out / f"explain_{stem}.json", out / f"explain_{stem}.png", out / f"explain_{stem}.rrd"


def _refuse_taken(out: Path, recs: list[Any]) -> None:
    from capsviz.commands._options import OptionError

    if taken := [p for r in recs for p in _outputs(out, r.path) if p.exists()]:
        raise OptionError(f"{taken[0]} exists; pass a new --out directory (explain never overwrites)")
