"""``capsviz record``: run episodes under CAPS and write one Rerun ``.rrd`` per episode plus ``results.json``."""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

from capsviz.commands._backend import add_backend_options
from capsviz.commands._options import add_run_options, path_arg


MAX_GHOST_HORIZON = 100_000
"""Control steps a ghost path may look ahead (the bundled tasks' episodes are at most 180 steps)."""


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``record``; cheap (no rerun, torch or mujoco import)."""
    parser = subparsers.add_parser(
        "record",
        help="record episodes under CAPS as Rerun .rrd files (one per episode) plus results.json",
        description="Run a policy under a decoding method and record every decision: one .rrd per episode (see docs/recording-schema.md) and a results table (results.json, results.parquet) in --out.",
    )
    add_run_options(parser, episodes_required=True)
    parser.add_argument("--out", type=path_arg, required=True, help="run directory (created; must be empty unless --overwrite)")
    parser.add_argument("--cameras", action="store_true", help="also record the top camera (JPEG; needs MUJOCO_GL=egl)")
    parser.add_argument("--no-lookahead", action="store_true", help="skip the ghost paths (no proposal rollouts)")
    parser.add_argument("--ghost-horizon", type=int, default=None, metavar="STEPS",
                        help="ghost paths cover this many control steps: the chunk, then its last action held "
                             "(live uses capsviz.sim.GHOST_HORIZON; default: the chunk alone, the cheapest to record)")  # fmt: skip
    parser.add_argument("--recorder", default="process", choices=("process", "loop"),
                        help="where the recordings are built and written: a child process beside the control loop "
                             "(default; needs a spare core) or the control loop's own process")  # fmt: skip
    parser.add_argument("--overwrite", action="store_true", help="replace the recordings of a non-empty --out")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    add_backend_options(parser, resume="--out",
                        resume_help="go on with the stopped run in --out (the same command, plus --resume): its complete "
                                    "episodes are kept, those its hand-over journals hold whole are written, the rest run "
                                    "(with --backend ray running the same command again does the same)")  # fmt: skip
    parser.set_defaults(run=run)
    return parser


def run(args: argparse.Namespace) -> int:
    from capsviz.commands._options import (
        OptionError,
        build_config,
        check_cameras,
        check_output_dir,
        check_run_options,
        load_run,
        with_default_gamma,
    )

    from capsviz.commands._backend import check_backend_options

    backend = check_backend_options(args)
    check_run_options(args)
    if args.ghost_horizon is not None and not 1 <= args.ghost_horizon <= MAX_GHOST_HORIZON:  # each step costs memory per proposal
        raise OptionError(f"--ghost-horizon must be in 1..{MAX_GHOST_HORIZON:,} control steps, got {args.ghost_horizon}")
    if args.ghost_horizon is not None and args.no_lookahead:
        raise OptionError("--ghost-horizon with --no-lookahead: there are no ghost paths to extend; drop one of them")
    if args.ghost_horizon is not None and backend is not None:
        raise OptionError("--ghost-horizon applies to the local backend only; drop it with --backend ray (its ghost paths cover the chunk)")
    config = build_config(args, args.method)
    if backend is not None:  # Ray workers: keyed, resumable run directory (capsviz.apps.distributed)
        from capsviz.apps.distributed import record_command

        return record_command(args, backend, config)
    from capsviz.sinks.run_dir import RunDirError, RunLock, is_empty_run_dir, not_empty_text

    if args.resume and args.overwrite:
        raise OptionError("--resume and --overwrite: one goes on with the run in --out, the other replaces it; drop one of them")
    existing = None
    try:
        if args.out.is_dir():
            RunLock.check_free(args.out)  # refused now, not after loading the policy and calibrating gamma
        if args.resume:
            from capsviz.apps.resume import read_run_info

            existing = read_run_info(args.out)
    except RunDirError as exc:
        raise OptionError(str(exc)) from None
    if not is_empty_run_dir(args.out) and not args.overwrite and not args.resume:
        raise OptionError(not_empty_text(args.out))
    check_output_dir(args.out, "--out")
    if args.cameras:
        check_cameras()
    from capsviz.apps.record import stall_seconds_from_env

    try:
        stall_seconds_from_env()
    except ValueError as exc:
        raise OptionError(str(exc)) from None
    scene, policy = load_run(args)
    seeds = list(range(args.seed, args.seed + args.episodes))
    if existing is not None:
        config = resumed_config(args, existing, config, scene, seeds)
    else:
        config = with_default_gamma("record", args, policy, config, scene)
    from capsviz.apps.record import RecordingFailed, record
    from capsviz.sinks.run_dir import prepare_run_dir

    try:
        out = prepare_run_dir(args.out, args.overwrite, resume=args.resume)
    except RunDirError as exc:
        raise OptionError(str(exc)) from None
    try:
        results, signum = record(args.task, policy, config, seeds, out, method=args.method,
                                 policy_name=str(args.policy or args.task), cameras=args.cameras,
                                 lookahead=not args.no_lookahead, ghost_horizon=args.ghost_horizon, progress=not args.quiet,
                                 recorder=args.recorder, scene=scene, resume=args.resume)  # fmt: skip
    except RecordingFailed as exc:  # a full or read-only disk (2), a recording process that died or stalled (1)
        print(f"capsviz record: error: {exc}", file=sys.stderr)
        if exc.storage and args.recorder == "loop":  # rerun's exit hook would wait forever for a file writer stopped by a full disk
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(2)
        return 2 if exc.storage else 1
    agg = results["aggregated"]
    rate = "the env reports no success" if agg["pc_success"] is None else f"success {agg['pc_success']:.1f}%"
    done = f"{agg['n_episodes']} episode(s), {rate}" if agg["n_episodes"] else "no episode finished"
    if resumed := results["info"].get("resumed"):
        done += f" ({resumed['kept']} kept, {resumed['from_journals']} written from hand-over journals, {resumed['run_again']} run again)"
    if signum is not None:
        print(f"capsviz record: interrupted ({results['info']['interrupted']}); {done}; recordings in {out}", file=sys.stderr)
        return 128 + signum
    print(f"{out}: {done}")
    return 0


def resumed_config(args: argparse.Namespace, existing: dict[str, Any], config: Any, scene: Any, seeds: list[int]) -> Any:
    """The config of a ``--resume``: the run's calibrated gamma unless ``--gamma`` is given; raises
    ``OptionError`` naming what differs where the command is not the run in ``--out``."""
    from dataclasses import asdict, replace

    from capsviz.apps.resume import different
    from capsviz.commands._options import OptionError
    from capsviz.envs import scene_file

    gamma = (existing.get("config") or {}).get("gamma")
    if args.gamma is None and gamma is not None:
        config = replace(config, gamma=float(gamma))
    info = {"task": args.task, "scene": str(scene_file(args.task, scene)), "method": args.method, "policy": str(args.policy or args.task),
            "seeds": seeds, "cameras": args.cameras, "lookahead": not args.no_lookahead, "ghost_horizon": args.ghost_horizon,
            "config": asdict(config)}  # fmt: skip
    if names := different(existing, info):
        raise OptionError(f"--resume: {args.out} holds another run (its {', '.join(names)} differ); run the command that "
                          "made it with --resume, or use another --out")  # fmt: skip
    return config
