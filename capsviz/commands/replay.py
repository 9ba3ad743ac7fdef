"""``capsviz replay REC.rrd --verify``: re-run a recorded episode from its first recorded state with its
recorded decisions and check that every recorded body pose and decision is reproduced bit for bit."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from capsviz.commands._options import add_redecide_options, path_arg


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``replay``; cheap (no rerun, torch or mujoco import)."""
    parser = subparsers.add_parser(
        "replay",
        help="re-run a recorded episode from its recorded MuJoCo states and check it is reproduced bit for bit",
        description=__doc__ + " Exit 0 when reproduced, 1 when anything differs (the first differences are "
        "listed), 2 when the recording cannot be replayed (schema 2, missing or changed scene). The recording "
        "is only read.",
    )
    parser.add_argument("recording", type=path_arg, metavar="REC.rrd", help="an episode recorded by 'capsviz record' (schema 3)")
    parser.add_argument("--verify", action="store_true", help="compare the re-run with the recording (required: the only mode)")
    parser.add_argument("--policy", default=None,
                        help="checkpoint to decide every chunk again with (default: the one the recording names)")  # fmt: skip
    parser.add_argument("--no-decisions", action="store_true", help="compare the physics only; do not decide the chunks again")
    add_redecide_options(parser)
    parser.set_defaults(run=run)
    return parser


def run(args: argparse.Namespace) -> int:
    from capsviz.commands._options import OptionError, restore_decided_with  # one line, exit 2 (capsviz.cli)

    if not args.verify:
        raise OptionError("pass --verify (re-run the recording and compare it; the only mode of replay)")
    from capsviz.replay import ReplayError, load_recorded
    from capsviz.replay.verify import FLOAT_TOLERANCE, verify

    try:
        rec = load_recorded(args.recording)
    except ReplayError as exc:
        raise OptionError(str(exc))
    policy, named, exact = None, args.policy or rec.trace.started.policy or rec.task, True
    if not args.no_decisions:
        from capsviz.policy.checkpoints import CheckpointError, load_policy

        device, exact = restore_decided_with("replay", args, rec.trace.started.decided_with)
        try:
            policy = load_policy(named, task=rec.task, device=device)
        except CheckpointError as exc:
            if args.policy is not None:
                raise OptionError(str(exc))
            print(f"capsviz replay: decisions not decided again: the recorded policy {named!r} is not available ({exc})",
                  file=sys.stderr)  # fmt: skip
    report = verify(rec, policy=policy, exact=exact)
    decided = f", {report.decisions} decisions decided again with {named}" if policy is not None else ""
    if not exact and policy is not None:
        decided += f" (tokens and gate verdicts bit for bit, floats within {FLOAT_TOLERANCE:g}: see the line above)"
    if report.ok:
        print(f"{rec.path}: reproduced bit for bit: {report.steps} steps (body poses, end effector, actions, "
              f"observations), {report.chunks} MuJoCo states{decided}")  # fmt: skip
        return 0
    print(f"{rec.path}: NOT reproduced ({report.steps} steps, {report.chunks} states{decided} compared):")
    for line in report.mismatches:
        print(f"  {line}")
    return 1
