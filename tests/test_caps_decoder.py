"""decode_chunk: determinism rules, the gate, the baselines, the trace, and errors on bad input."""

from __future__ import annotations

import math

import pytest
import torch

from capsviz.caps import (
    CapsConfig,
    CapsInputError,
    TabularTokenModel,
    calibrate_gamma,
    decode_chunk,
    preset,
    score_chunk,
)
from capsviz.caps.prefetch import likely_tree, proposal_tree
from capsviz.policy import ActionTokenTransformer, TransformerConfig


def tabular(seed: int = 0, vocab: int = 4, length: int = 3) -> TabularTokenModel:
    return TabularTokenModel.random(vocab, length, torch.Generator().manual_seed(seed))


def transformer(batch: int = 12) -> tuple[ActionTokenTransformer, dict[str, torch.Tensor]]:
    """A random float64 transformer (float64 so that cached and uncached logits agree to ~1e-15)."""
    torch.manual_seed(0)
    model = ActionTokenTransformer(TransformerConfig(state_dim=6, vocab_size=17, chunk_len=6, d_model=32, n_layers=2)).double().eval()
    context = {"state": torch.randn(batch, 6, dtype=torch.float64), "instruction": torch.randint(1, 20, (batch, 5))}
    return model, context


class Recorder:
    """Wraps a TokenModel (uncached) and records the batch size of every next_logits call."""

    def __init__(self, model: TabularTokenModel) -> None:
        self.model, self.vocab_size, self.chunk_len, self.batches = model, model.vocab_size, model.chunk_len, []

    def next_logits(self, context: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        self.batches.append(prefix.shape[0])
        return self.model.next_logits(context, prefix)


def same_decision(a, b) -> bool:
    trace_equal = all(
        torch.equal(getattr(a.system2, f), getattr(b.system2, f))
        if getattr(a.system2, f).dtype in (torch.int64, torch.bool)
        else torch.allclose(getattr(a.system2, f), getattr(b.system2, f), equal_nan=True, atol=1e-9)
        for f in ("cut", "proposal", "accepted", "chain", "logp_new", "logq_rev", "accept_prob")
    )
    return torch.equal(a.tokens, b.tokens) and torch.equal(a.gate_fired, b.gate_fired) and trace_equal


# -- determinism ---------------------------------------------------------------------------------------

CONFIGS = [preset("caps_always", n_mcmc=12), preset("caps", gamma=1.2, n_mcmc=8), preset("best_of_n", n_mcmc=6), preset("sample")]


@pytest.mark.parametrize("config", CONFIGS, ids=lambda c: c.method + "-" + c.gate)
def test_cached_and_uncached_paths_decide_identically(config: CapsConfig) -> None:
    for model, context in [(tabular(), torch.zeros(32)), transformer()]:
        batch = next(iter(context.values())).shape[0] if isinstance(context, dict) else context.shape[0]
        seeds = torch.arange(batch) * 7919
        cached = decode_chunk(model, context, config, seeds=seeds)
        uncached = decode_chunk(model, context, config.with_(use_prefix_cache=False), seeds=seeds)
        assert same_decision(cached, uncached)


@pytest.mark.slow
@pytest.mark.parametrize("config", CONFIGS, ids=lambda c: c.method + "-" + c.gate)
def test_a_batch_decides_as_its_items_alone_with_the_matching_seeds(config: CapsConfig) -> None:
    model, context = transformer()
    batch = decode_chunk(model, context, config, generator=torch.Generator().manual_seed(3))
    for b in range(batch.batch_size):
        single = decode_chunk(model, {k: v[b : b + 1] for k, v in context.items()}, config, seeds=batch.seeds[b : b + 1])
        assert torch.equal(single.tokens[0], batch.tokens[b])
        assert torch.equal(single.system2.chain[:, 0], batch.system2.chain[:, b])


@pytest.mark.slow
def test_prefetching_changes_speed_not_decisions() -> None:
    model = tabular(1)
    seeds = torch.arange(64)
    settings = [(1, 1), (3, 1), (3, 3), (20, 1), (20, 2), (8, None)]
    decisions = [decode_chunk(model, torch.zeros(64), CapsConfig(gate="always", n_mcmc=20, prefetch=k, prefetch_depth=d), seeds=seeds) for k, d in settings]
    assert all(same_decision(decisions[0], d) for d in decisions[1:])
    assert decisions[4].model_calls < decisions[3].model_calls < decisions[0].model_calls


def test_the_default_tree_of_likely_proposals_decides_as_one_proposal_at_a_time() -> None:
    for model, context in [(tabular(5), torch.zeros(64)), transformer(batch=40)]:
        batch = next(iter(context.values())).shape[0] if isinstance(context, dict) else context.shape[0]
        seeds = torch.arange(batch)
        sequential = decode_chunk(model, context, CapsConfig(gate="always", n_mcmc=9, prefetch=1, prefetch_depth=1), seeds=seeds)
        default = decode_chunk(model, context, CapsConfig(gate="always", n_mcmc=9), seeds=seeds)
        assert same_decision(sequential, default)
        assert default.model_calls < sequential.model_calls


def test_a_likely_tree_follows_the_chain_that_keeps_moving() -> None:
    tree = likely_tree(span=5, rows=16, move_rate=0.9)
    assert tree.width == 16
    node = 0
    for k in range(5):  # the all-moves spine: iteration k's proposal from the chunk moved to at k - 1
        node = int(tree.child[node, k])
        assert node > 0
    assert bool((tree.parent[1:] < torch.arange(1, 16)).all())  # parents come first: a valid tree
    assert likely_tree(span=5, rows=32, move_rate=0.9).width == proposal_tree(5, 5).width  # all 2**5 nodes


def test_the_uniforms_of_a_whole_chain_are_the_keyed_draws_one_by_one() -> None:
    """MH draws all of a chain's uniforms at once; each is the draw keyed by its stream, iteration and
    position, so when it is drawn cannot change it."""
    from capsviz.caps import rng

    seeds = torch.randint(0, 1 << 62, (5,), generator=torch.Generator().manual_seed(1))
    cut, accept, token = rng.mh_uniforms(seeds, n_iter=4, length=6)
    m, p = torch.arange(4), torch.arange(6)
    assert torch.equal(cut, rng.uniform(seeds.unsqueeze(1), rng.STREAM_CUT, m))
    assert torch.equal(accept, rng.uniform(seeds.unsqueeze(1), rng.STREAM_ACCEPT, m))
    assert torch.equal(token, rng.uniform(seeds[:, None, None], rng.STREAM_PROPOSAL_TOKEN, m[:, None], p))


def test_the_same_generator_seed_gives_the_same_decision() -> None:
    model = tabular(2)
    config = CapsConfig(gate="always", n_mcmc=10)
    a = decode_chunk(model, torch.zeros(16), config, generator=torch.Generator().manual_seed(5))
    b = decode_chunk(model, torch.zeros(16), config, generator=torch.Generator().manual_seed(5))
    c = decode_chunk(model, torch.zeros(16), config, generator=torch.Generator().manual_seed(6))
    assert same_decision(a, b)
    assert not torch.equal(a.system2.chain, c.system2.chain)


# -- efficiency ------------------------------------------------------------------------------------------


def distinct_proposals(cuts: list[int], k: int) -> int:
    """How many different proposals iteration k has over the 2**k nodes of the full tree (one per set of
    earlier iterations that moved): a proposal is its cut plus its prefix before the cut, and position
    p of that prefix holds what the last move before k with cut <= p drew there, from its own prefix."""

    def prefix(j: int, moved: frozenset[int]) -> tuple:
        last = [max((i for i in moved if cuts[i] <= p), default=None) for p in range(cuts[j])]
        return tuple(None if i is None else (i, prefix(i, frozenset(m for m in moved if m < i))) for i in last)

    subsets = (frozenset(i for i in range(k) if bits >> i & 1) for bits in range(1 << k))
    return len({prefix(k, moved) for moved in subsets})


def test_only_gated_items_enter_system_2_in_one_batch() -> None:
    """System 1 is one call per token for the whole batch; with a full-depth proposal tree, System 2 is
    one pre-fetched pass: at most L - 1 calls over the gated chains' tree rows only, and at position p
    only the rows whose prefix is new run the model: each distinct proposal whose cut is at or before p
    (the current chunks' own cache is grafted from, not recomputed). Iteration k has 2**k nodes in the
    full tree (one per subset of the earlier iterations that moved the chunk), but many propose the same
    chunk (a move whose cut is after k's, or that a later move with an earlier cut overwrote, does not
    reach k's prefix): those are computed once."""
    model = Recorder(tabular(3, vocab=4, length=4))
    config = CapsConfig(gate="random", gate_rate=0.3, n_mcmc=6, prefetch=6, prefetch_depth=6)
    decision = decode_chunk(model, torch.zeros(40), config, seeds=torch.arange(40))
    gated = int(decision.gate_fired.sum())
    assert 0 < gated < 40
    assert model.batches[: model.chunk_len] == [40] * model.chunk_len
    system2 = model.batches[model.chunk_len :]
    assert proposal_tree(6, 6).width == 2**6  # the root and every subset of the 6 iterations
    assert 0 < len(system2) <= model.chunk_len - 1
    cuts = decision.system2.cut[:, decision.gate_fired]  # [6, G]
    assert bool((cuts >= 0).all())  # all 6 iterations ran
    distinct = torch.tensor([[distinct_proposals(cuts[:, g].tolist(), k) for g in range(gated)] for k in range(6)])
    start = int(cuts.min())
    expected = [int((distinct * (cuts <= p)).sum()) for p in range(start, model.chunk_len - 1)]
    assert system2 == expected
    assert max(system2) < gated * 2**6


class WithoutGraft:
    """A model's prefix cache without the optional ``graft``; records the rows of every cached call."""

    def __init__(self, model) -> None:
        self.model, self.vocab_size, self.chunk_len, self.rows = model, model.vocab_size, model.chunk_len, []

    def next_logits(self, context, prefix):
        return self.model.next_logits(context, prefix)

    def start(self, context):
        state, logits = self.model.start(context)
        self.rows.append(logits.shape[0])
        return state, logits

    def extend(self, state, tokens):
        self.rows.append(tokens.shape[0])
        return self.model.extend(state, tokens)

    def fork(self, state, rows, length):
        return self.model.fork(state, rows, length)


class Grafting(WithoutGraft):
    def graft(self, state, rows, donor, donor_rows, length):
        return self.model.graft(state, rows, donor, donor_rows, length)


@pytest.mark.slow
@pytest.mark.parametrize("config", [preset("caps_always", n_mcmc=12), preset("caps", gate="random", gate_rate=0.5, n_mcmc=9),
                                    preset("caps", gate="random", gate_rate=0.5, n_mcmc=9, prefetch=2)], ids=str)  # fmt: skip
def test_a_cache_without_graft_re_runs_the_current_chunks_and_decides_the_same(config: CapsConfig) -> None:
    """``graft`` is optional: without it each pre-fetch pass re-runs the current chunks from the pass's
    first cut (one more row per chain in those calls), and every decision is the same."""
    for model, context in [(tabular(2, length=5), torch.zeros(24)), transformer(batch=24)]:
        batch = next(iter(context.values())).shape[0] if isinstance(context, dict) else context.shape[0]
        seeds = torch.arange(batch) * 13
        plain, grafting = WithoutGraft(model), Grafting(model)
        without = decode_chunk(plain, context, config, seeds=seeds)
        grafted = decode_chunk(grafting, context, config, seeds=seeds)
        assert int(without.gate_fired.sum()) > 0
        assert same_decision(without, grafted)
        assert without.model_calls == grafted.model_calls
        assert sum(plain.rows) > sum(grafting.rows)


def test_always_on_caps_decodes_system_1_in_its_first_pass_and_decides_the_same() -> None:
    """With gate "always" the greedy chunk is decoded inside System 2's first pre-fetched pass; a gate
    that fires on every chunk after a separate System 1 (gamma below any entropy) makes the same choices."""
    for model, context in [(tabular(6), torch.zeros(48)), transformer(batch=24)]:
        batch = next(iter(context.values())).shape[0] if isinstance(context, dict) else context.shape[0]
        seeds = torch.arange(batch) * 31
        shared = decode_chunk(model, context, CapsConfig(gate="always", n_mcmc=7), seeds=seeds)
        separate = decode_chunk(model, context, CapsConfig(gate="mean_entropy", gamma=-1.0, n_mcmc=7), seeds=seeds)
        assert bool(separate.gate_fired.all()) and bool(shared.gate_fired.all())
        assert same_decision(shared, separate)
        assert torch.equal(shared.greedy_tokens, separate.greedy_tokens)
        assert torch.allclose(shared.entropy, separate.entropy, atol=1e-9)
        assert torch.allclose(shared.gate_value, separate.gate_value, atol=1e-9)
        assert shared.model_calls < separate.model_calls


def test_always_on_caps_with_a_full_tree_costs_the_model_calls_of_greedy() -> None:
    """One shared pass: the start call, then one call per position up to L - 2, as greedy decoding."""
    model = Recorder(tabular(3, vocab=4, length=4))
    config = CapsConfig(gate="always", n_mcmc=5, prefetch=5, prefetch_depth=5)
    decision = decode_chunk(model, torch.zeros(10), config, seeds=torch.arange(10))
    assert bool((decision.system2.cut >= 0).all())  # all 5 iterations of every chain ran
    assert decision.model_calls == len(model.batches) == model.chunk_len
    assert model.batches[0] == 10 and max(model.batches) > 10  # the proposals joined System 1's calls


def test_one_pre_fetched_pass_costs_at_most_L_minus_1_model_calls() -> None:
    model = tabular(4, vocab=4, length=4)
    one = decode_chunk(model, torch.zeros(1), CapsConfig(gate="always", n_mcmc=1), seeds=torch.zeros(1, dtype=torch.int64))
    assert one.model_calls - model.chunk_len <= model.chunk_len - 1


# -- the gate and the methods ------------------------------------------------------------------------------


def test_mean_entropy_gate_fires_exactly_above_gamma() -> None:
    model = tabular(5)
    probe = decode_chunk(model, torch.zeros(50), CapsConfig(method="greedy"), seeds=torch.arange(50))
    gamma = float(probe.gate_value.median())
    decision = decode_chunk(model, torch.zeros(50), CapsConfig(gamma=gamma, n_mcmc=4), seeds=torch.arange(50))
    assert torch.equal(decision.gate_fired, decision.gate_value > gamma)
    assert torch.allclose(decision.gate_value, decision.entropy.mean(-1))
    silent = decode_chunk(model, torch.zeros(50), CapsConfig(gamma=float(probe.gate_value.max()) + 1e-6), seeds=torch.arange(50))
    assert not bool(silent.gate_fired.any())
    assert torch.equal(silent.tokens, silent.greedy_tokens)
    assert bool((silent.system2.cut == -1).all()) and silent.system2_seconds == 0.0


@pytest.mark.parametrize(
    ("gate", "check"),
    [
        ("max_entropy", lambda d: torch.equal(d.gate_fired, d.entropy.max(-1).values > 0.9)),
        ("min_prob", lambda d: torch.equal(d.gate_fired, d.greedy_logp.exp().min(-1).values < 0.9)),
        ("always", lambda d: bool(d.gate_fired.all())),
        ("never", lambda d: not bool(d.gate_fired.any())),
    ],
)
def test_each_gate_metric_fires_by_its_own_rule(gate: str, check) -> None:
    decision = decode_chunk(tabular(6), torch.zeros(64), CapsConfig(gate=gate, gamma=0.9, n_mcmc=2), seeds=torch.arange(64))
    assert check(decision)


def test_random_gate_fires_at_its_rate() -> None:
    decision = decode_chunk(tabular(7), torch.zeros(4000), CapsConfig(gate="random", gate_rate=0.2, n_mcmc=1), seeds=torch.arange(4000))
    assert abs(float(decision.gate_fired.double().mean()) - 0.2) < 0.03


@pytest.mark.parametrize("config", [CapsConfig(gate="never"), CapsConfig(method="greedy"), CapsConfig(gamma=1e9)])
def test_diagnostics_without_system_2_are_those_of_an_empty_trace(config: CapsConfig) -> None:
    from capsviz.caps.decoder import _diagnostics

    d = decode_chunk(tabular(7), torch.zeros(6), config, seeds=torch.arange(6))
    assert not bool(d.gate_fired.any())
    full = _diagnostics(d.system2, d.greedy_tokens, d.tokens, config.method == "caps")
    for name in ("acceptance_rate", "moves", "distinct_chunks", "distinct_proposals", "hamming_from_greedy",
                 "first_token_changed", "cut_histogram"):  # fmt: skip
        a, b = getattr(d.diagnostics, name), getattr(full, name)
        assert a.dtype == b.dtype and torch.equal(a.nan_to_num(-1.0) if a.is_floating_point() else a,
                                                  b.nan_to_num(-1.0) if b.is_floating_point() else b), name  # fmt: skip


def test_greedy_method_never_runs_system_2_whatever_the_gate() -> None:
    decision = decode_chunk(tabular(8), torch.zeros(16), CapsConfig(method="greedy", gate="always"), seeds=torch.arange(16))
    assert not bool(decision.gate_fired.any())
    assert torch.equal(decision.tokens, decision.greedy_tokens)


def test_greedy_tokens_are_the_argmax_chain() -> None:
    model = tabular(9)
    decision = decode_chunk(model, torch.zeros(1), CapsConfig(method="greedy"), seeds=torch.zeros(1, dtype=torch.int64))
    prefix: tuple[int, ...] = ()
    for _ in range(model.chunk_len):
        prefix = prefix + (int(model.table[model.row_of(prefix)].argmax()),)
    assert decision.greedy_tokens[0].tolist() == list(prefix)


def test_best_of_n_executes_its_highest_log_prob_sample() -> None:
    model = tabular(10)
    decision = decode_chunk(model, torch.zeros(20), preset("best_of_n", n_mcmc=8), seeds=torch.arange(20))
    trace = decision.system2
    winner = trace.logp_new.argmax(0)
    assert torch.equal(decision.tokens, trace.proposal[winner, torch.arange(20)])
    assert torch.equal(trace.accepted.sum(0), torch.ones(20, dtype=torch.int64))
    logp, _ = score_chunk(model, torch.zeros(20), decision.tokens)
    assert torch.allclose(logp.sum(-1), decision.tokens_logp)
    assert torch.allclose(model.chunk_log_prob(trace.proposal.reshape(-1, 3)).reshape(8, 20), trace.logp_new)


def test_sample_draws_chunks_at_temperature_1() -> None:
    model = tabular(11, vocab=3, length=2)
    decision = decode_chunk(model, torch.zeros(20000), preset("sample"), seeds=torch.arange(20000))
    empirical = torch.bincount(model.chunk_index(decision.tokens), minlength=9).double() / 20000
    assert 0.5 * float((empirical - model.power_distribution(1.0)).abs().sum()) < 0.02


# -- the trace and its diagnostics ---------------------------------------------------------------------------


def test_the_trace_is_consistent_with_the_decision() -> None:
    model = tabular(12)
    config = CapsConfig(gamma=1.0, n_mcmc=9)
    d = decode_chunk(model, torch.zeros(30), config, seeds=torch.arange(30))
    n, b, length = 9, 30, model.chunk_len
    t = d.system2
    assert t.cut.shape == (n, b) and t.proposal.shape == (n, b, length) and t.chain.shape == (n, b, length)
    gated = d.gate_fired
    assert bool((t.cut[:, gated] >= 0).all()) and bool((t.cut[:, ~gated] == -1).all())
    assert torch.equal(t.chain[-1, gated], d.tokens[gated])  # the last chain state is executed
    # every proposal keeps the prefix of the chain state it was drawn from
    previous = torch.cat([d.greedy_tokens.unsqueeze(0), t.chain[:-1]])
    keep = torch.arange(length).view(1, 1, -1) < t.cut.unsqueeze(-1)
    assert bool(((t.proposal == previous) | ~keep).all())
    # an accepted proposal becomes the chain state; a rejected one leaves it unchanged
    assert bool((t.chain[t.accepted] == t.proposal[t.accepted]).all())
    assert bool((t.chain[~t.accepted & gated] == previous[~t.accepted & gated]).all())
    assert bool(((t.accept_prob[:, gated] >= 0) & (t.accept_prob[:, gated] <= 1)).all())
    # log-probs in the trace are the model's
    new_suffix = model.chunk_log_prob(t.proposal[:, gated].reshape(-1, length)) - prefix_logp(model, t.proposal[:, gated], t.cut[:, gated])
    assert torch.allclose(new_suffix, t.logp_new[:, gated].reshape(-1))
    diag = d.diagnostics
    assert torch.equal(diag.hamming_from_greedy, (d.tokens != d.greedy_tokens).sum(-1))
    assert torch.equal(diag.cut_histogram.sum(-1), torch.where(gated, n, 0))
    assert bool((diag.distinct_chunks[~gated] == 1).all()) and bool((diag.distinct_chunks[gated] >= 1).all())
    accepted_rate = t.accepted[:, gated].double().mean(0)
    assert torch.allclose(diag.acceptance_rate[gated], accepted_rate) and bool(diag.acceptance_rate[~gated].isnan().all())
    changed_first = (torch.cat([d.greedy_tokens[None], t.chain])[..., 0] != d.greedy_tokens[:, 0]).any(0)
    assert torch.equal(diag.first_token_changed, changed_first)
    previous_differs = (t.proposal != previous).any(-1)
    assert torch.equal(diag.moves, (t.accepted & previous_differs).sum(0))
    assert bool((diag.distinct_chunks <= diag.moves + 1).all())


def prefix_logp(model: TabularTokenModel, chunks: torch.Tensor, cut: torch.Tensor) -> torch.Tensor:
    """log p of each chunk's first ``cut`` tokens, flattened like ``chunks[..., 0]``."""
    flat, cuts = chunks.reshape(-1, chunks.shape[-1]), cut.reshape(-1)
    out = torch.zeros(flat.shape[0], dtype=torch.float64)
    for t in range(chunks.shape[-1]):
        lp = torch.log_softmax(model.next_logits(torch.zeros(flat.shape[0]), flat[:, :t]), -1).gather(-1, flat[:, t : t + 1]).squeeze(-1)
        out += torch.where(cuts > t, lp, 0.0)
    return out


def test_calibrate_gamma_hits_the_target_trigger_rate() -> None:
    model, context = transformer(batch=500)
    seeds = torch.arange(500)
    for gate in ("mean_entropy", "max_entropy", "min_prob"):
        values = decode_chunk(model, context, CapsConfig(method="greedy", gate=gate), seeds=seeds).gate_value
        gamma = calibrate_gamma(values, 0.2, gate)
        fired = decode_chunk(model, context, CapsConfig(gate=gate, gamma=gamma, n_mcmc=1), seeds=seeds).gate_fired
        assert abs(float(fired.double().mean()) - 0.2) < 0.01, gate
    with pytest.raises(CapsInputError, match="target_rate"):
        calibrate_gamma(values, 1.5)
    with pytest.raises(CapsInputError, match="thresholded gate metric"):
        calibrate_gamma(values, 0.2, "random")


# -- bad input ---------------------------------------------------------------------------------------------


class Broken:
    vocab_size, chunk_len = 4, 3

    def __init__(self, fault: str) -> None:
        self.fault = fault

    def next_logits(self, context: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        logits = torch.zeros(prefix.shape[0], 4)
        if self.fault == "nan" and prefix.shape[1] == 1:
            logits[0, 2] = math.nan
        if self.fault == "inf":
            logits[:, 0] = -math.inf
        if self.fault == "shape":
            return torch.zeros(prefix.shape[0], 5)
        if self.fault == "ints":
            return torch.zeros(prefix.shape[0], 4, dtype=torch.int64)
        return logits


@pytest.mark.parametrize(
    ("fault", "message"),
    [("nan", "NaN or inf logits.*model call 1"), ("inf", "NaN or inf"), ("shape", r"shape \(2, 5\).*\[2, 4\]"), ("ints", "float tensor")],
)
def test_a_model_breaking_the_contract_gets_a_clear_error(fault: str, message: str) -> None:
    with pytest.raises(CapsInputError, match=message):
        decode_chunk(Broken(fault), torch.zeros(2), CapsConfig(gate="always"))


def test_the_proposal_temperature_is_named_after_the_papers_two_readings() -> None:
    assert CapsConfig(alpha=4.0).proposal_temperature == "1/alpha" and CapsConfig(alpha=4.0).temperature == 0.25  # the text
    assert CapsConfig(alpha=4.0, proposal_temperature="alpha").temperature == 4.0  # Algorithm 1
    assert CapsConfig(alpha=4.0, proposal_temperature=0.7).temperature == 0.7
    assert CapsConfig(alpha=4.0, proposal_temperature="alpha").with_(alpha=2.0).temperature == 2.0  # a name follows alpha


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"alpha": 0.5}, r"alpha must be a number from 1 to 1000 \(got 0.5\)"),
        ({"alpha": math.nan}, "alpha"),
        ({"n_mcmc": -1}, r"n_mcmc must be an integer >= 0 \(got -1\)"),
        ({"gate": "entropy"}, "gate must be one of"),
        ({"method": "beam"}, "method must be one of"),
        ({"proposal_temperature": 0.0}, "proposal_temperature"),
        ({"proposal_temperature": "alpha/2"}, r"proposal_temperature must be '1/alpha' or 'alpha' or a finite number > 0 \(got 'alpha/2'\)"),
        ({"proposal_temperature": None}, "proposal_temperature"),
        ({"cut_probs": (0.5, 0.6)}, "cut_probs"),
        ({"gate_rate": 2.0}, "gate_rate"),
        ({"prefetch": 0}, "prefetch"),
    ],
)
def test_a_bad_config_names_the_field_and_value(fields: dict, message: str) -> None:
    with pytest.raises(CapsInputError, match=message):
        CapsConfig(**fields)


def test_cut_probs_must_cover_the_chunk() -> None:
    with pytest.raises(CapsInputError, match="cut_probs has 2 entries; the model's chunk_len is 3"):
        decode_chunk(tabular(), torch.zeros(2), CapsConfig(cut_probs=(0.5, 0.5)))


def test_tokens_out_of_range_are_refused() -> None:
    with pytest.raises(CapsInputError, match=r"out of range.*\[0, 4\].*vocab_size is 4"):
        score_chunk(tabular(), torch.zeros(1), torch.tensor([[0, 4, 1]]))
    with pytest.raises(CapsInputError, match="tokens must be an integer tensor"):
        score_chunk(tabular(), torch.zeros(1), torch.tensor([[0, 1]]))


def test_seeds_must_match_the_batch() -> None:
    with pytest.raises(CapsInputError, match=r"seeds must be an int64 tensor of shape \[3\]"):
        decode_chunk(tabular(), torch.zeros(3), CapsConfig(), seeds=torch.arange(2))


@pytest.mark.parametrize("which", ["transformer", "tabular"])
def test_graft_holds_rows_of_both_states_and_leaves_the_donor_usable(which: str) -> None:
    """``graft(state, rows, donor, donor_rows, length)``: rows of ``state`` then rows of ``donor``, each cut
    to ``length`` tokens; the donor is only read, so it can be grafted from (and extended) again."""
    model, context = transformer(batch=4) if which == "transformer" else (tabular(5, length=5), torch.zeros(4))
    prefix = torch.tensor([[1, 2, 3], [3, 1, 0], [2, 2, 2], [0, 3, 1]])
    donor, _ = model.start(context)
    for t in range(3):
        donor, _ = model.extend(donor, prefix[:, t])
    own = model.fork(donor, torch.tensor([1, 0]), 2)  # rows 1 and 0, first 2 tokens
    for _ in range(2):  # the donor stays valid: the same graft twice
        grafted = model.graft(model.fork(own, torch.arange(2), 2), torch.tensor([0, 1]), donor, torch.tensor([3, 2]), 1)
        rows_context = context[[1, 0, 3, 2]] if isinstance(context, torch.Tensor) else {k: v[[1, 0, 3, 2]] for k, v in context.items()}
        cut = torch.stack([prefix[1, :1], prefix[0, :1], prefix[3, :1], prefix[2, :1]])  # every row cut to 1 token
        next_token = torch.tensor([0, 1, 2, 3])
        _, logits = model.extend(grafted, next_token)
        expected = model.next_logits(rows_context, torch.cat([cut, next_token.unsqueeze(1)], dim=1))
        assert torch.allclose(logits, expected, atol=1e-9)
    _, logits = model.extend(donor, torch.tensor([1, 1, 1, 1]))
    assert torch.allclose(logits, model.next_logits(context, torch.cat([prefix, torch.ones(4, 1, dtype=torch.int64)], 1)), atol=1e-9)
