"""``capsviz live`` smoke test: the viser view and the Rerun gRPC and web servers start on free ports (both
URLs printed), an episode streams and is recorded, and both pages render in headless Chromium."""

from __future__ import annotations

import io
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from capsviz.policy.checkpoints import bundled_checkpoint
from helpers import CHROMIUM, CHROMIUM_ARGS, free_port, read_line_with
from rerun_web import hook, wait_for_state
from test_record import TASK

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]  # the whole demo: `make test` only


@pytest.mark.browser
def test_live_serves_the_viewer_and_records(tmp_path: Path) -> None:
    from playwright.sync_api import sync_playwright
    from PIL import Image

    policy_dir = tmp_path / "policy"
    shutil.copytree(bundled_checkpoint(TASK), policy_dir)  # a checkpoint folder of the user's
    web, grpc, viser = free_port(), free_port(), free_port()
    stderr = (tmp_path / "stderr.txt").open("w")  # a file, not a pipe nobody reads: a full pipe would block the app
    proc = subprocess.Popen(
        [sys.executable, "-m", "capsviz", "live", "--task", TASK, "--policy", str(policy_dir), "--episodes", "1", "--fast",
         "--web-port", str(web), "--grpc-port", str(grpc), "--viser-port", str(viser), "--record-dir", str(tmp_path / "recordings"),
         "--n-mcmc", "3", "--gate", "always"],
        env=os.environ | {"PYTHONUNBUFFERED": "1"}, stdout=subprocess.PIPE, stderr=stderr,
        text=True,
    )  # fmt: skip
    seen: list[str] = []
    try:
        viser_url = read_line_with(proc, "viser view:", 120, seen, tmp_path / "stderr.txt").split(":", 1)[1].strip()
        assert viser_url == f"http://127.0.0.1:{viser}"  # bound to loopback by default
        url = read_line_with(proc, "Rerun web viewer:", 120, seen, tmp_path / "stderr.txt").split(":", 1)[1].strip()
        assert url.startswith(f"http://127.0.0.1:{web}/") and str(grpc) in url
        # The episode streamed and its file was finalised (about 15 s here; CI machines can be much slower).
        read_line_with(proc, "still serving", 300, seen, tmp_path / "stderr.txt")
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(url)
            page.wait_for_selector("canvas", timeout=60_000)
            hook(page)  # the viewer's own state: the episode's recording arrived with its steps
            wait_for_state(page, lambda st: any(t.get("step", (0, 0))[1] > 0 for t in st.timelines.values()), timeout=300,
                           what="the episode's step data in the web viewer")  # fmt: skip
            shot = page.screenshot(path=str(tmp_path / "live.png"))
            page.goto(viser_url)  # the second URL: the viser view of the same session
            page.get_by_role("button", name="Reset with seed").wait_for(timeout=60_000)
            page.get_by_text("episodes finished 1").wait_for(timeout=30_000)
            browser.close()
        pixels = np.asarray(Image.open(io.BytesIO(shot)).convert("L"), np.float32)
        assert pixels.std() > 10, "viewer page is blank"
        files = list((tmp_path / "recordings").glob("live-*/episode_0000.rrd"))
        assert len(files) == 1 and files[0].stat().st_size > 10_000
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
        stderr.close()
    assert proc.returncode == 0, (tmp_path / "stderr.txt").read_text()[-3000:]  # Ctrl-C is how a live session ends: recordings finalised, clean exit


def test_two_live_sessions_started_in_the_same_second_record_into_folders_of_their_own(tmp_path: Path) -> None:
    from capsviz.apps.live import new_session_dir

    first, second = new_session_dir(tmp_path), new_session_dir(tmp_path)
    assert first != second and first.is_dir() and second.is_dir() and first.parent == second.parent == tmp_path
