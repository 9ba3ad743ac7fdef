"""What is left on disk after a crash is read back: ``capsviz inspect`` reports every readable episode of a
run directory and names the files it cannot read; ``--overwrite`` checks everything before it removes a
file; the hand-over journal holds every event the loop handed over."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from capsviz.cli import main


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A run of two greedy fork episodes."""
    out = tmp_path_factory.mktemp("recovery") / "base"
    assert main(["record", "--quiet", "--task", "fork", "--episodes", "2", "--out", str(out), "--method", "greedy",
                 "--no-lookahead", "--recorder", "loop"]) == 0  # fmt: skip
    return out


def _summary_episodes(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, int, str]:
    """(exit code, episodes in the report, stderr) of ``capsviz inspect ARGS --json -``."""
    code = main(["inspect", *args, "--json", "-"])
    captured = capsys.readouterr()
    return code, len(json.loads(captured.out)["episodes"]) if code == 0 else 0, captured.err


@pytest.mark.slow
def test_a_file_named_twice_is_counted_once(base: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, episodes, _ = _summary_episodes(capsys, str(base), str(base / "episode_0000.rrd"), str(base / ".." / base.name))
    assert (code, episodes) == (0, 2)


def test_a_bad_file_in_a_run_directory_is_named_and_the_good_ones_are_reported(base: Path, tmp_path: Path,
                                                                                capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    run = tmp_path / "run"
    shutil.copytree(base, run)
    good = (run / "episode_0001.rrd").read_bytes()
    (run / "episode_0001.rrd").write_bytes(good[:200])  # cut before its properties were flushed
    (run / "episode_0002.rrd").write_bytes(b"not an rrd at all")
    code, episodes, err = _summary_episodes(capsys, str(run))
    assert (code, episodes) == (0, 1), err
    warnings = [line for line in err.splitlines() if line.startswith("capsviz inspect: warning: ")]
    assert any("episode_0001.rrd" in w and "left out" in w for w in warnings), err
    assert any("episode_0002.rrd" in w and "left out" in w for w in warnings), err
    # Named explicitly, a bad file is still an error: one line, exit 2.
    assert main(["inspect", str(run / "episode_0002.rrd"), "--summary"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "episode_0002.rrd" in err


def test_a_file_cut_mid_episode_is_recovered_with_a_warning(base: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    shutil.copytree(base, run)
    data = (run / "episode_0001.rrd").read_bytes()
    (run / "episode_0001.rrd").write_bytes(data[: len(data) * 2 // 3])  # no footer, no outcome
    code, episodes, err = _summary_episodes(capsys, str(run))
    assert (code, episodes) == (0, 2), err
    assert "episode_0001.rrd: the file has no footer" in err


def test_a_journal_left_by_a_kill_is_read_in_place_of_the_cut_file(base: Path, tmp_path: Path) -> None:
    from capsviz.sinks.process import ProcessSink, journal_file
    from capsviz.trace.rrd import read_episode, recover_run

    complete = read_episode(base / "episode_0001.rrd")
    events = [complete.started, *sorted([*complete.chunks, *complete.steps], key=lambda e: (e.step, not hasattr(e, "cut")))]
    assert complete.ended is not None
    run = tmp_path / "run"
    run.mkdir()
    sink = ProcessSink(_Nothing(), journal=run)  # journals what it is handed; the child drops it
    sink._process.kill()  # ... and is gone before it could remove the journal
    sink._process.join()
    for event in [*events, complete.ended]:
        sink._pending.append(event)
    sink._journal(1, sink._pending)  # what the loop's process writes before it tells the child
    sink._pending.clear()
    (run / "episode_0001.rrd").write_bytes((base / "episode_0001.rrd").read_bytes()[:300])  # the cut file
    assert journal_file(run, 1).exists()
    traces, problems = recover_run(run)
    assert problems == [] and len(traces) == 1
    (trace,) = traces
    assert trace.source.endswith(".journal") and "hand-over journal" in trace.warnings[0]
    assert trace.n_steps == complete.n_steps and len(trace.chunks) == len(complete.chunks)
    assert trace.ended is not None and trace.ended.success == complete.ended.success


class _Nothing:
    def __call__(self):
        return lambda event: None


def test_overwrite_checks_everything_before_it_removes_a_file(base: Path, tmp_path: Path) -> None:
    from capsviz.sinks.run_dir import RunDirError, prepare_run_dir

    run = tmp_path / "run"
    shutil.copytree(base, run)
    (run / "results.json").unlink()
    (run / "results.json").mkdir()  # where a run writes a file
    before = sorted(p.name for p in run.iterdir())
    with pytest.raises(RunDirError, match="is a directory"):
        prepare_run_dir(run, overwrite=True)
    assert sorted(p.name for p in run.iterdir()) == before
