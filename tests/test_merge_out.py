"""``capsviz inspect A.rrd B.rrd --merge-out C.rrd``: one recording with both runs under /a and /b, and a
side-by-side blueprint (a world view per run, one time-series view overlaying both runs' entropy and gate)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from rerun.chunk import RrdReader

from capsviz.cli import main

RERUN = str(Path(sys.executable).parent / "rerun")


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("runs")
    for name, method in (("greedy", "greedy"), ("caps", "caps")):
        assert main(["record", "--task", "fork", "--method", method, "--gamma", "1.2", "--episodes", "1", "--out",
                     str(base / name), "--recorder", "loop", "--quiet"]) == 0  # fmt: skip
    return base / "greedy" / "episode_0000.rrd", base / "caps" / "episode_0000.rrd"


def _entity_paths(path: Path) -> set[str]:
    return set(RrdReader(path).store().schema().entity_paths())


def _views(path: Path) -> list[tuple[str, str, list[str]]]:
    """(class, origin, contents) of every view of the file's blueprint."""
    reader = RrdReader(path)
    views: dict[str, dict] = {}
    for chunk in reader.store(store=reader.blueprints()[0]).stream():
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            view = chunk.entity_path.split("/ViewContents")[0]
            if name.endswith("class_identifier"):
                views.setdefault(view, {})["class"] = batch.column(name).to_pylist()[0][0]
            elif name.endswith("space_origin"):
                views.setdefault(view, {})["origin"] = batch.column(name).to_pylist()[0][0]
            elif chunk.entity_path.endswith("/ViewContents") and "query" in name.lower():
                views.setdefault(view, {})["contents"] = batch.column(name).to_pylist()[0]
    return [(v.get("class", ""), v.get("origin", ""), v.get("contents", [])) for v in views.values()]


def test_merge_out_holds_both_runs_under_prefixes_with_a_side_by_side_blueprint(two_runs: tuple[Path, Path], tmp_path: Path) -> None:
    a, b = two_runs
    out = tmp_path / "new folder" / "compare.rrd"  # a folder that does not exist yet is made
    assert main(["inspect", str(a), str(b), "--merge-out", str(out)]) == 0
    assert subprocess.run([RERUN, "rrd", "verify", str(out)], capture_output=True).returncode == 0
    merged = _entity_paths(out)
    for prefix, source in (("/a", a), ("/b", b)):
        wanted = {prefix + p for p in _entity_paths(source) if not p.startswith("/__")}
        assert wanted <= merged, sorted(wanted - merged)[:5]
    assert not [p for p in merged if not p.startswith(("/a/", "/b/", "/__properties"))]
    views = _views(out)
    worlds = sorted(origin for kind, origin, _ in views if kind == "3D")
    assert worlds == ["/a/world", "/b/world"]
    series = [contents for kind, _, contents in views if kind == "TimeSeries"]
    assert len(series) == 1
    text = " ".join(map(str, series[0]))
    for path in ("/a/caps/entropy", "/b/caps/entropy", "/a/caps/gate/value", "/b/caps/gate/value", "/a/caps/gate/system", "/b/caps/gate/system"):
        assert path in text, (path, text)
    props = RrdReader(out).store().stream().collect().reader(index=None, contents=["/__properties/**"]).to_arrow_table().to_pylist()[0]
    sources = json.loads(props["property:compare:sources"][0])
    assert sources["a"]["method"] == "greedy" and sources["b"]["method"] == "caps"


def test_inspect_of_a_comparison_says_what_it_is_and_how_to_open_it(two_runs: tuple[Path, Path], tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    out = tmp_path / "compare.rrd"
    assert main(["inspect", *map(str, two_runs), "--merge-out", str(out)]) == 0
    capsys.readouterr()
    assert main(["inspect", str(out), "--summary"]) == 2
    [line] = capsys.readouterr().err.strip().splitlines()
    assert "a comparison of two runs written by `capsviz inspect --merge-out`" in line and f"rerun {out}" in line


@pytest.mark.parametrize("case", ["three-paths", "exists", "not-rrd-name", "missing-input"])
def test_merge_out_refuses_bad_inputs_with_one_line(two_runs: tuple[Path, Path], tmp_path: Path, case: str,
                                                     capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    a, b = two_runs
    out = tmp_path / ("c.txt" if case == "not-rrd-name" else "c.rrd")
    if case == "exists":
        out.write_bytes(b"earlier")
    paths = [str(a), str(b), str(a)] if case == "three-paths" else [str(a), str(b)]
    if case == "missing-input":
        paths[1] = str(tmp_path / "nope.rrd")
    assert main(["inspect", *paths, "--merge-out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--merge-out" in err[0]
    if case == "missing-input":
        assert "nope.rrd does not exist" in err[0]
    assert (out.read_bytes() == b"earlier") if case == "exists" else not out.exists()
