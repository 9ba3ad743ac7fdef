"""capsviz study: the paper's studies as paired evaluations, a report directory and plain-words verdicts."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from capsviz.apps.study import Study, compare, paired_difference
from capsviz.apps.evaluate import MethodResult
from capsviz.cli import main
from capsviz.sinks.run_dir import LOCK

pytestmark = pytest.mark.slow  # studies: `make test` only


def result(label: str, successes: list[bool], seconds: float = 1.0) -> MethodResult:
    return MethodResult(method=label, config={}, episodes=len(successes), successes=sum(successes), ci_low=0.0, ci_high=1.0,
                        trigger_rate=0.0, acceptance=float("nan"), changed_chunk_rate=0.0, seconds_per_episode=seconds,
                        decision_ms_per_chunk=0.0, wins_vs_greedy=0, losses_vs_greedy=0, first_chunk_trigger_rate=0.0)  # fmt: skip


def test_a_paired_difference_has_the_mean_of_the_differences_and_an_interval_around_it() -> None:
    mean, low, high = paired_difference([True] * 30 + [False] * 10, [False] * 40)
    assert mean == pytest.approx(0.75) and low < 0.75 < high and low > 0.5


@pytest.mark.parametrize("outcome", [True, False])
def test_a_paired_difference_keeps_an_honest_width_when_every_seed_agrees(outcome: bool) -> None:
    mean, low, high = paired_difference([outcome] * 4, [outcome] * 4)
    assert mean == 0.0 and low < -0.3 and high > 0.3, "4 agreeing seeds cannot show the arms are equal"
    _, low_200, high_200 = paired_difference([outcome] * 200, [outcome] * 200)
    assert low < low_200 < 0.0 < high_200 < high and high_200 < 0.03, "more agreeing seeds narrow it"


def test_the_paired_interval_matches_newcombes_worked_example() -> None:
    # Newcombe (1998), Statistics in Medicine 17:2635, example (a, b, c, d) = (36, 12, 2, 0): method 10 gives
    # 0.2000 in [0.0569, 0.3404] (the normal approximation: [0.0628, 0.3372]).
    a = [True] * 36 + [True] * 12 + [False] * 2 + [False] * 0
    b = [True] * 36 + [False] * 12 + [True] * 2 + [False] * 0
    mean, low, high = paired_difference(a, b)
    assert mean == pytest.approx(0.2) and low == pytest.approx(0.0569, abs=5e-5) and high == pytest.approx(0.3404, abs=5e-5)


@pytest.mark.parametrize(("better", "worse", "outcome"), [
    ([True] * 35 + [False] * 5, [False] * 35 + [True] * 5, "reproduces"),
    ([False] * 35 + [True] * 5, [True] * 35 + [False] * 5, "does not reproduce"),
    ([True, False] * 20, [False, True] * 20, "inconclusive"),
])  # fmt: skip
def test_a_claim_reproduces_only_when_the_paired_interval_excludes_zero(better, worse, outcome) -> None:
    study = Study("s", "s", [result("a", better), result("greedy", worse)], per_episode={"a": better, "greedy": worse})
    assert compare(study, "a", "greedy", "a beats greedy").outcome == outcome


def test_a_small_study_writes_its_report_and_says_what_reproduces(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "report"
    code = main(["study", "--task", "fork", "--out", str(out), "--episodes", "3", "--n-mcmc", "2", "--studies", "alpha", "threshold"])
    assert code == 0
    assert {p.name for p in out.iterdir() if p.name != LOCK} == {"report.md", "study.json", "alpha.png", "threshold.png"}
    doc = json.loads((out / "study.json").read_text())
    alpha = next(s for s in doc["studies"] if s["name"] == "alpha")
    assert [r["method"] for r in alpha["results"]] == ["greedy", "alpha=1", "alpha=2", "alpha=3", "alpha=5", "alpha=10"]
    assert all(r["episodes"] == 3 for r in alpha["results"])
    assert next(r for r in alpha["results"] if r["method"] == "greedy")["cost_vs_greedy"] == pytest.approx(1.0)
    assert all(0.0 <= r["acceptance"] <= 1.0 for r in alpha["results"][1:])
    printed = capsys.readouterr().out.splitlines()
    assert any("MH acceptance falls as alpha grows" in line and line.startswith("[fork] ") for line in printed)
    assert "## What reproduces" in (out / "report.md").read_text()


def test_the_proposal_study_runs_both_readings_of_the_paper_against_alpha_and_behind_the_gate(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "report"
    assert main(["study", "--task", "fork", "--out", str(out), "--episodes", "2", "--n-mcmc", "2", "--studies", "proposal"]) == 0
    assert {p.name for p in out.iterdir() if p.name != LOCK} == {"report.md", "study.json", "proposal.png"}
    (study,) = json.loads((out / "study.json").read_text())["studies"]
    temperatures = {r["method"]: r["config"].get("proposal_temperature") for r in study["results"]}
    for t in ("1/alpha", "alpha"):
        assert all(temperatures[f"T={t} alpha={a}"] == t for a in (2, 3, 5, 10))
        assert temperatures[f"caps T={t}"] == t
    claims = {v["claim"]: v for v in study["verdicts"]}
    assert {"MH acceptance falls as alpha grows (T = 1/alpha)", "MH acceptance falls as alpha grows (T = alpha)"} <= set(claims)
    source = claims["the paper's acceptance figures come from its Algorithm 1 (T = alpha), not its text (T = 1/alpha)"]
    assert "T = 1/alpha" in source["evidence"] and "T = alpha" in source["evidence"]
    assert "gated CAPS: Algorithm 1's proposal beats the text's" in claims
    assert "## What reproduces" in (out / "report.md").read_text()


def test_an_existing_report_is_kept_unless_overwrite_is_given(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "report.md").write_text("earlier results\n")
    assert main(["study", "--task", "fork", "--out", str(tmp_path), "--episodes", "3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--overwrite" in err[0]
    assert (tmp_path / "report.md").read_text() == "earlier results\n"


def test_a_report_directory_another_study_is_writing_is_refused_naming_it(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import subprocess
    import sys

    out = tmp_path / "report"
    holder = subprocess.Popen([sys.executable, "-c", "import sys; from pathlib import Path; from capsviz.sinks.run_dir import RunLock; "
                               f"Path({str(out)!r}).mkdir(); RunLock(Path({str(out)!r})).acquire(); print('held', flush=True); sys.stdin.read()"],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        assert main(["study", "--task", "fork", "--out", str(out), "--episodes", "3", "--resume"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "in use by another capsviz process" in err[0] and f"pid {holder.pid}" in err[0], err
        assert [p.name for p in out.iterdir()] == [LOCK]
    finally:
        holder.kill()
        holder.wait()


@pytest.mark.parametrize("argv", [
    ["--studies", "ablations"], ["--episodes", "1"], ["--alpha", "nan"], ["--n-mcmc", "0"], ["--task", "forks"],
])  # fmt: skip
def test_bad_options_are_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str]) -> None:
    base = {"--task": "fork", "--out": str(tmp_path / "r")}
    for flag, value in zip(argv[::2], argv[1::2]):
        base[flag] = value
    assert main(["study", *[x for kv in base.items() for x in kv]]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("capsviz study: ")
    assert not (tmp_path / "r").exists()


def test_a_run_cut_short_keeps_its_finished_studies_and_resume_runs_only_the_rest(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                                capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    from capsviz.apps import study as study_module

    out = tmp_path / "report"
    argv = ["study", "--task", "fork", "--out", str(out), "--episodes", "3", "--n-mcmc", "2", "--studies", "alpha", "threshold"]

    def preempted(ctx: object) -> Study:
        raise KeyboardInterrupt

    monkeypatch.setitem(study_module.STUDIES, "threshold", preempted)
    assert main(argv) == 130, "an interrupted run exits as interrupted"
    kept = json.loads((out / "study.json").read_text())
    assert [s["name"] for s in kept["studies"]] == ["alpha"]
    assert "**Not finished**: threshold" in (out / "report.md").read_text()
    assert main(argv) == 2 and "--resume" in capsys.readouterr().err, "a report is not replaced without being asked"

    def not_again(ctx: object) -> Study:
        raise AssertionError("--resume ran a study the report had finished")

    monkeypatch.setitem(study_module.STUDIES, "threshold", study_module.threshold_sweep)
    monkeypatch.setitem(study_module.STUDIES, "alpha", not_again)
    assert main([*argv, "--resume"]) == 0
    doc = json.loads((out / "study.json").read_text())
    assert [s["name"] for s in doc["studies"]] == ["alpha", "threshold"]
    assert doc["studies"][0] == kept["studies"][0], "the finished study is kept as it was"
    assert doc["seconds"] > kept["seconds"]
    assert "Not finished" not in (out / "report.md").read_text()
    assert {p.name for p in out.iterdir() if p.name != LOCK} == {"report.md", "study.json", "alpha.png", "threshold.png"}


def test_resume_refuses_a_report_run_with_other_options(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "report"
    assert main(["study", "--task", "fork", "--out", str(out), "--episodes", "3", "--n-mcmc", "2", "--studies", "alpha"]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.name != LOCK}
    capsys.readouterr()
    assert main(["study", "--task", "fork", "--out", str(out), "--episodes", "4", "--n-mcmc", "2", "--resume"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "episodes 3 (now 4)" in err[0]
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.name != LOCK} == before
    doc = json.loads((out / "study.json").read_text())
    for s in doc["studies"]:
        del s["per_episode"]
    (out / "study.json").write_text(json.dumps(doc))
    assert main(["study", "--task", "fork", "--out", str(out), "--episodes", "3", "--n-mcmc", "2", "--resume"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot be extended" in err[0] and "--overwrite" in err[0]
