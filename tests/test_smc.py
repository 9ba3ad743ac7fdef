"""System 2 by sequential Monte Carlo reaches the power distribution p(tau)^alpha as its particles grow.

Checked by enumeration on small tabular models: the distribution of the picked chunk over many seeds is
compared with the exact p^alpha; a sampler with a wrong weight must fail the same check.
"""

from __future__ import annotations

import pytest
import torch

from capsviz.caps import CapsConfig, TabularTokenModel, decode_chunk, preset
from capsviz.caps import smc as smc_module
from helpers import sweep

DRAWS = 20000


def picked_distribution(model: TabularTokenModel, config: CapsConfig, seed: int = 0) -> torch.Tensor:
    decision = decode_chunk(model, torch.zeros(DRAWS), config, seeds=torch.arange(DRAWS) + seed * DRAWS)
    index = model.chunk_index(decision.tokens)
    return torch.bincount(index, minlength=model.vocab_size**model.chunk_len).to(torch.float64) / DRAWS


def tv(p: torch.Tensor, q: torch.Tensor) -> float:
    return 0.5 * float((p - q).abs().sum())


@pytest.mark.parametrize("alpha", sweep([2.0, 4.0]))
@pytest.mark.parametrize(("vocab", "length", "table_seed"), sweep([(3, 3, 0), (4, 2, 1)]))
def test_the_picked_chunk_converges_to_the_power_distribution_as_particles_grow(alpha: float, vocab: int, length: int, table_seed: int) -> None:
    model = TabularTokenModel.random(vocab, length, torch.Generator().manual_seed(table_seed))
    target = model.power_distribution(alpha)
    distance = {k: tv(picked_distribution(model, preset("smc_always", alpha=alpha, n_mcmc=k)), target) for k in (1, 4, 64)}
    assert distance[64] < 0.03, distance
    assert distance[64] < distance[1], distance  # one particle is plain sampling at temperature 1 / alpha


@pytest.mark.slow
def test_a_proposal_at_temperature_1_is_reweighted_to_the_same_target() -> None:
    model = TabularTokenModel.random(3, 3, torch.Generator().manual_seed(2))
    config = preset("smc_always", alpha=3.0, n_mcmc=64, proposal_temperature=1.0)
    assert tv(picked_distribution(model, config), model.power_distribution(3.0)) < 0.03


def test_the_same_check_catches_particles_that_are_never_reweighted(monkeypatch: pytest.MonkeyPatch) -> None:
    model = TabularTokenModel.random(3, 3, torch.Generator().manual_seed(0))
    monkeypatch.setattr(smc_module, "incremental_log_weight", lambda alpha, lp, lq: torch.zeros_like(lp))
    empirical = picked_distribution(model, preset("smc_always", alpha=4.0, n_mcmc=64))
    assert tv(empirical, model.power_distribution(4.0)) > 0.06


def test_an_item_decides_alike_alone_and_in_a_batch_and_with_or_without_the_cache() -> None:
    model = TabularTokenModel.random(4, 4, torch.Generator().manual_seed(5))
    config = preset("smc_always", n_mcmc=16)
    batch = decode_chunk(model, torch.zeros(12), config, seeds=torch.arange(12) * 31)
    uncached = decode_chunk(model, torch.zeros(12), config.with_(use_prefix_cache=False), seeds=torch.arange(12) * 31)
    assert torch.equal(batch.tokens, uncached.tokens)
    for b in range(12):
        alone = decode_chunk(model, torch.zeros(1), config, seeds=batch.seeds[b : b + 1])
        assert torch.equal(alone.tokens[0], batch.tokens[b])
        assert torch.equal(alone.system2.proposal[:, 0], batch.system2.proposal[:, b])


def test_its_trace_holds_the_particles_and_marks_the_one_executed() -> None:
    model = TabularTokenModel.random(4, 3, torch.Generator().manual_seed(6))
    decision = decode_chunk(model, torch.zeros(8), preset("smc_always", n_mcmc=10), seeds=torch.arange(8))
    trace = decision.system2
    assert trace.proposal.shape == (10, 8, 3) and bool((trace.cut == 0).all())
    assert torch.equal(trace.accepted.sum(0), torch.ones(8, dtype=torch.int64))
    picked = trace.proposal[trace.accepted.to(torch.int64).argmax(0), torch.arange(8)]
    assert torch.equal(picked, decision.tokens)
    torch.testing.assert_close(trace.logp_new, model.chunk_log_prob(trace.proposal.reshape(-1, 3)).view(10, 8).to(torch.float64))
    assert decision.model_calls == 3 + 2  # System 1 (L calls) + one pass of L - 1 extends


def test_gated_smc_runs_only_where_the_gate_fires() -> None:
    model = TabularTokenModel.random(4, 3, torch.Generator().manual_seed(7))
    decision = decode_chunk(model, torch.zeros(6), preset("caps_smc", gamma=1e9, n_mcmc=8), seeds=torch.arange(6))
    assert not bool(decision.gate_fired.any())
    assert torch.equal(decision.tokens, decision.greedy_tokens)


@pytest.mark.slow
def test_on_the_negative_pivotal_window_many_particles_reach_the_power_distributions_first_action() -> None:
    eps, eps_bad, futures, alpha = 0.4, 0.6, 4, 4.0
    model = TabularTokenModel.pivotal_window(eps, eps_bad, futures)
    exact = eps**alpha / (eps**alpha + futures ** (1 - alpha) * eps_bad**alpha)  # p^alpha's mass on a_good
    decision = decode_chunk(model, torch.zeros(4000), preset("smc_always", alpha=alpha, n_mcmc=256), seeds=torch.arange(4000))
    from capsviz.caps.tabular import PIVOT_GOOD

    assert abs(float((decision.tokens[:, 0] == PIVOT_GOOD).double().mean()) - exact) < 0.03


# -- variable-length chunks (a stop token ends the chunk; docs/variable-length-chunks.md) ------------------------
# SMC runs on the padded model (``capsviz.caps.stopping``): past a particle's stop every position is a point mass
# on the stop token, whose weight increment is exactly 0, so the weights hold the stop token's own factor and
# nothing after it, and the picked chunk's distribution converges to p(tau)^alpha over variable-length chunks.


def stop_model(vocab: int, length: int, table_seed: int, stop: int) -> TabularTokenModel:
    return TabularTokenModel.random(vocab, length, torch.Generator().manual_seed(table_seed), stop_token=stop)


@pytest.mark.slow
@pytest.mark.parametrize(("vocab", "length", "table_seed", "stop", "alpha"), sweep([(3, 3, 0, 2, 2.0), (4, 3, 1, 0, 2.0), (4, 3, 1, 0, 4.0)]))
def test_on_variable_length_chunks_the_picked_chunk_converges_to_the_power_distribution(vocab: int, length: int, table_seed: int,
                                                                                         stop: int, alpha: float) -> None:  # fmt: skip
    from capsviz.caps.stopping import chunk_lengths

    model = stop_model(vocab, length, table_seed, stop)
    target = model.power_distribution(alpha)
    assert chunk_lengths(model.all_chunks()[target > 0.05], stop).unique().numel() >= 2  # much mass on several lengths
    distance = {k: tv(picked_distribution(model, preset("smc_always", alpha=alpha, n_mcmc=k)), target) for k in (1, 64)}
    assert distance[64] < 0.03, distance
    assert distance[64] < distance[1], distance


@pytest.mark.slow
def test_on_variable_length_chunks_a_proposal_at_temperature_1_is_reweighted_to_the_same_target() -> None:
    model = stop_model(3, 3, 0, 2)  # p^4 puts 62% of its mass on one-token chunks, which T = 1/4 rarely proposes
    config = preset("smc_always", alpha=4.0, n_mcmc=64, proposal_temperature=1.0)
    assert tv(picked_distribution(model, config), model.power_distribution(4.0)) < 0.03


@pytest.mark.slow
@pytest.mark.parametrize(("vocab", "length", "table_seed", "stop"), sweep([(3, 3, 0, 2), (4, 3, 1, 0)]))
def test_the_same_check_catches_weights_without_the_stop_tokens_factor(monkeypatch: pytest.MonkeyPatch, vocab: int, length: int,
                                                                        table_seed: int, stop: int) -> None:  # fmt: skip
    """A sampler whose particles stop for free: the increment of the token that ends a chunk is dropped (the
    tokens just drawn are seen through the sampler's own draw)."""
    from capsviz.caps import rng

    model = stop_model(vocab, length, table_seed, stop)
    drawn: dict[str, torch.Tensor] = {}
    draw = rng.sample_categorical

    def remember(log_probs: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        drawn["tokens"] = draw(log_probs, u)
        return drawn["tokens"]

    monkeypatch.setattr(rng, "sample_categorical", remember)
    monkeypatch.setattr(smc_module, "incremental_log_weight", lambda alpha, lp, lq: torch.where(drawn["tokens"] == stop, 0.0, alpha * lp - lq))
    assert tv(picked_distribution(model, preset("smc_always", alpha=2.0, n_mcmc=64)), model.power_distribution(2.0)) > 0.08


def test_on_variable_length_chunks_the_trace_scores_each_particle_by_its_own_length() -> None:
    from capsviz.caps.stopping import chunk_lengths

    model = stop_model(4, 3, 1, 0)
    decision = decode_chunk(model, torch.zeros(8), preset("smc_always", n_mcmc=10), seeds=torch.arange(8))
    particles = decision.system2.proposal
    assert chunk_lengths(particles, 0).unique().numel() > 1
    after = torch.arange(3) >= chunk_lengths(particles, 0).unsqueeze(-1)
    assert bool((particles[after] == 0).all())  # filled with the stop token after each particle's end
    expected = model.chunk_log_prob(particles.reshape(-1, 3)).view(10, 8).to(torch.float64)
    torch.testing.assert_close(decision.system2.logp_new, expected)
    assert bool(torch.isfinite(expected).all())
