"""The ``capsviz`` command line: one subcommand per module in ``capsviz.commands``.

Each command module exposes ``add_parser(subparsers)`` (cheap: no torch import) and ``run(args) -> int``
(imports what it needs), so ``capsviz --help`` answers at once. A new command is one module and one entry
in ``COMMANDS``; options several commands share are defined once in ``capsviz.commands._options``.
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys
from collections.abc import Sequence
from typing import NoReturn

from capsviz import __version__

# Subcommand name -> module under capsviz.commands. Order is the order of `capsviz --help`.
COMMANDS: dict[str, str] = {
    "pivotal": "pivotal",
    "bench": "bench",
    "demos": "demos",
    "train": "train",
    "eval": "eval",
    "study": "study",
    "record": "record",
    "live": "live",
    "inspect": "inspect",
    "replay": "replay",
    "branch": "branch",
    "explain": "explain",
}


class CommandParser(argparse.ArgumentParser):
    """argparse with capsviz's error convention: one line on stderr (``capsviz CMD: error: ...`` and where to
    look), exit code 2; ``{tasks}`` in help texts filled from the task registry only when help is shown;
    backticks shown as quotes."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")

    def format_help(self) -> str:
        if any("{tasks}" in (action.help or "") for action in self._actions):
            from capsviz.envs.registry import TASKS  # imports mujoco: only when help is printed

            for action in self._actions:
                if action.help and "{tasks}" in action.help:
                    action.help = action.help.replace("{tasks}", ", ".join(TASKS))
        # Descriptions are often module docstrings: their ``code`` marks read as quotes in a terminal.
        return re.sub(r"``?([^`\n]+?)``?", r"'\1'", super().format_help())


def build_parser() -> argparse.ArgumentParser:
    parser = CommandParser(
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
    from capsviz.commands._options import OptionError, check_mujoco_gl, fail

    try:
        check_mujoco_gl()
        return int(args.run(args) or 0)
    except OptionError as exc:  # a bad value a command found before doing anything
        return fail(args.command, str(exc))
    except KeyboardInterrupt:
        print("capsviz: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
