"""``capsviz record``: run episodes under CAPS and write one Rerun ``.rrd`` per episode plus ``results.json``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``record``; cheap (no rerun, torch or mujoco import)."""
    parser = subparsers.add_parser(
        "record",
        help="record episodes under CAPS as Rerun .rrd files (one per episode) plus results.json",
        description="Run a policy under a decoding method and record every decision: one .rrd per episode "
        "(see docs/recording-schema.md) and a results table (results.json, results.parquet) in --out.",
    )
    parser.add_argument("--task", required=True, help="bundled task (fork, sequential, stack)")
    parser.add_argument("--episodes", type=int, required=True, help="number of episodes (seeds --seed, --seed + 1, ...)")
    parser.add_argument("--out", type=Path, required=True, help="run directory (created; must be empty unless --overwrite)")
    parser.add_argument("--method", default="caps", help="method preset: greedy, sample, best_of_n, mh_alpha1, caps_always, caps (default)")
    parser.add_argument("--policy", default=None, help="checkpoint folder (default: the task's shipped checkpoint)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first episode (default 0)")
    parser.add_argument("--scene", type=Path, default=None, metavar="PATH",
                        help="MJCF file to use instead of the task's bundled scene (scenes/<task>.xml); it must keep "
                             "the task's named parts (bodies, sites, joints, actuators, welds)")  # fmt: skip
    parser.add_argument("--n-mcmc", type=int, default=None, help="System-2 budget N (default: the preset's)")
    parser.add_argument("--alpha", type=float, default=None, help="sharpening exponent (default: the preset's)")
    parser.add_argument("--gamma", type=float, default=None, help=GAMMA_HELP)
    parser.add_argument("--gate", default=None, help="gate metric: mean_entropy, max_entropy, min_prob, random, always, never")
    parser.add_argument("--cameras", action="store_true", help="also record the top camera (JPEG; needs MUJOCO_GL=egl)")
    parser.add_argument("--no-lookahead", action="store_true", help="skip the ghost paths (no proposal rollouts)")
    parser.add_argument("--recorder", default="process", choices=("process", "loop"),
                        help="where the recordings are built and written: a child process beside the control loop "
                             "(default; needs a spare core) or the control loop's own process")  # fmt: skip
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"), help="policy device (default cpu)")
    parser.add_argument("--overwrite", action="store_true", help="replace the recordings of a non-empty --out")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(run=run)
    return parser


GAMMA_HELP = ("gate threshold (default: calibrated as `capsviz eval` does, so that the gate fires on 25%% of the "
              "chunks of 50 greedy episodes)")
"""``--gamma`` of ``record`` and ``live`` (``with_default_gamma``)."""


def with_default_gamma(command: str, args: argparse.Namespace, task: str, policy, config, scene):  # -> CapsConfig
    """``config`` with gamma calibrated when the user gave no ``--gamma`` and the method gates on a
    threshold, saying so in one line on stderr."""
    if args.gamma is not None:
        return config
    from capsviz.apps.evaluate import with_calibrated_gamma

    config, calibrated = with_calibrated_gamma(task, policy, config, scene)
    if calibrated:
        print(f"capsviz {command}: gamma {config.gamma:.4g} (calibrated: the gate fires on 25% of the chunks of 50 "
              f"greedy episodes; --gamma sets it)", file=sys.stderr)  # fmt: skip
    return config


def build_config(method: str, n_mcmc: int | None, alpha: float | None, gamma: float | None, gate: str | None):  # -> CapsConfig
    """The method preset with the options the user gave; raises ``CapsInputError`` on bad values."""
    from capsviz.caps import preset

    overrides = {k: v for k, v in {"n_mcmc": n_mcmc, "alpha": alpha, "gamma": gamma, "gate": gate}.items() if v is not None}
    return preset(method, **overrides)


def run(args: argparse.Namespace) -> int:
    from capsviz.caps import CapsInputError
    from capsviz.commands._common import task_method_error

    def fail(message: str) -> int:
        print(f"capsviz record: {message}", file=sys.stderr)
        return 2

    if (error := task_method_error(args.task, args.method)) is not None:
        return fail(error)
    if args.episodes < 1:
        return fail(f"--episodes must be >= 1, got {args.episodes}")
    try:
        config = build_config(args.method, args.n_mcmc, args.alpha, args.gamma, args.gate)
    except CapsInputError as exc:
        return fail(str(exc))
    from capsviz.apps.record import RecordingFailed, RunDirError, prepare_run_dir, record
    from capsviz.envs import check_scene
    from capsviz.policy.checkpoints import CheckpointError, load_policy
    from capsviz.sim import SceneError

    if args.out.exists() and args.out.is_dir() and any(args.out.iterdir()) and not args.overwrite:
        return fail(f"run directory {args.out} is not empty; pass --overwrite to replace its recordings")
    try:
        scene = None if args.scene is None else check_scene(args.task, args.scene)
    except SceneError as exc:
        return fail(str(exc))
    try:
        policy = load_policy(args.policy or args.task, device=args.device, task=args.task)
    except CheckpointError as exc:
        return fail(str(exc))
    config = with_default_gamma("record", args, args.task, policy, config, scene)
    try:
        out = prepare_run_dir(args.out, args.overwrite)
    except RunDirError as exc:
        return fail(str(exc))
    seeds = list(range(args.seed, args.seed + args.episodes))
    try:
        results, signum = record(args.task, policy, config, seeds, out, method=args.method,
                                 policy_name=str(args.policy or args.task), cameras=args.cameras,
                                 lookahead=not args.no_lookahead, progress=not args.quiet,
                                 recorder=args.recorder, scene=scene)  # fmt: skip
    except RecordingFailed as exc:  # a full or read-only disk (2), a recording process that died or stalled (1)
        print(f"capsviz record: error: {exc}", file=sys.stderr)
        return 2 if exc.storage else 1
    agg = results["aggregated"]
    done = f"{agg['n_episodes']} episode(s), success {agg['pc_success']:.1f}%" if agg["n_episodes"] else "no episode finished"
    if signum is not None:
        print(f"capsviz record: interrupted ({results['info']['interrupted']}); {done}; recordings in {out}", file=sys.stderr)
        return 128 + signum
    print(f"{out}: {done}")
    return 0
