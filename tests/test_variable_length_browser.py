"""Variable-length chunks in the viser view, in a real browser (headless Chromium through Playwright): the live
view of a stop-token policy stepped from the page, and the review of its recording. The page shows the
proposal table with each proposal's length, and the canvas draws the executed path and the proposals' ghost
paths (pixels of their colours that go away when the server hides them). The data behind it:
tests/test_variable_length_view.py."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest
from helpers import free_port, wait_for
from test_variable_length_chunks import record
from test_variable_length_view import DIMS, ENV_ID, STOP, loop_events
from test_viewer import browser_page, colour_mask, path_pixels

from capsviz.caps import preset
from capsviz.policy.external import ExternalPolicy
from capsviz.trace.lengths import token_lengths
from capsviz.trace.rrd import read_run
from capsviz.viewer import TraceView
from examples.gym_token_policy import make_stop_token_policy

pytestmark = pytest.mark.browser


def assert_the_canvas_draws_the_paths(server, view: TraceView, page) -> None:
    """Pixels of the executed and ghost paths' colours that go away when the server hides those paths."""
    from capsviz.viewer.view import EXECUTED_RGB

    shown, hidden, shades = path_pixels(server, view, page)
    colours = np.array([*shades, EXECUTED_RGB])
    drawn = colour_mask(shown, colours) & ~colour_mask(hidden, colours)
    assert drawn.sum() >= 30, f"only {drawn.sum()} path pixels on the canvas"


def several_lengths(view: TraceView) -> bool:
    c = view.chunk
    return c is not None and c.step > 0 and len(np.unique(token_lengths(c.proposals, STOP))) >= 2 and view._ghosts.visible


def test_the_live_view_of_a_stop_token_policy_shows_each_proposals_length_and_its_paths(tmp_path: Path) -> None:
    from capsviz.apps.live import start_live

    live = start_live(ENV_ID, ExternalPolicy(make_stop_token_policy(), action_dim=DIMS), preset("caps_always", n_mcmc=6),
                      method="caps_always", rerun_viewer=False, record_dir=None, viser_port=free_port(), paused=True,
                      fast=True, first_seed=2, print_fn=lambda _: None)  # fmt: skip
    thread = threading.Thread(target=live.run, daemon=True)
    thread.start()
    try:
        with browser_page(live.viser_url, "Step") as page:
            view = live.view
            for _ in range(30):  # the page's own Step button, until a chunk's proposals have several lengths
                if several_lengths(view):
                    break
                before = live.session.step_count
                page.get_by_role("button", name="Step", exact=True).click(timeout=120_000)
                wait_for(lambda: live.session.step_count == before + 1 and view.step == before, timeout=120.0, what="one more step")  # noqa: B023
            assert several_lengths(view), "no chunk with proposals of several lengths in 30 steps"
            assert view.trace.started.stop_token == STOP
            page.get_by_text("own steps", exact=False).first.wait_for(timeout=60_000)  # the table's length columns
            page.get_by_text("variable-length chunks: the executed chunk is", exact=False).first.wait_for(timeout=60_000)
            assert_the_canvas_draws_the_paths(live.server, view, page)
    finally:
        live.stop()
        thread.join(timeout=30)


def test_the_review_of_a_recording_of_a_stop_token_policy_shows_each_proposals_length_and_its_paths(tmp_path: Path) -> None:
    from capsviz.apps.review import serve_traces

    record(tmp_path / "episode_0000.rrd", loop_events(seed=2))
    (trace,) = read_run(tmp_path)
    assert trace.started.stop_token == STOP
    app = serve_traces([trace], port=free_port(), block=False, print_fn=lambda _: None)
    try:
        with browser_page(app.url, "Next gated chunk") as page:
            view = app.views[0]
            for _ in range(len(trace.chunks)):
                shown = view.chunk.chunk if view.chunk is not None else -1
                page.get_by_role("button", name="Next gated chunk", exact=True).click(timeout=120_000)
                wait_for(lambda: view.chunk is not None and view.chunk.chunk > shown, timeout=120.0, what="the jump")  # noqa: B023
                if several_lengths(view):
                    break
            assert several_lengths(view)
            c = view.chunk
            page.get_by_text(f"executed {int(token_lengths(c.tokens, STOP))} tokens", exact=False).first.wait_for(timeout=60_000)
            page.get_by_text("own steps", exact=False).first.wait_for(timeout=60_000)
            assert_the_canvas_draws_the_paths(app.server, view, page)
    finally:
        app.server.stop()
