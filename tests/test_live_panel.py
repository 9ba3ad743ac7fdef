"""The live panel names the configuration in force and the success rate docs/evaluation.md reports for it,
from a table shipped in the package (an installed package has no docs/), which must agree with the docs."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

from capsviz.apps.evaluated import evaluated_line, evaluated_table
from capsviz.caps import preset

ROOT = Path(__file__).resolve().parents[1]


def test_the_packaged_figures_are_the_ones_docs_evaluation_md_reports() -> None:
    spec = importlib.util.spec_from_file_location("evaluated_figures", ROOT / "scripts" / "evaluated_figures.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    from_docs = script.figures((ROOT / "docs" / "evaluation.md").read_text(), ROOT / "docs")
    packaged = json.loads((ROOT / "capsviz" / "apps" / "evaluated.json").read_text())
    assert packaged == json.loads(json.dumps(from_docs)), "run `python scripts/evaluated_figures.py`"
    assert evaluated_table() == packaged


def test_the_demo_configuration_shows_its_evaluated_success_rate() -> None:
    fork = evaluated_table()["tasks"]["fork"]["methods"]["caps_always"]
    line = evaluated_line("fork", "caps_always", preset("caps_always", n_mcmc=10), shipped_policy=True, bundled_scene=True)
    assert "fork · caps_always · N 10 · alpha 2" in line and f"{fork['success']:.1%}" in line and "evaluated success" in line


def test_a_configuration_that_was_not_evaluated_says_what_differs() -> None:
    line = evaluated_line("fork", "caps_always", preset("caps_always", n_mcmc=5), shipped_policy=True, bundled_scene=True)
    assert "only with N = 10" in line and "evaluated success" not in line
    gated = evaluated_line("fork", "caps", preset("caps", n_mcmc=10, gamma=1.0), shipped_policy=True, bundled_scene=True)
    assert "calibrated gamma" in gated
    calibrated = evaluated_table()["tasks"]["fork"]["gamma"]
    ok = evaluated_line("fork", "caps", preset("caps", n_mcmc=10, gamma=calibrated), shipped_policy=True, bundled_scene=True)
    assert "evaluated success" in ok
    other = evaluated_line("fork", "caps_always", preset("caps_always", n_mcmc=10), shipped_policy=False, bundled_scene=False)
    assert "the shipped policy" in other and "the bundled scene" in other


def test_the_demo_runs_the_evaluated_configuration() -> None:
    import argparse

    from capsviz.commands import live

    spec = importlib.util.spec_from_file_location("demo_app", ROOT / "app.py")
    app = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(app)  # defines DEMO_ARGS; runs nothing (no __main__)
    parser = argparse.ArgumentParser()
    live.add_parser(parser.add_subparsers())
    args = parser.parse_args(app.DEMO_ARGS)
    table = evaluated_table()
    assert (args.task, args.method, args.n_mcmc) == ("fork", "caps_always", table["n_mcmc"])
    assert preset(args.method).alpha == table["alpha"]
