"""Write capsviz/apps/evaluated.json, the success rates docs/evaluation.md reports, for the live view's panel.

The package cannot read docs/ at runtime (an installed package has no docs folder), so the figures it shows
are copied here from the tables of docs/evaluation.md (every task) and checked against docs/eval-<task>.json
where that file exists. Run it after re-evaluating: `python scripts/evaluated_figures.py`;
tests/test_live_panel.py fails while the package file and the docs disagree.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "capsviz" / "apps" / "evaluated.json"
HEADER = re.compile(r"^task (\w+): (\d+) paired seeds; gated CAPS gamma = ([\d.]+) \((.+)\)$")
ROW = re.compile(r"^(\w+)\s+([\d.]+)%\s+\[\s*([\d.]+)%,\s*([\d.]+)%\]")
SETTINGS = re.compile(r"defaults: N = (\d+), alpha = ([\d.]+)")


def figures(evaluation_md: str, docs: Path) -> dict:
    settings = SETTINGS.search(evaluation_md)
    assert settings is not None, "docs/evaluation.md no longer states the eval defaults (N, alpha)"
    n_mcmc, alpha = int(settings[1]), float(settings[2])
    tasks: dict[str, dict] = {}
    task = None
    for line in evaluation_md.splitlines():
        if m := HEADER.match(line.strip()):
            task = m[1]
            tasks[task] = {"episodes": int(m[2]), "gamma": float(m[3]), "gamma_gate": m[4], "methods": {}}
        elif task is not None and (m := ROW.match(line.strip())) and m[1] != "method":
            tasks[task]["methods"][m[1]] = {"success": round(float(m[2]) / 100, 4), "ci": [round(float(m[3]) / 100, 4), round(float(m[4]) / 100, 4)]}
        elif line.startswith("```") and task is not None and tasks[task]["methods"]:
            task = None
    for name, table in tasks.items():
        path = docs / f"eval-{name}.json"
        if path.exists():
            data = json.loads(path.read_text().replace("NaN", "null"))
            for r in data["results"]:
                shown = table["methods"][r["method"]]["success"]
                assert abs(shown - r["successes"] / r["episodes"]) < 1e-9, f"{name} {r['method']}: docs table and {path.name} disagree"
                assert r["config"]["n_mcmc"] == n_mcmc, f"{path.name} was run with N = {r['config']['n_mcmc']}"
    return {"source": "docs/evaluation.md (capsviz eval --episodes 200)", "n_mcmc": n_mcmc, "alpha": alpha,
            "calibration": "gamma calibrated on 50 greedy episodes to a 25% trigger rate", "tasks": tasks}  # fmt: skip


def main() -> int:
    table = figures((ROOT / "docs" / "evaluation.md").read_text(), ROOT / "docs")
    OUT.write_text(json.dumps(table, indent=1, sort_keys=True) + "\n")
    print(f"wrote {OUT.relative_to(ROOT)}: {', '.join(table['tasks'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
