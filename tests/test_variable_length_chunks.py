"""Variable-length chunks (a stop token ends the chunk): decided on [L] tensors filled with the stop token
after the end, recorded in a real .rrd with the stop token, read back and summarised with their lengths.
The exactness of MH on such chunks is checked in test_caps_exactness.py and test_mh_reference.py."""

from __future__ import annotations

import dataclasses
import uuid
from pathlib import Path

import numpy as np
import pytest
import torch

from capsviz.caps import CapsConfig, CapsInputError, TabularTokenModel, decode_chunk, preset
from capsviz.caps.stopping import chunk_lengths
from capsviz.policy import ActionTokenTransformer, TransformerConfig

STOP = 32


def stopping_transformer() -> tuple[ActionTokenTransformer, dict[str, torch.Tensor]]:
    """A random float64 transformer over 33 tokens (L = 8) whose token 32 ends a chunk, made likely enough
    that chunks of many lengths occur."""
    torch.manual_seed(4)
    model = ActionTokenTransformer(TransformerConfig(state_dim=6, vocab_size=33, chunk_len=8, d_model=32, n_layers=1)).double().eval()
    with torch.no_grad():
        model.head.bias[STOP] += 1.0
    model.stop_token = STOP
    context = {"state": torch.randn(16, 6, dtype=torch.float64), "instruction": torch.randint(1, 20, (16, 5))}
    return model, context


def assert_filled_after_the_end(tokens: torch.Tensor) -> None:
    """Every position after a chunk's first stop token holds the stop token."""
    lengths = chunk_lengths(tokens, STOP)
    after = torch.arange(tokens.shape[-1]) >= lengths.unsqueeze(-1)
    assert bool((tokens[after] == STOP).all())


def test_chunks_end_at_the_stop_token_and_hold_it_after_the_end() -> None:
    model, context = stopping_transformer()
    decision = decode_chunk(model, context, CapsConfig(alpha=2.0, gate="always", n_mcmc=6), seeds=torch.arange(16))
    assert decision.stop_token == STOP
    assert decision.lengths.unique().numel() > 2  # chunks of several lengths
    for tokens in (decision.tokens, decision.greedy_tokens, decision.system2.proposal.flatten(0, 1), decision.system2.chain.flatten(0, 1)):
        assert_filled_after_the_end(tokens)
    # a filled position is certain: entropy 0 along the greedy chunk after its end
    after = torch.arange(8) >= chunk_lengths(decision.greedy_tokens, STOP).unsqueeze(1)
    assert bool((decision.entropy[after].abs() < 1e-12).all())


def test_without_a_stop_token_every_chunk_holds_L_tokens() -> None:
    model, context = stopping_transformer()
    model.stop_token = None
    decision = decode_chunk(model, context, preset("greedy"), seeds=torch.arange(16))
    assert decision.stop_token is None and bool((decision.lengths == 8).all())


@pytest.mark.parametrize("config", [preset("caps_always", n_mcmc=8), preset("best_of_n", n_mcmc=5), preset("sample")], ids=lambda c: c.method)
def test_variable_length_decisions_with_the_cache_are_those_without(config: CapsConfig) -> None:
    model, context = stopping_transformer()
    cached = decode_chunk(model, context, config, seeds=torch.arange(16) * 31)
    uncached = decode_chunk(model, context, config.with_(use_prefix_cache=False), seeds=torch.arange(16) * 31)
    assert torch.equal(cached.tokens, uncached.tokens) and torch.equal(cached.system2.chain, uncached.system2.chain)
    assert torch.allclose(cached.system2.accept_prob, uncached.system2.accept_prob, atol=1e-9, equal_nan=True)


def test_a_variable_length_batch_decides_as_its_items_alone() -> None:
    model, context = stopping_transformer()
    config = CapsConfig(alpha=2.0, gate="always", n_mcmc=6)
    batch = decode_chunk(model, context, config, generator=torch.Generator().manual_seed(9))
    for b in range(16):
        single = decode_chunk(model, {k: v[b : b + 1] for k, v in context.items()}, config, seeds=batch.seeds[b : b + 1])
        assert torch.equal(single.system2.chain[:, 0], batch.system2.chain[:, b])


def test_a_stop_token_outside_the_vocabulary_or_a_cut_distribution_without_cut_0_is_refused() -> None:
    model = TabularTokenModel.random(3, 3, torch.Generator().manual_seed(0), stop_token=3)
    with pytest.raises(CapsInputError, match=r"stop_token must be None or a token id in \[0, vocab_size\) \(got 3\)"):
        decode_chunk(model, torch.zeros(2), preset("greedy"))
    model.stop_token = 2
    with pytest.raises(CapsInputError, match=r"cut_probs\[0\] must be > 0"):
        decode_chunk(model, torch.zeros(2), CapsConfig(gate="always", cut_probs=(0.0, 0.5, 0.5)))


def record(path: Path, events) -> Path:
    import rerun as rr

    from capsviz.sinks import APPLICATION_ID, DefaultBlueprint, RerunSink, build_blueprint

    blueprint = DefaultBlueprint(build_blueprint(), APPLICATION_ID)

    def open_recording(e) -> rr.RecordingStream:
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=str(uuid.uuid4()))
        blueprint.save(rec, path)
        return rec

    sink = RerunSink(open_recording)
    for event in events:
        sink(event)
    sink.close("test ended")
    return path


def variable_length_events(stop_token: int | None):
    """A synthetic fork episode (L = 8: 4 actions of 2 dims) whose chunks and proposals are real decisions of
    the stop-token transformer, one context per chunk."""
    from capsviz.bench.inspect import synthetic_events
    from capsviz.runtime.events import ChunkDecided, EpisodeStarted

    model, context = stopping_transformer()
    decision = decode_chunk(model, context, CapsConfig(alpha=2.0, gate="always", n_mcmc=3), seeds=torch.arange(16))
    for event in synthetic_events("fork", steps=32, n_mcmc=3):
        if isinstance(event, EpisodeStarted):
            event = dataclasses.replace(event, stop_token=stop_token)
        elif isinstance(event, ChunkDecided):
            c = event.chunk
            event = dataclasses.replace(event, tokens=decision.tokens[c].numpy(), greedy_tokens=decision.greedy_tokens[c].numpy(),
                                        proposals=decision.system2.proposal[:, c].numpy())  # fmt: skip
        yield event
    yield decision


def test_a_recording_keeps_the_stop_token_and_inspect_reports_the_chunk_lengths(tmp_path: Path) -> None:
    from capsviz.inspect.summary import format_report, summarize, summarize_run
    from capsviz.trace.rrd import read_episode

    events = list(variable_length_events(STOP))
    decision = events.pop()
    trace = read_episode(record(tmp_path / "variable.rrd", events))
    assert trace.started.stop_token == STOP
    recorded = np.stack([c.tokens for c in trace.chunks])
    assert np.array_equal(recorded, decision.tokens[: len(trace.chunks)].numpy())
    assert np.array_equal(trace.chunks[0].proposals, decision.system2.proposal[:, 0].numpy())
    lengths = decision.lengths[: len(trace.chunks)].tolist()
    summary = summarize(trace)
    assert summary.chunk_tokens == (min(lengths), max(lengths), pytest.approx(sum(lengths) / len(lengths)))
    assert summary.chunk_tokens[0] < summary.chunk_tokens[1]
    report = format_report(summarize_run([trace]))
    assert f"episode 0: {sum(lengths) / len(lengths):.1f} on average, {min(lengths)} to {max(lengths)}" in report


def test_a_fixed_length_recording_has_no_stop_token_and_no_length_line(tmp_path: Path) -> None:
    from capsviz.inspect.summary import format_report, summarize, summarize_run
    from capsviz.trace.rrd import read_episode

    events = list(variable_length_events(None))[:-1]
    trace = read_episode(record(tmp_path / "fixed.rrd", events))
    assert trace.started.stop_token is None and summarize(trace).chunk_tokens is None
    assert "variable-length chunks" not in format_report(summarize_run([trace]))
