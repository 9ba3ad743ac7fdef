"""``capsviz live``: watch a bundled task run under CAPS in the Rerun web viewer, recording it at the same time."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from capsviz.commands.record import GAMMA_HELP


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``live``; cheap (no rerun, torch or mujoco import)."""
    parser = subparsers.add_parser(
        "live",
        help="run a task under CAPS and watch it live: viser view with controls, and the Rerun web viewer (works headless)",
        description="Run episodes (seeds 0, 1, 2, ...) under a decoding method and serve two views of them: the viser "
        "view (MuJoCo scene, ghost paths of every System-2 proposal, play/pause/step controls, alpha/gamma/N "
        "sliders, proposal review) and the Rerun web viewer from the rerun-sdk wheel with the recording streamed "
        "over gRPC. Prints both URLs and records every episode to recordings/live-<timestamp>/. Runs until "
        "Ctrl-C (or --episodes), then keeps serving until Ctrl-C.",
    )
    parser.add_argument("--task", default="fork", help="bundled task (fork, sequential, stack; default fork)")
    parser.add_argument("--method", default="caps", help="method preset (default caps)")
    parser.add_argument("--policy", default=None, help="checkpoint folder (default: the task's shipped checkpoint)")
    parser.add_argument("--episodes", type=int, default=None, help="stop after this many episodes (default: never)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first episode (default 0)")
    parser.add_argument("--scene", type=Path, default=None, metavar="PATH",
                        help="MJCF file to use instead of the task's bundled scene (scenes/<task>.xml); it must keep "
                             "the task's named parts (bodies, sites, joints, actuators, welds)")  # fmt: skip
    parser.add_argument("--n-mcmc", type=int, default=None, help="System-2 budget N (default: the preset's)")
    parser.add_argument("--alpha", type=float, default=None, help="sharpening exponent (default: the preset's)")
    parser.add_argument("--gamma", type=float, default=None, help=GAMMA_HELP)
    parser.add_argument("--gate", default=None, help="gate metric (default: the preset's)")
    parser.add_argument("--connect", default=None, metavar="URL",
                        help="stream to a viewer you already run (e.g. rerun+http://127.0.0.1:9876/proxy); serve nothing")  # fmt: skip
    parser.add_argument("--viser-port", type=int, default=8080, help="viser view port (default 8080; a busy port moves to the next)")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address the viser view binds to (default 127.0.0.1; 0.0.0.0 exposes it, unauthenticated)")  # fmt: skip
    parser.add_argument("--paused", action="store_true", help="start paused (press Play or Step in the viser view)")
    parser.add_argument("--web-port", type=int, default=9090, help="Rerun web viewer port (default 9090)")
    parser.add_argument("--grpc-port", type=int, default=9876, help="gRPC port (default 9876)")
    parser.add_argument("--no-record", action="store_true", help="do not write .rrd files")
    parser.add_argument("--record-dir", type=Path, default=Path("recordings"), help="parent of the run directory (default recordings/)")
    parser.add_argument("--fast", action="store_true", help="do not sleep to real time between control steps")
    parser.add_argument("--exit-when-done", action="store_true", help="exit after --episodes instead of serving on")
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"), help="policy device (default cpu)")
    parser.set_defaults(run=run)
    return parser


def run(args: argparse.Namespace) -> int:
    from capsviz.caps import CapsInputError
    from capsviz.commands._common import task_method_error
    from capsviz.commands.record import build_config, with_default_gamma

    def fail(message: str) -> int:
        print(f"capsviz live: {message}", file=sys.stderr)
        return 2

    if (error := task_method_error(args.task, args.method)) is not None:
        return fail(error)
    if args.episodes is not None and args.episodes < 1:
        return fail(f"--episodes must be >= 1, got {args.episodes}")
    try:
        config = build_config(args.method, args.n_mcmc, args.alpha, args.gamma, args.gate)
    except CapsInputError as exc:
        return fail(str(exc))
    from capsviz.apps.live import live
    from capsviz.envs import check_scene
    from capsviz.policy.checkpoints import CheckpointError, load_policy
    from capsviz.sim import SceneError

    try:
        scene = None if args.scene is None else check_scene(args.task, args.scene)
    except SceneError as exc:
        return fail(str(exc))
    try:
        policy = load_policy(args.policy or args.task, device=args.device, task=args.task)
    except CheckpointError as exc:
        return fail(str(exc))
    config = with_default_gamma("live", args, args.task, policy, config, scene)
    import signal

    def on_sigterm(signum: int, frame: object) -> None:  # finalise the open recording as Ctrl-C does
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_sigterm)
    try:
        live(args.task, policy, config, method=args.method, policy_name=str(args.policy or args.task),
             episodes=args.episodes, first_seed=args.seed, connect=args.connect, web_port=args.web_port,
             grpc_port=args.grpc_port, viser_port=args.viser_port, host=args.host, paused=args.paused,
             record_dir=None if args.no_record else args.record_dir, fast=args.fast,
             exit_when_done=args.exit_when_done, scene=scene)  # fmt: skip
    except KeyboardInterrupt:
        # Stopping a live session is how it normally ends: the open recording is finalised, exit 0.
        print("capsviz live: stopped; recordings finalised", file=sys.stderr)
        return 0
    except OSError as exc:  # a busy port, an unwritable recordings directory
        return fail(str(exc))
    return 0
