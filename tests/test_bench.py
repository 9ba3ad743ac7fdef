"""The benchmark scripts run end to end and print their verdicts (their figures are not checked here:
timings belong in the scripts' own output, measured side by side, not in tests)."""

from __future__ import annotations

import re

import pytest

from capsviz.bench import decoder

pytestmark = pytest.mark.slow  # the benchmark scripts: `make test` only


def test_the_decoder_bench_prints_every_ratio_and_a_verdict_per_target(capsys: pytest.CaptureFixture[str]) -> None:
    assert decoder.main(["--model", "random", "--contexts", "10", "--repeats", "1", "--threads", "1"]) == 0
    out = capsys.readouterr().out
    for setting in ("greedy", "CAPS always-on N=5", "CAPS always-on N=10", "CAPS gated N=5"):
        assert re.search(rf"{re.escape(setting)}\s.*ms", out), setting
    assert len(re.findall(r"batch 64\s+[\d.]+ ms/item", out)) == 4
    verdicts = re.findall(r"^  (?:always-on|gated|batch-64).*: [\d.]+x?.*, (met|NOT met|not measured.*)$", out, re.M)
    assert len(verdicts) == 6, out


def test_the_recording_bench_prints_each_variant_and_the_verdict(capsys: pytest.CaptureFixture[str]) -> None:
    from capsviz.bench import recording

    assert recording.main(["--task", "fork", "--seconds", "0.1", "--block", "1"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"3 rounds of 1 episodes per variant", out)
    for variant in ("no sink (un-instrumented)", "events built, then dropped", "record (recording process)"):
        assert re.search(rf"{re.escape(variant)}\s+[\d.]+\s+[\d.]+", out), variant
    assert re.search(r"^  fork\s+[+-][\d.]+% \(95% interval .*\)  (met|NOT met)$", out, re.M), out


def test_the_recording_bench_times_the_recorder_in_your_own_loop_against_the_bare_loop(capsys: pytest.CaptureFixture[str]) -> None:
    from capsviz.bench import recording

    assert recording.main(["--own-loop", "--seconds", "0.1", "--block", "1"]) == 0
    out = capsys.readouterr().out
    assert "own-loop bench: Reacher-v5 (gymnasium)" in out and "3 rounds of 1 episodes per variant" in out
    assert re.search(r"cores, load average [\d.]+ at the start, [\d.]+ at the end", out), out
    assert re.search(r"bare loop \(decode_chunk \+ detokenize\)\s+[\d.]+\s+1\.00\s", out), out
    for variant in ("Recorder, .rrd + ghost paths", "Recorder, .rrd, no ghost paths"):
        assert re.search(rf"{re.escape(variant)}\s+[\d.]+\s+[\d.]+\s+[+-][\d.]+\s+[\d.]+$", out, re.M), variant
    assert "recording bench: task" not in out  # --own-loop alone skips the bundled tasks


def test_the_transformers_adapter_bench_prints_cached_and_uncached_costs_side_by_side(capsys: pytest.CaptureFixture[str]) -> None:
    from capsviz.bench import hf

    argv = ["--hidden", "32", "--layers", "1", "--prompt-len", "8", "--contexts", "2", "--repeats", "1", "--batch", "2", "--threads", "1"]
    assert hf.main(argv) == 0
    out = capsys.readouterr().out
    for setting in ("greedy", "CAPS always-on N=5", "CAPS always-on N=10"):
        assert len(re.findall(rf"^{re.escape(setting)}\s+[12]\s+[\d.]+ ms\s+[\d.]+ ms\s+[\d.]+x$", out, re.M)) == 2, out


def test_the_scale_bench_prints_the_resume_check_against_a_full_read(capsys: pytest.CaptureFixture[str]) -> None:
    from capsviz.bench import scale

    assert scale.main(["--episodes", "1", "--skip-ray", "--resume-episodes", "20"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"local backend \(record: 1 episode at a time\)\s+[\d.]+\s+[\d.]+", out), out
    assert re.search(r"resume of 20 episodes, 18 complete .*\(18 found complete; .*read every file in full", out), out


@pytest.mark.timeout(900)  # four fresh capsviz processes; beside two busy loops they took more than 300 s
def test_the_explain_bench_times_the_cli_in_fresh_processes_and_says_each_verdict(capsys: pytest.CaptureFixture[str]) -> None:
    from capsviz.bench import explain

    assert explain.main(["--seeds", "3", "--fork-samples", "2", "--sort-samples", "1"]) == 0
    out = capsys.readouterr().out
    # fork's seed 0 fails greedily: a timed row with its verdict; sort's first three seeds may all succeed
    assert re.search(r"^fork, one failure \(episode_\d{4}\)\s+2\s+1\s+[\d.]+\s+[\d.]+\s+[\d.]+  <= 10 s: (met|NOT met)$", out, re.M), out
    assert re.search(r"^sort, one failure.*(<= 60 s: (met|NOT met)|no failure in 3 greedy episodes: pass more --seeds)$", out, re.M), out
