"""``capsviz explain``: the pivotal window is where the losing decision was taken. A scripted fork policy takes
a planted losing branch (straight up into the barrier, 70 %) over the winning one (on to the wide passage,
30 %) at a known chunk k and is deterministic everywhere else; explain must name chunk k, though the episode
fails only chunks later."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from capsviz.caps import decode_chunk, preset
from capsviz.cli import main
from capsviz.policy.tokenizer import ActionTokenizer
from capsviz.sinks.run_dir import LOCK

N_BINS, D, A = 33, 2, 4
CHUNK_TRAVEL = 0.08
"""Metres the puck moves in one chunk at full speed (4 steps of 2 cm)."""


class PlantedForkPolicy:
    """A scripted fork policy as a token model: one-hot logits for a state-feedback controller, except in
    one band of x the puck crosses at the start of chunk ``k`` exactly, where the chunk's first token picks
    "up" (p 0.7, the greedy choice, into the barrier) or "left" (p 0.3, on round the barrier's end)."""

    vocab_size = N_BINS
    chunk_len = A * D

    def __init__(self, k: int) -> None:
        self.action_tokenizer = ActionTokenizer(N_BINS, D, A)
        self.band = (-CHUNK_TRAVEL * k - 0.04, -CHUNK_TRAVEL * k + 0.04)  # x at chunk k's start: about -0.08 k

    def context_from_batch(self, batch: dict) -> torch.Tensor:
        return torch.as_tensor(batch["observation.state"], dtype=torch.float32)

    @torch.no_grad()
    def decide(self, batch: dict, config=None, **kwargs):
        return decode_chunk(self, self.context_from_batch(batch), config or preset("greedy"), **kwargs)

    def _action(self, s: torch.Tensor) -> tuple[float, float] | None:
        """The controller's action at state ``s`` ([x, y, z, vx, vy]); None in the planted band."""
        x, y, vy = float(s[0]), float(s[1]), float(s[4])
        if y > 0.08:  # past the barrier: to the goal at (0, 0.2)
            return (float(np.clip(-x / 0.04, -1, 1)), float(np.clip((0.2 - y) / 0.04, -1, 1)))
        if vy > 0.05:  # committed upwards
            return (0.0, 1.0)
        if self.band[0] < x <= self.band[1]:
            return None
        return (-1.0, 0.0) if x > -0.31 else (0.0, 1.0)

    def _tokens(self, action: tuple[float, float]) -> list[int]:
        return self.action_tokenizer.encode(torch.tensor([[action] * A])).reshape(-1).tolist()[:D]

    def next_logits(self, context: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        b, t = context.shape[0], prefix.shape[1]
        logits = torch.full((b, N_BINS), -30.0)
        up, left = self._tokens((0.0, 1.0)), self._tokens((-1.0, 0.0))
        for row in range(b):
            action = self._action(context[row])
            if action is None and t == 0:  # the planted choice, on the chunk's first token (vx)
                logits[row, up[0]], logits[row, left[0]] = float(np.log(0.7)), float(np.log(0.3))
                continue
            if action is None:
                target = left if int(prefix[row, 0]) == left[0] else up
            else:
                target = self._tokens(action)
            logits[row, target[t % D]] = 0.0
        return logits


def _planted_recording(k: int, out: Path) -> tuple[Path, PlantedForkPolicy]:
    from capsviz.sinks.run_dir import RunRecorder, episode_file
    from capsviz.runtime import ControlLoop

    policy = PlantedForkPolicy(k)
    out.mkdir(parents=True, exist_ok=True)
    sink = RunRecorder(out, f"planted-{k}")()
    loop = ControlLoop("fork", policy, preset("greedy"), [0], sinks=[sink], method="greedy", policy_name="planted")
    while not loop.done:
        loop.step()
    sink.close("done")
    return out / episode_file(0), policy


@pytest.mark.parametrize("k", [1, 2])
def test_the_pivotal_window_is_the_chunk_where_the_planted_losing_branch_was_taken(k: int, tmp_path: Path) -> None:
    from capsviz.explain import explain_episode
    from capsviz.explain.analysis import VALUED_DROPS
    from capsviz.replay import load_recorded

    path, policy = _planted_recording(k, tmp_path)
    rec = load_recorded(path)
    starts = [torch.as_tensor(rec.trace.steps[c.step].state) for c in rec.chunks if c.step < rec.trace.n_steps]
    choices = [i for i, s in enumerate(starts) if policy._action(s) is None]
    assert choices == [k], f"the scenario is not as planted: chunk starts {[s.tolist() for s in starts]}"
    assert rec.trace.ended is not None and not rec.trace.ended.success
    assert len(rec.chunks) > k + 1, "the failure must come chunks after the losing decision"

    x = explain_episode(rec, policy, samples=16)
    assert x.deterministic and x.pivotal_chunk is not None
    assert x.pivotal_chunk.chunk == k
    assert x.chunks[x.located].chunk == k  # the largest drop of own success probability is across it
    assert x.total_chunks == len(starts) == len(x.profile) and len(x.chunks) <= VALUED_DROPS
    pivot = x.pivotal_chunk
    assert pivot.executed.value.p == 0.0 and pivot.best.value.p == 1.0 and pivot.regret == 1.0
    # a chunk sampled there goes left about 30 % of the time, and left then greedy succeeds: the expected regret
    assert 0.0 < pivot.expected_regret == pivot.expected.p < 1.0 and pivot.expected.trials == 16
    assert pivot.best.label.startswith("sample")  # a sampled "left" chunk
    assert 0.0 < pivot.own.p < 1.0  # the policy's own sampling goes left about 30 % of the time
    assert pivot.executed_rank == 1  # the losing chunk was the most likely one: the paper's trap
    for c in x.chunks:
        if c.chunk != k:
            assert c.regret == 0.0 and c.expected_regret == 0.0, f"chunk {c.chunk}: regret {c.regret} (the policy is deterministic there)"


def _record_sort(policy, seed: int, out: Path) -> Path:
    from capsviz.sinks.run_dir import RunRecorder, episode_file
    from capsviz.runtime import ControlLoop

    out.mkdir(parents=True, exist_ok=True)
    sink = RunRecorder(out, f"planted-sort-{seed}")()
    loop = ControlLoop("sort", policy, preset("greedy"), [seed], sinks=[sink], method="greedy", policy_name="planted")
    while not loop.done:
        loop.step()
    sink.close("done")
    return out / episode_file(0)


def _planted_sort_recording(out: Path):
    """(recording, policy, k): the first seed whose deterministic run sorts all three blocks and starts a chunk
    after step 80 carrying the last block on its way to the bin; the planted band is that chunk start's y ± 5 mm."""
    from capsviz.replay import load_recorded
    from planted_sort import PlantedSortPolicy

    search = PlantedSortPolicy((0.01, 0.08))
    for seed in range(30):
        calm = load_recorded(_record_sort(PlantedSortPolicy(None), seed, out / f"calm-{seed}"))
        if calm.trace.ended is None or not calm.trace.ended.success:
            continue
        instruction = calm.trace.started.instruction
        late = [(c.chunk, calm.trace.steps[c.step].state) for c in calm.chunks if c.step >= 80 and c.step < calm.trace.n_steps
                and search.planted(calm.trace.steps[c.step].state, instruction)]  # fmt: skip
        if late:
            k, state = late[0]
            policy = PlantedSortPolicy((float(state[1]) - 0.005, float(state[1]) + 0.005))
            return _record_sort(policy, seed, out / "planted"), policy, k
    raise AssertionError("no seed in 0..29 gives the planted sort scenario")


@pytest.mark.slow
def test_the_pivotal_window_of_sort_is_the_planted_late_release_not_an_early_chunk(tmp_path: Path) -> None:
    from capsviz.envs.endings import EndCode
    from capsviz.explain import explain_episode
    from capsviz.replay import load_recorded

    path, policy, k = _planted_sort_recording(tmp_path)
    rec = load_recorded(path)
    instruction = rec.trace.started.instruction
    starts = {c.chunk: rec.trace.steps[c.step].state for c in rec.chunks if c.step < rec.trace.n_steps}
    assert [chunk for chunk, s in starts.items() if policy.planted(s, instruction)] == [k], "the scenario is not as planted"
    ended = rec.trace.ended
    assert ended is not None and not ended.success and ended.reason.code == EndCode.BLOCK_DROPPED
    step_k = rec.chunks[k].step
    assert ended.reason.step == step_k  # let go by the planted chunk's first action
    assert len(rec.chunks) > k + 3, "the failure must come chunks after the losing decision"

    x = explain_episode(rec, policy, samples=16)
    assert x.deterministic and x.pivotal_chunk is not None
    assert x.pivotal_chunk.chunk == k and x.pivotal_chunk.step == step_k
    assert x.chunks[x.located].chunk == k  # the largest drop of own success probability is across it
    pivot = x.pivotal_chunk
    assert pivot.executed.value.p == 0.0 and pivot.best.value.p == 1.0
    assert 0.0 < pivot.expected_regret < 1.0  # about 30 % of the chunks sampled there carry the block on
    for c in x.chunks:
        if c.chunk != k:
            assert c.regret == 0.0, f"chunk {c.chunk}: regret {c.regret} (the policy is deterministic there)"


@pytest.mark.slow
def test_explain_writes_the_table_json_plot_and_a_sidecar_on_the_episodes_timelines(tmp_path: Path, capsys) -> None:
    from capsviz.explain import explain_episode
    from capsviz.explain.report import PIVOTAL, REGRET, as_json, plot, summary_table, write_sidecar
    from capsviz.replay import load_recorded
    from rerun.chunk import RrdReader

    path, policy = _planted_recording(2, tmp_path / "run")
    rec = load_recorded(path)
    x = explain_episode(rec, policy, samples=8)
    table = summary_table(x)
    assert "pivotal window: chunk 2" in table and table.count("<<") == 1
    doc = json.loads(json.dumps(as_json(x)))
    assert doc["pivotal"]["chunk"] == 2 and len(doc["chunks"]) == len(x.chunks)
    png = plot(x, tmp_path / "x.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    sidecar = write_sidecar(x, tmp_path / "x.rrd")
    [entry] = RrdReader(str(sidecar)).recordings()
    assert entry.recording_id == rec.trace.recording_id and entry.application_id == "capsviz"
    store = RrdReader(str(sidecar)).stream().collect()
    regret = store.reader(index="step", contents=[REGRET]).to_arrow_table()
    assert regret.column("step").to_pylist() == [c.step for c in x.chunks]
    assert PIVOTAL in {str(p) for p in store.schema().entity_paths()}


def test_explain_refuses_bad_input_with_one_line_and_exit_2(tmp_path: Path, capsys) -> None:
    schema2 = Path(__file__).parent / "artifacts" / "schema2_fork_greedy.rrd"
    out = tmp_path / "out"
    for argv in (["explain", str(schema2), "--out", str(out)], ["explain", str(tmp_path / "none.rrd")],
                 ["explain", str(schema2), "--samples", "0"]):  # fmt: skip
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and err.startswith("capsviz explain: ")
    assert not out.exists()


@pytest.mark.slow
def test_explain_of_a_recorded_fork_episode_prints_json_and_writes_its_outputs_without_touching_it(tmp_path: Path, capsys) -> None:
    from capsviz.apps.record import record
    from capsviz.sinks.run_dir import prepare_run_dir
    from capsviz.policy.checkpoints import load_policy

    run = prepare_run_dir(tmp_path / "run", False)
    record("fork", load_policy("fork"), preset("greedy"), [0], run, method="greedy", policy_name="fork", progress=False,
           recorder="loop", lookahead=False)  # fmt: skip
    path = run / "episode_0000.rrd"
    before = path.read_bytes()
    out = tmp_path / "explain"
    capsys.readouterr()
    assert main(["explain", str(path), "--samples", "2", "--json", "--out", str(out)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["samples"] == 2 and doc["task"] == "fork" and len(doc["chunks"]) > 0
    assert all(c["own"]["trials"] == 2 for c in doc["chunks"])
    assert sorted(p.name for p in out.iterdir() if p.name != LOCK) == ["explain_0000.json", "explain_0000.png", "explain_0000.rrd"]
    assert path.read_bytes() == before
    assert main(["explain", str(path), "--samples", "2", "--out", str(out)]) == 2  # never overwrites
    assert "exists" in capsys.readouterr().err
    busy = tmp_path / "busy"  # another process writing there: refused, naming it, before any work
    holder = subprocess.Popen([sys.executable, "-c", "import sys; from pathlib import Path; from capsviz.sinks.run_dir import RunLock; "
                               f"Path({str(busy)!r}).mkdir(); RunLock(Path({str(busy)!r})).acquire(); print('held', flush=True); sys.stdin.read()"],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        assert main(["explain", str(path), "--samples", "2", "--out", str(busy)]) == 2
        err = capsys.readouterr().err
        assert "in use by another capsviz process" in err and f"pid {holder.pid}" in err, err
        assert [p.name for p in busy.iterdir()] == [LOCK]
    finally:
        holder.kill()
        holder.wait()


@pytest.mark.parametrize("chunks", [1, 2, 5, 7, 20, 30, 64, 100])
def test_the_scan_locates_a_planted_drop_at_any_chunk(chunks: int) -> None:
    from capsviz.explain.analysis import locate_drop

    for k in sorted({0, chunks // 3, chunks - 1}):
        profile = [0.4 if pos <= k else 0.0 for pos in range(chunks)]  # success still possible up to chunk k, lost after it
        assert locate_drop(profile, outcome=0.0) == k


@pytest.mark.parametrize(("profile", "located"), [
    ([0.5, 0.5, 0.0, 0.4, 0.4, 0.4, 0.4, 0.4], 1),  # a bisection followed the later fall to chunk 7
    ([1.0, 1.0, 0.6, 0.6, 0.6, 0.35, 0.35, 0.1], 1),  # a bisection located chunk 6
])  # fmt: skip
def test_the_largest_drop_is_located_where_a_later_rise_or_fall_would_have_misled_a_bisection(profile: list[float], located: int) -> None:
    from capsviz.explain.analysis import largest_drops, locate_drop

    assert locate_drop(profile, outcome=0.0) == located
    assert located in largest_drops(profile, outcome=0.0, count=3)


def test_a_late_loss_of_a_certain_episode_is_its_last_chunk_and_no_chunks_locate_nothing() -> None:
    from capsviz.explain.analysis import locate_drop

    assert locate_drop([1.0] * 4, outcome=0.0) == 3  # certain until the last chunk failed
    assert locate_drop([0.9, 0.9, 0.5, 0.5], outcome=0.4) == 1  # a success's own loss
    assert locate_drop([], outcome=0.0) is None
    assert locate_drop([float("nan"), 0.5, 0.0], outcome=0.0) == 1  # an estimate without trials never wins
