"""``capsviz branch``: children restored at the branch chunk, executing the chosen alternative there, one child
recording per sample naming its parent; bad input refused before anything is written."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from capsviz.caps import preset
from capsviz.cli import main


def _record(out: Path, method: str, **overrides) -> Path:
    from capsviz.apps.record import record
    from capsviz.sinks.run_dir import prepare_run_dir
    from capsviz.policy.checkpoints import load_policy

    record("fork", load_policy("fork"), preset(method, **overrides), [1], prepare_run_dir(out, False), method=method,
           policy_name="fork", progress=False, recorder="loop", lookahead=False)  # fmt: skip
    return out / "episode_0000.rrd"


@pytest.fixture(scope="module")
def greedy_rec(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _record(tmp_path_factory.mktemp("greedy"), "greedy")


@pytest.fixture(scope="module")
def caps_rec(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _record(tmp_path_factory.mktemp("caps"), "caps_always", n_mcmc=3)


def _property(path: Path, name: str):
    from capsviz.trace.rrd import open_recording

    table = open_recording(path).store.reader(index=None, contents=["/__properties/**"]).to_arrow_table()
    return table.column(f"property:capsviz:{name}").to_pylist()[0][0]


def test_a_greedy_branch_of_a_greedy_episode_is_its_parent_again_and_names_it(greedy_rec: Path, tmp_path: Path) -> None:
    """Greedy is deterministic: executing the greedy chunk at chunk 1 and going on greedily is the recorded
    episode, pose for pose, which shows the restored state is the recorded one."""
    from capsviz.trace.rrd import read_episode

    out = tmp_path / "branches"
    assert main(["branch", str(greedy_rec), "--chunk", "1", "--greedy", "--out", str(out)]) == 0
    parent, [child_file] = read_episode(greedy_rec), sorted(out.glob("episode_*.rrd"))
    child = read_episode(child_file)
    assert child.n_steps == parent.n_steps > 0
    for a, b in zip(child.steps, parent.steps, strict=True):
        np.testing.assert_array_equal(a.body_pos, b.body_pos)
    assert child.ended.success == parent.ended.success
    assert _property(child_file, "parent_recording_id") == parent.recording_id != child.recording_id
    assert _property(child_file, "branch_chunk") == 1
    table = json.loads((out / "results.json").read_text())
    assert table["info"]["parent_recording_id"] == parent.recording_id and len(table["per_episode"]) == 1


@pytest.mark.slow
def test_a_proposal_branch_executes_that_proposal_at_the_branch_chunk(caps_rec: Path, tmp_path: Path) -> None:
    from capsviz.trace.rrd import read_episode

    parent = read_episode(caps_rec)
    k = next(c.chunk for c in parent.chunks[1:] if len(c.cut) and not np.array_equal(c.proposals[-1], c.tokens))
    last = len(parent.chunks[k].cut) - 1
    out = tmp_path / "b"
    assert main(["branch", str(caps_rec), "--chunk", str(k), "--proposal", str(last), "--out", str(out), "--samples", "2"]) == 0
    files = sorted(out.glob("episode_*.rrd"))
    assert len(files) == 2
    for f in files:
        child = read_episode(f)
        for c in child.chunks[:k]:  # the recorded decisions before the branch
            np.testing.assert_array_equal(c.tokens, parent.chunks[c.chunk].tokens)
        np.testing.assert_array_equal(child.chunks[k].tokens, parent.chunks[k].proposals[last])
        for a, b in zip(child.steps[: parent.chunks[k].step], parent.steps, strict=False):  # restored: the same prefix
            np.testing.assert_array_equal(a.body_pos, b.body_pos)
    assert len(json.loads((out / "results.json").read_text())["per_episode"]) == 2


@pytest.mark.slow
def test_sampled_branches_differ_in_their_seeds_and_each_gets_a_recording(greedy_rec: Path, tmp_path: Path) -> None:
    from capsviz.trace.rrd import read_episode

    out = tmp_path / "s"
    assert main(["branch", str(greedy_rec), "--chunk", "0", "--method", "sample", "--samples", "3", "--out", str(out)]) == 0
    children = [read_episode(f) for f in sorted(out.glob("episode_*.rrd"))]
    assert len(children) == 3
    assert len({c.chunks[0].tokens.tobytes() for c in children}) > 1, "three temperature-1 samples, all the same chunk"
    assert len({c.chunks[0].decoder_seed for c in children}) == 3


@pytest.mark.parametrize("case", ["chunk_high", "chunk_negative", "no_proposal", "truncated", "out_not_empty", "method"])
def test_bad_input_prints_one_line_exits_2_and_writes_nothing(case: str, greedy_rec: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from capsviz.trace.rrd import read_episode

    n = len(read_episode(greedy_rec).chunks)
    rec, out, extra = greedy_rec, tmp_path / "out", []
    if case == "chunk_high":
        extra = ["--chunk", str(n)]
    elif case == "chunk_negative":
        extra = ["--chunk", "-1"]
    elif case == "no_proposal":
        extra = ["--chunk", "0", "--proposal", "0"]  # greedy: System 2 never ran
    elif case == "truncated":
        rec = tmp_path / "cut.rrd"
        rec.write_bytes(greedy_rec.read_bytes()[:300])
        extra = ["--chunk", "0"]
    elif case == "out_not_empty":
        out.mkdir()
        (out / "keep.txt").write_text("mine")
        extra = ["--chunk", "0"]
    elif case == "method":
        extra = ["--chunk", "0", "--method", "nonsense"]
    before = greedy_rec.read_bytes()
    assert main(["branch", str(rec), "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("capsviz branch: ")
    assert greedy_rec.read_bytes() == before
    if case == "out_not_empty":
        assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]
    else:
        assert not out.exists()


@pytest.mark.slow
def test_branches_restored_by_copying_one_restored_env_end_as_branches_that_replay_their_prefix(greedy_rec: Path) -> None:
    """Without sinks (explain), each chunk is restored once and copied; with sinks (branch), every branch
    executes its prefix: the same branches must end the same way, step for step."""
    from capsviz.policy.checkpoints import load_policy
    from capsviz.replay import load_recorded
    from capsviz.replay.branch import Branch, branch_key, run_branches

    rec = load_recorded(greedy_rec)
    branches = [Branch(c.chunk, None, branch_key(rec.seed, c.chunk, i, "t")) for c in rec.chunks for i in range(2)]
    policy = load_policy("fork")
    copied = run_branches(rec, policy, preset("sample"), branches)
    replayed = run_branches(rec, policy, preset("sample"), branches, sinks=[lambda event: None])
    assert [(e.success, e.steps, e.chunks) for e in copied] == [(e.success, e.steps, e.chunks) for e in replayed]
    assert len({e.steps for e in copied}) > 1
