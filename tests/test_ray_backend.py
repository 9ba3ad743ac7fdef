"""``--backend ray``: the same episodes as the local backend, and no episode lost, duplicated or half-listed
when a worker or the driver dies, when the driver is interrupted, or when two drivers share a run directory.

One local Ray instance serves the whole module (``ray_address``; it takes 10-20 s to start here):
two CPUs, a small object store, no dashboard, token authentication off. The drivers under fault run as
real subprocesses (``python -m capsviz record|eval --backend ray --address ...``) joined to it; faults are
injected when a condition on disk holds (a row written, a ``.partial`` open), never after a fixed time,
beside a busy loop on every core under ``make soak`` (``loaded``, ``CAPSVIZ_FAULT_LOAD=1``, as in ``tests/test_faults.py``);
``CAPSVIZ_RAY_FAULT_TRIALS=N`` repeats each fault N times, and each checked run prints one
``ray-fault-trial`` line (episodes, lost, duplicated, partial taken for complete; ``pytest -s``).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from helpers import cpu_load

pytest.importorskip("ray")

from capsviz.apps.distributed import PROBE_SECONDS  # noqa: E402
from capsviz.apps.episode_store import MANIFEST, complete_rows, episode_keys  # noqa: E402
from capsviz.cli import main  # noqa: E402
from capsviz.trace.rrd import has_footer, read_episode  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1200)]  # Ray clusters, fault injection under CPU load: `make test` only

CAPSVIZ = [sys.executable, "-m", "capsviz"]
RERUN = str(Path(sys.executable).parent / "rerun")
EPISODES = 6
RUN = ["record", "--task", "fork", "--method", "caps", "--gamma", "1.2", "--episodes", str(EPISODES), "--no-lookahead"]
"""A gated run whose gate fires on some chunks and not others (System 2 decisions are compared too)."""
COMPARED = ("seed", "success", "steps", "chunks", "gated_chunks", "proposals", "accepted", "changed_chunks", "end_reason", "end_step")
TRIALS = int(os.environ.get("CAPSVIZ_RAY_FAULT_TRIALS", "1"))
"""Trials per fault (the fault tests are parametrised by trial; each injects its fault on a condition on disk)."""
DEADLINE = 900.0
"""Seconds a condition is waited for (a loaded 2-core machine starts a worker in 20-60 s)."""


@pytest.fixture(scope="module")
def ray_address(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """The address of the module's local Ray instance (this process is its first driver; shut down after the
    module, so that its servers do not share the cores with the rest of the suite)."""
    import ray

    os.environ.setdefault("RAY_AUTH_MODE", "disabled")
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=100 * 1024 * 1024, log_to_driver=False,
             _temp_dir=str(tmp_path_factory.mktemp("ray")))  # fmt: skip
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()


RAY_WORKER_NICENESS = 15
"""Ray starts its workers at this niceness (its ``worker_niceness``): busy loops at nice 0 would leave them
almost no CPU on a 2-core machine and a fault trial would crawl, not compete."""


@pytest.fixture
def loaded() -> Iterator[None]:
    """A busy loop on every core while a fault test runs (as ``tests/test_faults.py`` runs its trials): the
    faults land while workers and driver compete for the cores."""
    with cpu_load(nice=RAY_WORKER_NICENESS):
        yield


def _wait(condition: Callable[[], bool], what: str, proc: subprocess.Popen | None = None) -> None:
    deadline = time.monotonic() + DEADLINE
    while not condition():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the driver ended (exit {proc.returncode}) before {what}")
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.2)


def _driver(out: Path, address: str, log: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([*CAPSVIZ, *RUN, "--out", str(out), "--backend", "ray", "--address", address, "--workers", "2",
                             "--quiet", *extra], stdout=log.open("w"), stderr=subprocess.STDOUT,
                            env=os.environ | {"PYTHONUNBUFFERED": "1"})  # fmt: skip


def _rows_on_disk(out: Path) -> int:
    return len(list(out.glob("episode_*.row.json")))


def _partials(out: Path) -> list[Path]:
    return sorted(out.glob("episode_*.rrd.*.partial"))


def _final_bar(stderr: str) -> dict[str, int]:
    """The last state of the run's progress bar in ``stderr``: done, total, success, failed (tqdm redraws it
    after carriage returns; the other lines and the bar's width do not matter)."""
    states = [seg for seg in re.split(r"[\r\n]", stderr) if re.search(r"\d+/\d+ \[", seg) and "success=" in seg]
    assert states, f"no progress bar in:\n{stderr[-2000:]}"
    last = states[-1]
    done, total = map(int, re.search(r"(\d+)/(\d+) \[", last).groups())
    return {"done": done, "total": total, **{k: int(re.search(rf"\b{k}=(\d+)", last).group(1)) for k in ("success", "failed")}}


def _trial_line(**figures: object) -> None:
    """One ``ray-fault-trial`` line per checked run (``pytest -s`` shows them; docs/distributed.md tabulates them)."""
    test = os.environ.get("PYTEST_CURRENT_TEST", "?").split(" ")[0].split("::")[-1]
    print("ray-fault-trial", test, " ".join(f"{k}={v}" for k, v in figures.items()), flush=True)


def _check_complete_run(out: Path, reference: dict[int, dict]) -> dict:
    """The run in ``out`` is complete: every seed once, in seed order, each file verified, the decisions the
    local backend made; returns the table."""
    table = json.loads((out / "results.json").read_text())
    rows = table["per_episode"]
    seeds = [r["seed"] for r in rows]
    unverified = [r for r in rows if r["file"].endswith(".partial") or not has_footer(out / r["file"])
                  or (out / r["file"]).stat().st_size != r["file_bytes"]]  # fmt: skip
    _trial_line(episodes=len(set(seeds)), lost=len(set(range(EPISODES)) - set(seeds)), duplicated=len(seeds) - len(set(seeds)),
                partial_as_complete=len(unverified), restarts=table["info"].get("worker_restarts"))  # fmt: skip
    assert seeds == list(range(EPISODES)), "each seed exactly once, in seed order"
    for row in rows:
        assert not row["file"].endswith(".partial")
        assert has_footer(out / row["file"]) and (out / row["file"]).stat().st_size == row["file_bytes"]
        assert {k: row[k] for k in COMPARED} == {k: reference[row["seed"]][k] for k in COMPARED}
    verify = subprocess.run([RERUN, "rrd", "verify", *(str(out / r["file"]) for r in rows)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr
    manifest = json.loads((out / MANIFEST).read_text())
    assert len(complete_rows(out, episode_keys(manifest))) == EPISODES
    return table


@pytest.fixture(scope="module")
def local_run(tmp_path_factory: pytest.TempPathFactory) -> dict[int, dict]:
    """The local backend's rows of the same seeds, by seed."""
    out = tmp_path_factory.mktemp("local") / "run"
    assert main([*RUN, "--out", str(out), "--recorder", "loop", "--quiet"]) == 0
    return {r["seed"]: r | {"path": str(out / r["file"])} for r in json.loads((out / "results.json").read_text())["per_episode"]}


def test_ray_recording_gives_the_local_backends_episodes_and_deterministic_ids(ray_address: str, local_run: dict, tmp_path: Path) -> None:
    out = tmp_path / "ray"
    assert main([*RUN, "--out", str(out), "--backend", "ray", "--address", ray_address, "--workers", "2", "--quiet"]) == 0
    table = _check_complete_run(out, local_run)
    assert not _partials(out)
    # every decision: the executed and greedy tokens of every chunk and the gate; the gate's value to float32
    # rounding (the workers batch up to 8 episodes, the local recorder runs one: the matmuls round differently)
    for row in table["per_episode"]:
        ray, local = read_episode(out / row["file"]), read_episode(local_run[row["seed"]]["path"])
        assert len(ray.chunks) == len(local.chunks) and len(ray.steps) == len(local.steps)
        for a, b in zip(ray.chunks, local.chunks):
            assert np.array_equal(a.tokens, b.tokens) and np.array_equal(a.greedy_tokens, b.greedy_tokens)
            assert a.gate_fired == b.gate_fired and a.gate_value == pytest.approx(b.gate_value, rel=1e-5)
        assert ray.started.decided_with is not None and ray.started.decided_with.batch > 1
    # replayed locally, as a user would (a fresh process): the batch it was decided in is said in one line, and the
    # decisions are decided again with their tokens bit for bit
    replay = subprocess.run([*CAPSVIZ, "replay", str(out / table["per_episode"][0]["file"]), "--verify"], capture_output=True, text=True,
                            timeout=900)  # fmt: skip
    assert replay.returncode == 0, replay.stdout + replay.stderr
    assert "reproduced" in replay.stdout and "floats within" in replay.stdout, replay.stdout
    assert "batches of up to" in replay.stderr and len(replay.stderr.strip().splitlines()) == 1, replay.stderr
    ids = [r["recording_id"] for r in table["per_episode"]]
    assert len(set(ids)) == EPISODES
    # the same command in another directory gives the same run id, files and recording ids
    again = tmp_path / "again"
    assert main([*RUN, "--out", str(again), "--backend", "ray", "--address", ray_address, "--workers", "1", "--quiet"]) == 0
    rows = json.loads((again / "results.json").read_text())["per_episode"]
    assert [r["recording_id"] for r in rows] == ids and [r["file"] for r in rows] == [r["file"] for r in table["per_episode"]]
    # and running it again where it is complete runs nothing and changes no file
    before = {p.name: p.stat().st_mtime_ns for p in again.glob("episode_*.rrd")}
    assert main([*RUN, "--out", str(again), "--backend", "ray", "--address", ray_address, "--quiet"]) == 0
    assert {p.name: p.stat().st_mtime_ns for p in again.glob("episode_*.rrd")} == before


def test_ray_eval_gives_the_local_backends_results(ray_address: str) -> None:
    from capsviz.apps.distributed import Backend, evaluate_configs_distributed
    from capsviz.apps.evaluate import evaluate
    from capsviz.policy.checkpoints import load_policy

    policy = load_policy("fork", task="fork")
    args = {"task": "fork", "policy": None, "scene": None}
    local = evaluate("fork", policy, ("greedy", "caps"), 8, gamma=1.2, progress=False)
    distributed = evaluate("fork", policy, ("greedy", "caps"), 8, gamma=1.2, progress=False,
                           run_configs=evaluate_configs_distributed(Backend(address=ray_address, workers=2), args))  # fmt: skip
    for name in ("greedy", "caps"):
        assert [(e.seed, e.success, e.steps, e.gated_chunks, e.accepted) for e in distributed[2][name]] == \
               [(e.seed, e.success, e.steps, e.gated_chunks, e.accepted) for e in local[2][name]]  # fmt: skip
    assert [(r.method, r.successes, r.trigger_rate, r.first_chunk_trigger_rate) for r in distributed[0]] == \
           [(r.method, r.successes, r.trigger_rate, r.first_chunk_trigger_rate) for r in local[0]]  # fmt: skip


def _worker_pids(session_dir_hint: str) -> list[int]:
    """Processes of this session's Ray instance that run a capsviz worker (their raylet names the session)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            if not (entry / "cmdline").read_bytes().startswith(b"ray::EpisodeWorker"):
                continue
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            if session_dir_hint.encode() in Path(f"/proc/{ppid}/cmdline").read_bytes():
                pids.append(int(entry.name))
        except (OSError, ValueError, IndexError):
            continue
    return pids


def _session_hint() -> str:
    """The session directory of this test session's Ray instance (its raylet's command line names it)."""
    import ray

    return ray._private.worker.global_worker.node.get_session_dir_path()


@pytest.mark.parametrize("trial", range(TRIALS))
def test_a_killed_worker_is_replaced_and_its_unfinished_episodes_are_run_again(ray_address: str, loaded: None, local_run: dict, tmp_path: Path, trial: int) -> None:
    out, log = tmp_path / "run", tmp_path / "driver.log"
    driver = _driver(out, ray_address, log)
    hint = _session_hint()
    _wait(lambda: _rows_on_disk(out) >= 1 and bool(_partials(out)) and bool(_worker_pids(hint)), "a row and an open episode", driver)
    victim = _worker_pids(hint)[0]
    os.kill(victim, signal.SIGKILL)
    assert driver.wait(timeout=DEADLINE) == 0, log.read_text()
    table = _check_complete_run(out, local_run)
    assert table["info"]["worker_restarts"] >= 1


@pytest.mark.parametrize("trial", range(TRIALS))
def test_a_killed_driver_resumes_skipping_every_complete_episode(ray_address: str, loaded: None, local_run: dict, tmp_path: Path, trial: int) -> None:
    out, log = tmp_path / "run", tmp_path / "driver.log"
    driver = _driver(out, ray_address, log)
    _wait(lambda: _rows_on_disk(out) >= 2, "two complete episodes", driver)
    driver.kill()
    driver.wait()
    manifest = json.loads((out / MANIFEST).read_text())
    complete = complete_rows(out, episode_keys(manifest))
    assert complete, "the episodes complete at the kill"
    kept = {i: (out / r["file"]).stat().st_ino for i, r in complete.items()}
    resumed = subprocess.run([*CAPSVIZ, *RUN, "--out", str(out), "--backend", "ray", "--address", ray_address],
                             capture_output=True, text=True, timeout=DEADLINE, env=os.environ | {"COLUMNS": "100"})  # fmt: skip
    assert resumed.returncode == 0, resumed.stderr
    skipped = int(re.search(r"\((\d+) already complete, skipped\)", resumed.stdout).group(1))
    assert skipped >= len(complete)
    table = _check_complete_run(out, local_run)
    # the one progress bar ends at the whole run's counts, the skipped episodes included
    successes = sum(bool(r["success"]) for r in table["per_episode"])
    assert _final_bar(resumed.stderr) == {"done": EPISODES, "total": EPISODES, "success": successes, "failed": EPISODES - successes}
    for i, inode in kept.items():  # the episodes complete at the kill were skipped, not written again
        assert (out / complete[i]["file"]).stat().st_ino == inode


@pytest.mark.parametrize("trial", range(TRIALS))
def test_sigint_stops_the_workers_leaving_complete_files_and_partials_that_resume_redoes(ray_address: str, loaded: None, local_run: dict,
                                                                                         tmp_path: Path, trial: int) -> None:  # fmt: skip
    out, log = tmp_path / "run", tmp_path / "driver.log"
    driver = _driver(out, ray_address, log)
    _wait(lambda: _rows_on_disk(out) >= 1 and bool(_partials(out)), "a row and an open episode", driver)
    driver.send_signal(signal.SIGINT)
    assert driver.wait(timeout=DEADLINE) == 128 + signal.SIGINT, log.read_text()
    table = json.loads((out / "results.json").read_text())
    assert table["info"]["interrupted"] == "SIGINT"
    listed = table["per_episode"]
    assert 1 <= len(listed) < EPISODES
    for row in listed:
        assert has_footer(out / row["file"])
    for path in out.iterdir():  # every file is complete, a row, a partial, or the run's own
        assert path.suffix in (".rrd", ".json", ".partial", ".parquet", ".lock"), path
    assert main([*RUN, "--out", str(out), "--backend", "ray", "--address", ray_address, "--resume", "--quiet"]) == 0
    _check_complete_run(out, local_run)


EVAL = ["eval", "--task", "fork", "--methods", "greedy", "caps", "--episodes", "4", "--gamma", "1.2"]
TIMING = ("seconds_per_episode", "seconds_per_step", "decision_ms_per_chunk", "eval_ep_s", "wall_seconds")
"""The columns of an evaluation that are times (never equal from run to run)."""


def _untimed(value: object) -> object:
    if isinstance(value, dict):
        return {k: _untimed(v) for k, v in value.items() if k not in TIMING}
    if isinstance(value, list):
        return [_untimed(v) for v in value]
    return value


@pytest.fixture(scope="module")
def local_eval(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The local backend's ``eval --json`` document of ``EVAL``."""
    out = tmp_path_factory.mktemp("local-eval") / "eval.json"
    assert main([*EVAL, "--json", str(out)]) == 0
    return json.loads(out.read_text())


def _eval_rows(out: Path) -> list[Path]:
    return sorted(out.glob("eval_rows/*/*.*.json"))


def test_a_terminated_eval_driver_exits_with_the_signal_and_says_how_to_resume(ray_address: str, tmp_path: Path) -> None:
    out, log = tmp_path / "eval", tmp_path / "driver.log"
    command = [*CAPSVIZ, *EVAL[:-4], "--episodes", "40", "--gamma", "1.2", "--output-dir", str(out), "--backend", "ray",
               "--address", ray_address, "--workers", "2"]  # fmt: skip
    driver = subprocess.Popen(command, stdout=log.open("w"), stderr=subprocess.STDOUT, env=os.environ | {"PYTHONUNBUFFERED": "1"})
    _wait(lambda: len(_eval_rows(out)) >= 1, "an evaluated episode", driver)
    driver.send_signal(signal.SIGTERM)
    assert driver.wait(timeout=DEADLINE) == 128 + signal.SIGTERM, "as record exits on SIGTERM"
    said = [line for line in log.read_text().splitlines() if line.startswith("capsviz")]
    assert said and "interrupted by SIGTERM" in said[-1] and "the same command continues" in said[-1], log.read_text()[-2000:]
    assert "Traceback" not in log.read_text()
    kept = len(_eval_rows(out))
    assert f"after {kept} of 80 episode(s)" in said[-1], "it counts the rows it kept"
    assert not (out / "eval_info.json").exists(), "no results of an unfinished evaluation"


@pytest.mark.parametrize("trial", range(TRIALS))
def test_a_killed_eval_driver_resumes_skipping_every_complete_episode(ray_address: str, loaded: None, local_eval: dict, tmp_path: Path, trial: int) -> None:
    out, log = tmp_path / "eval", tmp_path / "driver.log"
    command = [*CAPSVIZ, *EVAL, "--output-dir", str(out), "--backend", "ray", "--address", ray_address, "--workers", "2"]
    total = len(local_eval["per_episode"])
    driver = subprocess.Popen(command, stdout=log.open("w"), stderr=subprocess.STDOUT, env=os.environ | {"PYTHONUNBUFFERED": "1"})
    _wait(lambda: len(_eval_rows(out)) >= 2, "two evaluated episodes", driver)
    driver.kill()
    driver.wait()
    kept = {p.name: p.stat().st_ino for p in _eval_rows(out)}
    assert 2 <= len(kept) < total, "the kill left episodes to run"
    assert not (out / "eval_info.json").exists()
    resumed = subprocess.run(command, capture_output=True, text=True, timeout=DEADLINE, env=os.environ | {"COLUMNS": "100"})
    assert resumed.returncode == 0, resumed.stderr
    skipped = int(re.search(rf"(\d+) of {total} episode\(s\) already complete, skipped", resumed.stderr).group(1))
    assert skipped == len(kept), "the driver writes the rows: every row on disk at the kill is skipped, no other"
    assert {p.name: p.stat().st_ino for p in _eval_rows(out) if p.name in kept} == kept, "and not written again"
    assert len(_eval_rows(out)) == total
    doc = json.loads((out / "eval_info.json").read_text())
    pairs = [(r["method"], r["seed"]) for r in doc["per_episode"]]
    expected = {(r["method"], r["seed"]) for r in local_eval["per_episode"]}
    clean = {(r["method"], r["seed"]): _untimed(r) for r in local_eval["per_episode"]}
    _trial_line(episodes=len(set(pairs)), lost=len(expected - set(pairs)), duplicated=len(pairs) - len(set(pairs)),
                partial_as_complete=sum(_untimed(r) != clean.get((r["method"], r["seed"])) for r in doc["per_episode"]),
                skipped=skipped)  # fmt: skip
    assert len(set(pairs)) == len(pairs) == total, "each (method, seed) exactly once"
    assert _untimed(doc) == _untimed(local_eval), "the results of a clean (local) run"
    successes = sum(bool(r["success"]) for r in doc["per_episode"])
    assert _final_bar(resumed.stderr) == {"done": total, "total": total, "success": successes, "failed": total - successes}
    # a complete evaluation run again runs nothing and gives the same results
    again = subprocess.run([*command, "--resume"], capture_output=True, text=True, timeout=DEADLINE)
    assert again.returncode == 0 and f"{total} of {total} episode(s) already complete" in again.stderr, again.stderr
    assert _untimed(json.loads((out / "eval_info.json").read_text())) == _untimed(local_eval)


def test_a_second_driver_on_the_same_run_directory_is_refused(ray_address: str, loaded: None, local_run: dict, tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    out, log = tmp_path / "run", tmp_path / "driver.log"
    first = _driver(out, ray_address, log)
    _wait(lambda: (out / MANIFEST).exists(), "the first driver's manifest", first)
    for extra in ((), ("--resume",), ("--overwrite",)):
        assert main([*RUN, "--out", str(out), "--backend", "ray", "--address", ray_address, "--quiet", *extra]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "in use by another capsviz process" in err[0], err
    assert first.wait(timeout=DEADLINE) == 0, log.read_text()
    _check_complete_run(out, local_run)


@pytest.mark.parametrize("extra, message", [
    (("--workers", "0"), "--workers must be in"),
    (("--gpus-per-worker", "nan"), "--gpus-per-worker must be"),
    (("--address", "auto", "--backend", "local"), "--address needs --backend ray"),
    (("--resume", "--backend", "local"), "holds no run to resume"),  # a local run resumes too; there is none in --out
    (("--resume",), "holds no run to resume"),
    (("--device", "cuda", "--gpus-per-worker", "0"), "--gpus-per-worker 0"),
    (("--address", "127.0.0.1:1"), "no Ray head node answers there"),
    (("--address", "bogus"), "is not 'auto' or HOST:PORT"),
    (("--recorder", "loop"), "--recorder is for --backend local"),
])  # fmt: skip
def test_bad_backend_options_get_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: tuple[str, ...],
                                                     message: str) -> None:  # fmt: skip
    argv = [*RUN, "--out", str(tmp_path / "run"), "--backend", "ray", *extra]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not (tmp_path / "run").exists()


@pytest.fixture
def not_ray() -> Iterator[str]:
    """``HOST:PORT`` of a listener that accepts connections and never answers (a port where no Ray head
    node runs but something else listens, or a head node that hangs): Ray itself retries there for minutes,
    logging each attempt from C++ on stderr."""
    server = socket.create_server(("127.0.0.1", 0))
    held: list[socket.socket] = []

    def accept() -> None:
        with contextlib.suppress(OSError):
            while True:
                held.append(server.accept()[0])

    threading.Thread(target=accept, daemon=True).start()
    yield f"127.0.0.1:{server.getsockname()[1]}"
    server.close()
    for conn in held:
        conn.close()


@pytest.mark.parametrize("command", [
    [*RUN, "--workers", "1"],
    ["eval", "--task", "fork", "--methods", "greedy", "--episodes", "2", "--gamma", "1.2"],
])  # fmt: skip
def test_an_address_where_no_ray_cluster_answers_gets_one_line_quickly_and_writes_nothing(not_ray: str, tmp_path: Path,
                                                                                           command: list[str]) -> None:  # fmt: skip
    out = tmp_path / "out"
    where = ["--out", str(out)] if command[0] == "record" else ["--output-dir", str(out), "--json", str(tmp_path / "eval.json")]
    began = time.monotonic()
    done = subprocess.run([*CAPSVIZ, *command, *where, "--backend", "ray", "--address", not_ray], capture_output=True, text=True,
                          timeout=DEADLINE)  # fmt: skip
    seconds = time.monotonic() - began
    err = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(err) == 1, done.stderr  # no line of Ray's own
    assert f"--address {not_ray}: no Ray cluster to join there" in err[0] and "ray start --head" in err[0], err
    assert not out.exists() and not (tmp_path / "eval.json").exists()
    assert seconds < PROBE_SECONDS, f"{seconds:.1f} s"  # Ray alone retries for minutes


@pytest.mark.parametrize("extra, message", [
    (("--backend", "ray", "--resume"), "--resume needs --output-dir"),
    (("--resume", "--output-dir", "{out}"), "--resume needs --backend ray"),
    (("--backend", "ray", "--resume", "--output-dir", "{out}"), "holds no rows of this evaluation to resume"),
])  # fmt: skip
def test_bad_eval_resume_options_get_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: tuple[str, ...],
                                                        message: str) -> None:  # fmt: skip
    out = tmp_path / "eval"
    assert main([*EVAL, *(a.replace("{out}", str(out)) for a in extra)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not out.exists()


def test_a_ray_run_refuses_a_local_run_directory_and_leaves_it_unchanged(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "local"
    out.mkdir()
    (out / "episode_0000.rrd").write_bytes(b"earlier")
    (out / "results.json").write_text("{}")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert main([*RUN, "--out", str(out), "--backend", "ray", "--quiet"]) == 2
    assert "is not empty; pass --overwrite" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_an_eval_row_counts_only_when_whole_and_of_its_own_run_method_and_seed(tmp_path: Path) -> None:
    from capsviz.apps.eval_store import EvalRow, EvalStore
    from capsviz.envs.endings import EndCode, EndReason
    from capsviz.runtime.events import EpisodeEnded

    store = EvalStore(tmp_path, {"task": "fork", "episodes": 2})
    store.open()
    end = EpisodeEnded(episode=1, seed=7, success=False, steps=40, chunks=5, gated_chunks=2, proposals=20, accepted=3, changed_chunks=1,
                       decision_ms=12.5, wall_seconds=0.4, reason=EndReason(EndCode.TIMEOUT, "ran out of steps", 39))  # fmt: skip
    store.write("caps", EvalRow(end, True, 0.25))
    assert store.read("caps", 1, 7) == EvalRow(end, True, 0.25)
    assert store.read("caps", 1, 8) is None and store.read("greedy", 1, 7) is None  # another seed, another method
    assert EvalStore(tmp_path, {"task": "fork", "episodes": 3}).read("caps", 1, 7) is None  # another run
    text = store.path("caps", 1).read_text()
    store.path("caps", 1).write_text(text[: len(text) // 2])  # a half-written row (never left by write_atomic)
    assert store.read("caps", 1, 7) is None
    assert not list(store.root.glob("*.partial"))
    store.close()
