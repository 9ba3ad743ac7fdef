"""Fault injection into ``capsviz record`` under CPU load: what the control loop finished is never lost.

Every trial runs ``capsviz record`` (default recorder: a recording process beside the loop), with a
busy-loop process on every core under ``make soak`` (``CAPSVIZ_FAULT_LOAD=1``), injects one fault at a seeded random point, and then compares
what the loop did (its ``progress.log``) with what is on disk:

- no episode the loop ended is lost: each one comes back, with its outcome and every step, from its
  ``.rrd`` or, after a ``kill -9`` of the whole run, from its hand-over journal;
- of the episode running at the fault, at most 1 s of the loop's work is lost (measured against the
  loop's last progress line; the loop writes one every 0.1 s);
- every ``.rrd`` but the one the recording process was writing passes ``rerun rrd verify``;
- ``capsviz inspect RUN --summary`` reports the run (exit 0).

Trials per fault: ``CAPSVIZ_FAULT_TRIALS`` (default 1); seed: ``CAPSVIZ_FAULT_SEED`` (default 0). Each
trial prints one ``fault-trial`` line with its figures (``pytest -s`` shows them; docs/reliability.md
lists runs with more trials).
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from helpers import FAULT_LOAD
from helpers import cpu_load as busy_cores

from capsviz.sinks.run_dir import read_progress

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]  # fault injection: `make test` once, `make soak` under load

TRIALS = int(os.environ.get("CAPSVIZ_FAULT_TRIALS", "1"))
SEED = int(os.environ.get("CAPSVIZ_FAULT_SEED", "0"))
CAPSVIZ = [sys.executable, "-m", "capsviz"]
RERUN = str(Path(sys.executable).parent / "rerun")
MAX_LOST_SECONDS = 1.0
STALL_SECONDS = 3.0
"""The stall timeout the stalled-recorder trials give ``capsviz record``."""


@pytest.fixture(scope="module", autouse=True)
def cpu_load() -> Iterator[None]:
    """A busy-loop process on every core for as long as the module's trials run (``CAPSVIZ_FAULT_LOAD=1``)."""
    with busy_cores():
        yield


# -- running and watching a recording --------------------------------------------------------------------


def _start(out: Path, *, episodes: int = 40, env: dict[str, str] | None = None, extra: tuple[str, ...] = ()) -> subprocess.Popen:
    """``capsviz record`` in a session of its own (its process group is the run: loop and recorder); its
    stderr goes to ``_log(out)``."""
    err = _log(out).open("w")
    return subprocess.Popen(
        [*CAPSVIZ, "record", "--task", "fork", "--method", "greedy", "--episodes", str(episodes), "--out", str(out),
         "--quiet", *extra],
        env=os.environ | {"PYTHONUNBUFFERED": "1"} | (env or {}),
        stdout=subprocess.DEVNULL, stderr=err, start_new_session=True,
    )  # fmt: skip


def _log(out: Path) -> Path:
    """Where the run's stderr goes: beside the disk it writes to (which may be full or read-only)."""
    logs = Path(os.environ.get("PYTEST_FAULT_LOGS", "/tmp")) / "capsviz-fault-logs"
    logs.mkdir(parents=True, exist_ok=True)
    return logs / f"{abs(hash(str(out)))}.stderr"


def _stderr(out: Path) -> str:
    return _log(out).read_text()


def _progress(out: Path) -> list[dict]:
    return read_progress(out) if (out / "progress.log").exists() else []


def _wait_for(condition: Callable[[], bool], proc: subprocess.Popen | None, out: Path, what: str, timeout: float = 240.0) -> None:
    """Poll ``condition`` until it holds; fail if ``proc`` exits first or ``timeout`` passes."""
    deadline = time.monotonic() + timeout
    while not condition():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"capsviz record exited ({proc.returncode}) before {what}: {_stderr(out)[-2000:]}")
        if time.monotonic() > deadline:
            raise AssertionError(f"no {what} within {timeout:.0f} s")
        time.sleep(0.05)


def _recorder_pid(pid: int) -> int:
    """The recording process among ``pid``'s children (the other is multiprocessing's resource tracker)."""
    for child in Path(f"/proc/{pid}/task/{pid}/children").read_text().split():
        cmdline = Path(f"/proc/{child}/cmdline").read_bytes()
        if b"spawn_main" in cmdline:
            return int(child)
    raise AssertionError(f"process {pid} has no recording process")


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] not in "ZX"
    except (FileNotFoundError, IndexError):
        return False


def _random_point(rng: random.Random, out: Path, proc: subprocess.Popen) -> None:
    """Wait until the loop's progress log reaches a random line: some point of its first episodes
    (a start, a step mid-episode, an end)."""
    target = rng.randint(3, 60)
    _wait_for(lambda: len(_progress(out)) >= target and _recorder_alive(proc), proc, out, f"progress line {target}")


def _recorder_alive(proc: subprocess.Popen) -> bool:
    try:
        return _alive(_recorder_pid(proc.pid))
    except (AssertionError, FileNotFoundError):
        return False


# -- what must hold after every trial ---------------------------------------------------------------------


def _verify(path: Path) -> bool:
    done = subprocess.run([RERUN, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120)
    return done.returncode == 0


def _check_run(out: Path, fault: str, *, being_written_may_fail: bool) -> dict:
    """Compare the loop's progress log with what is on disk (see the module docstring); returns figures."""
    from capsviz.cli import main
    from capsviz.trace.rrd import recover_run

    entries = _progress(out)
    assert entries, "the loop wrote its progress log"
    ended = {e["episode"]: e["step"] for e in entries if e["event"] == "ended"}
    started = [e["episode"] for e in entries if e["event"] == "started"]
    traces, problems = recover_run(out)
    by_episode = {t.started.episode: t for t in traces}
    for episode, steps in ended.items():  # no completed episode lost
        trace = by_episode.get(episode)
        assert trace is not None, f"{fault}: episode {episode} ended in the loop but is not on disk ({problems})"
        assert trace.ended is not None and trace.n_steps == steps, (fault, episode, trace.n_steps, steps, trace.warnings)
    running = [e for e in started if e not in ended]
    assert len(running) <= 1, running
    lost = 0.0
    for episode in running:  # at most about 1 s of the episode running at the fault
        trace = by_episode.get(episode)
        lost = _lost_seconds(entries, episode, trace.n_steps if trace is not None else 0)
        assert lost <= MAX_LOST_SECONDS, f"{fault}: episode {episode} lost {lost:.2f} s of the loop's work"
    failing = [p for p in sorted(out.glob("episode_*.rrd")) if not _verify(p)]
    if being_written_may_fail:  # only the file the recording process was writing, whose journal is left
        assert len(failing) <= 1 and all(p.with_suffix(".journal").exists() for p in failing), failing
    else:
        assert not failing, failing
    assert main(["inspect", str(out), "--summary"]) == 0
    listed = len(json.loads((out / "results.json").read_text())["per_episode"])
    figures = {"fault": fault, "ended": len(ended), "on_disk": len(traces), "listed": listed, "running": len(running),
               "lost_s": round(lost, 3), "unverified": len(failing), "journals": len(list(out.glob("episode_*.journal")))}  # fmt: skip
    print("fault-trial", json.dumps(figures))
    return figures


def _lost_seconds(entries: list[dict], episode: int, recovered_steps: int) -> float:
    """Seconds of the loop's work on ``episode`` that did not come back: from the first progress line of
    a step past the recovered ones to the log's last line (0 when no logged step is missing)."""
    beyond = [e["time"] for e in entries if e["episode"] == episode and e["event"] == "step" and e["step"] >= recovered_steps]
    return max(0.0, entries[-1]["time"] - beyond[0]) if beyond else 0.0


def _one_line(text: str) -> str:
    lines = [line for line in text.splitlines() if line.strip() and not line.startswith("Loading weights")]
    assert len(lines) == 1 and "Traceback" not in text, text
    return lines[0]


# -- the trials --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("trial", range(TRIALS))
@pytest.mark.parametrize("target", ["loop", "group", "recorder"])
def test_kill_9_loses_no_finished_episode_and_at_most_a_second(target: str, trial: int, tmp_path: Path) -> None:
    rng = random.Random(f"{SEED}-{target}-{trial}")
    out = tmp_path / "run"
    proc = _start(out)
    try:
        _random_point(rng, out, proc)
        recorder = _recorder_pid(proc.pid)
        if target == "loop":
            os.kill(proc.pid, signal.SIGKILL)
        elif target == "group":
            os.killpg(proc.pid, signal.SIGKILL)
        else:
            os.kill(recorder, signal.SIGKILL)
        _wait_or_kill(proc, 240)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    if target == "loop":  # the orphaned recording process finishes what it was handed, then exits
        _wait_for(lambda: not _alive(recorder), None, out, "exit of the orphaned recording process")
    else:
        _wait_for(lambda: not _alive(recorder), None, out, "end of the recording process", timeout=30)
    if target == "recorder":
        assert proc.returncode == 1, _stderr(out)
        line = _one_line(_stderr(out))
        assert line.startswith("capsviz record: error: the recording process") and "died (killed by SIGKILL)" in line, line
    figures = _check_run(out, f"kill -9 {target}", being_written_may_fail=target == "group")
    if target == "group":  # the loop hands an episode's end over only once the one before is listed
        assert figures["ended"] - figures["listed"] <= 1, figures


@pytest.mark.parametrize("trial", range(TRIALS))
@pytest.mark.parametrize("when", ["mid-episode", "episode end"])
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_finalises_the_run_at_any_phase(signum: int, when: str, trial: int, tmp_path: Path) -> None:
    rng = random.Random(f"{SEED}-{signum}-{when}-{trial}")
    out = tmp_path / "run"
    proc = _start(out)
    try:
        if when == "mid-episode":
            _random_point(rng, out, proc)
        else:  # just after the loop handed an episode's end over: the end is being finalised
            episode = rng.randint(0, 2)
            _wait_for(lambda: any(e["event"] == "ended" and e["episode"] >= episode for e in _progress(out)), proc, out,
                      f"end of episode {episode}")  # fmt: skip
        proc.send_signal(signum)
        _wait_or_kill(proc, 240)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 128 + signum, _stderr(out)
    assert "Traceback" not in _stderr(out) and "interrupted" in _stderr(out)
    results = json.loads((out / "results.json").read_text())
    assert results["info"]["interrupted"] == signal.Signals(signum).name
    assert (out / "results.parquet").exists() == bool(results["per_episode"])
    figures = _check_run(out, f"{signal.Signals(signum).name} {when}", being_written_may_fail=False)
    assert figures["listed"] == figures["ended"] and figures["journals"] == 0


@pytest.mark.parametrize("trial", range(TRIALS))
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_stalled_recorder_does_not_hang_the_signal(signum: int, trial: int, tmp_path: Path) -> None:
    rng = random.Random(f"{SEED}-stall-{signum}-{trial}")
    out = tmp_path / "run"
    proc = _start(out, env={"CAPSVIZ_RECORDER_STALL_SECONDS": str(STALL_SECONDS)})
    try:
        _random_point(rng, out, proc)
        recorder = _recorder_pid(proc.pid)
        os.kill(recorder, signal.SIGSTOP)
        lines = len(_progress(out))
        _wait_for(lambda: len(_progress(out)) > lines, proc, out, "a progress line after the stop")
        proc.send_signal(signum)
        _wait_or_kill(proc, 60)  # the stall timeout, the take-over, the table: far less than this
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 1, _stderr(out)
    line = _one_line(_stderr(out))
    assert f"interrupted ({signal.Signals(signum).name})" in line and "sent nothing" in line and "killed it" in line, line
    assert not _alive(recorder)
    results = json.loads((out / "results.json").read_text())
    assert results["info"]["interrupted"] == signal.Signals(signum).name
    _check_run(out, f"SIGSTOP recorder, then {signal.Signals(signum).name}", being_written_may_fail=False)


def _mount_tmpfs(path: Path, *options: str) -> None:
    """A tmpfs at ``path``; skips the test where this process may not mount one."""
    if os.geteuid() != 0:
        pytest.skip("needs root: mounts a small tmpfs (disk full) or a read-only one")
    path.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", ",".join(options), "tmpfs", str(path)], capture_output=True, text=True)
    if done.returncode:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")


@pytest.mark.parametrize("trial", range(TRIALS))
def test_a_full_disk_stops_the_run_with_one_line_and_keeps_the_complete_files(tmp_path: Path, trial: int) -> None:
    disk = tmp_path / "small"
    _mount_tmpfs(disk, "size=1200k")
    try:
        out = disk / "run"
        proc = _start(out)
        _wait_or_kill(proc, 600)
        assert proc.returncode == 2, _stderr(out)
        line = _one_line(_stderr(out))
        assert line.startswith("capsviz record: error: ") and "No space left on device" in line, line
        assert not list(out.glob(".*.tmp")), "no half-written table is left"
        rows = json.loads((out / "results.json").read_text())["per_episode"]
        assert rows, "episodes completed before the disk filled"
        assert all(_verify(out / row["file"]) for row in rows)
        print("fault-trial", json.dumps({"fault": "disk full", "trial": trial, "listed": len(rows)}))
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


@pytest.mark.parametrize("trial", range(TRIALS))
def test_a_recording_file_that_fills_the_disk_stops_the_run_with_one_line(tmp_path: Path, trial: int) -> None:
    """The recording process's file fills the disk first (rerun's writer then never finishes a flush)."""
    disk = tmp_path / "tiny"
    _mount_tmpfs(disk, "size=200k")  # an episode's journal fits, its recording does not
    try:
        out = disk / "run"
        proc = _start(out, episodes=3)
        _wait_or_kill(proc, 600)
        assert proc.returncode == 2, _stderr(out)
        line = _one_line(_stderr(out))
        assert line.startswith("capsviz record: error: ") and "No space left on device" in line, line
        assert not list(out.glob(".*.tmp")), "no half-written table is left"
        rows = json.loads((out / "results.json").read_text())["per_episode"]
        assert all(_verify(out / row["file"]) for row in rows), "only complete files are listed"
        print("fault-trial", json.dumps({"fault": "recording fills the disk", "trial": trial, "listed": len(rows)}))
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


def _wait_or_kill(proc: subprocess.Popen, timeout: float) -> None:
    """Wait for the run to exit; one still running after ``timeout`` s is killed (process group) and fails the test."""
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        pytest.fail(f"capsviz record did not exit within {timeout:.0f} s")


SHUTDOWN_SECONDS = 30.0
"""SIGTERM to exit, at most (docs/reliability.md), beside ``HEAVY_LOAD`` busy processes under ``make soak``."""
HEAVY_LOAD = 16


@pytest.mark.parametrize("trial", range(TRIALS))
def test_sigterm_ends_a_run_within_30_s_beside_16_busy_processes(tmp_path: Path, trial: int) -> None:
    out = tmp_path / "run"
    with busy_cores(count=HEAVY_LOAD - (os.cpu_count() or 2)):  # on top of the module's one per core
        proc = _start(out)
        try:
            _wait_for(lambda: any(e["event"] == "finalised" for e in _progress(out)), proc, out, "the first episode listed", timeout=600)
            sent = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            _wait_or_kill(proc, 300)
            seconds = time.monotonic() - sent
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
    print("fault-trial", json.dumps({"fault": f"SIGTERM beside {HEAVY_LOAD if FAULT_LOAD else 0} busy processes", "trial": trial,
                                     "exit_s": round(seconds, 1)}))  # fmt: skip
    assert proc.returncode == 128 + signal.SIGTERM, _stderr(out)
    assert seconds <= SHUTDOWN_SECONDS, f"exit {seconds:.1f} s after SIGTERM"
    _check_run(out, "SIGTERM under heavy load", being_written_may_fail=False)


def test_a_read_only_run_directory_is_refused_with_one_line_and_nothing_is_lost(tmp_path: Path) -> None:
    disk = tmp_path / "ro"
    _mount_tmpfs(disk, "size=1m")
    try:
        out = disk / "run"
        out.mkdir()
        (out / "results.json").write_text('{"per_episode": []}')
        (out / "episode_0000.rrd").write_bytes(b"RRF2 an earlier run")
        subprocess.run(["mount", "-o", "remount,ro", str(disk)], check=True, capture_output=True)
        before = {p.name: p.read_bytes() for p in out.iterdir()}
        proc = _start(out, extra=("--overwrite",))
        _wait_or_kill(proc, 300)
        assert proc.returncode == 2, _stderr(out)
        line = _one_line(_stderr(out))
        assert line.startswith("capsviz record: ") and str(out) in line and "Read-only file system" in line, line
        assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


_FILL_AND_CLOSE = """
import errno, os, sys
import numpy as np
import rerun as rr
from capsviz.sinks.rerun_sink import _disconnect
rec = rr.RecordingStream("capsviz-test", recording_id="full-disk")
rec.save(sys.argv[1] + "/episode_0000.rrd")
for i in range(200):
    rec.set_time("step", sequence=i)
    rec.log("/points", rr.Points3D(np.random.default_rng(i).random((200, 3))))
try:
    _disconnect(rec, __import__("pathlib").Path(sys.argv[1]))
    print("closed")
except OSError as exc:
    print("errno", errno.errorcode[exc.errno])
sys.stdout.flush()
os._exit(0)
"""


@pytest.mark.parametrize("trial", range(TRIALS))
def test_closing_a_recording_whose_disk_filled_returns_instead_of_waiting_forever(tmp_path: Path, trial: int) -> None:
    """rerun's file writer stops at ENOSPC; its disconnect then may never return (nor its exit hook): closing
    raises ENOSPC then, or returns with the file cut short (which the footer check reports)."""
    disk = tmp_path / "tiny"
    _mount_tmpfs(disk, "size=300k")  # less than the points logged
    try:
        proc = subprocess.Popen([sys.executable, "-c", _FILL_AND_CLOSE, str(disk)], stdout=subprocess.PIPE,
                                stderr=subprocess.DEVNULL, text=True, start_new_session=True)  # fmt: skip
        _wait_or_kill(proc, 300)
        outcome = proc.stdout.read().strip()
        assert outcome in ("errno ENOSPC", "closed"), outcome
        free = os.statvfs(disk)
        assert free.f_bavail * free.f_frsize < 64 << 10, "the points logged filled the disk"
        print("fault-trial", json.dumps({"fault": "disk fills under an open recording", "trial": trial, "outcome": outcome}))
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)
