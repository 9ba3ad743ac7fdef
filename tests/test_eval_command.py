"""``capsviz eval``'s outputs: JSON that any JSON parser reads (null, never NaN), lerobot-eval's
``eval_info.json`` in ``--output-dir``, and a time column that is fair between methods."""

from __future__ import annotations

import json
from pathlib import Path

import pytest


@pytest.fixture(scope="module")
def fork_policy():
    from capsviz.policy.checkpoints import load_policy

    return load_policy("fork", task="fork")


def _strict_load(text: str) -> dict:
    def refuse(constant: str) -> None:
        raise AssertionError(f"the JSON holds {constant}, which JSON.parse rejects")

    return json.loads(text, parse_constant=refuse)


@pytest.mark.slow
def test_eval_writes_json_and_eval_info_with_null_for_nan(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from capsviz.cli import main

    out_json, out_dir = tmp_path / "sub" / "eval.json", tmp_path / "evaldir"
    assert main(["eval", "--task", "fork", "--episodes", "2", "--methods", "greedy", "best_of_n", "--n-mcmc", "2",
                 "--gamma", "1.0", "--json", str(out_json), "--output-dir", str(out_dir)]) == 0  # fmt: skip
    doc = _strict_load(out_json.read_text())
    assert (out_dir / "eval_info.json").read_text() == out_json.read_text()
    greedy = next(r for r in doc["results"] if r["method"] == "greedy")
    assert greedy["acceptance"] is None, "greedy proposes nothing: its acceptance is null, not NaN"
    assert set(doc["aggregated"]) == {"greedy", "best_of_n"} and 0.0 <= doc["aggregated"]["greedy"]["pc_success"] <= 100.0
    assert [(e["method"], e["seed"]) for e in doc["per_episode"]] == [("greedy", 0), ("greedy", 1), ("best_of_n", 0), ("best_of_n", 1)]
    assert "x greedy" in capsys.readouterr().out


@pytest.mark.slow
def test_methods_are_timed_after_a_warm_up_and_interleaved_block_by_block(monkeypatch: pytest.MonkeyPatch, fork_policy) -> None:
    """Every method runs untimed warm-up episodes on seeds outside the evaluation first; then each block of
    seeds is run by every method before the next block, the order rotating, so greedy (first) does not
    absorb the warm-up."""
    from capsviz.apps import evaluate as ev

    calls: list[tuple[str, tuple[int, ...]]] = []
    real = ev.run_episodes

    def spy(task, policy, config, seeds, **kwargs):
        calls.append((kwargs.get("method", "?"), tuple(seeds)))
        return real(task, policy, config, seeds, **kwargs)

    monkeypatch.setattr(ev, "run_episodes", spy)
    results, _, per_method = ev.evaluate("fork", fork_policy, ("greedy", "best_of_n", "caps"), 4, n_mcmc=2, gamma=1.0,
                                         batch_size=2, progress=False)  # fmt: skip
    warm = [c for c in calls if not set(c[1]) & {0, 1, 2, 3}]
    assert [m for m, _ in warm] == ["greedy", "best_of_n", "caps"] and calls[:3] == warm
    assert calls[3:] == [("greedy", (0, 1)), ("best_of_n", (0, 1)), ("caps", (0, 1)),
                         ("best_of_n", (2, 3)), ("caps", (2, 3)), ("greedy", (2, 3))]  # fmt: skip
    assert all([e.seed for e in runs] == [0, 1, 2, 3] for runs in per_method.values())
    assert all(r.episodes == 4 and r.seconds_per_episode > 0 for r in results)
