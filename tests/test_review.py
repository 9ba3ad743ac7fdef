"""``capsviz inspect`` in the browser: the viser view over recordings made by ``capsviz record``. Scrubbing
the step slider in headless Chromium moves the scene and changes the proposal panel; the gated-chunk
jump lands on the next gated chunk; two recordings side by side jump to their first divergence."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from helpers import free_port
from test_record import record_run
from test_viewer import browser_page, set_slider, wait_for

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def traces(tmp_path_factory) -> list:
    from capsviz.trace.rrd import read_run

    out = tmp_path_factory.mktemp("review") / "run"
    record_run(out, [0, 1])
    return read_run(out)


@pytest.fixture(scope="module")
def review(traces) -> Iterator[object]:
    from capsviz.apps.review import serve_traces
    from capsviz.inspect.drift import find_drift_events

    app = serve_traces(traces, port=free_port(), drift=[find_drift_events(t) for t in traces], block=False,
                       print_fn=lambda _: None)  # fmt: skip
    yield app
    app.server.stop()


@pytest.fixture(scope="module")
def page(review) -> Iterator[object]:
    with browser_page(review.url, "Next gated chunk") as page:
        yield page


def scrub(page, step: int) -> None:
    """Move the Step slider (typing into its number box sends what dragging it does)."""
    set_slider(page, "Step", step)


def test_scrubbing_moves_the_scene_and_changes_the_proposal_panel(review, page) -> None:
    view = review.views[0]
    trace = review.traces[0]
    gated = [c for c in trace.chunks if c.gate_fired and len(c.cut)]
    assert len(gated) >= 2, "the recording needs two gated chunks"
    target = gated[1].step + 1  # a step inside the second gated chunk
    ee_before = np.array(view._ee.position)
    table_before = view.proposal_table.content
    scrub(page, target)
    wait_for(lambda: review.step == target, what="the server to follow the slider")
    assert view.step == target
    np.testing.assert_allclose(np.array(view._ee.position), trace.steps[target].ee_pos, atol=1e-5)
    assert not np.allclose(view._ee.position, ee_before)  # the scene moved
    assert view.proposal_table.content != table_before and f"**chunk {gated[1].chunk}**" in view.proposal_table.content
    page.get_by_text(f"chunk {gated[1].chunk}", exact=False).first.wait_for(timeout=60_000)  # the page shows it (slow under load)


def test_the_gated_chunk_jump_lands_on_the_next_gated_chunk(review, page) -> None:
    trace = review.traces[0]
    starts = sorted(c.step for c in trace.chunks if c.gate_fired)
    scrub(page, 0)
    wait_for(lambda: review.step == 0, what="step 0")
    page.get_by_role("button", name="Next gated chunk").click()
    expected = next(s for s in starts if s > 0)
    wait_for(lambda: review.step == expected, what=f"the jump to step {expected}")


def test_selecting_a_recorded_proposal_highlights_its_ghost(review, page) -> None:
    from capsviz.viewer.view import proposal_label

    view = review.views[0]
    chunk = view.chunk
    assert chunk is not None and len(chunk.cut) >= 2
    page.get_by_label("Proposal", exact=True).click()
    page.get_by_role("option", name=proposal_label(chunk, 1), exact=True).click()
    wait_for(lambda: view.selected == 1, what="proposal 1 selected")
    np.testing.assert_allclose(np.array(view._highlight.points)[-1, 1], chunk.ghost_paths[1][-1] + view.path_offset, atol=1e-5)


def test_the_end_reason_shows_at_the_step_where_it_happened(review, page) -> None:
    view = review.views[0]
    reason = review.traces[0].ended.reason
    assert reason.code != "unknown" and reason.step >= 1
    scrub(page, reason.step - 1)
    # review.step is set before the view redraws: wait on what the view shows
    wait_for(lambda: review.step == reason.step - 1 and f"step **{reason.step}** /" in view.status.content,
             what="the step before the end reason")  # fmt: skip
    assert "(later)" in view.status.content and not view._end.visible
    scrub(page, reason.step)
    wait_for(lambda: review.step == reason.step and "this step" in view.status.content, what="the end reason's step")
    assert reason.text in view.status.content
    if reason.position is not None:  # its place is marked in the scene from its step on
        assert view._end.visible
        np.testing.assert_allclose(np.array(view._end.position), reason.position, atol=1e-5)
    page.get_by_text(reason.text, exact=False).first.wait_for(timeout=10_000)  # the page shows it
    assert f"ended: {reason.code.value} at step {reason.step}" in review.gui["where"].content


def test_two_recordings_side_by_side_jump_to_their_first_divergence(traces, tmp_path: Path) -> None:
    from capsviz.apps.review import serve_traces

    a, b = traces[0], traces[1]  # different seeds: their executed actions differ from some step on
    from capsviz.inspect import compare

    app = serve_traces([a, b], port=free_port(), compare=compare(a, b), block=False, print_fn=lambda _: None)
    try:
        assert len(app.views) == 2 and app.divergence is not None
        n = min(a.n_steps, b.n_steps)
        first = next((i for i in range(n) if not np.allclose(a.steps[i].action, b.steps[i].action)), n)
        assert app.divergence == first
        app.show(app.divergence)
        assert [v.step for v in app.views] == [first, first]
        assert app.views[1].offset[0] > 0  # the second scene stands beside the first
    finally:
        port = app.server.get_port()
        app.server.stop()
    deadline = time.monotonic() + 30
    while _listening(port) and time.monotonic() < deadline:  # the server has let its port go
        time.sleep(0.05)
    assert not _listening(port)


def _listening(port: int) -> bool:
    import socket

    with socket.socket() as sock:
        return sock.connect_ex(("127.0.0.1", port)) == 0
