"""``capsviz record``: recordings read back with ``rerun.chunk.RrdReader`` match the schema and the results
table; crash safety under ``kill -9`` and SIGINT; a non-empty run directory is never overwritten."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from capsviz.caps import preset
from capsviz.trace import schema as s

TASK = "fork"
N_MCMC = 3
CAPSVIZ = [sys.executable, "-m", "capsviz"]


def make_policy(task: str = TASK):
    """The shipped checkpoint of ``task``."""
    from capsviz.policy.checkpoints import load_policy

    return load_policy(task)


def record_run(out: Path, seeds: list[int], n_mcmc: int = N_MCMC) -> dict:
    from capsviz.apps.record import record
    from capsviz.sinks.run_dir import prepare_run_dir

    config = preset("caps", gate="always", n_mcmc=n_mcmc)
    results, signum = record(TASK, make_policy(), config, seeds, prepare_run_dir(out, False), method="caps",
                             policy_name="test", progress=False)  # fmt: skip
    assert signum is None
    return results


def read(path: Path):
    from rerun.chunk import RrdReader

    return RrdReader(str(path)).stream().collect()  # also reads a file without footer (a crash)


def table(store, index: str | None, contents: list[str]):
    return store.reader(index=index, contents=contents).to_arrow_table().to_pandas()


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run") / "fork_caps"
    record_run(out, [0, 1])
    return out


@pytest.fixture(scope="module")
def policy_dir() -> Path:
    """A checkpoint folder for the CLI: the shipped one."""
    from capsviz.policy.checkpoints import bundled_checkpoint

    return bundled_checkpoint(TASK)


def test_every_step_has_entropy_gate_and_transforms(run_dir: Path) -> None:
    results = json.loads((run_dir / "results.json").read_text())
    assert len(results["per_episode"]) == 2
    for row in results["per_episode"]:
        store = read(run_dir / row["file"])
        body = next(p for p in map(str, store.schema().entity_paths()) if p.startswith(s.BODIES + "/") and p.count("/") == 3
                    and not p.endswith("/world"))  # fmt: skip
        df = table(store, s.STEP, [s.ENTROPY, s.GATE_VALUE, s.GAMMA, s.GATE_SYSTEM, body, s.ACTION, s.STATE])
        assert sorted(df[s.STEP].tolist()) == list(range(row["steps"]))
        for column in (f"{s.ENTROPY}:Scalars:scalars", f"{s.GATE_VALUE}:Scalars:scalars", f"{s.GAMMA}:Scalars:scalars",
                       f"{s.GATE_SYSTEM}:Scalars:scalars", f"{body}:Transform3D:translation",
                       f"{body}:Transform3D:quaternion", f"{s.ACTION}:Scalars:scalars"):  # fmt: skip
            assert df[column].notna().all(), column
        # gate="always": System 2 on every step, entropies finite and non-negative (nats)
        assert all(float(v[0]) == 1.0 for v in df[f"{s.GATE_SYSTEM}:Scalars:scalars"])
        entropy = np.stack(df[f"{s.ENTROPY}:Scalars:scalars"].map(np.asarray))
        assert np.isfinite(entropy).all() and (entropy >= 0).all()


def test_every_gated_chunk_has_exactly_n_proposals_matching_the_table(run_dir: Path) -> None:
    results = json.loads((run_dir / "results.json").read_text())
    for row in results["per_episode"]:
        store = read(run_dir / row["file"])
        df = table(store, s.MCMC_ITER, [s.PROPOSAL])
        df = df[df[f"{s.PROPOSAL}:Proposal:cut"].notna()]
        per_chunk = df.groupby(s.CHUNK).size()
        assert row["gated_chunks"] == row["chunks"] == len(per_chunk)
        assert (per_chunk == N_MCMC).all()
        assert len(df) == row["proposals"]
        accepted = sum(bool(v[0]) for v in df[f"{s.PROPOSAL}:Proposal:accepted"])
        assert accepted == row["accepted"]
        tokens = df[f"{s.PROPOSAL}:Proposal:tokens"].iloc[0]
        actions = df[f"{s.PROPOSAL}:Proposal:actions"].iloc[0]
        assert len(tokens) == len(actions) > 0  # L = A * D tokens, one per action dimension
        # mcmc_iter = chunk * N + k: contiguous per chunk, never shared between chunks
        k = df[f"{s.PROPOSAL}:Proposal:iteration"].map(lambda v: int(v[0]))
        assert (df[s.MCMC_ITER] == df[s.CHUNK] * N_MCMC + k).all()
        ghosts = table(store, s.STEP, [s.GHOST_PROPOSALS, s.GHOST_EXECUTED])
        strips = ghosts[f"{s.GHOST_PROPOSALS}:LineStrips3D:strips"].dropna()
        assert len(strips) == row["chunks"] and all(len(v) == N_MCMC for v in strips)


def test_properties_blueprint_and_outcome(run_dir: Path) -> None:
    from rerun.chunk import RrdReader

    results = json.loads((run_dir / "results.json").read_text())
    ids = set()
    for row in results["per_episode"]:
        reader = RrdReader(str(run_dir / row["file"]))
        (entry,) = reader.recordings()
        assert entry.application_id == "capsviz"
        ids.add(entry.recording_id)
        assert entry.recording_id == row["recording_id"]
        assert len(reader.blueprints()) == 1  # the default blueprint is embedded
        props = table(reader.store().stream().collect(), None, ["/__properties/**"])
        assert props["property:capsviz:schema_version"][0][0] == s.SCHEMA_VERSION
        assert props["property:capsviz:run_id"][0][0] == results["info"]["run_id"]
        assert props["property:capsviz:seed"][0][0] == row["seed"]
        assert props["property:capsviz:task"][0][0] == TASK
        assert props["property:capsviz:scene"][0][0] == results["info"]["scene"]  # the bundled scene, by path
        assert json.loads(props["property:capsviz:config"][0][0])["n_mcmc"] == N_MCMC
        assert bool(props["property:outcome:success"][0][0]) == row["success"]
        assert props["property:outcome:steps"][0][0] == row["steps"]
    assert len(ids) == 2
    agg = results["aggregated"]
    assert agg["n_episodes"] == 2
    assert agg["pc_success"] == 100.0 * sum(r["success"] for r in results["per_episode"]) / 2
    assert agg["trigger_rate"] == 1.0


def test_the_results_file_is_the_table_as_json_at_every_rewrite(run_dir: Path, tmp_path: Path) -> None:
    from capsviz.sinks.run_dir import ResultsFile

    recorded = json.loads((run_dir / "results.json").read_text())
    results = ResultsFile(tmp_path, recorded["info"])
    rows = recorded["per_episode"]
    again = [row | {"episode_ix": row["episode_ix"] + len(rows)} for row in rows]
    for row in [*rows, *again]:  # each row is serialised once, when added
        results.add(row)
        assert (tmp_path / "results.json").read_text() == json.dumps(results.table(), indent=2)
    results.write()
    assert json.loads((tmp_path / "results.json").read_text())["aggregated"]["n_episodes"] == 2 * len(rows)
    results.add(rows[0] | {"success": not rows[0]["success"]})  # an episode finished again (from its journal): one row
    assert len(results.rows) == 2 * len(rows) and results.rows[0]["success"] != rows[0]["success"]
    empty = tmp_path / "empty"
    empty.mkdir()
    ResultsFile(empty, recorded["info"]).write()
    assert json.loads((empty / "results.json").read_text())["per_episode"] == []


def test_the_proposal_temperature_is_a_run_option_recorded_in_every_file_and_replayed_with_it(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from rerun.chunk import RrdReader

    from capsviz.cli import main

    out = tmp_path / "algorithm1"
    assert main(["record", "--task", TASK, "--method", "caps_always", "--n-mcmc", "3", "--episodes", "1", "--proposal-temp", "alpha",
                 "--out", str(out), "--quiet"]) == 0  # fmt: skip
    results = json.loads((out / "results.json").read_text())
    assert results["info"]["config"]["proposal_temperature"] == "alpha"
    file = out / results["per_episode"][0]["file"]
    props = table(RrdReader(str(file)).store().stream().collect(), None, ["/__properties/**"])
    assert json.loads(props["property:capsviz:config"][0][0])["proposal_temperature"] == "alpha"
    capsys.readouterr()
    assert main(["replay", str(file), "--verify"]) == 0  # decided again at the recorded temperature
    assert "reproduced bit for bit" in capsys.readouterr().out


def test_files_verify(run_dir: Path) -> None:
    files = sorted(run_dir.glob("episode_*.rrd"))
    assert len(files) == 2
    done = subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify", *map(str, files)],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert done.returncode == 0, done.stderr


def _start_record(out: Path, policy_dir: Path | None, episodes: int, n_mcmc: int, task: str = TASK) -> subprocess.Popen:
    env = os.environ | {"PYTHONUNBUFFERED": "1"}
    policy = ["--policy", str(policy_dir)] if policy_dir is not None else []  # default: the task's shipped one
    return subprocess.Popen(
        [*CAPSVIZ, "record", "--task", task, "--episodes", str(episodes), "--out", str(out), *policy,
         "--n-mcmc", str(n_mcmc), "--gate", "always", "--quiet"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def _wait_for_episodes(out: Path, n: int, proc: subprocess.Popen, timeout: float = 600.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if len(json.loads((out / "results.json").read_text())["per_episode"]) >= n:
                return
        except (FileNotFoundError, json.JSONDecodeError):
            pass
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.1)
    raise AssertionError(f"no {n} finished episodes in {timeout} s")


def _wait_for_flushed_steps_of_the_current_episode(out: Path, proc: subprocess.Popen, timeout: float = 300.0) -> tuple[Path, int]:
    """Return (file, steps) once the episode being recorded has step data on disk (its flushes reached
    the file)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        finished = {r["file"] for r in json.loads((out / "results.json").read_text())["per_episode"]}
        current = [f for f in sorted(out.glob("episode_*.rrd")) if f.name not in finished]
        if current:
            try:
                steps = len(table(read(current[-1]), s.STEP, [s.ACTION]))
                if steps > 0:
                    return current[-1], steps
            except (ValueError, RuntimeError):  # nothing on the step timeline yet, or a message half written
                pass
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    raise AssertionError(f"the current episode flushed no step within {timeout} s")


@pytest.mark.slow
def test_kill_9_keeps_every_episode_the_loop_ended_and_the_handed_over_part(tmp_path: Path, policy_dir: Path) -> None:
    # One quiet trial; tests/test_faults.py repeats this (and kills of the recorder and of the whole run)
    # under CPU load.
    from capsviz.sinks.run_dir import read_progress
    from capsviz.trace.rrd import read_episode

    out = tmp_path / "killed"
    proc = _start_record(out, None, episodes=20, n_mcmc=8, task="sequential")
    try:
        _wait_for_episodes(out, 1, proc)
        seen, seen_steps = _wait_for_flushed_steps_of_the_current_episode(out, proc)
        recorder = next(int(c) for c in Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
                        if b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes())  # fmt: skip
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    # The recording process sees the loop's process gone: it works through everything it was handed (the
    # journals hold it), listing each episode it completes, finalises the episode in progress as
    # interrupted, and exits.
    deadline = time.monotonic() + 120
    while Path(f"/proc/{recorder}").exists() and Path(f"/proc/{recorder}/stat").read_text().split(") ")[1][0] != "Z":
        assert time.monotonic() < deadline, "the orphaned recording process did not exit"
        time.sleep(0.05)
    assert not list(out.glob("episode_*.journal"))  # every journal was worked through
    files = sorted(out.glob("episode_*.rrd"))
    done = subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify", *map(str, files)],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert done.returncode == 0, done.stderr  # every file, the interrupted one included, is complete
    progress = read_progress(out)
    ended = {e["episode"]: e["step"] for e in progress if e["event"] == "ended"}
    rows = json.loads((out / "results.json").read_text())["per_episode"]
    assert {r["episode_ix"]: r["steps"] for r in rows} == ended  # every episode the loop ended, and only those
    # The episode running at the kill, if one had begun (the kill can land between two episodes: the episode
    # seen on disk may have ended in the meantime), is the one unlisted file, finalised as interrupted.
    unlisted = [f for f in files if f.name not in {r["file"] for r in rows}]
    assert len(unlisted) <= 1, unlisted
    for interrupted in unlisted:
        partial = read_episode(interrupted)
        assert partial.ended is None and any("interrupted" in w for w in partial.warnings)
        assert all(np.isfinite(step.action).all() for step in partial.steps)
        # The loop hands its events over at least every 0.1 s: every step it logged before its last 0.15 s came back.
        handed = [e["step"] for e in progress if e["event"] == "step" and e["episode"] == partial.started.episode
                  and e["time"] <= progress[-1]["time"] - 0.15]  # fmt: skip
        assert partial.n_steps > max(handed, default=-1)
    filed = {int(f.name[len("episode_") : -len(".rrd")]) for f in files}
    for e in progress:  # an episode the loop began without a file yet: begun within the last 0.15 s
        if e["event"] == "step" and e["episode"] not in filed:
            assert e["time"] > progress[-1]["time"] - 0.15, e
    assert read_episode(seen).n_steps >= seen_steps  # the steps seen on disk before the kill come back


@pytest.mark.slow
def test_sigint_finalises_the_current_file_and_exits_non_zero(tmp_path: Path, policy_dir: Path) -> None:
    out = tmp_path / "interrupted"
    proc = _start_record(out, policy_dir, episodes=20, n_mcmc=24)
    _wait_for_episodes(out, 1, proc)
    _wait_for_flushed_steps_of_the_current_episode(out, proc)  # the signal lands inside an episode
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGINT, err
    assert "interrupted" in err
    files = sorted(out.glob("episode_*.rrd"))
    assert len(files) >= 2
    done = subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify", *map(str, files)],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert done.returncode == 0, done.stderr  # the interrupted episode's file is complete too
    results = json.loads((out / "results.json").read_text())
    assert results["info"]["interrupted"] == "SIGINT"
    assert len(results["per_episode"]) == len(files) - 1


@pytest.mark.slow
def test_a_sigterm_after_the_last_episode_ended_still_exits_128_plus_the_signal(tmp_path: Path) -> None:
    from capsviz.sinks.run_dir import read_progress

    out = tmp_path / "ending"
    proc = _start_record(out, None, episodes=2, n_mcmc=3)
    _wait_for_episodes(out, 1, proc)
    recorder = next(int(c) for c in Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
                    if b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes())  # fmt: skip
    os.kill(recorder, signal.SIGSTOP)  # the run's end waits for it: the signal lands in the clean-up
    deadline = time.monotonic() + 600
    while not any(e["event"] == "ended" and e["episode"] == 1 for e in read_progress(out)):
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    os.kill(recorder, signal.SIGCONT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, err
    results = json.loads((out / "results.json").read_text())
    assert results["info"]["interrupted"] == "SIGTERM" and [r["episode_ix"] for r in results["per_episode"]] == [0, 1]


@pytest.mark.slow
def test_a_second_overwriting_run_into_a_directory_being_written_is_refused_and_the_first_completes(tmp_path: Path) -> None:
    from capsviz.sinks.run_dir import RunBusyError, RunLock

    out = tmp_path / "run"
    first = _start_record(out, None, episodes=3, n_mcmc=4)
    deadline = time.monotonic() + 300
    while True:  # until the first run holds the directory
        try:
            RunLock.check_free(out)
        except RunBusyError:
            break
        assert first.poll() is None and time.monotonic() < deadline, first.communicate()
        time.sleep(0.05)
    second = subprocess.run([*CAPSVIZ, "record", "--task", TASK, "--episodes", "3", "--out", str(out), "--overwrite", "--quiet"],
                            capture_output=True, text=True, timeout=300)  # fmt: skip
    assert second.returncode == 2 and second.stderr.count("\n") == 1, second.stderr
    assert f"in use by another capsviz process (pid {first.pid} on " in second.stderr and "record --task" in second.stderr
    _, err = first.communicate(timeout=600)
    assert first.returncode == 0, err
    files = sorted(out.glob("episode_*.rrd"))
    assert [f.name for f in files] == [f"episode_{i:04d}.rrd" for i in range(3)]
    done = subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify", *map(str, files)],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert len(json.loads((out / "results.json").read_text())["per_episode"]) == 3


@pytest.mark.slow
def test_refuses_to_overwrite_and_rejects_bad_input(run_dir: Path, policy_dir: Path, tmp_path: Path) -> None:
    before = {p.name: p.stat().st_mtime_ns for p in run_dir.iterdir()}
    cases = [
        (["--task", TASK, "--out", str(run_dir), "--policy", str(policy_dir)], "not empty"),
        (["--task", "nope", "--out", str(tmp_path / "a")], "unknown task"),
        (["--task", TASK, "--method", "nope", "--out", str(tmp_path / "b")], "unknown method"),
        (["--task", TASK, "--out", str(tmp_path / "c"), "--policy", str(tmp_path / "missing")], "does not exist"),
    ]
    for args, message in cases:
        done = subprocess.run([*CAPSVIZ, "record", "--episodes", "1", *args], capture_output=True, text=True, timeout=120)
        assert done.returncode == 2, (args, done.stderr)
        assert message in done.stderr and done.stderr.strip().count("\n") == 0, done.stderr
    assert {p.name: p.stat().st_mtime_ns for p in run_dir.iterdir()} == before
    assert not (tmp_path / "a").exists() and not (tmp_path / "c").exists()


def _record_main(args: list[str]) -> int:
    from capsviz.cli import main

    return main(["record", "--quiet", *args])


def test_a_checkpoint_for_another_task_prints_one_line_and_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from capsviz.policy.checkpoints import bundled_checkpoint

    out = tmp_path / "wrong_task"
    assert _record_main(["--task", TASK, "--episodes", "1", "--out", str(out), "--policy", str(bundled_checkpoint("stack"))]) == 2
    err = capsys.readouterr().err
    assert err.startswith("capsviz record: checkpoint ") and err.count("\n") == 1, err
    assert "trained for task 'stack', not 'fork'" in err
    assert not out.exists(), "nothing is written before the checks pass"


@pytest.mark.slow
def test_gated_caps_without_gamma_calibrates_it_as_eval_does(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from capsviz.apps.evaluate import CALIBRATION_EPISODES, TARGET_RATE, calibrate
    from capsviz.policy.checkpoints import load_policy

    expected, _ = calibrate(TASK, load_policy(TASK), CALIBRATION_EPISODES, TARGET_RATE)
    args = ["--task", TASK, "--episodes", "1", "--method", "caps", "--n-mcmc", "2", "--no-lookahead"]
    assert _record_main([*args, "--out", str(tmp_path / "calibrated")]) == 0
    assert f"gamma {expected:.4g} (calibrated" in capsys.readouterr().err
    info = json.loads((tmp_path / "calibrated" / "results.json").read_text())["info"]
    assert info["config"]["gamma"] == expected
    assert _record_main([*args, "--gamma", "0.5", "--out", str(tmp_path / "given")]) == 0
    assert "calibrated" not in capsys.readouterr().err
    assert json.loads((tmp_path / "given" / "results.json").read_text())["info"]["config"]["gamma"] == 0.5


@pytest.mark.slow
def test_the_progress_bar_counts_every_episode_before_it_closes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from capsviz.apps.record import record
    from capsviz.sinks.run_dir import prepare_run_dir

    record(TASK, make_policy(), preset("greedy"), [0, 1, 2], prepare_run_dir(tmp_path / "bar", False), method="greedy",
           lookahead=False)  # fmt: skip
    assert "3/3" in capsys.readouterr().err.splitlines()[-1]


RECORDING_THREADS = """
import os, sys
from pathlib import Path
from capsviz.cli import main

def recording_threads():
    # threads rerun starts per recording stream (its chunk batcher and its sender)
    names = []
    for tid in os.listdir("/proc/self/task"):
        try:
            names.append(Path(f"/proc/self/task/{tid}/comm").read_text().strip())
        except (FileNotFoundError, ProcessLookupError):  # the thread ended between the listing and the read
            continue
    return sum(name.startswith(("ChunkBatcher", "RecordingStream")) for name in names)

out, policy = Path(sys.argv[1]), sys.argv[2]
for episodes in (1, 4):
    before = recording_threads()
    code = main(["record", "--quiet", "--task", "fork", "--episodes", str(episodes), "--out", str(out / f"run{episodes}"),
                 "--policy", policy, "--method", "greedy", "--no-lookahead", "--recorder", "loop"])
    assert code == 0, code
    print("threads-after", episodes, recording_threads() - before, flush=True)
"""


def test_a_finished_episode_leaves_no_recording_threads_behind(tmp_path: Path, policy_dir: Path) -> None:
    # Every episode used to leave two streams running (its own and its blueprint's), two threads each:
    # 4 threads per episode, which rerun frees neither way without help. Now a run keeps one blueprint
    # stream, whatever its length. A process of its own: the threads of other tests' streams do not count.
    done = subprocess.run([sys.executable, "-c", RECORDING_THREADS, str(tmp_path), str(policy_dir)], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    after = {int(e): int(n) for _, e, n in (line.split() for line in done.stdout.splitlines() if line.startswith("threads-after"))}
    assert after[1] == after[4] <= 2, after


def test_scene_runs_the_task_in_a_users_mjcf_and_the_recordings_name_it(tmp_path: Path, policy_dir: Path) -> None:
    from capsviz.sim import scene_path

    scene = tmp_path / "my_fork.xml"
    box = '<geom name="decor_box" type="box" pos="0.3 0.2 0.03" size="0.02 0.02 0.03" rgba="0.9 0.2 0.9 1"/>'
    scene.write_text(scene_path(TASK).read_text().replace("<worldbody>", f"<worldbody>{box}", 1))
    out = tmp_path / "run"
    assert _record_main(["--task", TASK, "--episodes", "2", "--out", str(out), "--policy", str(policy_dir), "--scene", str(scene),
                         "--method", "greedy", "--no-lookahead", "--recorder", "loop"]) == 0  # fmt: skip
    results = json.loads((out / "results.json").read_text())
    assert results["info"]["scene"] == str(scene.resolve())
    rows = results["per_episode"]
    assert len(rows) == 2
    for row in rows:
        store = read(out / row["file"])
        props = table(store, None, ["/__properties/**"])
        assert props["property:capsviz:scene"][0][0] == str(scene.resolve())
        paths = [str(p) for p in store.schema().entity_paths()]
        assert any(p.endswith("/decor_box") for p in paths), "the sink logs the meshes of the user's scene"


def test_a_bad_scene_prints_one_line_and_exits_2_before_anything_is_written(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    plane = tmp_path / "plane_and_box.xml"
    plane.write_text('<mujoco><worldbody><geom type="plane" size="1 1 0.1"/>'
                     '<body><freejoint/><geom type="box" size="0.05 0.05 0.05"/></body></worldbody></mujoco>')  # fmt: skip
    cases = [(tmp_path / "nowhere.xml", "no such file"), (plane, "cannot run task 'fork': it has no body 'puck'")]
    for scene, message in cases:
        out = tmp_path / f"run_{scene.stem}"
        assert _record_main(["--task", TASK, "--episodes", "1", "--out", str(out), "--scene", str(scene)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("capsviz record: ") and str(scene) in err and message in err, err
        assert err.count("\n") == 1, err
        assert not out.exists()


def _blueprint_rows(path: Path) -> list[str]:
    """The embedded blueprint's chunks as text, less row ids and log times (they differ from stream to stream)."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    (store,) = reader.blueprints()
    rows = []
    for chunk in reader.stream(store=store):
        batch = chunk.to_record_batch()
        columns = sorted((name, batch.column(name).to_pylist()) for name in batch.schema.names
                         if "RowId" not in name and not name.startswith("log_"))  # fmt: skip
        rows.append(f"{chunk.entity_path} {columns}")
    return sorted(rows)


@pytest.mark.parametrize("cameras", [False, True])
def test_every_recording_embeds_the_blueprint_rerun_itself_would(tmp_path: Path, cameras: bool) -> None:
    import rerun as rr

    from capsviz.sinks import APPLICATION_ID, DefaultBlueprint, build_blueprint

    blueprint = DefaultBlueprint(build_blueprint(cameras=cameras), APPLICATION_ID)
    for name in ("a", "b"):  # the second recording replays the same arrays again
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=name)
        blueprint.save(rec, tmp_path / f"{name}.rrd")
        rec.log("/x", rr.Points3D([[0.0, 0.0, 0.0]]))
        rec.disconnect()
    ref = rr.RecordingStream(APPLICATION_ID, recording_id="ref")
    ref.save(tmp_path / "ref.rrd", default_blueprint=blueprint.blueprint)
    ref.log("/x", rr.Points3D([[0.0, 0.0, 0.0]]))
    ref.disconnect()

    expected = _blueprint_rows(tmp_path / "ref.rrd")
    assert len(expected) > 20
    assert _blueprint_rows(tmp_path / "a.rrd") == expected
    assert _blueprint_rows(tmp_path / "b.rrd") == expected
