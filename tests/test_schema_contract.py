"""The recording contract is written once (``capsviz.trace.schema.ENTITIES``): the recordings hold exactly
what it declares, the reader finds only declared columns, and docs/recording-schema.md states it."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from test_record import record_run

from capsviz.trace import schema as s
from capsviz.trace.rrd import open_recording

DOCS = Path(__file__).resolve().parents[1] / "docs" / "recording-schema.md"
ONLY_SOMETIMES = {s.CAMERA, s.CONFIG, s.END_REASON}
"""Optional entities a gated, looked-ahead run without cameras or live changes may leave out."""


def _documented_rows() -> dict[str, tuple[str, str]]:
    """Path -> (archetype cell, rows cell) of every row of the Entities section's tables."""
    text = DOCS.read_text()
    section = text[text.index("\n## Entities") : text.index("\n## End reasons")]
    rows: dict[str, tuple[str, str]] = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 3 and (m := re.fullmatch(r"`([^`]+)`", cells[0])):
            rows[m.group(1)] = (cells[1], cells[2])
    return rows


@pytest.fixture(scope="module")
def recorded_columns(tmp_path_factory) -> set[tuple[str, str, str]]:
    """(path, archetype, field) of every non-property column of a gated, looked-ahead fork episode."""
    out = tmp_path_factory.mktemp("contract") / "run"
    results = record_run(out, [0])
    store = open_recording(out / results["per_episode"][0]["file"]).store
    return {(c.entity_path, (c.archetype or "").split(".")[-1], c.component.split(":")[-1])
            for c in store.schema().component_columns() if not c.entity_path.startswith("/__properties")}  # fmt: skip


def test_every_recorded_column_is_declared_by_the_contract(recorded_columns: set[tuple[str, str, str]]) -> None:
    for path, archetype, field in recorded_columns:
        assert field in s.entity(path, archetype).fields, f"{path} {archetype}:{field} is written but not declared"


def test_every_declared_entity_is_recorded(recorded_columns: set[tuple[str, str, str]]) -> None:
    written = {(s.pattern(path), archetype) for path, archetype, _ in recorded_columns}
    missing = [(e.path, e.archetype) for e in s.ENTITIES if e.path not in ONLY_SOMETIMES and (e.path, e.archetype) not in written]
    assert not missing, f"declared but not written: {missing}"


def test_the_reader_cannot_ask_for_an_undeclared_column() -> None:
    assert s.column(s.ACTION, "scalars") == "/action:Scalars:scalars"
    assert s.column("/world/bodies/puck", "translation") == "/world/bodies/puck:Transform3D:translation"
    with pytest.raises(KeyError, match="not in the recording contract"):
        s.column(s.ACTION, "values")
    with pytest.raises(KeyError, match="not in the recording contract"):
        s.entity(s.ACTION, "Points3D")


def test_the_documentation_states_every_entity_with_its_archetype_and_rows() -> None:
    documented = _documented_rows()
    for e in s.ENTITIES:
        assert e.path in documented, f"{e.path} is not in {DOCS.name}'s Entities tables"
        archetypes, rows = documented[e.path]
        assert e.archetype in archetypes, f"{e.path}: {DOCS.name} says {archetypes!r}, the contract {e.archetype}"
        shared = any(o.path == e.path and o is not e for o in s.ENTITIES)
        if e.rows != "static" or not shared:
            for kind in e.rows.split(", "):
                assert kind in rows, f"{e.path}: {DOCS.name} says rows {rows!r}, the contract {e.rows!r}"


def test_the_documentation_states_nothing_the_contract_does_not() -> None:
    declared = {e.path for e in s.ENTITIES}
    extra = sorted(set(_documented_rows()) - declared)
    assert not extra, f"{DOCS.name} documents entities the contract does not declare: {extra}"
