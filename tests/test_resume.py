"""``capsviz record --resume`` as a user runs it (the console script, fresh processes, a session of its own):
a local run killed with its recording process goes on from what it left, and ends as the uninterrupted run
does, episode for episode; the loop never runs more than one ended episode ahead of the recording process."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import wait_for

pytestmark = pytest.mark.slow

CAPSVIZ = str(Path(sys.executable).parent / "capsviz")
RUN = ["record", "--task", "fork", "--episodes", "5", "--method", "caps", "--gate", "always", "--n-mcmc", "3", "--quiet"]
TIMEOUT = 600.0


def _start(out: Path, *extra: str, env: dict[str, str] | None = None) -> subprocess.Popen:
    err = (out.parent / f"{out.name}.stderr").open("w")
    return subprocess.Popen([CAPSVIZ, *RUN, "--out", str(out), *extra], stdout=subprocess.PIPE, stderr=err, text=True,
                            start_new_session=True, env=os.environ | (env or {}))  # fmt: skip


def _progress(out: Path) -> list[dict]:
    from capsviz.sinks.run_dir import read_progress

    return read_progress(out) if (out / "progress.log").exists() else []


def _listed(out: Path) -> set[int]:
    try:
        return {r["episode_ix"] for r in json.loads((out / "results.json").read_text())["per_episode"]}
    except (FileNotFoundError, json.JSONDecodeError):
        return set()


def _recorder_pid(pid: int) -> int:
    children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    return next(int(c) for c in children if b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes())


def _stop_the_recorder_after_episode_0(out: Path, proc: subprocess.Popen) -> int:
    """SIGSTOP the run's recording process once episode 0 is listed; returns its pid."""
    wait_for(lambda: 0 in _listed(out) or proc.poll() is not None, timeout=TIMEOUT, what="episode 0 listed")
    assert proc.poll() is None, (out.parent / f"{out.name}.stderr").read_text()
    recorder = _recorder_pid(proc.pid)
    os.kill(recorder, signal.SIGSTOP)
    return recorder


def _whole_journals(out: Path) -> list[int]:
    from capsviz.runtime.events import EpisodeEnded
    from capsviz.trace.journal import read_journal

    return [int(p.stem.removeprefix("episode_")) for p in sorted(out.glob("episode_*.journal"))
            if (events := read_journal(p)[0]) and isinstance(events[-1], EpisodeEnded)]  # fmt: skip


def _rows(out: Path) -> list[dict]:
    timing = {"decision_ms", "latency_ms_mean", "latency_ms_p50", "latency_ms_max", "wall_seconds"}
    return [{k: v for k, v in r.items() if k not in timing} for r in json.loads((out / "results.json").read_text())["per_episode"]]


def test_a_stopped_recorder_holds_the_loop_at_one_ended_episode_and_the_stall_detector_ends_the_run(tmp_path: Path) -> None:
    out = tmp_path / "held"
    proc = _start(out, env={"CAPSVIZ_RECORDER_STALL_SECONDS": "15"})
    try:
        recorder = _stop_the_recorder_after_episode_0(out, proc)
        proc.wait(timeout=TIMEOUT)  # the loop waits at episode 2's end until the stall detector takes over
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        os.kill(recorder, signal.SIGKILL) if Path(f"/proc/{recorder}").exists() else None
    err = (tmp_path / "held.stderr").read_text()
    assert proc.returncode == 1 and "sent nothing for 15 s" in err, err
    started = {e["episode"] for e in _progress(out) if e["event"] == "started"}
    assert started == {0, 1, 2}, started  # never into episode 3 with episodes 1 and 2 both unwritten
    assert _listed(out) == {0, 1, 2} and not list(out.glob("episode_*.journal"))  # the loop's process wrote them


def test_a_killed_run_resumed_with_resume_equals_the_uninterrupted_run_episode_for_episode(tmp_path: Path) -> None:
    from capsviz.sinks.run_dir import recording_id
    from capsviz.trace.rrd import read_episode

    killed = tmp_path / "killed"
    proc = _start(killed)
    try:
        _stop_the_recorder_after_episode_0(killed, proc)
        wait_for(lambda: any(e["event"] == "step" and e["episode"] == 2 for e in _progress(killed)) or proc.poll() is not None,
                 timeout=TIMEOUT, what="the loop in episode 2")  # fmt: skip
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # loop and recording process at once
        proc.wait(timeout=60)
    assert _listed(killed) == {0} and _whole_journals(killed) == [1], (_listed(killed), _whole_journals(killed))

    again = subprocess.run([CAPSVIZ, *RUN, "--out", str(killed)], capture_output=True, text=True, timeout=TIMEOUT)
    assert again.returncode == 2 and "pass --resume to go on with its run" in again.stderr, again.stderr
    other = subprocess.run([CAPSVIZ, *RUN, "--out", str(killed), "--resume", "--n-mcmc", "4"], capture_output=True, text=True, timeout=TIMEOUT)
    assert other.returncode == 2 and "config.n_mcmc" in other.stderr and len(other.stderr.strip().splitlines()) == 1, other.stderr
    resumed = subprocess.run([CAPSVIZ, *RUN, "--out", str(killed), "--resume"], capture_output=True, text=True, timeout=TIMEOUT)
    assert resumed.returncode == 0, resumed.stderr
    assert "1 kept, 1 written from hand-over journals, 3 run again" in resumed.stdout, resumed.stdout
    straight = tmp_path / "straight"
    done = subprocess.run([CAPSVIZ, *RUN, "--out", str(straight)], capture_output=True, text=True, timeout=TIMEOUT)
    assert done.returncode == 0, done.stderr

    assert not list(killed.glob("episode_*.journal"))
    files = sorted(killed.glob("episode_*.rrd"))
    assert [f.name for f in files] == [f.name for f in sorted(straight.glob("episode_*.rrd"))]
    verified = subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify", *map(str, files)], capture_output=True, text=True, timeout=120)
    assert verified.returncode == 0, verified.stderr
    ours, theirs = _rows(killed), _rows(straight)
    run_id = json.loads((killed / "results.json").read_text())["info"]["run_id"]
    assert ours == [{**r, "recording_id": o["recording_id"]} for r, o in zip(theirs, ours, strict=True)]
    assert len({o["recording_id"] for o in ours}) == 5 and json.loads((killed / "results.json").read_text())["info"]["resumed"] == {
        "kept": 1, "from_journals": 1, "run_again": 3}  # fmt: skip
    for name in [f.name for f in files]:
        a, b = read_episode(killed / name), read_episode(straight / name)
        assert a.recording_id == recording_id(run_id, a.started.episode)  # one run, whatever wrote the file
        assert [c.tokens.tolist() for c in a.chunks] == [c.tokens.tolist() for c in b.chunks], name
        assert all(c.ghost_paths is not None and np.isfinite(c.ghost_paths).all() for c in a.chunks), name  # the journal's too
        np.testing.assert_array_equal(np.array([s.action for s in a.steps]), np.array([s.action for s in b.steps]))
