"""The success rates ``docs/evaluation.md`` reports (copied into the package as ``evaluated.json`` by
``scripts/evaluated_figures.py``), and whether a running configuration is the one they were measured with."""

from __future__ import annotations

import json
import math
from functools import cache
from importlib import resources
from typing import Any

from capsviz.caps import CapsConfig

ALPHA_METHODS = ("caps", "caps_always")
"""Presets whose alpha the evaluation set (mh_alpha1 fixes alpha = 1; the others do not sharpen)."""


@cache
def evaluated_table() -> dict[str, Any]:
    """The packaged figures (``{}`` when the package file is missing: the panel then says so)."""
    try:
        return json.loads(resources.files("capsviz.apps").joinpath("evaluated.json").read_text())
    except (FileNotFoundError, ModuleNotFoundError, json.JSONDecodeError):
        return {}


def evaluated_line(task: str, method: str, config: CapsConfig, *, shipped_policy: bool, bundled_scene: bool) -> str:
    """One markdown line: the running configuration and its evaluated success rate, or why there is none."""
    table = evaluated_table()
    running = f"{task} · {method} · N {config.n_mcmc}" + (f" · alpha {config.alpha:g}" if method in ALPHA_METHODS else "")
    if method == "caps":
        running += f" · gate {config.gate}, gamma {config.gamma:.4g}"
    entry = table.get("tasks", {}).get(task, {})
    figure = entry.get("methods", {}).get(method)
    if figure is None:
        return f"running **{running}**; no evaluated success rate for it is shipped"
    differs = []
    if not shipped_policy:
        differs.append("the shipped policy")
    if not bundled_scene:
        differs.append("the bundled scene")
    if method != "greedy" and config.n_mcmc != table["n_mcmc"]:
        differs.append(f"N = {table['n_mcmc']}")
    if method in ALPHA_METHODS and not math.isclose(config.alpha, table["alpha"]):
        differs.append(f"alpha = {table['alpha']:g}")
    if method == "caps" and (config.gate != "mean_entropy" or abs(config.gamma - entry["gamma"]) > 5e-4):
        differs.append(f"gate mean_entropy with the calibrated gamma {entry['gamma']:g}")
    low, high = figure["ci"]
    measured = f"{figure['success']:.1%} [{low:.1%}, {high:.1%}] of {entry['episodes']} seeds"
    if differs:
        return f"running **{running}**; evaluated ({measured}) only with {', '.join(differs)}"
    return f"running **{running}**: evaluated success **{measured}** (`capsviz eval`, docs/evaluation.md)"
