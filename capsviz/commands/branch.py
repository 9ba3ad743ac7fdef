"""``capsviz branch REC.rrd --chunk K --out DIR``: "what if it had decided differently here?"

Restores the recorded episode at chunk K, executes an alternative to the recorded decision there (another
method's decision, one of the recorded System-2 proposals, or the greedy chunk) and continues closed-loop
to the end, all samples stepped together. Writes one child recording per sample (same schema; its
``capsviz`` property names the parent recording id, the branch chunk and the alternative) and a results
table (results.json, results.parquet) to DIR. Without --method/--proposal/--greedy the recorded method
decides chunk K again with fresh seeds. The source recording is only read.
"""

from __future__ import annotations

import argparse
from typing import Any

from capsviz.commands._options import add_redecide_options, path_arg


MAX_SAMPLES = 10_000


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``branch``; cheap (no rerun, torch or mujoco import)."""
    parser = subparsers.add_parser(
        "branch",
        help="branch a recorded episode at one chunk: execute an alternative decision there and run to the end",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("recording", type=path_arg, metavar="REC.rrd", help="an episode recorded by 'capsviz record' (schema 3)")
    parser.add_argument("--chunk", type=int, required=True, metavar="K", help="chunk index to branch at (0-based)")
    what = parser.add_mutually_exclusive_group()
    what.add_argument("--method", default=None,
                      help="decide chunk K, and every chunk after it, with this method preset instead (greedy, sample, "
                           "best_of_n, mh_alpha1, caps_always, caps; the recording's alpha, N and gamma)")  # fmt: skip
    what.add_argument("--proposal", type=int, default=None, metavar="I",
                      help="execute System 2's recorded proposal I at chunk K, then the recorded method")  # fmt: skip
    what.add_argument("--greedy", action="store_true", help="execute System 1's greedy chunk at chunk K, then the recorded method")
    parser.add_argument("--samples", type=int, default=1, metavar="S", help="branches to run (default 1); they differ in their decoder seeds")
    parser.add_argument("--out", type=path_arg, required=True, help="directory for the child recordings (created; must not hold files)")
    parser.add_argument("--policy", default=None, help="checkpoint (default: the one the recording names)")
    add_redecide_options(parser)
    parser.set_defaults(run=run)
    return parser


def run(args: argparse.Namespace) -> int:
    from capsviz.commands._options import OptionError, restore_decided_with  # one line, exit 2 (capsviz.cli)

    if not 1 <= args.samples <= MAX_SAMPLES:  # every sample is an environment stepped at once
        raise OptionError(f"--samples must be in 1..{MAX_SAMPLES:,}, got {args.samples}")
    if args.out.exists() and (not args.out.is_dir() or any(args.out.iterdir())):
        raise OptionError(f"--out {args.out} exists and is not an empty directory; pass a new directory")
    from capsviz.commands._options import check_output_dir

    check_output_dir(args.out, "--out")  # before the policy loads and the branches run
    if args.method is not None:
        from capsviz.caps import PRESETS

        if args.method not in PRESETS:
            raise OptionError(f"unknown method {args.method!r}; choose from {', '.join(PRESETS)}")
    from capsviz.replay import ReplayError, load_recorded

    try:
        rec = load_recorded(args.recording)
    except ReplayError as exc:
        raise OptionError(str(exc))
    n = len(rec.chunks)
    if not 0 <= args.chunk < n:
        raise OptionError(f"--chunk {args.chunk} is out of range: {args.recording} has chunks 0..{n - 1}")
    chunk = rec.chunks[args.chunk]
    if args.proposal is not None and not 0 <= args.proposal < len(chunk.cut):
        have = f"proposals 0..{len(chunk.cut) - 1}" if len(chunk.cut) else "no proposals (System 2 did not run there)"
        raise OptionError(f"--proposal {args.proposal}: chunk {args.chunk} of {args.recording} has {have}")
    from capsviz.policy.checkpoints import CheckpointError, load_policy

    policy_name = args.policy or rec.trace.started.policy or rec.task
    device, _ = restore_decided_with("branch", args, rec.trace.started.decided_with, compared=False)
    try:
        policy = load_policy(policy_name, task=rec.task, device=device)
    except CheckpointError as exc:
        raise OptionError(str(exc))
    from capsviz.apps.branch import branch

    summary = branch(rec, policy, chunk=args.chunk, method=args.method, proposal=args.proposal, greedy=args.greedy,
                     samples=args.samples, out=args.out, policy_name=policy_name)  # fmt: skip
    print(summary)
    return 0
