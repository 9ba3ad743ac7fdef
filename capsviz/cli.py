"""The ``capsviz`` command line: one subcommand per module in ``capsviz.commands``.

Each command module exposes ``add_parser(subparsers)`` (cheap: no torch import) and ``run(args) -> int``
(imports what it needs), so ``capsviz --help`` answers at once.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from capsviz import __version__

# Subcommand name -> module under capsviz.commands. Order is the order of `capsviz --help`.
COMMANDS: dict[str, str] = {
    "pivotal": "pivotal",
    "bench": "bench",
    "demos": "demos",
    "train": "train",
    "eval": "eval",
    "record": "record",
    "live": "live",
    "inspect": "inspect",
    "replay": "replay",
    "branch": "branch",
    "explain": "explain",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="capsviz",
        description="Run an action-token policy under Context-Aware Power Sampling (CAPS) and inspect every decision.",
    )
    parser.add_argument("--version", action="version", version=f"capsviz {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module_name in COMMANDS.values():
        module = importlib.import_module(f"capsviz.commands.{module_name}")
        module.add_parser(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except KeyboardInterrupt:
        print("capsviz: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
