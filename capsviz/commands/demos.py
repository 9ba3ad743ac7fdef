"""``capsviz demos``: record scripted-expert demonstrations of a task into a LeRobot dataset."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from capsviz.commands._options import path_arg


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``demos``; cheap (no mujoco, torch or lerobot import)."""
    parser = subparsers.add_parser(
        "demos",
        help="record scripted-expert demonstrations as a LeRobot dataset",
        description="Record successful scripted-expert episodes of a task into a local LeRobot v3 dataset.",
    )
    parser.add_argument("--task", required=True, help="task name (fork, sequential, stack, sort)")
    parser.add_argument("--episodes", type=int, required=True, help="number of successful episodes to record")
    parser.add_argument("--out", type=path_arg, required=True, help="dataset directory (created)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first attempt; attempt i uses seed + i")
    parser.add_argument("--noise", type=float, default=0.05, help="std of the expert's action noise (actions in [-1, 1])")
    parser.add_argument(
        "--expert",
        choices=("scripted", "reactive"),
        default="scripted",
        help="scripted: the task's expert, recording its noisy actions (default); reactive (tabletop tasks): a memoryless expert that records its clean actions while executing noisy ones",
    )
    parser.add_argument("--perturb", type=float, default=0.0, help="reactive expert: per-step probability of a burst of random actions it then recovers from")
    parser.add_argument("--images", action="store_true", help="also store the top camera as observation.images.top")
    parser.add_argument("--overwrite", action="store_true", help="replace --out if it exists and is not empty")
    parser.set_defaults(run=run)
    return parser


def run(args: argparse.Namespace) -> int:
    _quiet_lerobot()
    from capsviz.data import DatasetExistsError, record_demos
    from capsviz.envs import UnknownTaskError, env_class

    try:
        env_class(args.task)
    except UnknownTaskError as exc:
        print(f"capsviz demos: {exc}", file=sys.stderr)
        return 2
    import math

    from capsviz.commands._options import OptionError, check_episodes, check_output_dir

    check_episodes(args.episodes, args.seed)
    if not (math.isfinite(args.noise) and args.noise >= 0):
        raise OptionError(f"--noise must be a finite number >= 0, got {args.noise!r}")
    if not (math.isfinite(args.perturb) and 0 <= args.perturb <= 1):
        raise OptionError(f"--perturb must be a probability in [0, 1], got {args.perturb!r}")
    check_output_dir(args.out, "--out")
    try:
        root = record_demos(
            args.task, args.episodes, args.out, seed=args.seed, noise=args.noise, images=args.images,
            progress=True, overwrite=args.overwrite, expert=args.expert, perturb=args.perturb,
        )  # fmt: skip
    except DatasetExistsError as exc:
        print(f"capsviz demos: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"capsviz demos: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:
        print(f"capsviz demos: {exc}", file=sys.stderr)
        return 1
    print(root)
    return 0


def _quiet_lerobot() -> None:
    """Keep the terminal to our one progress bar: lerobot logs a long traceback when torchcodec cannot
    load (it then falls back to pyav, which works), and HF datasets draws a bar per saved episode."""
    import logging

    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)
    import datasets

    datasets.disable_progress_bars()
