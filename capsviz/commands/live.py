"""``capsviz live``: watch a bundled task run under CAPS in the Rerun web viewer, recording it at the same time."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from capsviz.commands._options import add_run_options, add_server_options, path_arg

DEFAULT_CONNECT = "rerun+http://127.0.0.1:9876/proxy"
"""Where ``--connect`` without a URL streams: a Rerun viewer started with its defaults (``rerun``)."""


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``live``; cheap (no rerun, torch or mujoco import)."""
    parser = subparsers.add_parser(
        "live",
        help="run a task under CAPS and watch it live: viser view with controls, and the Rerun web viewer (works headless)",
        description="Run episodes (seeds --seed, --seed + 1, ...) under a decoding method and serve two views of them: "
        "the viser view (MuJoCo scene, ghost paths of every System-2 proposal, play/pause/step controls, "
        "alpha/gamma/N sliders, proposal review) and the Rerun web viewer from the rerun-sdk wheel with the "
        "recording streamed over gRPC. Prints both URLs and records every episode to recordings/live-<timestamp>/. "
        "Runs until Ctrl-C (or --episodes), then keeps serving until Ctrl-C. Every server binds to --host.",
    )
    add_run_options(parser, task_default="fork", episodes_help="stop after this many episodes (default: never)")
    rerun = parser.add_mutually_exclusive_group()
    rerun.add_argument("--serve", action="store_true",
                       help="serve Rerun's web viewer and gRPC server on --web-port and --grpc-port (the default)")  # fmt: skip
    rerun.add_argument("--connect", nargs="?", const=DEFAULT_CONNECT, default=None, metavar="URL",
                       help=f"stream to a Rerun viewer you already run instead (default URL {DEFAULT_CONNECT}); serve no Rerun server")  # fmt: skip
    rerun.add_argument("--headless", action="store_true", help="no Rerun viewer at all: the viser view and the recordings only")
    add_server_options(parser)
    parser.add_argument("--paused", action="store_true", help="start paused (press Play or Step in the viser view)")
    parser.add_argument("--save", type=path_arg, default=None, metavar="FILE",
                        help="also save the whole session, every episode's recording, to this one .rrd file (rewritten as "
                             "each episode ends; an existing file only with --overwrite), as Rerun's --save does")  # fmt: skip
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --save FILE")
    parser.add_argument("--no-record", action="store_true", help="do not write the run directory's per-episode .rrd files")
    parser.add_argument("--record-dir", type=path_arg, default=Path("recordings"), metavar="DIR",
                        help="parent of the run directory (default recordings/)")  # fmt: skip
    parser.add_argument("--fast", action="store_true", help="do not sleep to real time between control steps")
    parser.add_argument("--exit-when-done", action="store_true", help="exit after --episodes instead of serving on")
    parser.set_defaults(run=run)
    return parser


def run(args: argparse.Namespace) -> int:
    import signal

    from capsviz.commands._options import (
        OptionError,
        build_config,
        check_host,
        check_output_dir,
        check_port,
        check_port_number,
        check_run_options,
        check_save_file,
        check_viewer_url,
        fail,
        load_run,
        with_default_gamma,
    )

    check_run_options(args)
    config = build_config(args, args.method)
    args.host = check_host(args.host)
    check_port_number(args.viser_port, "--viser-port")  # viser moves a busy port to the next itself
    if args.connect is not None:
        check_viewer_url(args.connect)
    serve = args.connect is None and not args.headless
    if serve:  # before anything runs: a busy port would otherwise surface after the first episode
        check_port(args.host, args.web_port, "--web-port")
        check_port(args.host, args.grpc_port, "--grpc-port")
        if args.web_port == args.grpc_port:
            raise OptionError(f"--web-port and --grpc-port are both {args.web_port}; give them different ports")
    if not args.no_record:
        check_output_dir(args.record_dir, "--record-dir")
    if args.save is not None:
        check_save_file(args.save, overwrite=args.overwrite)
    # Installed explicitly: a shell starts a background job with SIGINT ignored, and Python then keeps it so.
    signal.signal(signal.SIGINT, _raise_interrupt)
    signal.signal(signal.SIGTERM, _raise_interrupt)  # finalise the open recording as Ctrl-C does
    scene, policy = load_run(args)
    config = with_default_gamma("live", args, policy, config, scene)
    from capsviz.apps.live import live

    try:
        live(args.task, policy, config, method=args.method, policy_name=str(args.policy or args.task),
             episodes=args.episodes, first_seed=args.seed, connect=args.connect, rerun_viewer=not args.headless,
             web_port=args.web_port, grpc_port=args.grpc_port, viser_port=args.viser_port, host=args.host,
             paused=args.paused, record_dir=None if args.no_record else args.record_dir, save=args.save, fast=args.fast,
             exit_when_done=args.exit_when_done, scene=scene)  # fmt: skip
    except KeyboardInterrupt:
        # Stopping a live session is how it normally ends: the open recording is finalised, exit 0.
        print("capsviz live: stopped; recordings finalised", file=sys.stderr)
        return 0
    except OSError as exc:  # a port taken since the check, an unwritable recordings directory
        return fail("live", str(exc))
    return 0


def _raise_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt
