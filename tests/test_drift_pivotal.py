"""Drift events placed by value: the pivotal window of an explanation, how the detectors are scored against
it, and ``capsviz inspect --explain`` / a sidecar explanation shown by ``inspect --summary``."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from test_inspect import ScriptedPolicy
from test_record import TASK, make_policy

from capsviz.caps import preset
from capsviz.cli import main
from capsviz.explain.drift_study import BEFORE_COMMIT, load_detector_at, score
from capsviz.inspect import find_drift_events
from capsviz.inspect.drift import pivotal_event


def _wall_crash():
    from capsviz.runtime import run_episodes
    from capsviz.trace import TraceCollector

    collector = TraceCollector()
    policy = ScriptedPolicy(make_policy(), {(0, 1000): [1.0, 0.0]})  # straight right into the arena's wall
    run_episodes(TASK, policy, preset("greedy"), [0], sinks=[collector], method="greedy")
    return collector.traces[0]


def _explanation(trace, chunk: int, *, recording_id: str = "") -> dict:
    c = trace.chunks[chunk]
    return {"recording_id": recording_id, "pivotal": {"chunk": chunk, "step": c.step, "regret": 0.75},
            "chunks": [{"chunk": chunk, "gate_value": 1.25, "gamma": 1.5, "gate_fired": False,
                        "executed": {"value": {"p": 0.0}}, "best": {"label": "greedy", "value": {"p": 0.75}}}]}  # fmt: skip


def test_an_explanation_adds_a_pivotal_event_at_its_chunk_naming_regret_gate_and_system_2() -> None:
    trace = _wall_crash()
    assert len(trace.chunks) > 2
    plain = find_drift_events(trace)
    events = find_drift_events(trace, explanation=_explanation(trace, 1))
    [pivotal] = [e for e in events if e.kind == "pivotal"]
    assert pivotal.step == pivotal.end_step == trace.chunks[1].step
    assert "chunk 1, regret 0.75" in pivotal.cause and "gate 1.250 vs gamma 1.500: System 2 did not fire" in pivotal.cause
    assert "executed chunk 0.00 against greedy 0.75" in pivotal.cause
    assert pivotal.describe().startswith(f"pivotal window at step {pivotal.step}")
    assert [e for e in events if e.kind != "pivotal"] == plain  # the progress and failure events are unchanged


def test_the_pivotal_event_of_a_greedy_explanation_names_its_expected_regret_and_no_gate() -> None:
    trace = _wall_crash()
    explanation = _explanation(trace, 1) | {"method": "greedy"}
    explanation["pivotal"] |= {"expected_regret": 0.25}
    [pivotal] = [e for e in find_drift_events(trace, explanation=explanation) if e.kind == "pivotal"]
    assert "chunk 1, expected regret +0.25, regret 0.75" in pivotal.cause
    assert "greedy: no System 2" in pivotal.cause and "gamma" not in pivotal.cause


def test_an_explanation_of_another_recording_or_without_a_pivotal_window_adds_nothing() -> None:
    trace = _wall_crash()
    trace.recording_id = "this-one"
    assert pivotal_event(trace, _explanation(trace, 1, recording_id="another")) is None
    assert pivotal_event(trace, {"recording_id": "this-one", "pivotal": None, "chunks": []}) is None
    assert pivotal_event(trace, _explanation(trace, 1, recording_id="this-one")) is not None


def test_an_event_hits_only_within_eight_steps_of_the_pivotal_window() -> None:
    s = score([(10, [2, 18, 19]), (0, [9]), (5, [])])
    assert (s["events"], s["hits"], s["found"], s["episodes"]) == (4, 2, 1, 3)
    assert s["precision"] == 0.5 and s["recall"] == pytest.approx(1 / 3)
    assert score([(3, [])])["precision"] is None


def test_the_detector_read_from_before_failure_events_finds_the_same_progress_events_but_no_failure() -> None:
    trace = _wall_crash()
    old = [(e.kind, e.step, e.end_step) for e in load_detector_at(BEFORE_COMMIT)(trace)]
    today = [(e.kind, e.step, e.end_step) for e in find_drift_events(trace)]
    assert [e for e in today if e[0] != "failure"] == old
    assert sum(e[0] == "failure" for e in today) == 1 and all(e[0] != "failure" for e in old)


@pytest.mark.slow
def test_inspect_explain_writes_the_explanation_beside_the_recording_and_the_summary_shows_its_pivotal_window(tmp_path: Path, capsys) -> None:
    from capsviz.apps.record import record
    from capsviz.sinks.run_dir import prepare_run_dir
    from capsviz.policy.checkpoints import load_policy

    run = prepare_run_dir(tmp_path / "run", False)
    record("fork", load_policy("fork"), preset("greedy"), [0], run, method="greedy", policy_name="fork", progress=False,
           recorder="loop", lookahead=False)  # fmt: skip
    path = run / "episode_0000.rrd"
    before = path.read_bytes()
    capsys.readouterr()
    assert main(["inspect", str(run), "--explain", "--samples", "4"]) == 0
    first = capsys.readouterr()
    assert f"capsviz explain {path} --samples 4 --out {run}" in first.err
    assert {"explain_0000.json", "explain_0000.png", "explain_0000.rrd"} <= {p.name for p in run.iterdir()}
    assert path.read_bytes() == before
    doc = json.loads((run / "explain_0000.json").read_text())
    assert doc["pivotal"] is not None, "greedy fork seed 0 fails at its route choice: explain finds a better chunk"
    assert f"- pivotal window at step {doc['pivotal']['step']}" in first.out and "1 pivotal)" in first.out

    assert main(["inspect", str(path), "--summary"]) == 0  # the sidecar alone: nothing explained again
    again = capsys.readouterr()
    assert "explaining" not in again.err and f"- pivotal window at step {doc['pivotal']['step']}" in again.out
    (run / "explain_0000.json").write_text("{not json")
    assert main(["inspect", str(path), "--summary"]) == 0
    assert "explain_0000.json: not an explanation" in capsys.readouterr().out  # a warning in the report


def test_inspect_explain_refuses_bad_samples_with_one_line_and_exit_2(tmp_path: Path, capsys) -> None:
    schema2 = Path(__file__).parent / "artifacts" / "schema2_fork_greedy.rrd"
    assert main(["inspect", str(schema2), "--explain", "--samples", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--samples must be in 1..10,000, got 0" in err


def test_the_review_panel_names_the_pivotal_window_of_an_explained_episode_and_jumps_to_it() -> None:
    from helpers import free_port

    from capsviz.apps.review import serve_traces

    trace = _wall_crash()
    events = find_drift_events(trace, explanation=_explanation(trace, 1))
    app = serve_traces([trace], port=free_port(), drift=[events], block=False, print_fn=lambda _: None)
    try:
        app.show(0)
        step = trace.chunks[1].step
        assert f"**pivotal window at step {step}" in app.gui["where"].content
        assert "gate 1.250 vs gamma 1.500: System 2 did not fire" in app.gui["where"].content
        assert step in app.drift_steps[0]
        app.jump(app.drift_steps[0], +1)
        assert app.step == min(s for s in app.drift_steps[0] if s > 0)
    finally:
        app.server.stop()
    plain = serve_traces([trace], port=free_port(), drift=[find_drift_events(trace)], block=False, print_fn=lambda _: None)
    try:
        plain.show(0)
        assert "pivotal window" not in plain.gui["where"].content
    finally:
        plain.server.stop()


def test_the_drift_study_scores_its_log_again_and_refuses_bad_options_with_one_line(tmp_path: Path, capsys) -> None:
    from capsviz.explain.drift_study import main, score_log

    log = tmp_path / "log.jsonl"
    rows = [{"seed": 1, "pivotal_step": 4, "before": [30], "today": [30, 31], "with explain": [4, 30, 31]},
            {"seed": 2, "pivotal_step": None, "before": [], "today": [9], "with explain": [9]},
            {"seed": 3, "pivotal_step": 20, "before": [14], "today": [14], "with explain": [14, 20]}]  # fmt: skip
    log.write_text("".join(json.dumps(r) + "\n" for r in rows))
    scores = score_log(log)
    assert scores["before"] == {"episodes": 2, "events": 2, "hits": 1, "precision": 0.5, "found": 1, "recall": 0.5}
    assert scores["with explain"]["found"] == 2 and scores["with explain"]["hits"] == 3
    before = log.read_bytes()
    for argv in (["--seeds", "0"], ["--score", str(tmp_path / "none.jsonl")], ["--log", str(log)], ["--samples", "0"],
                 ["--pivots", str(tmp_path / "none.jsonl")]):  # fmt: skip
        capsys.readouterr()
        with pytest.raises(SystemExit) as exit_:
            main(argv)
        err = capsys.readouterr().err.strip()
        assert exit_.value.code == 2 and len(err.splitlines()) == 1 and "error:" in err, err
    assert log.read_bytes() == before


@pytest.mark.slow
def test_the_drift_study_resumed_from_a_cut_log_ends_where_one_uninterrupted_run_ends(tmp_path: Path, capsys) -> None:
    from capsviz.explain.drift_study import main

    pivots = tmp_path / "pivots.jsonl"
    pivots.write_text("".join(json.dumps({"seed": s, "pivotal": 0}) + "\n" for s in range(12)))
    common = ["--task", "fork", "--seeds", "12", "--batch", "4", "--pivots", str(pivots)]
    whole, cut = tmp_path / "whole.jsonl", tmp_path / "cut.jsonl"
    assert main([*common, "--failures", "3", "--log", str(whole)]) == 0
    assert main([*common, "--failures", "1", "--log", str(cut)]) == 0
    capsys.readouterr()
    assert main([*common, "--failures", "3", "--log", str(cut), "--resume"]) == 0
    out = capsys.readouterr()
    assert cut.read_text() == whole.read_text() and len(whole.read_text().splitlines()) == 3
    assert "--resume: 1 failed episodes" in out.err and "3 failed episodes" in out.out
    with pytest.raises(SystemExit) as exit_:
        main([*common, "--resume", "--log", str(tmp_path / "none.jsonl")])
    assert exit_.value.code == 2 and "--resume continues a --log file" in capsys.readouterr().err
