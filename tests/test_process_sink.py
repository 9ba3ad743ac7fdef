"""``ProcessSink``: the recording is built in a child process; the files are the ones an in-process
``RerunSink`` writes, a failure in the child reaches the parent, and a parent that dies is finalised."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from capsviz.sinks.run_dir import RunRecorder, episode_file
from capsviz.caps import preset
from capsviz.runtime.events import EpisodeStarted, Event
from capsviz.sinks import ProcessSink, SinkProcessError
from capsviz.trace.rrd import read_episode

pytestmark = pytest.mark.slow  # the recording process, killed parents: `make test` only

RERUN = str(Path(sys.executable).parent / "rerun")


@pytest.fixture(scope="module")
def events() -> list[Event]:
    """The events of two short CAPS episodes on fork (always-on, so every chunk has proposals)."""
    from capsviz.policy.checkpoints import load_policy
    from capsviz.runtime import run_episodes

    captured: list[Event] = []
    run_episodes("fork", load_policy("fork"), preset("caps_always", n_mcmc=4), [0, 1], sinks=[captured.append],
                 method="caps_always", batch_size=1, lookahead=True)  # fmt: skip
    return captured


def test_the_child_writes_the_same_recordings_as_an_in_process_sink(events: list[Event], tmp_path: Path) -> None:
    here, there = tmp_path / "in_process", tmp_path / "child"
    here.mkdir()
    there.mkdir()
    sink = RunRecorder(here, "run-a")()
    for event in events:
        sink(event)
    sink.close("run ended")
    complete_when_reported: list[tuple[int, bool]] = []

    def on_finalised(episode: int, success: bool) -> None:  # the file must be complete by the time it is reported
        trace = read_episode(there / episode_file(episode))
        complete_when_reported.append((episode, trace.ended is not None and not trace.warnings))

    child = ProcessSink(RunRecorder(there, "run-a"), on_finalised=on_finalised)
    for event in events:
        child(event)
    child.close("run ended")
    assert complete_when_reported == [(0, True), (1, True)]

    for index in (0, 1):
        a, b = read_episode(here / episode_file(index)), read_episode(there / episode_file(index))
        assert a.n_steps == b.n_steps > 0
        assert len(a.chunks) == len(b.chunks) > 0
        assert [len(c.cut) for c in a.chunks] == [len(c.cut) for c in b.chunks] == [4] * len(a.chunks)
        assert a.ended is not None and b.ended is not None and a.ended.success == b.ended.success
    done = subprocess.run([RERUN, "rrd", "verify", *map(str, sorted(there.glob("*.rrd")))], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr


class _AnswerBeforeHandOverEnds:
    """The parent's end of the pipe, made to wait after sending "close" until the child has answered and
    exited: the child's "closed" is then read by the hand-over's own reading of replies, as happens when the
    child is quick or the parent is descheduled."""

    def __init__(self, conn, process) -> None:
        self._conn, self._process = conn, process

    def send(self, message) -> None:
        self._conn.send(message)
        if message[0] == "close":
            self._process.join(timeout=120)

    def __getattr__(self, name: str):
        return getattr(self._conn, name)


def test_closing_succeeds_when_the_child_answered_while_the_last_events_were_handed_over(events: list[Event], tmp_path: Path) -> None:
    sink = ProcessSink(RunRecorder(tmp_path, "run-a"))
    sink.wait_ready()
    sink._conn = _AnswerBeforeHandOverEnds(sink._conn, sink._process)
    for event in events:
        sink(event)
    sink.close("run ended")  # raised "the recording process died (exit code 0)" when that answer was read first
    assert sink._process.exitcode == 0
    assert [read_episode(tmp_path / episode_file(i)).ended is not None for i in (0, 1)] == [True, True]


class FailingRecorder:
    """A sink factory whose sink fails on the first episode start (a full disk, say)."""

    def __call__(self):
        def sink(event: Event) -> None:
            if isinstance(event, EpisodeStarted):
                raise OSError(28, "No space left on device")

        return sink


def test_a_failure_in_the_child_is_raised_in_the_parent_naming_it(events: list[Event]) -> None:
    sink = ProcessSink(FailingRecorder())
    sink.wait_ready()
    with pytest.raises(SinkProcessError, match="No space left on device"):
        for event in events:  # the error is raised at a later event or, if the events run out first, at close
            sink(event)
        sink.close("run ended")


def test_a_parent_killed_mid_episode_leaves_a_finalised_file(tmp_path: Path) -> None:
    script = textwrap.dedent(f"""
        import os, signal, torch
        from pathlib import Path
        from capsviz.sinks.run_dir import RunRecorder
        from capsviz.caps import preset
        from capsviz.policy.checkpoints import load_policy
        from capsviz.runtime import run_episodes
        from capsviz.runtime.events import StepTaken
        from capsviz.sinks import ProcessSink

        if __name__ == "__main__":
            sink = ProcessSink(RunRecorder(Path({str(tmp_path)!r}), "run-killed"))
            sink.wait_ready()

            def die_at_step_12(event):  # runs after the ProcessSink got the event
                if isinstance(event, StepTaken) and event.step == 12:
                    sink._send_pending()  # what the loop had handed over so far
                    os.kill(os.getpid(), signal.SIGKILL)

            run_episodes("fork", load_policy("fork"), preset("greedy"), [0], sinks=[sink, die_at_step_12], method="greedy", batch_size=1)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300,
                          env=dict(os.environ))  # fmt: skip
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    path = tmp_path / episode_file(0)
    deadline = time.monotonic() + 60  # the orphaned child finalises on its own
    while True:
        done = subprocess.run([RERUN, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=60)
        if done.returncode == 0 or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    assert done.returncode == 0, done.stderr
    trace = read_episode(path)
    assert trace.n_steps == 13 and trace.ended is None  # steps 0 .. 12, all handed over before the kill
    assert any("interrupted" in w for w in trace.warnings)


def test_the_recording_process_runs_without_torch(tmp_path: Path) -> None:
    """What the recording process imports to make and run the recorder (ghost paths rolled out from the
    loop's MuJoCo states, results table) leaves torch out: it starts in about half the time."""
    import pickle

    from capsviz.policy.checkpoints import load_policy
    from capsviz.runtime import run_episodes

    captured: list[Event] = []  # as `capsviz record`'s loop sends them: each decision with its MuJoCo state
    run_episodes("fork", load_policy("fork"), preset("caps_always", n_mcmc=3), [0, 1], sinks=[captured.append],
                 method="caps_always", batch_size=1)  # fmt: skip
    (tmp_path / "events.pkl").write_bytes(pickle.dumps(captured))
    script = textwrap.dedent(f"""
        import pickle, sys
        from pathlib import Path
        from capsviz.sinks.run_dir import RunRecorder

        out = Path({str(tmp_path)!r})
        sink = RunRecorder(out, "run-no-torch", ghosts=True, results={{"run_id": "run-no-torch"}})()
        for event in pickle.loads((out / "events.pkl").read_bytes()):
            sink(event)
        sink.close("run ended")
        print("torch" in sys.modules)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split() == ["False"]
    assert len(json.loads((tmp_path / "results.json").read_text())["per_episode"]) == 2
    assert len(read_episode(tmp_path / episode_file(0)).chunks[0].ghost_paths) == 3
