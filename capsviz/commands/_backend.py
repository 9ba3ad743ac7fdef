"""The backend options of ``record`` and ``eval`` (``--backend local|ray`` and Ray's), defined once.

Cheap to import (no ray import: it is imported only when ``--backend ray`` is chosen)."""

from __future__ import annotations

import argparse
import importlib.util
import math
from typing import Any

from capsviz.commands._options import OptionError

MAX_WORKERS = 4096


def add_backend_options(parser: argparse.ArgumentParser, *, resume: str = "", resume_help: str = "") -> None:
    """Register ``--backend``, ``--address``, ``--workers``, ``--gpus-per-worker`` (and ``--resume``, where
    ``resume`` names the option of the directory it goes on with; ``resume_help``: its help, when not the
    Ray backend's alone)."""
    parser.add_argument("--backend", default="local", choices=("local", "ray"),
                        help="where the episodes run: this process (default) or Ray workers (one actor per worker, "
                             "each holding the policy; the run directory must be on storage every node reaches)")  # fmt: skip
    parser.add_argument("--address", default=None, metavar="ADDR",
                        help="with --backend ray: 'auto' or a head node's address (default: start a local Ray instance)")  # fmt: skip
    parser.add_argument("--workers", type=int, default=None, metavar="W", help="with --backend ray: number of workers (default 2)")
    parser.add_argument("--gpus-per-worker", type=float, default=None, metavar="G",
                        help="with --backend ray: GPUs each worker reserves, fractions allowed (default 1 with --device cuda, else 0)")  # fmt: skip
    if resume:
        parser.add_argument("--resume", action="store_true",
                            help=resume_help or f"with --backend ray: go on with the run in {resume}, skipping its complete "
                                                "episodes (running the same command again does the same)")  # fmt: skip


def check_backend_options(args: argparse.Namespace) -> Any:  # Backend | None
    """The checked ``Backend`` for ``--backend ray`` (None for local); raises ``OptionError``.

    With Ray, ``args.device`` becomes the workers' device and the driver's copy of the policy (checks,
    calibration) stays on the CPU, which a driver without a GPU has."""
    ray_only = [flag for flag, given in (("--address", args.address is not None), ("--gpus-per-worker", args.gpus_per_worker is not None),
                                         ("--workers", args.workers is not None)) if given]  # fmt: skip
    if args.backend == "local":
        if ray_only:
            raise OptionError(f"{ray_only[0]} needs --backend ray")
        return None
    workers = 2 if args.workers is None else args.workers
    if not 1 <= workers <= MAX_WORKERS:
        raise OptionError(f"--workers must be in 1..{MAX_WORKERS}, got {workers}")
    gpus = args.gpus_per_worker if args.gpus_per_worker is not None else (1.0 if args.device == "cuda" else 0.0)
    if not (math.isfinite(gpus) and 0.0 <= gpus <= 64):
        raise OptionError(f"--gpus-per-worker must be a number from 0 to 64 (fractions allowed), got {args.gpus_per_worker!r}")
    if args.device == "cuda" and gpus == 0:
        raise OptionError("--device cuda with --gpus-per-worker 0: the workers would see no GPU; give --gpus-per-worker (e.g. 1 or 0.5)")
    if args.address is not None:
        check_address(args.address)
    if getattr(args, "recorder", "process") != "process":
        raise OptionError("--recorder is for --backend local; Ray workers record in their own process")
    if importlib.util.find_spec("ray") is None:
        raise OptionError("--backend ray needs the ray package: pip install 'ray==2.60.0'")
    from capsviz.apps.distributed import Backend, probe

    if args.address is not None and (reason := probe(args.address)) is not None:  # before the policy loads or anything is written
        raise OptionError(f"--address {args.address}: no Ray cluster to join there ({reason}); start one there "
                          "(ray start --head) or fix the address")  # fmt: skip

    backend = Backend(address=args.address, workers=workers, gpus_per_worker=gpus, device=args.device)
    args.device = "cpu"
    return backend


def check_address(address: str) -> None:
    """``--address`` is ``auto``, a ``ray://`` client URL, or ``HOST:PORT`` where something listens (Ray
    itself retries an address where nothing answers for minutes)."""
    if address in ("auto",) or address.startswith("ray://"):
        return
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise OptionError(f"--address {address!r} is not 'auto' or HOST:PORT of a Ray head node (such as 10.0.0.1:6379)")
    from capsviz.apps.rerun_web import listening

    if not listening(host.strip("[]"), int(port)):
        raise OptionError(f"--address {address}: no Ray head node answers there; start one (ray start --head) or fix the address")
