"""The fast System 2 (batched, pre-fetching, cached MH) decides exactly as the paper's algorithm as written.

``capsviz.caps.reference.reference_mh`` runs one chain, one proposal at a time, on full prefixes; every
item of a ``decode_chunk`` batch must make the same cut, proposal, acceptance and chain move at every
iteration, whatever the batch, the pre-fetch tree, the cache and the gate.
"""

from __future__ import annotations

import pytest
import torch

from capsviz.caps import CapsConfig, TabularTokenModel, decode_chunk
from capsviz.caps.reference import reference_mh
from capsviz.caps.stopping import chunk_lengths
from capsviz.policy import ActionTokenTransformer, TransformerConfig
from helpers import sweep


def tabular(seed: int, vocab: int, length: int) -> TabularTokenModel:
    return TabularTokenModel.random(vocab, length, torch.Generator().manual_seed(seed))


def transformer(batch: int) -> tuple[ActionTokenTransformer, dict[str, torch.Tensor]]:
    """A random float64 transformer (float64 so that cached and uncached logits agree to rounding)."""
    torch.manual_seed(1)
    model = ActionTokenTransformer(TransformerConfig(state_dim=6, vocab_size=17, chunk_len=6, d_model=32, n_layers=2)).double().eval()
    context = {"state": torch.randn(batch, 6, dtype=torch.float64), "instruction": torch.randint(1, 20, (batch, 5))}
    return model, context


def item(context: torch.Tensor | dict[str, torch.Tensor], b: int) -> torch.Tensor | dict[str, torch.Tensor]:
    if isinstance(context, dict):
        return {k: v[b : b + 1] for k, v in context.items()}
    return context[b : b + 1]


def assert_item_follows_the_reference(model, context, config: CapsConfig, decision, b: int) -> None:
    ref = reference_mh(model, item(context, b), config, int(decision.seeds[b]))
    trace = decision.system2
    assert torch.equal(decision.greedy_tokens[b], ref.greedy)
    assert torch.equal(trace.cut[:, b], ref.cut), f"item {b}: cuts differ"
    assert torch.equal(trace.proposal[:, b], ref.proposal), f"item {b}: proposals differ"
    assert torch.equal(trace.accepted[:, b], ref.accepted), f"item {b}: acceptances differ"
    assert torch.equal(trace.chain[:, b], ref.chain), f"item {b}: chain moves differ"
    torch.testing.assert_close(trace.accept_prob[:, b], ref.accept_prob, rtol=0, atol=1e-9)
    assert torch.equal(decision.tokens[b], ref.chain[-1])


CONFIGS = [
    CapsConfig(alpha=2.0, gate="always", n_mcmc=5),
    CapsConfig(alpha=4.0, gate="always", n_mcmc=12),  # more iterations than one pass pre-fetches
    CapsConfig(alpha=1.0, gate="always", n_mcmc=7),
    CapsConfig(alpha=3.0, gate="always", n_mcmc=6, cut_probs=(0.5, 0.3, 0.1, 0.1)),
    CapsConfig(alpha=2.0, gate="always", n_mcmc=6, proposal_temperature=1.0),
    CapsConfig(alpha=2.0, gate="always", n_mcmc=9, prefetch=3, prefetch_depth=2),
    CapsConfig(alpha=2.0, gate="always", n_mcmc=8, use_prefix_cache=False),
    CapsConfig(alpha=3.0, gate="always", n_mcmc=8, proposal_temperature="alpha"),  # the paper's Algorithm 1
    CapsConfig(alpha=3.0, gate="always", n_mcmc=8, proposal_temperature="alpha", use_prefix_cache=False),
]


@pytest.mark.parametrize("config", CONFIGS, ids=lambda c: f"a{c.alpha}-n{c.n_mcmc}-cut{c.cut_probs is not None}-T{c.proposal_temperature}-pf{c.prefetch}-cache{c.use_prefix_cache}")
@pytest.mark.parametrize(("table_seed", "vocab"), sweep([(0, 3), (1, 5)]))
def test_every_item_of_a_batch_makes_the_reference_chains_choices(config: CapsConfig, table_seed: int, vocab: int) -> None:
    model = tabular(table_seed, vocab, length=4)
    context = torch.zeros(24)
    decision = decode_chunk(model, context, config, seeds=torch.arange(24) * 7919 + table_seed)
    for b in range(24):
        assert_item_follows_the_reference(model, context, config, decision, b)


def test_gated_items_follow_the_reference_and_the_others_keep_their_greedy_chunk() -> None:
    model, context = transformer(batch=16)
    probe = decode_chunk(model, context, CapsConfig(gate="always", n_mcmc=1), seeds=torch.arange(16))
    gamma = float(probe.gate_value.median())
    config = CapsConfig(alpha=2.0, gate="mean_entropy", gamma=gamma, n_mcmc=6)
    decision = decode_chunk(model, context, config, seeds=torch.arange(16))
    fired = decision.gate_fired.nonzero().squeeze(1).tolist()
    assert 0 < len(fired) < 16  # the check covers both kinds of item
    for b in range(16):
        if b in fired:
            assert_item_follows_the_reference(model, context, config, decision, b)
        else:
            assert torch.equal(decision.tokens[b], decision.greedy_tokens[b])


@pytest.mark.slow
def test_a_neural_policy_with_its_prefix_cache_makes_the_reference_chains_choices() -> None:
    model, context = transformer(batch=10)
    config = CapsConfig(alpha=2.0, gate="always", n_mcmc=10)
    decision = decode_chunk(model, context, config, seeds=torch.arange(10) + 100)
    for b in range(10):
        assert_item_follows_the_reference(model, context, config, decision, b)


def test_the_comparison_catches_a_chain_that_ignores_the_reverse_proposal(monkeypatch: pytest.MonkeyPatch) -> None:
    from capsviz.caps import mh as mh_module

    monkeypatch.setattr(mh_module, "acceptance_log_ratio", lambda alpha, new, old, fwd, rev: alpha * (new - old) - fwd)
    model, config = tabular(0, 3, length=4), CapsConfig(alpha=4.0, gate="always", n_mcmc=12)
    decision = decode_chunk(model, torch.zeros(24), config, seeds=torch.arange(24) * 7919)
    failures = 0
    for b in range(24):
        try:
            assert_item_follows_the_reference(model, torch.zeros(24), config, decision, b)
        except AssertionError:
            failures += 1
    assert failures > 0


# -- variable-length chunks: a stop token ends the chunk, the cut falls within it --------------------------

VARIABLE_CONFIGS = [
    CapsConfig(alpha=2.0, gate="always", n_mcmc=12),
    CapsConfig(alpha=3.0, gate="always", n_mcmc=6, cut_probs=(0.5, 0.3, 0.1, 0.1)),
    CapsConfig(alpha=2.0, gate="always", n_mcmc=9, prefetch=3, prefetch_depth=2),
    CapsConfig(alpha=2.0, gate="always", n_mcmc=8, use_prefix_cache=False),
    CapsConfig(alpha=3.0, gate="always", n_mcmc=8, proposal_temperature="alpha"),
    CapsConfig(alpha=3.0, gate="always", n_mcmc=8, proposal_temperature="alpha", use_prefix_cache=False),
]


@pytest.mark.slow
@pytest.mark.parametrize("config", VARIABLE_CONFIGS, ids=lambda c: f"a{c.alpha}-n{c.n_mcmc}-cut{c.cut_probs is not None}-T{c.proposal_temperature}-pf{c.prefetch}-cache{c.use_prefix_cache}")
@pytest.mark.parametrize(("table_seed", "vocab", "stop"), sweep([(0, 3, 2), (1, 5, 0)]))
def test_variable_length_chains_make_the_reference_chains_choices(config: CapsConfig, table_seed: int, vocab: int, stop: int) -> None:
    model = TabularTokenModel.random(vocab, 4, torch.Generator().manual_seed(table_seed), stop_token=stop)
    decision = decode_chunk(model, torch.zeros(24), config, seeds=torch.arange(24) * 7919 + table_seed)
    assert chunk_lengths(decision.system2.chain, stop).unique().numel() > 1  # the chains visit chunks of several lengths
    for b in range(24):
        assert_item_follows_the_reference(model, torch.zeros(24), config, decision, b)


@pytest.mark.slow
def test_the_comparison_catches_a_variable_length_chain_without_the_cut_term(monkeypatch: pytest.MonkeyPatch) -> None:
    from capsviz.caps import mh as mh_module

    monkeypatch.setattr(mh_module, "cut_log_prob", lambda cdf, cut, lengths: torch.zeros(cut.shape, dtype=torch.float64))
    model = TabularTokenModel.random(3, 4, torch.Generator().manual_seed(0), stop_token=2)
    config = CapsConfig(alpha=2.0, gate="always", n_mcmc=12)
    decision = decode_chunk(model, torch.zeros(24), config, seeds=torch.arange(24) * 7919)
    failures = 0
    for b in range(24):
        try:
            assert_item_follows_the_reference(model, torch.zeros(24), config, decision, b)
        except AssertionError:
            failures += 1
    assert failures > 0
