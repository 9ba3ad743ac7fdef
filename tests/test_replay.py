"""Schema 3 recordings restore exactly: states and seeds at every chunk, the scene's hash, and
``capsviz replay --verify`` reproducing every bundled task bit for bit (and refusing what it cannot replay)."""

from __future__ import annotations

import dataclasses
import hashlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from capsviz.caps import preset
from capsviz.cli import main

ARTIFACTS = Path(__file__).parent / "artifacts"
SCHEMA2 = ARTIFACTS / "schema2_fork_greedy.rrd"
"""A fork episode written by the last schema 2 capsviz (``capsviz record --method greedy --no-lookahead``)."""

# Gated CAPS with a low gamma: System 2 fires on some chunks, so its proposals are checked too.
CONFIG = dict(n_mcmc=3, gamma=0.3)


def _record(task: str, out: Path, seeds: list[int], *, scene: Path | None = None, method: str = "caps") -> list[Path]:
    from capsviz.apps.record import record
    from capsviz.sinks.run_dir import prepare_run_dir
    from capsviz.policy.checkpoints import load_policy

    config = preset(method, **(CONFIG if method == "caps" else {}))
    record(task, load_policy(task), config, seeds, prepare_run_dir(out, False), method=method, policy_name=task,
           progress=False, recorder="loop", scene=scene)  # fmt: skip
    return sorted(out.glob("episode_*.rrd"))


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One recorded episode of every bundled task."""
    root = tmp_path_factory.mktemp("replay")
    return {task: _record(task, root / task, [3])[0] for task in ("fork", "sequential", "stack", "sort")}


@pytest.fixture(scope="module")
def fork_policy():
    from capsviz.policy.checkpoints import load_policy

    return load_policy("fork")


def _digest(path: Path) -> tuple[str, int]:
    return hashlib.sha256(path.read_bytes()).hexdigest(), path.stat().st_mtime_ns


def test_a_schema_3_recording_holds_the_state_and_seeds_of_every_chunk_and_the_model_hash(recordings, fork_policy) -> None:
    from capsviz.envs import make_env
    from capsviz.runtime import ChunkDecided, ControlLoop, chunk_seed
    from capsviz.sim import model_hash
    from capsviz.trace.rrd import read_episode

    trace = read_episode(recordings["fork"])
    assert trace.schema_version == 3
    assert trace.started.model_hash == model_hash(make_env("fork").model)
    live: list = []
    loop = ControlLoop("fork", fork_policy, preset("caps", **CONFIG), [3], sinks=[live.append], method="caps")
    while not loop.done:
        loop.step()
    decided = [e for e in live if isinstance(e, ChunkDecided)]
    assert len(decided) == len(trace.chunks) > 1
    for a, b in zip(decided, trace.chunks, strict=True):
        assert b.sim_state.dtype == np.float64
        np.testing.assert_array_equal(a.sim_state, b.sim_state)  # float64 states survive the file exactly
        assert b.decoder_seed == a.decoder_seed == chunk_seed(3, b.chunk)


def test_the_model_hash_is_the_same_in_another_process_and_changes_with_the_scene(tmp_path: Path) -> None:
    from capsviz.envs import make_env
    from capsviz.sim import model_hash

    here = model_hash(make_env("stack").model)
    code = "from capsviz.envs import make_env; from capsviz.sim import model_hash; print(model_hash(make_env('stack').model))"
    there = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert here == there
    fork = model_hash(make_env("fork").model)
    assert model_hash(make_env("fork", scene=_fork_scene(tmp_path / "fork.xml", box=True)).model) != fork
    assert model_hash(make_env("fork", scene=_fork_scene(tmp_path / "same.xml")).model) == fork


BOX = '<geom name="decor_box" type="box" pos="0.3 0.2 0.03" size="0.02 0.02 0.03"/>'


def _fork_scene(path: Path, *, box: bool = False) -> Path:
    """A copy of the bundled fork scene (self-contained), with a decorative box added when ``box``."""
    from capsviz.sim import scene_path

    text = scene_path("fork").read_text()
    path.write_text(text.replace("<worldbody>", f"<worldbody>{BOX}", 1) if box else text)
    return path


def test_the_reader_still_reads_schema_2_recordings_which_have_no_states() -> None:
    from capsviz.trace.rrd import read_episode

    trace = read_episode(SCHEMA2)
    assert trace.schema_version == 2 and trace.n_steps > 0 and trace.chunks
    assert all(c.sim_state is None and c.decoder_seed is None for c in trace.chunks)
    assert trace.started.model_hash == ""


@pytest.mark.parametrize("task", ["fork", "sequential", "stack", "sort"])
def test_replay_verify_reproduces_every_pose_and_decision_of_a_recording_of_each_task(task: str, recordings, capsys: pytest.CaptureFixture[str]) -> None:
    from capsviz.trace.rrd import read_episode

    path = recordings[task]
    before = _digest(path)
    assert main(["replay", str(path), "--verify"]) == 0
    out = capsys.readouterr().out
    trace = read_episode(path)
    assert f"reproduced bit for bit: {trace.n_steps} steps" in out
    assert f"{len(trace.chunks)} decisions decided again" in out
    assert _digest(path) == before  # the source recording is only read


def test_verify_reports_a_difference_when_the_replay_departs_from_the_recording(recordings) -> None:
    """The control: one recorded action changed, and verify names the step where the poses part."""
    from capsviz.replay import load_recorded
    from capsviz.replay.verify import verify

    rec = load_recorded(recordings["fork"])
    chunk = rec.chunks[1]
    actions = chunk.actions.copy()
    actions[0, 0] = -actions[0, 0] if actions[0, 0] else 0.5
    rec.chunks[1] = dataclasses.replace(chunk, actions=actions)
    report = verify(rec)
    assert not report.ok
    assert any(line.startswith(f"step {chunk.step}: ") for line in report.mismatches), report.mismatches


def test_a_schema_2_recording_is_refused_with_one_line_and_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    before = _digest(SCHEMA2)
    assert main(["replay", str(SCHEMA2), "--verify"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "schema version 2" in err and "record it again" in err
    assert _digest(SCHEMA2) == before


def test_a_recording_whose_scene_changed_or_vanished_is_refused_with_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    scene = _fork_scene(tmp_path / "fork.xml")
    [path] = _record("fork", tmp_path / "run", [0], scene=scene, method="greedy")
    assert main(["replay", str(path), "--verify", "--no-decisions"]) == 0
    capsys.readouterr()
    before = _digest(path)
    _fork_scene(scene, box=True)
    assert main(["replay", str(path), "--verify"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "has changed since the recording" in err
    scene.unlink()
    assert main(["replay", str(path), "--verify"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no longer exists" in err
    assert _digest(path) == before


@pytest.mark.parametrize("content", [b"", b"not an rrd at all", None])
def test_a_foreign_empty_or_truncated_file_is_refused_with_one_line_and_exit_2(content: bytes | None, recordings, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "bad.rrd"
    if content is None:  # cut inside its first messages
        path.write_bytes(recordings["fork"].read_bytes()[:400])
    else:
        path.write_bytes(content)
    assert main(["replay", str(path), "--verify"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
