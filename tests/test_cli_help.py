"""The command line's help: one convention for every command, read from the registries."""

from __future__ import annotations

import subprocess
import sys

import pytest

from capsviz.caps.config import GATE_METRICS, PRESETS
from capsviz.cli import COMMANDS, build_parser


def help_of(command: str) -> str:
    parser = build_parser()
    subparsers = next(a for a in parser._actions if a.dest == "command")
    return subparsers.choices[command].format_help()


@pytest.mark.parametrize("command", list(COMMANDS))
def test_no_help_shows_raw_backticks(command: str) -> None:
    assert "`" not in help_of(command)


@pytest.mark.parametrize("command", ["eval", "record", "live"])
def test_the_run_commands_list_every_method_preset_gate_and_task_from_the_registries(command: str) -> None:
    from capsviz.envs import TASKS

    text = " ".join(help_of(command).split())
    for name in [*PRESETS, *GATE_METRICS, *TASKS]:
        assert name in text, f"{command} --help does not name {name}"
    for flag in ("--task", "--policy", "--scene", "--episodes", "--seed", "--n-mcmc", "--alpha", "--gamma", "--gate",
                 "--trigger-rate", "--device"):  # fmt: skip
        assert flag in text


def test_live_and_inspect_name_their_servers_the_same_way() -> None:
    for command in ("live", "inspect"):
        text = help_of(command)
        for flag in ("--host", "--viser-port", "--web-port", "--grpc-port", "--serve", "--connect"):
            assert flag in text, f"{command} --help lacks {flag}"


def test_building_the_parser_imports_neither_torch_nor_mujoco() -> None:
    code = "import sys; from capsviz.cli import build_parser; build_parser(); print(sorted({'torch', 'mujoco', 'rerun'} & set(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
