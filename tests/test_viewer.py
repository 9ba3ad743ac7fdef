"""The viser web view in a real browser (headless Chromium driven by Playwright): the live app's page
renders the scene, its controls drive the server's loop, and the proposal review highlights the ghost of
the proposal a reviewer selects.

The app runs in this process (``start_live`` with the Rerun viewer off) so the tests can read the
server's state directly while the browser clicks."""

from __future__ import annotations

import contextlib
import io
import re
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest
from helpers import CHROMIUM, CHROMIUM_ARGS, free_port, wait_for
from test_record import make_policy

from capsviz.envs import TASKS

pytestmark = pytest.mark.browser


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


def canvas_pixels(page) -> np.ndarray:
    """``[H, W, 3]`` uint8 screenshot of the 3-D canvas (the scene at the camera the page has)."""
    from PIL import Image

    shot = page.locator("canvas").first.screenshot(timeout=120_000)
    return np.asarray(Image.open(io.BytesIO(shot)).convert("RGB"))


def colour_mask(pixels: np.ndarray, colours: np.ndarray, tol: float = 40.0) -> np.ndarray:
    """``[H, W]`` bool: pixels within ``tol`` (RGB distance) of any of ``colours`` ``[C, 3]``."""
    d = np.linalg.norm(pixels[:, :, None, :].astype(np.float32) - np.asarray(colours, np.float32)[None, None], axis=-1)
    return (d < tol).any(axis=-1)


def wait_for_pixels(page, condition: Callable[[np.ndarray], bool], timeout: float = 120.0, what: str = "pixels") -> np.ndarray:
    """Screenshot the canvas until ``condition(pixels)`` holds (the client draws when its messages arrive)."""
    deadline = time.monotonic() + timeout
    while True:
        pixels = canvas_pixels(page)
        if condition(pixels):
            return pixels
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def drawn_after(server, page) -> None:
    """Return once ``page`` has applied every message ``server`` sent before this call: a marker text sent after
    them over the same websocket is on the page (viser delivers one client's messages in order)."""
    token = f"drawn-after-{time.monotonic_ns()}"
    marker = server.gui.add_markdown(token)
    try:
        page.get_by_text(token).wait_for(timeout=120_000)
    finally:
        marker.remove()


def settled_pixels(page, colours: np.ndarray, what: str) -> np.ndarray:
    """The canvas once two screenshots in a row have the same number of pixels of ``colours`` (drawn, not
    mid-frame)."""
    counts: list[int] = []

    def settled(px: np.ndarray) -> bool:
        counts.append(int(colour_mask(px, colours).sum()))
        return len(counts) >= 2 and counts[-1] == counts[-2]

    return wait_for_pixels(page, settled, what=what)


def path_pixels(server, view, page, what: str = "the paths") -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """``(with_paths, without_paths, shades)``: the canvas with the view's paths drawn, and again once the
    server hid them (shown again after), so the pixels of the path colours that go away are the paths' own, not
    the scene's (whose red and green blocks share the ghosts' hues). ``shades``: the ghost colours as drawn,
    each proposal's base colour (accepted 6, then rejected 6) darkened by its log-prob weight (0.55 .. 1); the
    executed path is ``EXECUTED_RGB``."""
    from capsviz.viewer.view import ACCEPTED_RGB, EXECUTED_RGB, REJECTED_RGB

    shades = [np.asarray(base) * w for base in (ACCEPTED_RGB, REJECTED_RGB) for w in np.linspace(0.55, 1.0, 6)]
    colours = np.array([*shades, EXECUTED_RGB])
    drawn_after(server, page)
    shown = settled_pixels(page, colours, f"the canvas with {what}")
    handles = (view._ghosts, view._ends, view._executed, view._horizon)
    visible = [h.visible for h in handles]
    with server.atomic():
        for handle in handles:
            handle.visible = False
    try:
        drawn_after(server, page)
        hidden = settled_pixels(page, colours, f"the canvas without {what}")
    finally:
        with server.atomic():
            for handle, was in zip(handles, visible, strict=True):
                handle.visible = was
    return shown, hidden, shades


def test_the_page_loads_and_the_canvas_is_not_blank(app, page) -> None:
    page.get_by_role("button", name="Step", exact=True).click()  # one step: the scene and the first chunk's ghosts
    wait_for(lambda: app.session.step_count >= 1, what="the first step")
    wait_for_pixels(page, lambda px: px.astype(np.float32).mean(axis=-1).std() > 5, what="a drawn scene")


def test_step_advances_the_servers_step_counter(app, page) -> None:
    before = app.session.step_count
    page.get_by_role("button", name="Step", exact=True).click()
    wait_for(lambda: app.session.step_count == before + 1, what="one more step")
    looked = app.session.idle_passes
    wait_for(lambda: app.session.idle_passes >= looked + 2, what="the loop to come round idle twice")
    assert app.session.step_count == before + 1  # exactly one
    page.get_by_text(f"step {before + 1} /").wait_for(timeout=10_000)  # and the status panel says so


def assert_the_default_camera_shows_the_ghost_paths(app, page) -> None:
    """The gated chunk on screen draws its proposals' ghost paths (green / red) and the executed path in
    pixels of their colours, past the chunk too (the held last action), at the camera the page opened with."""
    from capsviz.sim import GHOST_HORIZON
    from capsviz.viewer.view import EXECUTED_RGB

    view = app.view
    if app.session.step_count == 0:  # run alone: one step, so that a chunk is on screen (gated under caps_always)
        app.session.request_step(1)
    wait_for(lambda: view.chunk is not None and len(view.chunk.cut) >= 2 and view._ghosts.visible, what="a gated chunk")
    chunk = view.chunk
    assert chunk.ghost_paths.shape[1] == GHOST_HORIZON and view._horizon.visible  # the paths run on past the chunk
    assert "held for" in view.path_legend.content  # and the panel says what that part is
    with_ghosts, without, shades = path_pixels(app.server, view, page, "the ghosts")
    colours = np.array([*shades, EXECUTED_RGB])
    ghost_pixels = colour_mask(with_ghosts, colours) & ~colour_mask(without, colours)
    assert ghost_pixels.sum() >= 150, f"only {ghost_pixels.sum()} ghost pixels at the default camera"
    green = colour_mask(with_ghosts, np.array(shades[:6])) & ~colour_mask(without, np.array(shades[:6]))
    red = colour_mask(with_ghosts, np.array(shades[6:])) & ~colour_mask(without, np.array(shades[6:]))
    assert green.sum() + red.sum() >= 50, "the proposals' own paths (green / red) are not visible"


def test_the_default_camera_shows_the_ghost_paths_of_a_gated_chunk(app, page) -> None:
    assert_the_default_camera_shows_the_ghost_paths(app, page)


@pytest.mark.parametrize("task", [t for t in TASKS if t != "fork"])  # fork: the test above, on the shared app
def test_the_default_camera_shows_the_ghost_paths_of_a_gated_chunk_on_every_other_task(task: str, page) -> None:
    from capsviz.apps.live import start_live
    from capsviz.caps import preset

    live = start_live(task, make_policy(task), preset("caps_always", n_mcmc=4), method="caps_always", rerun_viewer=False,
                      record_dir=None, viser_port=free_port(), paused=True, fast=True, print_fn=lambda _: None)  # fmt: skip
    thread = threading.Thread(target=live.run, daemon=True)
    thread.start()
    # A browser of its own, from the module's Playwright (its sync API runs one instance per thread at a time;
    # a second page of the module's browser is not drawn while the first one is in front).
    browser = page.context.browser.browser_type.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
    other = browser.new_page(viewport={"width": 1280, "height": 900})
    try:
        other.goto(live.viser_url)
        other.wait_for_selector("canvas", timeout=60_000)
        other.get_by_role("button", name="Step", exact=True).wait_for(timeout=60_000)
        assert_the_default_camera_shows_the_ghost_paths(live, other)
    finally:
        browser.close()
        live.stop()
        thread.join(timeout=30)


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
    np.testing.assert_allclose(first[-1, 1], chunk.ghost_paths[0][-1] + view.path_offset, atol=1e-5)  # the highlight is ghost 0
    choose(page, "Proposal", proposal_label(chunk, 1))
    wait_for(lambda: view.selected == 1, what="proposal 1 selected")
    second = np.array(view._highlight.points)
    np.testing.assert_allclose(second, path_segments(chunk.ghost_paths[1] + view.path_offset, view._decision_ee(chunk)), atol=1e-5)
    from capsviz.viewer.view import HIGHLIGHT_RGB

    wait_for_pixels(page, lambda px: colour_mask(px, np.array([HIGHLIGHT_RGB]), tol=30).sum() >= 30,
                    what="the yellow highlight at the default camera")  # fmt: skip
    # One line per action dimension against control step: 1 + 2 D columns of A values.
    plot = view.actions_plot
    a, d = chunk.greedy_actions.shape
    assert plot is not None and plot.visible and len(plot.data) == 1 + 2 * d
    np.testing.assert_array_equal(plot.data[0], np.arange(chunk.step, chunk.step + a))
    np.testing.assert_allclose(plot.data[2], chunk.greedy_actions[:, 0])
    np.testing.assert_allclose(plot.data[1], chunk.proposal_actions[1][:, 0])
    page.get_by_role("button", name="Next iteration").click()  # step through the chain
    wait_for(lambda: view.selected == 2, what="the next iteration")


def test_switching_to_gated_caps_in_the_ui_yields_a_calibrated_gamma(app, page) -> None:
    from capsviz.apps.evaluate import with_calibrated_gamma

    session = app.session
    if session.step_count == 0:  # run alone: one step, so the Decision header has an episode to describe
        session.request_step(1)
        wait_for(lambda: session.step_count == 1, what="a first step")
    assert session.method == "caps_always" and session.config.gamma == 1.0  # never calibrated: the gate is "always"
    choose(page, "Method", "caps")
    wait_for(lambda: session.method == "caps", timeout=300, what="the method switch (after calibrating)")
    expected, _ = with_calibrated_gamma("fork", session.policy, session.config)
    assert session.config.gate == "mean_entropy" and session.config.gamma == expected.gamma != 1.0
    page.get_by_text(f"gamma {expected.gamma:.4g} calibrated for gate mean_entropy").wait_for(timeout=30_000)
    page.get_by_text("gate metric mean_entropy: set by the caps preset").wait_for(timeout=30_000)
    wait_for(lambda: "from the next chunk" in app.view.status.content, what=f"the header to name the switch: {app.view.status.content}")
    page.get_by_text("from the next chunk").wait_for(timeout=30_000)  # the Decision header names the switch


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


def test_force_system2_is_disabled_under_greedy_with_the_reason(app, page) -> None:
    choose(page, "Method", "greedy")
    wait_for(lambda: app.session.method == "greedy", what="the switch to greedy")
    page.get_by_text("Force System 2 is off under greedy decoding").wait_for(timeout=30_000)
    assert page.get_by_role("button", name="Force System 2 on the next chunk").is_disabled()
    page.get_by_role("button", name="Step chunk").click()
    wait_for(lambda: not app.session._pending_chunk and app.view.chunk is not None and app.view.chunk.gamma is not None
             and app.view.method_at(app.view.chunk)[0] == "greedy", timeout=120, what="a chunk decided under greedy")  # fmt: skip
    page.get_by_text("greedy decoding runs no System 2").wait_for(timeout=30_000)


@pytest.fixture(scope="module")
def finished_app() -> Iterator[object]:
    """One episode run to its end, nothing after it (as the demo ends)."""
    from capsviz.apps.live import start_live
    from capsviz.caps import preset

    live = start_live("fork", make_policy(), preset("caps_always", n_mcmc=4), method="caps_always", rerun_viewer=False,
                      record_dir=None, viser_port=free_port(), episodes=1, fast=True, print_fn=lambda _: None)  # fmt: skip
    thread = threading.Thread(target=live.run, daemon=True)
    thread.start()
    wait_for(lambda: live.session.exhausted, timeout=300, what="the episode to end")
    yield live
    live.stop()
    thread.join(timeout=30)


def test_selecting_a_proposal_after_the_episode_ended_still_shows_it(finished_app, page) -> None:
    from capsviz.viewer.view import HIGHLIGHT_RGB, proposal_label

    view = finished_app.view
    assert view.trace.finished and view.chunk is not None and len(view.chunk.cut) >= 1
    page.goto(finished_app.viser_url)  # the module's browser, on the finished session's page (the last test)
    page.get_by_role("button", name="Step", exact=True).wait_for(timeout=60_000)
    page.get_by_text("outcome:").wait_for(timeout=60_000)
    choose(page, "Proposal", proposal_label(view.chunk, 0))
    wait_for(lambda: view.selected == 0 and view._highlight.visible, what="proposal 0 highlighted")
    wait_for_pixels(page, lambda px: colour_mask(px, np.array([HIGHLIGHT_RGB]), tol=30).sum() >= 30,
                    what="the highlight after the episode ended")  # fmt: skip
