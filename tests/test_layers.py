"""The layering of docs/ARCHITECTURE.md: data flows one way, so a module imports only from its own layer
or the layers before it in ``LAYERS``, and ``capsviz/caps`` imports nothing of capsviz but itself.

Imports are read from the source with ``ast`` (those inside functions too: a lazy import is still a
dependency), so the test needs none of the libraries the modules import.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "capsviz"

LAYERS = ("caps", "envs", "policy", "runtime", "trace", "sinks", "viewer", "replay", "explain", "inspect", "apps", "commands", "bench")
"""The layers in the order of docs/ARCHITECTURE.md: each may import the ones before it."""

KNOWN_UPWARD = {
    ("apps/distributed.py", "capsviz.commands._options"),
    ("commands/bench.py", "capsviz.bench"),
    ("explain/drift_study.py", "capsviz.inspect.drift"),
    ("explain/fork_study.py", "capsviz.apps.evaluate"),
    ("explain/gate_drift.py", "capsviz.apps.evaluate"),
}
"""Upward imports of the upper layers that are there today (a new one fails the test)."""


def capsviz_imports(path: Path) -> list[tuple[int, str]]:
    """``(line, module)`` of every absolute import of a ``capsviz`` module in ``path``."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module))
    return [(line, module) for line, module in found if module == "capsviz" or module.startswith("capsviz.")]


def layer_of(module: str) -> str | None:
    """The layer of ``capsviz.LAYER...``, or None for modules outside the layers (``palette``, ``sim``, ...)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in LAYERS else None


def upward_imports(layer: str, package: Path = PACKAGE) -> list[str]:
    """``file:line imports module`` for each import in ``layer`` of a layer after it."""
    rank = LAYERS.index(layer)
    bad = []
    for path in sorted((package / layer).rglob("*.py")):
        name = path.relative_to(package).as_posix()
        for line, module in capsviz_imports(path):
            target = layer_of(module)
            if target is not None and LAYERS.index(target) > rank and (name, module) not in KNOWN_UPWARD:
                bad.append(f"{name}:{line} imports {module}")
    return bad


@pytest.mark.parametrize("layer", LAYERS)
def test_no_module_imports_a_later_layer(layer: str) -> None:
    assert upward_imports(layer) == []


def test_the_algorithm_imports_nothing_of_capsviz_but_itself() -> None:
    outside = [f"{path.relative_to(PACKAGE)}:{line} imports {module}"
               for path in sorted((PACKAGE / "caps").rglob("*.py"))
               for line, module in capsviz_imports(path)
               if not (module == "capsviz.caps" or module.startswith("capsviz.caps."))]  # fmt: skip
    assert outside == []


def test_the_check_sees_an_upward_import(tmp_path: Path) -> None:
    """Negative control: a trace module importing a sink, lazily inside a function, is found."""
    (tmp_path / "trace").mkdir()
    (tmp_path / "trace" / "journal.py").write_text("import capsviz.caps\n\n\ndef read():\n    from capsviz.sinks.process import read_journal\n")
    assert upward_imports("trace", tmp_path) == ["trace/journal.py:5 imports capsviz.sinks.process"]
