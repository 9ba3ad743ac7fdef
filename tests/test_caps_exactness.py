"""CAPS samples the power distribution p(tau)^alpha exactly: checked by enumeration on small models."""

from __future__ import annotations

import math

import pytest
import torch

from capsviz.caps import CapsConfig, TabularTokenModel, decode_chunk, preset
from capsviz.caps import mh as mh_module
from capsviz.caps.tabular import PIVOT_BAD, PIVOT_GOOD
from helpers import sweep

CHAINS, STEPS, BURN_IN = 4000, 60, 10
# A sharper target mixes more slowly from the greedy warm start (it must first leave the greedy mode).
SLOW_MIXING = {4.0: (1500, 300, 100)}


def run_length(alpha: float) -> tuple[int, int, int]:
    """(chains, MH steps, burn-in) long enough for the chain to forget its greedy start."""
    return SLOW_MIXING.get(alpha, (CHAINS, STEPS, BURN_IN))


def chain_histogram(model: TabularTokenModel, config: CapsConfig, seed: int) -> torch.Tensor:
    """Empirical distribution of the chunks visited by many chains after their burn-in."""
    chains, steps, burn_in = run_length(config.alpha)
    decision = decode_chunk(model, torch.zeros(chains), config.with_(n_mcmc=steps), seeds=torch.arange(chains) + seed * chains)
    visited = decision.system2.chain[burn_in:]  # [steps - burn_in, chains, L]
    index = model.chunk_index(visited).flatten()
    return torch.bincount(index, minlength=model.vocab_size**model.chunk_len).to(torch.float64) / index.numel()


def tv(p: torch.Tensor, q: torch.Tensor) -> float:
    return 0.5 * float((p - q).abs().sum())


@pytest.mark.parametrize("alpha", sweep([2.0, 1.0, 4.0]))
@pytest.mark.parametrize(("vocab", "length", "table_seed"), sweep([(3, 3, 0), (4, 2, 1), (2, 4, 2)]))
def test_long_chains_match_the_power_distribution(alpha: float, vocab: int, length: int, table_seed: int) -> None:
    model = TabularTokenModel.random(vocab, length, torch.Generator().manual_seed(table_seed))
    config = CapsConfig(alpha=alpha, gate="always")
    empirical = chain_histogram(model, config, seed=table_seed)
    assert tv(empirical, model.power_distribution(alpha)) < 0.02


def test_the_same_check_catches_a_sampler_without_the_hastings_term(monkeypatch: pytest.MonkeyPatch) -> None:
    model = TabularTokenModel.random(3, 3, torch.Generator().manual_seed(0))
    alpha = 4.0
    monkeypatch.setattr(
        mh_module,
        "acceptance_log_ratio",
        lambda alpha, logp_new, logp_old, logq_fwd, logq_rev: alpha * (logp_new - logp_old),
    )
    empirical = chain_histogram(model, CapsConfig(alpha=alpha, gate="always"), seed=0)
    assert tv(empirical, model.power_distribution(alpha)) > 0.1


@pytest.mark.parametrize("alpha", sweep([2.0, 4.0]))
@pytest.mark.parametrize(("vocab", "length", "table_seed"), sweep([(3, 3, 0), (4, 2, 1)]))
def test_algorithm_1s_exploring_proposal_keeps_the_chain_exact(alpha: float, vocab: int, length: int, table_seed: int) -> None:
    """The paper's Algorithm 1 resamples "with high temperature" (T = alpha, q ∝ p^(1/alpha)): another
    kernel, the same target, since the Hastings ratio uses q at the temperature the suffix was drawn at."""
    model = TabularTokenModel.random(vocab, length, torch.Generator().manual_seed(table_seed))
    config = CapsConfig(alpha=alpha, gate="always", proposal_temperature="alpha")
    assert config.temperature == alpha
    assert tv(chain_histogram(model, config, seed=table_seed), model.power_distribution(alpha)) < 0.02


@pytest.mark.parametrize(("drawn_at", "ratio_at"), [("alpha", "1/alpha"), ("1/alpha", "alpha")])
def test_the_same_check_catches_a_ratio_at_another_temperature_than_the_draws(monkeypatch: pytest.MonkeyPatch, drawn_at: str, ratio_at: str) -> None:
    """The suffixes drawn at one reading of the paper, the Hastings ratio's q at the other: not p^alpha."""
    alpha = 4.0
    model = TabularTokenModel.random(3, 3, torch.Generator().manual_seed(0))
    config = CapsConfig(alpha=alpha, gate="always", proposal_temperature=ratio_at)
    rescale = config.temperature / CapsConfig(alpha=alpha, proposal_temperature=drawn_at).temperature
    draw = mh_module.rng.sample_categorical  # called with log p / T at the ratio's T: rescaled to the draw's
    monkeypatch.setattr(mh_module.rng, "sample_categorical", lambda logits, u: draw(logits * rescale, u))
    assert tv(chain_histogram(model, config, seed=0), model.power_distribution(alpha)) > 0.1


@pytest.mark.slow
def test_a_non_uniform_cut_distribution_keeps_the_chain_exact() -> None:
    model = TabularTokenModel.random(3, 3, torch.Generator().manual_seed(3))
    config = CapsConfig(alpha=2.0, gate="always", cut_probs=(0.6, 0.3, 0.1))
    assert tv(chain_histogram(model, config, seed=3), model.power_distribution(2.0)) < 0.02


def test_with_alpha_1_and_proposal_temperature_1_every_proposal_is_accepted() -> None:
    model = TabularTokenModel.random(4, 3, torch.Generator().manual_seed(5))
    decision = decode_chunk(model, torch.zeros(64), CapsConfig(alpha=1.0, gate="always", n_mcmc=30), seeds=torch.arange(64))
    assert decision.config.temperature == 1.0
    assert bool(decision.system2.accepted.all())
    assert torch.allclose(decision.system2.accept_prob, torch.ones_like(decision.system2.accept_prob))
    assert int(decision.diagnostics.distinct_chunks.min()) > 1  # the chain really moved


def test_the_warm_start_gets_real_proposal_log_probs() -> None:
    """log q(old | new) of the greedy start is computed from its logits: never 0 for an uncertain model."""
    model = TabularTokenModel.random(3, 3, torch.Generator().manual_seed(6))
    decision = decode_chunk(model, torch.zeros(8), CapsConfig(alpha=2.0, gate="always", n_mcmc=1), seeds=torch.arange(8))
    assert bool((decision.system2.logq_rev[0] < 0).all())
    # and it equals the greedy suffix under the proposal distribution (temperature 1/alpha)
    cut = decision.system2.cut[0]
    table = model.table
    for b in range(8):
        greedy = decision.greedy_tokens[b].tolist()
        expected = 0.0
        for t in range(int(cut[b]), model.chunk_len):
            lq = torch.log_softmax(table[model.row_of(tuple(greedy[:t]))] * 2.0, -1)
            expected += float(lq[greedy[t]])
        assert math.isclose(float(decision.system2.logq_rev[0, b]), expected, rel_tol=1e-9)


# -- the paper's negative pivotal window (appendix on global sharpening) -----------------------------------

GOOD, BAD = PIVOT_GOOD, PIVOT_BAD
pivotal_window = TabularTokenModel.pivotal_window


def first_token_mass(model: TabularTokenModel, alpha: float, token: int) -> float:
    power = model.power_distribution(alpha)
    return float(power[model.all_chunks()[:, 0] == token].sum())


def test_greedy_takes_the_locally_likely_but_dispersed_action() -> None:
    model = pivotal_window(0.4, 0.6, 4)
    decision = decode_chunk(model, torch.zeros(1), CapsConfig(method="greedy"), seeds=torch.zeros(1, dtype=torch.int64))
    assert int(decision.tokens[0, 0]) == BAD


@pytest.mark.parametrize(("eps", "eps_bad", "n_futures"), sweep([(0.4, 0.6, 4), (0.3, 0.7, 4), (0.45, 0.55, 3)]))
def test_the_power_distribution_prefers_a_good_exactly_above_the_critical_alpha(eps: float, eps_bad: float, n_futures: int) -> None:
    """eps^a > N^(1-a) eps'^a  <=>  a > log N / (log N - log(eps'/eps)), solved exactly."""
    model = pivotal_window(eps, eps_bad, n_futures)
    critical = math.log(n_futures) / (math.log(n_futures) - math.log(eps_bad / eps))
    assert first_token_mass(model, critical - 0.01, GOOD) < 0.5 < first_token_mass(model, critical + 0.01, GOOD)


def test_the_papers_closed_form_threshold_is_only_a_first_order_approximation() -> None:
    """The paper states the flip at a > log(eps'/eps)/log N + 1. Solving its own inequality gives
    log N / (log N - log(eps'/eps)), which is larger: between the two, a_bad is still preferred."""
    eps, eps_bad, n_futures = 0.4, 0.6, 4
    papers = math.log(eps_bad / eps) / math.log(n_futures) + 1  # 1.29
    exact = math.log(n_futures) / (math.log(n_futures) - math.log(eps_bad / eps))  # 1.41
    assert papers < exact
    assert first_token_mass(pivotal_window(eps, eps_bad, n_futures), (papers + exact) / 2, GOOD) < 0.5


@pytest.mark.parametrize("alpha", sweep([4.0, 1.0, 2.0]))
def test_the_sampler_picks_a_good_at_the_predicted_long_run_frequency(alpha: float) -> None:
    eps, eps_bad, n_futures = 0.4, 0.6, 4
    model = pivotal_window(eps, eps_bad, n_futures)
    predicted = eps**alpha / (eps**alpha + n_futures ** (1 - alpha) * eps_bad**alpha)
    chains, steps, burn_in = run_length(alpha)
    decision = decode_chunk(model, torch.zeros(chains), CapsConfig(alpha=alpha, gate="always", n_mcmc=steps), seeds=torch.arange(chains))
    frequency = float((decision.system2.chain[burn_in:, :, 0] == GOOD).to(torch.float64).mean())
    assert abs(frequency - predicted) < 0.02
    assert abs(first_token_mass(model, alpha, GOOD) - predicted) < 1e-9


# -- variable-length chunks (a stop token ends the chunk; MH's cut falls within the current chunk) ----------


def stop_model(vocab: int, length: int, table_seed: int, stop: int) -> TabularTokenModel:
    return TabularTokenModel.random(vocab, length, torch.Generator().manual_seed(table_seed), stop_token=stop)


def test_a_stop_token_model_enumerates_chunks_of_every_length_and_nothing_after_the_stop() -> None:
    model = stop_model(3, 4, 0, stop=2)
    power = model.power_distribution(1.0)
    chunks = model.all_chunks()
    ended = torch.cumsum(chunks == 2, dim=1) > 0
    after_stop = torch.cat([torch.zeros(chunks.shape[0], 1, dtype=torch.bool), ended[:, :-1]], dim=1)
    valid = ~(after_stop & (chunks != 2)).any(1)
    assert int(valid.sum()) == 1 + 2 + 4 + 8 * 3  # lengths 1, 2, 3 end at the stop; length 4 may end anywhere
    assert float(power[~valid].sum()) == 0.0 and math.isclose(float(power.sum()), 1.0)
    lengths = torch.where(ended.any(1), ended.to(torch.int8).argmax(1) + 1, 4)
    assert all(float(power[valid & (lengths == n)].sum()) > 0.01 for n in range(1, 5))


def test_sampling_a_stop_token_model_draws_the_enumerated_chunk_distribution() -> None:
    model = stop_model(3, 4, 0, stop=2)
    decision = decode_chunk(model, torch.zeros(20000), preset("sample"), seeds=torch.arange(20000))
    empirical = torch.bincount(model.chunk_index(decision.tokens), minlength=81).to(torch.float64) / 20000
    assert tv(empirical, model.power_distribution(1.0)) < 0.02


VARIABLE = [(3, 3, 1, 0, 1.0), (3, 3, 1, 0, 2.0), (3, 3, 1, 0, 4.0), (2, 5, 3, 1, 1.0), (2, 5, 3, 1, 2.0), (3, 4, 0, 2, 1.0)]


@pytest.mark.slow
@pytest.mark.parametrize(("vocab", "length", "table_seed", "stop", "alpha"), sweep(VARIABLE))
def test_long_chains_match_the_power_distribution_over_variable_length_chunks(vocab: int, length: int, table_seed: int, stop: int, alpha: float) -> None:
    model = stop_model(vocab, length, table_seed, stop)
    empirical = chain_histogram(model, CapsConfig(alpha=alpha, gate="always"), seed=table_seed)
    assert tv(empirical, model.power_distribution(alpha)) < 0.02


@pytest.mark.slow
@pytest.mark.parametrize(("vocab", "length", "table_seed", "stop", "alpha"), [(3, 3, 1, 0, 2.0), (2, 5, 3, 1, 4.0)])
def test_algorithm_1s_exploring_proposal_keeps_variable_length_chains_exact(vocab: int, length: int, table_seed: int, stop: int, alpha: float) -> None:
    model = stop_model(vocab, length, table_seed, stop)
    config = CapsConfig(alpha=alpha, gate="always", proposal_temperature="alpha")
    assert tv(chain_histogram(model, config, seed=table_seed), model.power_distribution(alpha)) < 0.02


@pytest.mark.slow
def test_a_non_uniform_cut_distribution_keeps_variable_length_chains_exact() -> None:
    model = stop_model(2, 5, 3, stop=1)
    config = CapsConfig(alpha=2.0, gate="always", cut_probs=(0.4, 0.3, 0.1, 0.1, 0.1))
    assert tv(chain_histogram(model, config, seed=3), model.power_distribution(2.0)) < 0.02


@pytest.mark.slow
@pytest.mark.parametrize(("vocab", "length", "table_seed", "stop", "alpha"), sweep([(2, 5, 3, 1, 1.0), (3, 3, 1, 0, 2.0)]))
def test_the_same_check_catches_a_ratio_without_the_cut_term_of_variable_length_chunks(monkeypatch: pytest.MonkeyPatch, vocab: int, length: int, table_seed: int, stop: int, alpha: float) -> None:
    """Drawing the cut within the current chunk makes its probability depend on the chunk's length: without
    log P(c | n(y)) - log P(c | n(x)) in the ratio, the chain samples another distribution."""
    monkeypatch.setattr(mh_module, "cut_log_prob", lambda cdf, cut, lengths: torch.zeros(cut.shape, dtype=torch.float64))
    model = stop_model(vocab, length, table_seed, stop)
    empirical = chain_histogram(model, CapsConfig(alpha=alpha, gate="always"), seed=table_seed)
    assert tv(empirical, model.power_distribution(alpha)) > 0.1
