"""``capsviz inspect`` and ``capsviz.trace.rrd``: recordings made by ``capsviz record`` read back into the
same trace events the loop emitted; the summary counts what ``results.json`` counts; drift events sit
where a deliberately failing episode stalls and backs away; bad input exits 2 with one clear line; a file
cut short is recovered with a warning; two methods on one seed are compared at their first divergence."""

from __future__ import annotations

import dataclasses
import json
import signal
import socket
import subprocess
import sys
import time
import types
import urllib.request
import uuid
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import free_port
from test_record import CAPSVIZ, TASK, make_policy

from capsviz.caps import preset
from capsviz.inspect import compare, drift, find_drift_events, summarize, summarize_run
from capsviz.runtime.events import ChunkDecided, EpisodeStarted, StepTaken
from capsviz.trace import EpisodeTrace
from capsviz.trace.rrd import RecordingError, read_episode, read_run

N_MCMC = 3
FREEZE_FROM_CHUNK = 4
"""The scripted episode backs away during chunks 2-3 (steps 8-15), then holds still from chunk 4 (step 16)."""


# -- recordings shared by the module ------------------------------------------------------------------------


class ScriptedPolicy:
    """The shipped policy, except that chunks in ``script`` (chunk range -> fixed action) execute that
    action: a deliberately failing episode whose drift is known in advance. Forced chunks are also the
    greedy chunk, so they read as System 1's own choice."""

    def __init__(self, policy, script: dict[tuple[int, int], list[float]], seeds: range = range(4)) -> None:
        from capsviz.runtime import chunk_seed

        self.policy, self.script = policy, script
        self.action_tokenizer = policy.action_tokenizer
        self.chunk_of_seed = {chunk_seed(s, k): k for s in seeds for k in range(200)}

    def decide(self, batch, config, seeds):
        decision = self.policy.decide(batch, config, seeds=seeds)
        tokens = decision.tokens.clone()
        tok = self.action_tokenizer
        for j, seed in enumerate(seeds.tolist()):
            k = self.chunk_of_seed[seed]
            for (first, stop), action in self.script.items():
                if first <= k < stop:
                    actions = torch.tensor(action, dtype=torch.float32).repeat(tok.actions_per_chunk, 1)[None]
                    tokens[j] = tok.encode(actions).reshape(-1)
        return dataclasses.replace(decision, tokens=tokens, greedy_tokens=tokens.clone())


def record_run(out: Path, method: str, seeds: list[int], policy=None, **overrides) -> Path:
    from capsviz.apps.record import record
    from capsviz.sinks.run_dir import prepare_run_dir

    config = preset(method, **overrides)
    _, signum = record(TASK, policy or make_policy(), config, seeds, prepare_run_dir(out, False), method=method,
                       policy_name="test", progress=False, recorder="loop")  # fmt: skip
    assert signum is None
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """``caps``: two caps_always episodes (seeds 0, 1); ``greedy``: seed 0 greedy; ``failing``: the scripted
    episode (seed 0), 80 steps, truncated."""
    root = tmp_path_factory.mktemp("inspect")
    return {
        "caps": record_run(root / "caps", "caps_always", [0, 1], n_mcmc=N_MCMC),
        "greedy": record_run(root / "greedy", "greedy", [0]),
        "failing": record_run(root / "failing", "greedy", [0], ScriptedPolicy(make_policy(), {
            (2, FREEZE_FROM_CHUNK): [0.0, -0.5],  # back away from the barrier's exits (1 cm per step)
            (FREEZE_FROM_CHUNK, 1000): [0.0, 0.0],  # then hold still until the episode is truncated
        })),
    }  # fmt: skip


def inspect_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*CAPSVIZ, "inspect", *args], check=False, capture_output=True, text=True, timeout=120)


def results(run: Path) -> dict:
    return json.loads((run / "results.json").read_text())


# -- the summary --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_summary_counts_equal_the_results_table(runs: dict[str, Path], tmp_path: Path) -> None:
    table = results(runs["caps"])
    run = summarize_run(read_run(runs["caps"]))
    assert [Path(e.source).name for e in run.episodes] == [r["file"] for r in table["per_episode"]]
    for episode, row in zip(run.episodes, table["per_episode"], strict=True):
        for key in ("seed", "success", "steps", "chunks", "gated_chunks", "proposals", "accepted", "changed_chunks",
                    "trigger_rate", "acceptance"):  # fmt: skip
            assert getattr(episode, key) == pytest.approx(row[key]), key
        assert episode.mode_switches == 0  # caps_always: System 2 on every chunk
        assert not episode.warnings
    agg = table["aggregated"]
    assert 100 * run.success_rate == pytest.approx(agg["pc_success"])
    assert run.trigger_rate == pytest.approx(agg["trigger_rate"]) == 1.0
    assert run.acceptance == pytest.approx(agg["acceptance"])

    # The same numbers through the command line's --json report.
    report = tmp_path / "report.json"
    done = inspect_cli(str(runs["caps"]), "--json", str(report))
    assert done.returncode == 0, done.stderr
    doc = json.loads(report.read_text())
    assert doc["aggregated"]["n_episodes"] == 2 and doc["aggregated"]["trigger_rate"] == 1.0
    assert [e["steps"] for e in doc["episodes"]] == [r["steps"] for r in table["per_episode"]]
    assert sorted(doc["worst_first"]) == [0, 1]


def test_mode_switches_count_changes_between_system_1_and_2() -> None:
    trace = synthetic_trace(advance=np.zeros(8), fired=[False, True, True, False, True, False, False, True])
    assert summarize(trace).mode_switches == 5


# -- drift events -------------------------------------------------------------------------------------------


def synthetic_trace(advance: np.ndarray, fired: list[bool] | None = None, entropy: list[float] | None = None) -> EpisodeTrace:
    """One subgoal, ``subgoal_distance = 1 - advance[i]`` (m), a 4-step chunk every 4 steps with the given
    gate decisions and mean entropies (nats)."""
    t = len(advance)
    n_chunks = (t + 3) // 4 if fired is None else len(fired)
    fired = fired or [False] * n_chunks
    entropy = entropy or [0.2] * n_chunks
    start = EpisodeStarted(
        episode=0, seed=0, task="fork", instruction="", method="caps", config={"gate": "mean_entropy", "n_mcmc": 2}, policy="", scene="", control_dt=0.05, body_names=("world", "puck")
    )
    trace = EpisodeTrace(start, source="synthetic")
    z3, z2 = np.zeros(3), np.zeros((2, 3))
    for k in range(n_chunks):
        tokens = np.full(8, 16)
        executed = tokens + (1 if fired[k] else 0)  # System 2 changed every chunk it ran on
        n = 2 if fired[k] else 0
        scores = dict.fromkeys(("logp_new", "logp_old", "logq_fwd", "logq_rev", "accept_prob"), np.zeros(n))
        trace.add(ChunkDecided(episode=0, step=4 * k, chunk=k, tokens=executed, greedy_tokens=tokens,
                               actions=np.zeros((4, 2), np.float32), greedy_actions=np.zeros((4, 2), np.float32),
                               entropy=np.full(8, entropy[k]), gate_value=entropy[k], gate_fired=fired[k], gamma=1.0,
                               proposals=np.zeros((n, 8), np.int64), proposal_actions=np.zeros((n, 4, 2), np.float32),
                               cut=np.zeros(n, np.int64), **scores, accepted=np.ones(n, bool), system1_ms=1.0, system2_ms=1.0))  # fmt: skip
    for i in range(t):
        distance = 1.0 - advance[i]
        trace.add(StepTaken(episode=0, step=i, sim_time=0.05 * (i + 1), action=np.zeros(2, np.float32), state=np.zeros(5, np.float32), ee_pos=z3, body_pos=z2, body_quat=z2,
                            subgoal="reach", subgoal_index=0, subgoal_distance=float(distance), progress=float(0.5 * (1 - min(distance, 1.0)))))  # fmt: skip
    return trace


def test_a_hand_made_stall_and_regress_are_found_at_their_steps() -> None:
    # 2 cm per step to step 19, then still for 30 steps (19-49), then 1 cm back per step for 10 steps
    # (50-59, 10 cm > REGRESS_DISTANCE_M), then forward again.
    advance = np.concatenate([0.02 * np.arange(20), np.full(30, 0.38), 0.38 - 0.01 * np.arange(1, 11),
                              0.28 + 0.02 * np.arange(1, 21)])  # fmt: skip
    fired = [False] * 20
    entropy = [0.2] * 20
    fired[4], entropy[4] = True, 2.0  # chunk 4 (steps 16-19): high entropy, System 2 ran and changed it
    events = find_drift_events(synthetic_trace(advance, fired, entropy))
    assert [(e.kind, e.step, e.end_step) for e in events] == [("stall", 19, 49), ("regress", 50, 59)]
    stall, regress = events
    assert stall.steps == 31 >= drift.STALL_WINDOW
    assert regress.setback_m == pytest.approx(0.10)
    assert 4 in stall.high_entropy_chunks and stall.system2_fired and stall.changed
    assert {n.chunk for n in stall.chunks_before} == {3, 4}  # chunks from steps 11-19 and the one executing step 19
    assert not regress.system2_fired and regress.high_entropy_chunks == ()


def test_steady_progress_and_short_pauses_are_not_drift() -> None:
    # Step 19 reaches 0.38 m and the next STALL_WINDOW - 2 steps stay there: one step short of a stall.
    advance = np.concatenate([0.02 * np.arange(20), np.full(drift.STALL_WINDOW - 2, 0.38), 0.38 + 0.02 * np.arange(1, 20)])
    wobble = advance - 0.9 * drift.REGRESS_DISTANCE_M * (np.arange(len(advance)) == 30)  # one setback under the threshold
    assert find_drift_events(synthetic_trace(advance)) == []
    assert find_drift_events(synthetic_trace(wobble)) == []


@pytest.mark.slow
def test_the_drift_of_a_deliberately_failing_recorded_episode_is_found_where_it_is(runs: dict[str, Path]) -> None:
    (row,) = results(runs["failing"])["per_episode"]
    assert not row["success"] and row["steps"] == 80  # truncated: it never got past the barrier
    trace = read_episode(runs["failing"] / row["file"])
    events = find_drift_events(trace)
    freeze = 4 * FREEZE_FROM_CHUNK
    assert [e.kind for e in events] == ["regress", "stall"]
    regress, stall = events
    assert regress.step == 8  # the first backward step (chunk 2)
    assert freeze - 1 <= regress.end_step <= freeze + 1  # the worst point: where it stopped backing away
    assert regress.setback_m > drift.REGRESS_DISTANCE_M
    assert regress.end_step < stall.step <= freeze + 2 and stall.end_step == 79  # still until the end
    assert [n.chunk for n in regress.chunks_before] == [0, 1, 2]
    assert not regress.system2_fired  # greedy: the gate never fires

    done = inspect_cli(str(runs["failing"]), "--summary")
    assert done.returncode == 0, done.stderr
    assert f"regress steps 8-{regress.end_step}" in done.stdout and f"stall steps {stall.step}-79" in done.stdout


# -- end reasons --------------------------------------------------------------------------------------------

GOLDEN_SCHEMA_2 = Path(__file__).parent / "artifacts" / "schema2_fork_greedy.rrd"
"""A fork greedy episode recorded by capsviz before end reasons existed (schema 2, no ``end_*`` outcome fields)."""


def event_lines(path: Path) -> list[tuple[int, str]]:
    """(step, text) of every ``/log/events`` row of a recording."""
    from capsviz.trace.rrd import open_recording

    out = []
    for chunk in open_recording(path).store.stream().filter(content="/log/events").to_chunks():
        batch = chunk.to_record_batch()
        for step, texts in zip(batch.column("step").to_pylist(), batch.column("TextLog:text").to_pylist(), strict=True):
            out += [(step, t) for t in texts or []]
    return out


@pytest.mark.slow
@pytest.mark.parametrize("run", ["greedy", "failing"])
def test_the_end_reason_round_trips_through_the_rrd_to_inspect_json(run: str, runs: dict[str, Path], tmp_path: Path) -> None:
    from capsviz.runtime import run_episodes

    (row,) = results(runs[run])["per_episode"]
    policy = make_policy() if run == "greedy" else ScriptedPolicy(make_policy(), {(2, FREEZE_FROM_CHUNK): [0.0, -0.5],
                                                                                   (FREEZE_FROM_CHUNK, 1000): [0.0, 0.0]})  # fmt: skip
    (live,) = run_episodes(TASK, policy, preset("greedy"), [0], method="greedy")  # no sinks: what eval sees
    reason = live.reason
    if run == "failing":  # backs away, then holds still: the step limit ends it
        assert reason.code == "timeout" and reason.step == 79
    else:
        assert reason.code in ("wall_contact", "success") and reason.step == row["steps"] - 1
    assert (row["end_reason"], row["end_step"], row["end_text"]) == (reason.code, reason.step, reason.text)

    report = tmp_path / "report.json"
    done = inspect_cli(str(runs[run]), "--json", str(report))
    assert done.returncode == 0, done.stderr
    (episode,) = json.loads(report.read_text())["episodes"]
    got = episode["end_reason"]
    assert (got["code"], got["step"], got["text"], got["subject"], got["ended_episode"]) == (reason.code.value, reason.step, reason.text, reason.subject, reason.ended_episode)
    assert got["position"] == (None if reason.position is None else pytest.approx(list(reason.position)))
    assert (reason.step, f"step {reason.step}: end reason {reason.code.value}: {reason.text}") in event_lines(runs[run] / row["file"])

    summary = inspect_cli(str(runs[run]), "--summary")
    assert f"{reason.code.value}@{reason.step}" in summary.stdout and f"ended: {reason.code.value}: {reason.text}" in summary.stdout


@pytest.mark.slow
def test_a_recording_made_before_end_reasons_still_reads_and_reports_unknown(tmp_path: Path) -> None:
    trace = read_episode(GOLDEN_SCHEMA_2)
    assert trace.ended is not None and trace.n_steps == trace.ended.steps > 0
    assert trace.ended.reason.code == "unknown" and trace.ended.reason.step == -1
    summary = summarize(trace)
    assert summary.end_reason.code == "unknown" and summary.to_dict()["end_reason"]["code"] == "unknown"
    done = inspect_cli(str(GOLDEN_SCHEMA_2), "--summary")
    assert done.returncode == 0, done.stderr
    assert "end reasons: unknown 1" in done.stdout


def test_a_failure_that_ends_the_episode_at_once_is_a_drift_event_at_its_step_naming_its_cause() -> None:
    from capsviz.inspect.summary import format_report
    from capsviz.runtime import run_episodes
    from capsviz.trace import TraceCollector

    collector = TraceCollector()
    policy = ScriptedPolicy(make_policy(), {(0, 1000): [1.0, 0.0]})  # straight right into the arena's wall
    (end,) = run_episodes(TASK, policy, preset("greedy"), [0], sinks=[collector], method="greedy")
    trace = collector.traces[0]
    assert end.reason.code == "wall_contact" and end.reason.subject == "wall_right"
    events = find_drift_events(trace)
    failures = [e for e in events if e.kind == "failure"]
    assert len(failures) == 1 and failures[0].step == failures[0].end_step == end.reason.step
    assert failures[0].cause == end.reason.text and not failures[0].system2_fired
    assert [n.chunk for n in failures[0].chunks_before] == [c.chunk for c in trace.chunks if c.step >= end.reason.step - 8]
    report = format_report(summarize_run([trace]))
    assert f"- failure at step {end.reason.step}" in report and end.reason.text in report and "1 failure, 0 pivotal)" in report


# -- bad and damaged input -----------------------------------------------------------------------------------


@pytest.mark.slow
def test_a_foreign_rrd_exits_2_with_one_clear_line(tmp_path: Path) -> None:
    import rerun as rr

    foreign = tmp_path / "other.rrd"
    rec = rr.RecordingStream("other_app", recording_id=str(uuid.uuid4()))
    rec.set_sinks(rr.FileSink(str(foreign)))
    rec.log("/points", rr.Points3D([[0.0, 0.0, 0.0]]))
    rec.disconnect()
    done = inspect_cli(str(foreign), "--summary")
    assert done.returncode == 2
    assert done.stderr.startswith("capsviz inspect: error: ") and done.stderr.strip().count("\n") == 0, done.stderr
    assert str(foreign) in done.stderr and "foreign Rerun recording" in done.stderr and "'other_app'" in done.stderr


def test_other_bad_input_exits_2_naming_the_file_and_the_problem(tmp_path: Path, capsys) -> None:
    import rerun as rr

    from capsviz.cli import main

    text = tmp_path / "notes.rrd"
    text.write_text("not a recording\n")
    future = tmp_path / "future.rrd"
    rec = rr.RecordingStream("capsviz", recording_id=str(uuid.uuid4()))
    rec.set_sinks(rr.FileSink(str(future)))
    rec.send_property("capsviz", rr.AnyValues(schema_version=99))
    rec.disconnect()
    empty = tmp_path / "empty_run"
    empty.mkdir()
    cases = [
        (tmp_path / "missing.rrd", "no such file"),
        (text, "not an .rrd file"),
        (future, "unsupported schema version 99 (this capsviz reads 2, 3)"),
        (empty, "no episode_*.rrd files"),
    ]
    for path, message in cases:
        assert main(["inspect", str(path), "--summary"]) == 2
        err = capsys.readouterr().err
        assert err.startswith("capsviz inspect: error: ") and err.strip().count("\n") == 0, err
        assert str(path) in err and message in err, err
        if path.is_file():
            with pytest.raises(RecordingError, match=message.split(" (")[0]):
                read_episode(path)


def test_a_truncated_rrd_is_recovered_with_a_warning(runs: dict[str, Path], tmp_path: Path, capsys) -> None:
    from capsviz.bench.inspect import write_synthetic_recording
    from capsviz.cli import main

    (row, _) = results(runs["caps"])["per_episode"]
    source = runs["caps"] / row["file"]
    data = source.read_bytes()
    cut = tmp_path / "episode_0000.rrd"
    cut.write_bytes(data[: 3 * len(data) // 4])  # the footer and the end of the manifest are gone
    trace = read_episode(cut)
    (warning,) = trace.warnings
    assert "no footer" in warning and "recovered up to its last flushed chunk" in warning
    assert f"{row['steps']} steps" in warning and trace.n_steps == row["steps"]

    assert main(["inspect", str(cut), "--summary"]) == 0
    captured = capsys.readouterr()
    assert "capsviz inspect: warning:" in captured.err and "recovered" in captured.out

    # A long episode cut mid-way keeps its flushed steps, contiguous from 0, and has no outcome.
    long = write_synthetic_recording(tmp_path / "long.rrd", task=TASK, steps=600, n_mcmc=2)
    data = long.read_bytes()
    (tmp_path / "long_cut.rrd").write_bytes(data[: int(0.6 * len(data))])
    partial = read_episode(tmp_path / "long_cut.rrd")
    assert 0 < partial.n_steps < 600 and partial.ended is None
    assert [s.step for s in partial.steps] == list(range(partial.n_steps))
    assert f"{partial.n_steps} steps" in partial.warnings[0]

    with pytest.raises(RecordingError, match="cut short"):
        (tmp_path / "stub.rrd").write_bytes(data[:100])
        read_episode(tmp_path / "stub.rrd")


# -- compare ------------------------------------------------------------------------------------------------


def test_compare_finds_the_first_divergence_of_greedy_and_caps_on_one_seed(runs: dict[str, Path], capsys) -> None:
    from capsviz.cli import main

    greedy = runs["greedy"] / "episode_0000.rrd"
    caps = runs["caps"] / "episode_0000.rrd"
    a, b = read_episode(greedy), read_episode(caps)
    d = compare(a, b)
    assert d.same_seed and d.reason == "action" and d.step is not None
    actions_a = np.stack([s.action for s in a.steps])
    actions_b = np.stack([s.action for s in b.steps])
    assert np.array_equal(actions_a[: d.step], actions_b[: d.step])  # identical up to it
    assert not np.array_equal(actions_a[d.step], actions_b[d.step])  # different at it
    assert d.first_token_chunk == a.chunk_at(d.step).chunk == b.chunk_at(d.step).chunk
    assert not d.decision_a.gate_fired and d.decision_b.gate_fired and d.decision_b.changed
    assert compare(a, a).step is None

    assert main(["inspect", str(greedy), str(caps), "--summary"]) == 0
    out = capsys.readouterr().out
    assert f"first divergence at step {d.step}" in out and f"caps_always seed 0: chunk {d.first_token_chunk}" in out


# -- round trip ---------------------------------------------------------------------------------------------


def assert_same_event(live, back, where: str) -> None:
    for f in dataclasses.fields(live):
        x, y = getattr(live, f.name), getattr(back, f.name)
        if f.name == "image":
            continue  # camera frames stay in the file
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            assert x is not None and y is not None, f"{where}: {f.name} missing"
            assert x.shape == y.shape and np.allclose(x, y, atol=1e-6), f"{where}: {f.name}"
        elif isinstance(x, float):
            assert x == pytest.approx(y), f"{where}: {f.name}"
        else:
            assert x == y, f"{where}: {f.name}"


def test_events_read_back_equal_the_events_collected_live(tmp_path: Path) -> None:
    import rerun as rr

    from capsviz.runtime import run_episodes
    from capsviz.sinks import APPLICATION_ID, RerunSink
    from capsviz.trace import TraceCollector

    def open_recording(e: EpisodeStarted) -> rr.RecordingStream:
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=str(uuid.uuid4()))
        rec.save(tmp_path / f"episode_{e.episode:04d}.rrd")
        return rec

    collector, sink = TraceCollector(), RerunSink(open_recording)
    run_episodes(TASK, make_policy(), preset("caps", n_mcmc=N_MCMC), [1], sinks=[collector, sink], method="caps",
                 batch_size=1, lookahead=True)  # fmt: skip
    sink.close()
    live = collector.traces[0]
    back = read_episode(tmp_path / "episode_0000.rrd")
    assert back.n_steps == live.n_steps > 0 and len(back.chunks) == len(live.chunks) > 0
    assert any(c.gate_fired for c in live.chunks) and any(len(c.ghost_paths) for c in live.chunks)  # proposals, ghosts
    assert_same_event(live.started, back.started, "started")
    for x, y in zip(live.steps, back.steps, strict=True):
        assert_same_event(x, y, f"step {x.step}")
    for x, y in zip(live.chunks, back.chunks, strict=True):
        assert_same_event(x, y, f"chunk {x.chunk}")
    assert back.ended == live.ended and back.subgoals == live.subgoals and back.warnings == []


# -- outputs and servers ------------------------------------------------------------------------------------


@pytest.mark.slow
def test_plots_are_written_as_png(runs: dict[str, Path], tmp_path: Path) -> None:
    from capsviz.cli import main

    assert main(["inspect", str(runs["caps"]), str(runs["failing"]), "--plots", str(tmp_path / "plots")]) == 0
    names = sorted(p.name for p in (tmp_path / "plots").iterdir())
    assert names == ["episode_0000.png", "episode_0000_2.png", "episode_0001.png", "trigger_rate.png"]
    assert all((tmp_path / "plots" / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for n in names)


def test_plain_inspect_hands_the_traces_to_the_browser_view(runs: dict[str, Path], monkeypatch, capsys) -> None:
    from capsviz.cli import main

    files = [str(runs["greedy"] / "episode_0000.rrd"), str(runs["caps"] / "episode_0000.rrd")]
    calls = []
    fake = types.ModuleType("capsviz.apps.review")
    fake.serve_traces = lambda traces, **kwargs: calls.append((traces, kwargs)) or object()  # returns its app
    monkeypatch.setitem(sys.modules, "capsviz.apps.review", fake)
    assert main(["inspect", *files, "--port", "8123"]) == 0
    ((traces, kwargs),) = calls
    assert [t.source for t in traces] == files
    assert kwargs["host"] == "127.0.0.1" and kwargs["port"] == 8123
    assert len(kwargs["drift"]) == 2  # two files: side by side, with the divergence the summary printed
    assert kwargs["compare"].step is not None and f"first divergence at step {kwargs['compare'].step}" in capsys.readouterr().out

    calls.clear()
    assert main(["inspect", files[0]]) == 0  # one file: one trace at a time
    assert calls[0][1]["compare"] is None


@pytest.mark.slow
def test_rerun_flag_serves_the_recordings_in_the_rerun_web_viewer(runs: dict[str, Path]) -> None:
    web, grpc = free_port(), free_port()
    proc = subprocess.Popen([*CAPSVIZ, "inspect", str(runs["caps"]), "--rerun", "--port", str(web), "--grpc-port", str(grpc)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        line = proc.stdout.readline()
        assert line.startswith("Rerun web viewer: http://127.0.0.1:"), (line, proc.stderr.read() if proc.poll() else "")
        with urllib.request.urlopen(line.split(": ", 1)[1].strip(), timeout=10) as page:
            assert page.status == 200
    finally:
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:  # the rerun server went with it
        with socket.socket() as sock:
            if sock.connect_ex(("127.0.0.1", web)) != 0:
                break
        time.sleep(0.1)
    else:
        raise AssertionError(f"port {web} still open after Ctrl-C")
