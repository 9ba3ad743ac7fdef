"""The control loop: episodes decide the same alone or batched, and the events add up to the results."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from capsviz.apps.evaluate import wilson_interval
from capsviz.caps import preset
from capsviz.policy.checkpoints import bundled_checkpoint, load_policy
from capsviz.runtime import ChunkDecided, ConfigChanged, ControlLoop, EpisodeEnded, EpisodeStarted, StepTaken, run_episodes
from capsviz.sim import GHOST_HORIZON


@pytest.fixture(scope="module")
def fork_policy():
    return load_policy(bundled_checkpoint("fork"))


@pytest.mark.slow
def test_an_episode_decides_the_same_alone_or_in_a_batch(fork_policy) -> None:
    config = preset("caps_always", n_mcmc=3)
    batched = run_episodes("fork", fork_policy, config, [3, 4, 5], batch_size=3)
    alone = run_episodes("fork", fork_policy, config, [3, 4, 5], batch_size=1)
    key = lambda r: (r.seed, r.success, r.steps, r.chunks, r.accepted, r.changed_chunks)  # noqa: E731
    assert [key(r) for r in batched] == [key(r) for r in alone]


def test_events_add_up_to_the_episode_summaries(fork_policy) -> None:
    events = []
    config = preset("caps", gamma=0.0, n_mcmc=4)  # gamma 0: every chunk is gated
    results = run_episodes("fork", fork_policy, config, [0, 1], sinks=[events.append], lookahead=True)
    for result in results:
        mine = [e for e in events if getattr(e, "episode", None) == result.episode]
        assert isinstance(mine[0], EpisodeStarted) and isinstance(mine[-1], EpisodeEnded)
        chunks = [e for e in mine if isinstance(e, ChunkDecided)]
        steps = [e for e in mine if isinstance(e, StepTaken)]
        assert len(chunks) == result.chunks == result.gated_chunks
        assert len(steps) == result.steps
        assert [s.step for s in steps] == list(range(result.steps))
        assert all(c.proposals.shape[0] == 4 and c.ghost_paths.shape == (4, max(c.actions.shape[0], GHOST_HORIZON), 3) for c in chunks)
        decode = fork_policy.action_tokenizer.decode  # every chunk's actions are its tokens, decoded
        for c in chunks:
            for tokens, actions in ((c.tokens[None], c.actions[None]), (c.greedy_tokens[None], c.greedy_actions[None]),
                                    (c.proposals, c.proposal_actions)):  # fmt: skip
                assert actions.dtype == np.float32
                np.testing.assert_array_equal(actions, decode(torch.as_tensor(tokens)).numpy())
        assert sum(int(c.accepted.sum()) for c in chunks) == result.accepted
        assert chunks[0].step == 0 and all(b.step - a.step == a.actions.shape[0] for a, b in zip(chunks, chunks[1:]))


def test_a_chunk_whose_gate_did_not_fire_has_empty_system2_fields_of_the_same_dtypes(fork_policy) -> None:
    events = []
    run_episodes("fork", fork_policy, preset("caps", gamma=1.6, n_mcmc=3), [0, 5], sinks=[events.append], batch_size=2)
    chunks = [e for e in events if isinstance(e, ChunkDecided)]
    calm, gated = [c for c in chunks if not c.gate_fired], [c for c in chunks if c.gate_fired]
    assert calm and gated
    fields = ("proposals", "proposal_actions", "cut", "logp_new", "logp_old", "logq_fwd", "logq_rev", "accept_prob", "accepted")
    for c in calm:
        assert c.proposals.shape == (0, c.tokens.shape[0]) and c.proposal_actions.shape == (0, *c.actions.shape)
        assert all(len(getattr(c, f)) == 0 for f in fields)
    for f in fields:
        assert {getattr(c, f).dtype for c in chunks} == {getattr(gated[0], f).dtype}, f
    assert all(len(c.cut) == 3 for c in gated)


def test_ghost_paths_rolled_out_from_the_attached_states_are_the_loops_own(fork_policy) -> None:
    """A sink stage (in the recording process) computes the same ghost paths as the loop itself, at the same horizon."""
    import numpy as np

    from capsviz.sinks import GhostPaths

    config = preset("caps", gamma=0.0, n_mcmc=3)
    in_loop, staged, raw = [], [], []
    run_episodes("fork", fork_policy, config, [2], sinks=[in_loop.append], lookahead=True)
    run_episodes("fork", fork_policy, config, [2], sinks=[raw.append, GhostPaths(staged.append, GHOST_HORIZON)])
    ours = [e for e in in_loop if isinstance(e, ChunkDecided)]
    theirs = [e for e in staged if isinstance(e, ChunkDecided)]
    assert len(ours) == len(theirs) > 0
    assert all(e.sim_state is not None and e.ghost_paths is None for e in raw if isinstance(e, ChunkDecided))
    for a, b in zip(ours, theirs, strict=True):
        np.testing.assert_array_equal(a.sim_state, b.sim_state)
        np.testing.assert_array_equal(a.ghost_paths, b.ghost_paths)
        np.testing.assert_array_equal(a.executed_path, b.executed_path)
        np.testing.assert_array_equal(a.greedy_path, b.greedy_path)


def test_settings_changed_mid_episode_are_announced_and_recorded(fork_policy, tmp_path) -> None:
    from capsviz.sinks.run_dir import RunRecorder, episode_file
    from capsviz.trace.rrd import read_episode

    events = []
    sink = RunRecorder(tmp_path, "run-config")()
    loop = ControlLoop("fork", fork_policy, preset("greedy"), [0], sinks=[events.append, sink], method="greedy")
    loop.step()  # chunk 0 decided greedily
    while not loop.chunk_boundary:
        loop.step()
    loop.config, loop.method = preset("caps_always", n_mcmc=3), "caps_always"
    while not loop.done:
        loop.step()
    sink.close("run ended")

    changes = [e for e in events if isinstance(e, ConfigChanged)]
    assert len(changes) == 1  # once, not at every later chunk
    change = changes[0]
    assert change.chunk == 1 and change.method == "caps_always"
    assert change.changes["method"] == ("greedy", "caps") and change.changes["gate"][1] == "always"
    assert change.changes["n_mcmc"][1] == 3
    later = [e for e in events if isinstance(e, ChunkDecided) and e.chunk >= 1]
    assert events.index(change) < events.index(later[0]) and all(c.proposals.shape[0] == 3 for c in later)

    recorded = read_episode(tmp_path / episode_file(0)).config_changes
    assert [(c.chunk, c.step, c.method, c.changes) for c in recorded] == [(1, change.step, "caps_always", change.changes)]


def test_wilson_interval_brackets_the_proportion() -> None:
    low, high = wilson_interval(50, 100)
    assert low < 0.5 < high and math.isclose(low + high, 1.0, rel_tol=1e-9)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == 1.0


@pytest.mark.slow
def test_evaluation_pairs_methods_by_seed_and_counts_wins_and_losses(fork_policy) -> None:
    from capsviz.apps.evaluate import evaluate

    results, gamma, _ = evaluate("fork", fork_policy, ("greedy", "best_of_n"), episodes=6, n_mcmc=4, gamma=1.5, progress=False)
    greedy, best = results
    assert gamma == 1.5 and greedy.episodes == best.episodes == 6
    assert greedy.wins_vs_greedy == greedy.losses_vs_greedy == 0
    assert best.successes - greedy.successes == best.wins_vs_greedy - best.losses_vs_greedy
    assert greedy.trigger_rate == 0.0 and best.trigger_rate == 1.0


def test_eval_command_names_a_bad_task_or_method(capsys) -> None:
    from capsviz.cli import main

    assert main(["eval", "--task", "nosuch"]) == 2
    assert "unknown task 'nosuch'; valid tasks: fork, sequential, stack, sort" in capsys.readouterr().err
    assert main(["eval", "--task", "fork", "--methods", "beam"]) == 2
    assert "unknown method 'beam'" in capsys.readouterr().err


def test_evaluation_runs_in_a_users_scene(tmp_path, fork_policy) -> None:
    """``scene``: every method runs in the user's MJCF. A box on the puck's start position (it collides, as the
    walls do) fails every episode, where the bundled scene lets best-of-N succeed."""
    from capsviz.apps.evaluate import evaluate
    from capsviz.sim import scene_path

    blocked = tmp_path / "blocked_fork.xml"
    box = '<geom name="block_start" type="box" pos="0 -0.2 0.015" size="0.06 0.06 0.02" contype="1" conaffinity="1"/>'
    blocked.write_text(scene_path("fork").read_text().replace("<worldbody>", f"<worldbody>{box}", 1))
    kwargs = dict(episodes=2, n_mcmc=4, gamma=1.5, progress=False)
    (bundled,), _, _ = evaluate("fork", fork_policy, ("best_of_n",), **kwargs)
    (inside,), _, _ = evaluate("fork", fork_policy, ("best_of_n",), scene=blocked, **kwargs)
    assert bundled.successes >= 1 and inside.successes == 0


def test_eval_command_refuses_a_scene_without_the_tasks_parts(tmp_path, capsys) -> None:
    from capsviz.cli import main

    plane = tmp_path / "plane.xml"
    plane.write_text('<mujoco><worldbody><geom type="plane" size="1 1 0.1"/></worldbody></mujoco>')
    assert main(["eval", "--task", "fork", "--scene", str(plane), "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("capsviz eval: ") and str(plane) in err and "it has no body 'puck'" in err and err.count("\n") == 1


@pytest.mark.slow
@pytest.mark.parametrize("horizon", [None, GHOST_HORIZON])
def test_the_recording_stage_rolls_ghost_paths_out_to_the_horizon_asked_the_chunk_alone_by_default(fork_policy, horizon) -> None:
    """``capsviz record`` rolls the paths out in its recording process (``GhostPaths``); the loop's own
    lookahead, as ``live`` uses it, covers ``GHOST_HORIZON``: the recording stage matches it when asked to."""
    from capsviz.sinks import GhostPaths

    config = preset("caps", gamma=0.0, n_mcmc=2)
    bare, looked = [], []
    run_episodes("fork", fork_policy, config, [0], sinks=[bare.append])
    run_episodes("fork", fork_policy, config, [0], sinks=[looked.append], lookahead=True)
    staged: list = []
    stage = GhostPaths(staged.append, horizon)
    for event in bare:
        stage(event)
    chunks = [e for e in staged if isinstance(e, ChunkDecided)]
    loop_paths = [e for e in looked if isinstance(e, ChunkDecided)]
    assert chunks and len(chunks) == len(loop_paths)
    for c, l in zip(chunks, loop_paths):
        steps = c.actions.shape[0] if horizon is None else max(c.actions.shape[0], horizon)
        assert c.ghost_paths.shape == (2, steps, 3) and c.executed_path.shape == (steps, 3)
        np.testing.assert_array_equal(c.executed_path, l.executed_path[:steps])  # the loop's own roll-out, cut to it
