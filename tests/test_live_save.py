"""``capsviz live --save FILE``: one .rrd file holding the whole live session (every episode's recording),
kept whole while the session runs, the interrupted episode added when it stops."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from test_live import free_port
from test_record import make_policy


def wait_for(condition: Callable[[], bool], timeout: float = 240.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.05)


def saved_recordings(path: Path) -> dict[str, tuple[int, dict]]:
    """Recording id -> (rows on the step timeline of ``/world/ee``, the ``outcome`` property's columns)."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    out = {}
    for entry in reader.recordings():
        store = reader.stream(store=entry).collect()
        steps = store.reader(index="step", contents=["/world/ee"]).to_pandas()
        props = store.reader(index=None, contents=["/__properties/**"]).to_pandas()
        outcome = {c: props[c][0] for c in props.columns if c.startswith("property:outcome:")}
        out[entry.recording_id] = (len(steps), outcome)
    return out


@pytest.mark.slow
def test_live_save_holds_every_finished_episode_while_running_and_the_interrupted_one_at_the_end(tmp_path: Path) -> None:
    from capsviz.apps.live import episode_recording_id, start_live
    from capsviz.caps import preset

    save = tmp_path / "session.rrd"
    app = start_live("fork", make_policy(), preset("greedy"), method="greedy", rerun_viewer=False, record_dir=None,
                     save=save, viser_port=free_port(), fast=True, print_fn=lambda _: None)  # fmt: skip
    staging = app.saved.episode_dir
    assert staging.parent == tmp_path and staging.is_dir()  # no run directory: the episode files are staged beside FILE
    thread = threading.Thread(target=app.run, daemon=True)
    thread.start()
    try:
        wait_for(lambda: app.saved.saved >= 2, what="two finished episodes in the saved file")
        # While the session runs on, FILE is a whole file with the finished episodes, each with its steps.
        during = saved_recordings(save)
        assert len(during) >= 2
        for (steps, outcome), ended in zip(during.values(), app.session.results):
            assert steps == ended.steps and bool(outcome["property:outcome:success"][0]) == ended.success
    finally:
        app.stop()
        thread.join(timeout=120)
    assert not thread.is_alive()
    session = app.session
    started = session.loop.episode_ids[0] + 1  # episodes 0 .. started - 1 ran, the last perhaps cut short
    interrupted = not session.loop.done
    after = saved_recordings(save)
    run_tag = next(iter(after)).split("-")[2]
    assert list(after) == [episode_recording_id(run_tag, i) for i in range(started)]
    for ended in session.results:
        assert after[episode_recording_id(run_tag, ended.episode)][0] == ended.steps
    last_steps, last_outcome = after[episode_recording_id(run_tag, started - 1)]
    if interrupted:
        assert "property:outcome:interrupted" in last_outcome and last_steps == session.trace.n_steps
    assert not staging.exists(), "the staged episode files are removed once FILE holds them"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["session.rrd"], "no temporary file left beside FILE"


def test_live_save_with_a_run_directory_merges_its_files_and_leaves_them(tmp_path: Path) -> None:
    from capsviz.apps.live import start_live
    from capsviz.caps import preset

    save = tmp_path / "session.rrd"
    app = start_live("fork", make_policy(), preset("greedy"), method="greedy", rerun_viewer=False, record_dir=tmp_path / "rec",
                     save=save, viser_port=free_port(), fast=True, episodes=2, print_fn=lambda _: None)  # fmt: skip
    assert app.saved.episode_dir == app.run_dir
    app.run(exit_when_done=True)
    files = sorted(p.name for p in app.run_dir.iterdir())
    assert files == ["episode_0000.rrd", "episode_0001.rrd"]  # the run directory keeps its own files
    recordings = saved_recordings(save)
    assert [steps for steps, _ in recordings.values()] == [e.steps for e in app.session.results]
