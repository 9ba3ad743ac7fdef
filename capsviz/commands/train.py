"""``capsviz train``: train the built-in action-token policy on a demonstrations dataset."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from capsviz.commands._options import path_arg


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "train",
        help="train the built-in action-token policy on a LeRobot dataset (CPU, minutes)",
        description="Train a CapsTokenPolicy (LeRobot PreTrainedPolicy) on a dataset written by 'capsviz demos', "
        "from a fixed seed, and save it with save_pretrained (config.json + model.safetensors).",
    )
    parser.add_argument("--dataset", type=path_arg, required=True, help="LeRobot dataset folder (from 'capsviz demos')")
    parser.add_argument("--out", type=path_arg, required=True, help="checkpoint folder to write")
    parser.add_argument("--steps", type=int, default=2000, help="optimisation steps (default 2000)")
    parser.add_argument("--batch-size", type=int, default=256, help="batch size (default 256)")
    parser.add_argument("--seed", type=int, default=0, help="seed of initialisation, batches and validation split (default 0)")
    parser.add_argument("--actions-per-chunk", type=int, default=4, help="actions per chunk (default 4)")
    parser.add_argument("--bins", type=int, default=33, help="bins per action dimension (default 33)")
    parser.add_argument("--lr", type=float, default=1e-3, help="peak learning rate (default 1e-3, cosine to 10%%)")
    parser.add_argument("--d-model", type=int, default=96, help="transformer width (default 96)")
    parser.add_argument("--layers", type=int, default=3, help="transformer layers (default 3)")
    parser.add_argument("--object-absolute", action="store_true", help="object tokens also carry each object's own position, not only its offset from the end effector")
    parser.add_argument("--object-words", action="store_true", help="object tokens also tell where the word naming the object (red for red_x) first occurs in the instruction")
    parser.add_argument("--compact-instructions", action="store_true", help="drop the words every instruction of the task shares (a shorter sequence trains faster)")
    parser.add_argument("--overwrite", action="store_true", help="replace --out if it already holds a checkpoint")
    parser.add_argument("--threads", type=int, default=None, metavar="N",
                        help="torch threads for training on the CPU (default: torch's, one per core: a batch of 256 is worth them)")  # fmt: skip
    parser.set_defaults(run=run)
    return parser


def run(args: argparse.Namespace) -> int:
    import math

    from capsviz.commands._options import OptionError, check_output_dir

    for flag, value, low, high in (("--steps", args.steps, 1, 10**8), ("--batch-size", args.batch_size, 1, 1 << 16),
                                   ("--actions-per-chunk", args.actions_per_chunk, 1, 64), ("--bins", args.bins, 2, 4096),
                                   ("--d-model", args.d_model, 8, 4096), ("--layers", args.layers, 1, 64),
                                   ("--seed", args.seed, 0, 2**63 - 1)):  # fmt: skip
        if not low <= value <= high:
            raise OptionError(f"{flag} must be in {low}..{high:,}, got {value}")
    if not (math.isfinite(args.lr) and args.lr > 0):
        raise OptionError(f"--lr must be a finite number > 0, got {args.lr!r}")
    if not args.dataset.is_dir():
        raise OptionError(f"--dataset {args.dataset} is not a folder; write one with 'capsviz demos'")
    if args.out.is_dir() and any(args.out.iterdir()) and not args.overwrite:
        raise OptionError(f"{args.out} exists and is not empty; pass --overwrite to replace it")
    check_output_dir(args.out, "--out")
    if args.threads is not None:
        from capsviz.commands._options import check_threads

        check_threads(args.threads)
        import torch

        torch.set_num_threads(args.threads)
    from capsviz.commands.demos import _quiet_lerobot
    from capsviz.policy.training import train

    _quiet_lerobot()
    try:
        report = train(args.dataset, args.out, steps=args.steps, batch_size=args.batch_size, seed=args.seed,
                       actions_per_chunk=args.actions_per_chunk, n_bins=args.bins, lr=args.lr, d_model=args.d_model,
                       n_layers=args.layers, object_absolute=args.object_absolute, object_words=args.object_words,
                       compact_instructions=args.compact_instructions)  # fmt: skip
    except FileNotFoundError as exc:
        print(f"capsviz train: {exc}", file=sys.stderr)
        return 2
    print(
        f"trained {report.steps} steps in {report.seconds:.0f} s: train loss {report.train_loss:.4f}, validation loss {report.val_loss:.4f}, validation token accuracy {report.val_token_accuracy:.3f}"
    )
    print(report.path)
    return 0
