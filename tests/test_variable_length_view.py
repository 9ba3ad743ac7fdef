"""Variable-length chunks (a stop token ends the chunk) recorded from real episodes and shown in the viser view.

The episodes are gymnasium's ``Reacher-v5`` under ``examples.gym_token_policy``'s stop-token policy
(chunks of 1 to 4 two-dim actions, 2 tokens each), run by capsviz's control loop (``--policy``'s ``ExternalPolicy``) and by
``capsviz.Recorder``. What is checked: the recording says the chunks end at a stop token, the stop token is
never executed as an action (a chunk's steps after its end hold its last action), and the view draws each
path over its own chunk's actions (the executed chunk, every proposal at its own length, the greedy chunk),
lists each proposal's length, and plots a selected proposal against the greedy chunk. The same view in a
real browser: tests/test_variable_length_browser.py.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch
import viser

import capsviz
from capsviz.caps import preset
from capsviz.policy.external import ExternalPolicy
from capsviz.policy.tokenizer import ActionTokenizer
from capsviz.runtime import ControlLoop
from capsviz.runtime.events import ChunkDecided, Event
from capsviz.trace import EpisodeTrace, TraceCollector
from capsviz.trace.lengths import own_actions, token_lengths
from capsviz.trace.rrd import read_run
from capsviz.viewer import TraceView
from capsviz.viewer.view import path_segments
from examples.gym_token_policy import N_BINS, STOP, make_stop_token_policy

REPO = Path(__file__).resolve().parents[1]
ENV_ID = "Reacher-v5"
DIMS = 2
"""Reacher's action dimensions: tokens per action."""
A = 4
"""Actions a chunk holds at most (8 tokens)."""


def loop_events(seed: int = 0, *, lookahead: bool = True) -> list[Event]:
    """One episode of the stop-token policy through capsviz's control loop (as ``--policy`` runs it)."""
    events: list[Event] = []
    policy = ExternalPolicy(make_stop_token_policy(), action_dim=DIMS)
    loop = ControlLoop(ENV_ID, policy, preset("caps_always", n_mcmc=6), [seed], sinks=[events.append], lookahead=lookahead)
    while not loop.done:
        loop.step()
    return events


def trace_of(events: list[Event]) -> EpisodeTrace:
    collector = TraceCollector("test")
    for event in events:
        collector(event)
    return collector.traces[0]


@pytest.fixture(scope="module")
def trace() -> EpisodeTrace:
    return trace_of(loop_events(seed=2))


@pytest.fixture(scope="module")
def view(trace: EpisodeTrace) -> Iterator[TraceView]:
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    view = TraceView(server)
    view.set_trace(trace)
    yield view
    server.stop()


def varied_chunk(trace: EpisodeTrace) -> ChunkDecided:
    """A chunk after the first step whose proposals have at least two lengths and whose executed chunk is short."""
    for c in trace.chunks:
        lengths = token_lengths(c.proposals, STOP)
        if c.step > 0 and len(np.unique(lengths)) >= 2 and own_actions(c.tokens, STOP, DIMS, A) < A:
            return c
    raise AssertionError("no chunk with proposals of several lengths and a short executed chunk")


def assert_each_chunk_executes_its_own_actions_then_holds_the_last(trace: EpisodeTrace) -> None:
    """Recorded actions (the policy's units, [-1, 1]): a chunk's own tokens' bins, then its last one held, so
    the stop token (id ``N_BINS``, past the last bin) is never read as an action."""
    centres = np.linspace(-1.0, 1.0, N_BINS, dtype=np.float32)
    held = 0
    for c in trace.chunks:
        n = int(token_lengths(c.tokens, STOP))
        own = int(own_actions(c.tokens, STOP, DIMS, len(c.actions)))
        assert own * DIMS == n - bool((c.tokens == STOP).any())  # the policy stops after whole actions only
        executed = np.stack([s.action for s in trace.steps[c.step : c.step + len(c.actions)]])
        expected = centres[c.tokens[: own * DIMS]].reshape(own, DIMS)
        np.testing.assert_allclose(executed[:own], expected[: len(executed)], atol=1e-6)
        if own:
            np.testing.assert_allclose(executed[own:], np.broadcast_to(expected[-1], executed[own:].shape), atol=1e-6)
            held += len(executed[own:])
    assert held > 0  # some chunk ended before its 4 steps


def test_the_loop_records_the_stop_token_and_never_executes_it(trace: EpisodeTrace) -> None:
    assert trace.started.stop_token == STOP and trace.started.tokens_per_action == DIMS
    assert_each_chunk_executes_its_own_actions_then_holds_the_last(trace)


def test_the_view_draws_each_path_over_its_own_chunk(trace: EpisodeTrace, view: TraceView) -> None:
    c = varied_chunk(trace)
    view.show(c.step)
    assert view.chunk is c and view._executed.visible and view._ghosts.visible and view._horizon.visible
    start = trace.steps[c.step - 1].ee_pos + view.path_offset
    own = {"executed": int(own_actions(c.tokens, STOP, DIMS, A)), "greedy": int(own_actions(c.greedy_tokens, STOP, DIMS, A))}
    np.testing.assert_allclose(view._executed.points, path_segments(c.executed_path[: own["executed"]] + view.path_offset, start), atol=1e-6)
    assert len(view._executed.points) == own["executed"] < A  # a short chunk: a short line, the rest dotted
    ghosts = [path_segments(path[:k] + view.path_offset, start) for path, k in zip(c.ghost_paths, own_actions(c.proposals, STOP, DIMS, A)) if k]
    np.testing.assert_allclose(view._ghosts.points, np.concatenate(ghosts), atol=1e-6)  # every proposal at its own length
    assert len({len(g) for g in ghosts}) >= 2
    if c.changed:
        np.testing.assert_allclose(view._greedy.points, path_segments(c.greedy_path[: own["greedy"]] + view.path_offset, start), atol=1e-6)
    assert f"the executed chunk is {int(token_lengths(c.tokens, STOP))} tokens" in view.path_legend.content


def test_the_proposal_table_lists_each_proposals_length_and_the_greedy_comparison_plots_it(trace: EpisodeTrace, view: TraceView) -> None:
    c = varied_chunk(trace)
    view.show(c.step)
    table = view.proposal_table.content
    assert f"executed {int(token_lengths(c.tokens, STOP))} tokens, greedy {int(token_lengths(c.greedy_tokens, STOP))}" in table
    rows = [line.split("|")[1:-1] for line in table.splitlines() if line.startswith("| ") and line[2].isdigit()]
    assert len(rows) == len(c.cut)
    lengths, own = token_lengths(c.proposals, STOP), own_actions(c.proposals, STOP, DIMS, A)
    for k, row in enumerate(rows):
        assert [int(x) for x in row[:4]] == [k, int(c.cut[k]), int(lengths[k]), int(own[k])]
    k = int(np.argmin(lengths))
    view.select(k)
    plot = view.actions_plot
    assert plot is not None and plot.visible
    for d in range(DIMS):  # per dimension: the proposal's line, then the greedy chunk's
        np.testing.assert_allclose(plot.data[1 + 2 * d], c.proposal_actions[k][:, d])
        np.testing.assert_allclose(plot.data[2 + 2 * d], c.greedy_actions[:, d])
    view.select(None)


def test_a_fixed_length_trace_keeps_its_table_and_legend(view: TraceView) -> None:
    from capsviz.bench.inspect import synthetic_events

    trace = trace_of(list(synthetic_events("fork", steps=24, n_mcmc=3)))
    view.set_trace(trace)
    try:
        c = next(c for c in trace.chunks if len(c.cut) and c.step > 0)
        view.show(c.step)
        assert "| iter | cut | log p new |" in view.proposal_table.content and "tokens" not in view.proposal_table.content
        assert "variable-length" not in view.path_legend.content
    finally:
        view.set_trace(trace_of(loop_events(seed=2)))


def test_a_recorder_with_the_bins_records_the_stop_token_and_its_view_draws_own_lengths(tmp_path: Path) -> None:
    env = gymnasium.make(ENV_ID, max_episode_steps=16)
    policy = make_stop_token_policy()
    bins = ActionTokenizer(N_BINS, action_dim=DIMS, actions_per_chunk=A, stop_token=STOP)
    with capsviz.Recorder(env, policy, bins, preset("caps_always", n_mcmc=4), out=tmp_path / "rec", task=ENV_ID, viser_port=0) as rec:
        obs, info = env.reset(seed=2)
        rec.start_episode(seed=2, obs=obs)
        done = terminated = False
        while not done:
            for action in rec.decide(torch.as_tensor(obs, dtype=torch.float32)[None]):
                obs, _, terminated, truncated, info = env.step(action)
                rec.step(action, obs=obs, info=info)
                if done := terminated or truncated:
                    break
        live = rec._view
        assert live.variable_length and "own steps" in live.proposal_table.content
        rec.end_episode(terminated=terminated, info=info)
    env.close()
    (trace,) = read_run(tmp_path / "rec")
    assert trace.started.stop_token == STOP and trace.started.tokens_per_action == DIMS
    assert_each_chunk_executes_its_own_actions_then_holds_the_last(trace)


@pytest.mark.slow
def test_record_and_inspect_summary_report_the_chunk_lengths_of_a_policy_with_a_stop_token(tmp_path: Path) -> None:
    env = os.environ | {"PYTHONPATH": str(REPO)}
    run = lambda *args: subprocess.run([sys.executable, "-m", "capsviz", *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=600)  # noqa: E731
    out = tmp_path / "varlen"
    done = run("record", "--env", ENV_ID, "--policy", "examples.gym_token_policy:make_stop_token_policy", "--episodes", "1",
               "--method", "caps_always", "--out", str(out))  # fmt: skip
    assert done.returncode == 0, done.stderr
    (trace,) = read_run(out)
    assert trace.started.stop_token == STOP and trace.started.tokens_per_action == DIMS
    lengths = token_lengths(np.stack([c.tokens for c in trace.chunks]), STOP)
    summary = run("inspect", str(out), "--summary")
    assert summary.returncode == 0, summary.stderr
    assert "variable-length chunks (tokens per executed chunk, stop token included):" in summary.stdout
    assert f"episode 0: {lengths.mean():.1f} on average, {lengths.min()} to {lengths.max()}" in summary.stdout


def test_the_proposal_table_names_the_temperature_its_suffixes_were_resampled_at(view: TraceView, trace: EpisodeTrace) -> None:
    chunk = next(c for c in trace.chunks if len(c.cut))
    assert trace.started.config["alpha"] == 2.0  # caps_always's default: the text's proposal at T = 1/2
    assert "resampled at T 0.5 (1/alpha: the paper's text)" in view.proposal_markdown(chunk).splitlines()[0]
