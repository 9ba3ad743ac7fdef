"""``capsviz inspect`` in the browser, on a failed fork episode opened with its branch recordings and its
explanation: the branch paths are drawn from the branch point in their outcomes' colours, the explain panel
shows the pivotal window's figures, and a marker stands where the pivotal chunk was decided. Also: inspect
finds explanations written with ``explain --out DIR`` elsewhere (``--explanations DIR``)."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from test_live import free_port
from test_viewer import browser_page, colour_mask, wait_for, wait_for_pixels

from capsviz.cli import main
from capsviz.sinks.run_dir import LOCK


def hue_mask(pixels: np.ndarray, rgb: tuple[int, int, int], degrees: float = 15.0) -> np.ndarray:
    """``[H, W]`` bool: saturated pixels of ``rgb``'s hue (lines render lighter than their colour, same hue)."""
    import colorsys

    px = pixels.astype(np.float32) / 255.0
    mx, mn = px.max(axis=-1), px.min(axis=-1)
    delta = np.where(mx - mn == 0, 1.0, mx - mn)
    r, g, b = px[..., 0], px[..., 1], px[..., 2]
    hue = np.where(mx == r, ((g - b) / delta) % 6, np.where(mx == g, (b - r) / delta + 2, (r - g) / delta + 4)) * 60.0
    target = colorsys.rgb_to_hsv(*(v / 255.0 for v in rgb))[0] * 360.0
    off = np.abs((hue - target + 180.0) % 360.0 - 180.0)
    return (off < degrees) & ((mx - mn) / np.maximum(mx, 1e-6) > 0.2) & (mx - mn > 0.1)


@pytest.fixture(scope="module")
def made(tmp_path_factory) -> dict[str, Path]:
    """A failed greedy fork episode (seed 0), its explanation in another directory, and 4 branches at chunk 0
    under the policy's own sampling."""

    from capsviz.apps.record import record
    from capsviz.sinks.run_dir import prepare_run_dir
    from capsviz.caps import preset
    from capsviz.policy.checkpoints import load_policy

    root = tmp_path_factory.mktemp("review-explain")
    run = prepare_run_dir(root / "run", False)
    results, _ = record("fork", load_policy("fork"), preset("greedy"), [0], run, method="greedy", policy_name="fork",
                        progress=False, recorder="loop")  # fmt: skip
    assert not results["per_episode"][0]["success"], "fork seed 0 under greedy is a failure"
    rec = run / "episode_0000.rrd"
    assert main(["explain", str(rec), "--samples", "4", "--out", str(root / "why")]) == 0
    assert main(["branch", str(rec), "--chunk", "0", "--method", "sample", "--samples", "4", "--out", str(root / "branches")]) == 0
    return {"rec": rec, "why": root / "why", "branches": root / "branches", "root": root}


@pytest.mark.slow
def test_inspect_finds_explanations_written_elsewhere_with_explanations_dir(made, capsys) -> None:
    capsys.readouterr()
    assert main(["inspect", str(made["rec"]), "--json", "-"]) == 0
    [alone] = json.loads(capsys.readouterr().out)["episodes"]
    assert "pivotal" not in {e["kind"] for e in alone["drift_events"]}  # nothing beside the recording
    assert main(["inspect", str(made["rec"]), "--explanations", str(made["why"]), "--json", "-"]) == 0
    [found] = json.loads(capsys.readouterr().out)["episodes"]
    doc = json.loads(next(made["why"].glob("explain_*.json")).read_text())
    pivotal = [e for e in found["drift_events"] if e["kind"] == "pivotal"]
    assert doc["pivotal"] is not None and len(pivotal) == 1 and pivotal[0]["step"] == doc["pivotal"]["step"]


def test_inspect_refuses_a_bad_explanations_dir_with_one_line_and_exit_2(made, tmp_path: Path, capsys) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "explain_0000.json").write_text(json.dumps({"recording_id": "someone-else", "pivotal": None, "chunks": []}))
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "explain_0000.json").write_text("{not json")
    out = tmp_path / "report.json"
    for bad in (tmp_path / "missing", a_file, empty, foreign, broken):
        capsys.readouterr()
        assert main(["inspect", str(made["rec"]), "--explanations", str(bad), "--json", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and err.startswith("capsviz inspect: error: ") and str(bad) in err, err
        assert not out.exists()


@pytest.fixture(scope="module")
def review(made) -> Iterator[object]:
    from capsviz.apps.review import serve_traces
    from capsviz.inspect.drift import find_drift_events
    from capsviz.inspect.sidecar import explanation_index, read_explanation
    from capsviz.trace.rrd import read_episode, read_run

    traces = [read_episode(made["rec"]), *read_run(made["branches"])]
    index = explanation_index(made["why"])
    docs = [read_explanation(t, index=index) for t in traces]
    app = serve_traces(traces, port=free_port(), drift=[find_drift_events(t, explanation=d) for t, d in zip(traces, docs)],
                       explanations=docs, block=False, print_fn=lambda _: None)  # fmt: skip
    yield app
    app.server.stop()


@pytest.fixture(scope="module")
def page(review) -> Iterator[object]:
    with browser_page(review.url, "Jump to pivotal window") as page:
        yield page


@pytest.mark.browser
def test_branches_opened_with_their_parent_are_drawn_from_the_branch_point_in_their_outcome_colours(review, page) -> None:
    from capsviz.viewer.branches import OUTCOME_RGB, outcome_of

    parent = review.traces[review.current]
    overlay, view = review.overlays[0], review.views[0]
    assert not parent.parent_recording_id and len(overlay.children) == 4
    assert all(c.parent_recording_id == parent.recording_id and c.branch_chunk == 0 for c in overlay.children)
    segments, colours = np.asarray(overlay._lines.points), np.asarray(overlay._lines.colors)
    start = overlay.children[0].steps[0].ee_pos + view.path_offset  # branch point of chunk 0: the first step's end
    np.testing.assert_allclose(np.asarray(overlay._points.points, np.float64)[0], start, atol=1e-3)  # viser keeps float16
    expected = {OUTCOME_RGB[outcome_of(c)] for c in overlay.children}
    assert {tuple(int(v) for v in rgb) for rgb in colours.reshape(-1, 3)} == expected
    assert len(segments) == sum(c.n_steps - 1 for c in overlay.children)
    legend = review.gui["branches"].content
    assert "4 branch(es)" in legend and all(f"{outcome_of(c)}:" in legend for c in overlay.children)
    page.get_by_text("4 branch(es)", exact=False).first.wait_for(timeout=60_000)

    def hues(px: np.ndarray) -> dict[tuple[int, int, int], np.ndarray]:
        return {rgb: hue_mask(px, rgb) for rgb in expected}

    shown = wait_for_pixels(page, lambda px: all(m.sum() >= 20 for m in hues(px).values()),
                            what="every branch outcome's colour on the canvas")  # fmt: skip
    before = hues(shown)
    page.get_by_label("Show branch paths", exact=True).click()  # hide them from the page
    wait_for(lambda: not overlay.visible, what="the branch paths hidden")
    hidden = wait_for_pixels(page, lambda px: all(m.sum() < before[rgb].sum() for rgb, m in hues(px).items()),
                             what="the canvas without the branches")  # fmt: skip
    changed = np.abs(shown.astype(int) - hidden.astype(int)).sum(axis=-1) > 60
    for rgb, mask in before.items():  # each outcome's colour is drawn by the branch paths themselves
        assert (mask & changed).sum() >= 20, f"only {(mask & changed).sum()} pixels of the branch paths in {rgb}"
    page.get_by_label("Show branch paths", exact=True).click()
    wait_for(lambda: overlay.visible, what="the branch paths shown again")


@pytest.mark.browser
def test_the_explain_panel_shows_the_pivotal_window_figures_and_marks_it_in_the_scene(review, page, made) -> None:
    from capsviz.viewer.explain_panel import PIVOTAL_RGB

    panel, view = review.panel, review.views[0]
    doc = review.explanations[review.current]
    assert doc is not None and doc["pivotal"] is not None
    row = next(c for c in doc["chunks"] if c["chunk"] == doc["pivotal"]["chunk"])
    text = panel.pivotal.content
    assert doc["method"] == "greedy"  # no gate was applied: the panel says so rather than compare it with gamma
    for figure in (f"pivotal window: chunk {row['chunk']}", f"expected regret **{row['expected_regret']:+.2f}**",
                   f"regret {row['regret']:.2f}", "greedy: no System 2",
                   f"log-prob {row['executed']['logp']:.2f}, rank {row['executed']['rank']} of {row['executed']['candidates']}",
                   f"success {row['system2_forced']['p']:.2f} [{row['system2_forced']['low']:.2f}, {row['system2_forced']['high']:.2f}]"):  # fmt: skip
        assert figure in text, figure
    for c in doc["chunks"]:  # every probed chunk's success with its interval
        assert f"{c['own']['p']:.2f} [{c['own']['low']:.2f}, {c['own']['high']:.2f}]" in panel.table.content
    page.get_by_text(f"pivotal window: chunk {row['chunk']}", exact=False).first.wait_for(timeout=60_000)
    page.get_by_text(f"rank {row['executed']['rank']} of {row['executed']['candidates']}", exact=False).first.wait_for(timeout=30_000)
    steps, own, low, high = (np.asarray(a) for a in panel.plot.data)
    np.testing.assert_allclose(own, [c["own"]["p"] for c in doc["chunks"]])
    assert (low <= own).all() and (own <= high).all()

    trace = review.traces[review.current]
    assert panel.marker_visible
    np.testing.assert_allclose(panel.marker_position, trace.steps[max(row["step"] - 1, 0)].ee_pos + view.path_offset, atol=1e-5)
    magenta = np.array([PIVOTAL_RGB])
    wait_for_pixels(page, lambda px: colour_mask(px, magenta, tol=60).sum() >= 20, what="the pivotal marker on the canvas")
    page.get_by_role("button", name="Jump to pivotal window").click()
    wait_for(lambda: review.step == row["step"], what="the jump to the pivotal window")


def test_choosing_another_episode_redraws_its_own_branches_and_explanation(review) -> None:
    from capsviz.viewer.explain_panel import NO_EXPLANATION

    parent = review.current
    child = next(i for i, t in enumerate(review.traces) if t.parent_recording_id)
    review.select_episode(child)  # a branch has no branches of its own and no explanation
    assert review.overlays[0].children == [] and not review.overlays[0].visible
    assert review.panel.pivotal.content == NO_EXPLANATION and not review.panel.marker_visible
    assert "no branch recordings" in review.gui["branches"].content
    review.select_episode(parent)
    assert len(review.overlays[0].children) == 4 and review.overlays[0].visible and review.panel.marker_visible


@pytest.mark.slow
def test_inspect_explain_with_explanations_dir_writes_there_and_not_beside_the_recording(made, capsys) -> None:
    out = made["root"] / "written-by-inspect"
    beside = sorted(p.name for p in made["rec"].parent.iterdir())
    capsys.readouterr()
    assert main(["inspect", str(made["rec"]), "--explain", "--samples", "2", "--explanations", str(out), "--json", "-"]) == 0
    [episode] = json.loads(capsys.readouterr().out)["episodes"]
    assert sorted(p.name for p in out.iterdir() if p.name != LOCK) == ["explain_0000.json", "explain_0000.png", "explain_0000.rrd"]
    assert sorted(p.name for p in made["rec"].parent.iterdir()) == beside  # nothing written beside the recording
    doc = json.loads((out / "explain_0000.json").read_text())
    assert ("pivotal" in {e["kind"] for e in episode["drift_events"]}) == (doc["pivotal"] is not None)
