"""The demo's Rerun web viewer, opened only after the demo's default 20 episodes have finished (``app.py
--fast``), shows step data of the first and of the last episode: asserted through the viewer's own state (its
recordings and their timelines' ranges) in headless Chromium."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from rerun_web import hook, wait_for_state
from helpers import CHROMIUM, CHROMIUM_ARGS, free_port, read_line_with

ROOT = Path(__file__).resolve().parents[1]

pytestmark = [
    pytest.mark.timeout(1500),
    pytest.mark.slow,
    pytest.mark.browser,
]


def test_a_web_viewer_opened_after_the_demo_shows_the_first_and_last_episodes_step_data(tmp_path: Path) -> None:
    from playwright.sync_api import sync_playwright

    web, grpc, viser = free_port(), free_port(), free_port()
    stderr_path = tmp_path / "stderr.txt"
    stderr = stderr_path.open("w")
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "app.py"), "--fast", "--web-port", str(web), "--grpc-port", str(grpc),
         "--viser-port", str(viser), "--record-dir", str(tmp_path / "recordings")],
        cwd=ROOT, env=os.environ | {"PYTHONUNBUFFERED": "1"}, stdout=subprocess.PIPE,
        stderr=stderr, text=True,
    )  # fmt: skip
    seen: list[str] = []
    try:
        url = read_line_with(proc, "Rerun web viewer:", 180, seen, stderr_path).split(":", 1)[1].strip()
        read_line_with(proc, "still serving", 900, seen, stderr_path)  # all 20 episodes ran, nobody watching
        steps = {int(m[1]): int(m[2]) for line in seen if (m := re.match(r"episode (\d+) seed \d+: \w+ after (\d+) steps", line))}
        assert sorted(steps) == list(range(20)), "".join(seen)
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(url)
            hook(page)

            def episode(state, index: int) -> tuple[int, int] | None:
                ids = [s for s in state.timelines if s.endswith(f"-episode-{index:04d}")]
                return state.timelines[ids[0]].get("step") if len(ids) == 1 else None

            # Every control step of both episodes is there: the step timeline runs 0 .. steps - 1.
            state = wait_for_state(page, lambda st: episode(st, 0) == (0, steps[0] - 1) and episode(st, 19) == (0, steps[19] - 1),
                                   timeout=900, what="step data of episodes 0 and 19")  # fmt: skip
            assert state.active is not None and state.active.startswith("Recording:capsviz:")
            page.screenshot(path=str(tmp_path / "late-join.png"))
            # Switching recordings: a click on another row of the Sources panel (top left) shows that episode.
            before = state.active
            page.mouse.click(120, 110)
            switched = wait_for_state(page, lambda st: st.active not in (None, before), timeout=120,
                                      what="another recording shown after a click in Sources")  # fmt: skip
            assert "-episode-" in switched.active and switched.timelines[switched.active].get("step") is not None
            page.screenshot(path=str(tmp_path / "late-join-switched.png"))
            browser.close()
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
        stderr.close()
