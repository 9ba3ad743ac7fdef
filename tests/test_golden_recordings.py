"""Recordings written by earlier versions of the writer keep reading: one file per schema version the reader
supports (``tests/artifacts/schema<N>_*.rrd``; ``scripts/regenerate-golden-recordings.py`` writes the current
version's)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from capsviz.trace.rrd import SUPPORTED_SCHEMA_VERSIONS, open_recording, read_episode
from capsviz.trace.schema import SCHEMA_VERSION

ARTIFACTS = Path(__file__).parent / "artifacts"
GOLDEN = json.loads((ARTIFACTS / "golden_episodes.json").read_text())


def test_every_supported_schema_version_has_a_golden_recording() -> None:
    versions = {int(p.name.removeprefix("schema").split("_")[0]) for p in ARTIFACTS.glob("schema*_*.rrd")}
    assert versions == set(SUPPORTED_SCHEMA_VERSIONS) and SCHEMA_VERSION in versions


def test_the_current_schema_golden_recording_holds_the_golden_decisions_and_a_state_per_chunk() -> None:
    path = ARTIFACTS / f"schema{SCHEMA_VERSION}_fork_caps_always_seed0.rrd"
    trace = read_episode(path)
    (episode,) = [e for e in GOLDEN["episodes"]["fork/caps_always"] if e["seed"] == 0]
    assert trace.started.method == "caps_always" and trace.started.config["n_mcmc"] == GOLDEN["methods"]["caps_always"]["n_mcmc"]
    assert [c.tokens.tolist() for c in trace.chunks] == [c["tokens"] for c in episode["chunks"]]
    assert [bool(c.gate_fired) for c in trace.chunks] == [c["gate_fired"] for c in episode["chunks"]]
    np.testing.assert_allclose([c.gate_value for c in trace.chunks], [c["gate_value"] for c in episode["chunks"]], rtol=1e-6)
    assert trace.n_steps == episode["steps"] and bool(trace.success) == episode["success"]
    assert trace.ended is not None and trace.ended.reason.code == episode["end_reason"]
    assert all(c.sim_state is not None and c.decoder_seed is not None for c in trace.chunks)
    assert all(len(c.proposals) == 4 and c.ghost_paths is not None for c in trace.chunks)


@pytest.mark.parametrize("path", sorted(ARTIFACTS.glob("schema*_*.rrd")), ids=lambda p: p.name)
def test_a_golden_recording_opens_complete_with_its_schema_version(path: Path) -> None:
    rec = open_recording(path)
    assert not rec.recovered, "a golden recording has its footer"
    trace = read_episode(path)
    assert trace.n_steps > 0 and trace.chunks and len(trace.steps) == trace.n_steps
