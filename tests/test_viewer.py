"""The viser web view in a real browser (headless Chromium driven by Playwright): the live app's page
renders the scene, its controls drive the server's loop, and the proposal review highlights the ghost of
the proposal a reviewer selects.

The app runs in this process (``start_live`` with the Rerun viewer off) so the tests can read the
server's state directly while the browser clicks."""

from __future__ import annotations

import contextlib
import io
import os
import re
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest
from test_live import CHROMIUM, CHROMIUM_ARGS, free_port
from test_record import make_policy

pytestmark = pytest.mark.skipif(not os.path.exists(CHROMIUM), reason="needs Debian's chromium (apt-get install -y chromium)")


def wait_for(condition: Callable[[], bool], timeout: float = 30.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


@pytest.fixture(scope="module")
def app() -> Iterator[object]:
    from capsviz.apps.live import start_live
    from capsviz.caps import preset

    live = start_live("fork", make_policy(), preset("caps_always", n_mcmc=4), method="caps_always", rerun_viewer=False,
                      record_dir=None, viser_port=free_port(), paused=True, fast=True, print_fn=lambda _: None)  # fmt: skip
    thread = threading.Thread(target=live.run, daemon=True)
    thread.start()
    yield live
    live.stop()
    thread.join(timeout=30)


@contextlib.contextmanager
def browser_page(url: str, ready_button: str) -> Iterator[object]:
    """A headless Chromium page on ``url``, once the viser GUI shows the button ``ready_button``."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        page.goto(url)
        page.wait_for_selector("canvas", timeout=60_000)
        page.get_by_role("button", name=ready_button, exact=True).wait_for(timeout=60_000)
        yield page
        browser.close()


@pytest.fixture(scope="module")
def page(app) -> Iterator[object]:
    with browser_page(app.viser_url, "Step") as page:
        yield page


def set_slider(page, label: str, value: float) -> None:
    """Type ``value`` into the number box beside the slider labelled ``label``."""
    row = page.locator("div.mantine-Flex-root", has=page.locator("label", has_text=re.compile(f"^{re.escape(label)}$")))
    box = row.locator("input").last
    box.fill(str(value))
    box.press("Enter")


def choose(page, label: str, option: str) -> None:
    page.get_by_label(label, exact=True).click()
    page.get_by_role("option", name=option, exact=True).click()


def test_the_page_loads_and_the_canvas_is_not_blank(app, page) -> None:
    from PIL import Image

    page.get_by_role("button", name="Step", exact=True).click()  # one step: the scene and the first chunk's ghosts
    wait_for(lambda: app.session.step_count >= 1, what="the first step")
    time.sleep(3)  # let the client receive the meshes and draw
    shot = page.locator("canvas").first.screenshot()
    pixels = np.asarray(Image.open(io.BytesIO(shot)).convert("L"), np.float32)
    assert pixels.std() > 5, "the 3-D canvas is blank"


def test_step_advances_the_servers_step_counter(app, page) -> None:
    before = app.session.step_count
    page.get_by_role("button", name="Step", exact=True).click()
    wait_for(lambda: app.session.step_count == before + 1, what="one more step")
    time.sleep(0.5)
    assert app.session.step_count == before + 1  # exactly one
    page.get_by_text(f"step {before + 1} /").wait_for(timeout=10_000)  # and the status panel says so


def test_selecting_a_proposal_highlights_its_ghost(app, page) -> None:
    from capsviz.viewer.view import path_segments, proposal_label

    view = app.view
    wait_for(lambda: view.chunk is not None and len(view.chunk.cut) >= 2, what="a gated chunk on screen")
    chunk = view.chunk
    assert view.selected is None and not view._highlight.visible
    choose(page, "Proposal", proposal_label(chunk, 0))
    wait_for(lambda: view.selected == 0, what="proposal 0 selected")
    first = np.array(view._highlight.points)
    assert view._highlight.visible
    np.testing.assert_allclose(first[-1, 1], chunk.ghost_paths[0][-1], atol=1e-5)  # the highlight is ghost 0
    choose(page, "Proposal", proposal_label(chunk, 1))
    wait_for(lambda: view.selected == 1, what="proposal 1 selected")
    second = np.array(view._highlight.points)
    np.testing.assert_allclose(second, path_segments(chunk.ghost_paths[1], view._decision_ee(chunk)), atol=1e-5)
    page.get_by_role("button", name="Next iteration").click()  # step through the chain
    wait_for(lambda: view.selected == 2, what="the next iteration")


def test_raising_gamma_above_every_entropy_stops_system2(app, page) -> None:
    session = app.session
    choose(page, "Gate metric", "mean_entropy")
    wait_for(lambda: session.config.gate == "mean_entropy", what="the gate metric to change")
    set_slider(page, "gamma", 5.0)  # above log(33) = 3.5 nats, the largest entropy a 33-bin token can have
    wait_for(lambda: session.config.gamma == 5.0, what="gamma to change")
    page.get_by_role("button", name="Step chunk").click()  # finish the chunk executing now
    wait_for(lambda: session.loop.chunk_boundary and not session._pending_chunk, what="a chunk boundary")
    trace = session.trace
    decided = len(trace.chunks)
    for k in range(1, 4):
        page.get_by_role("button", name="Step chunk").click()
        wait_for(lambda k=k: (session.trace is not trace or len(trace.chunks) >= decided + k) and not session._pending_chunk,
                 what="the next chunk to be decided and executed")  # fmt: skip
        if session.trace is not trace:  # the episode ended; the next one runs under the same config
            break
    new = trace.chunks[decided:] + (session.trace.chunks if session.trace is not trace else [])
    assert len(new) >= 2
    assert all(c.gamma == 5.0 and not c.gate_fired and len(c.cut) == 0 for c in new)
    assert all(c.gate_value < 5.0 for c in new)
