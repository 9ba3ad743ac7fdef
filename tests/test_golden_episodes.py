"""The shipped policies decide on fixed seeds exactly as the golden file says (tests/artifacts/golden_episodes.json).

Same-session round trips cannot catch a change that alters decisions everywhere at once (a tokenizer, a
seed derivation, a scene edit); this can. A change meant to alter decisions regenerates the file with
``scripts/regenerate-golden-episodes.py`` and says so in its commit message.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # every golden episode of every task decided again: `make test` only

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = json.loads((ROOT / "tests" / "artifacts" / "golden_episodes.json").read_text())


@pytest.fixture(scope="module")
def regenerated() -> dict:
    spec = importlib.util.spec_from_file_location("regenerate", ROOT / "scripts" / "regenerate-golden-episodes.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.golden_episodes()


@pytest.mark.parametrize("run", list(GOLDEN["episodes"]))
def test_every_decision_on_the_golden_seeds_is_unchanged(regenerated: dict, run: str) -> None:
    now = regenerated["episodes"][run]
    for golden, episode in zip(GOLDEN["episodes"][run], now, strict=True):
        where = f"{run} seed {golden['seed']}"
        assert [c["tokens"] for c in episode["chunks"]] == [c["tokens"] for c in golden["chunks"]], f"{where}: executed chunks differ"
        assert [c["gate_fired"] for c in episode["chunks"]] == [c["gate_fired"] for c in golden["chunks"]], f"{where}: gate differs"
        assert [c["gate_value"] for c in episode["chunks"]] == pytest.approx([c["gate_value"] for c in golden["chunks"]], abs=1e-6)
        assert (episode["success"], episode["steps"], episode["end_reason"]) == (golden["success"], golden["steps"], golden["end_reason"]), where


def test_the_golden_seeds_cover_successes_failures_and_system_2() -> None:
    episodes = [e for run in GOLDEN["episodes"].values() for e in run]
    assert {e["success"] for e in episodes} == {True, False}
    assert any(c["gate_fired"] for e in episodes for c in e["chunks"])
    assert {run.split("/")[0] for run in GOLDEN["episodes"]} == {"fork", "sequential", "stack", "sort"}
