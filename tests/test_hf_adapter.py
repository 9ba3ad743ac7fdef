"""The transformers adapter: a LlamaForCausalLM (built from a config, trained here on fork demonstrations)
decides through its own past_key_values exactly as without a cache, follows the paper's MH as written, and
keeps the seeding rule; with binned actions (OpenVLA) and with FAST-style variable-length chunks (LeRobot's
DCT+BPE action tokenizer and a stop token)."""

from __future__ import annotations

import copy
import math
from pathlib import Path

import pytest
import torch

from capsviz.caps import CapsConfig, CapsInputError, decode_chunk, preset
from capsviz.caps.model import GraftingPrefixCache, PrefixCacheModel, TokenModel
from capsviz.caps.reference import reference_mh
from capsviz.caps.stopping import chunk_lengths
from capsviz.policy.hf import CausalLMTokenModel
from capsviz.policy.hf_recipe import LlamaTrainingReport, PromptLayout, llama_token_model, train_llama
from capsviz.policy.training import load_demonstrations

pytestmark = pytest.mark.slow  # trains and decodes a Llama: `make test` only


@pytest.fixture(scope="session")
def trained(demo_dataset: Path) -> tuple[torch.nn.Module, PromptLayout, LlamaTrainingReport]:
    """A 2-layer Llama trained for 100 steps on 20 fork episodes (chunks of 4 actions: L = 8, 33 bins)."""
    return train_llama(load_demonstrations(demo_dataset, actions_per_chunk=4), steps=100, seed=0)


@pytest.fixture(scope="session")
def contexts(demo_dataset: Path, trained) -> dict[str, torch.Tensor]:
    """12 prompts from demonstration states; every third has a shorter instruction, so the batch is left-padded."""
    _, layout, _ = trained
    demos = load_demonstrations(demo_dataset, actions_per_chunk=4)
    picks = torch.randperm(demos.state.shape[0], generator=torch.Generator().manual_seed(5))[:12]
    instructions = [demos.instruction[i] if k % 3 else "move the puck" for k, i in enumerate(picks.tolist())]
    return layout.encode(demos.state[picks], instructions)


@pytest.fixture(scope="session")
def model64(trained) -> CausalLMTokenModel:
    """The trained model in float64, so that cached and uncached logits agree to rounding."""
    model, layout, _ = trained
    return llama_token_model(copy.deepcopy(model).double(), layout)


def same_decision(a, b) -> bool:
    trace = a.system2, b.system2
    return (
        torch.equal(a.tokens, b.tokens) and torch.equal(a.gate_fired, b.gate_fired)
        and all(torch.equal(getattr(trace[0], f), getattr(trace[1], f)) for f in ("cut", "proposal", "accepted", "chain"))
        and torch.allclose(trace[0].accept_prob, trace[1].accept_prob, atol=1e-9, equal_nan=True)
    )  # fmt: skip


def item(context: dict[str, torch.Tensor], b: int) -> dict[str, torch.Tensor]:
    return {k: v[b : b + 1] for k, v in context.items()}


def test_the_llama_learnt_the_demonstrations(trained) -> None:
    _, layout, report = trained
    assert report.val_loss < 0.5 * math.log(layout.action_bins)  # chance: log(33) = 3.5 nats
    assert report.val_token_accuracy > 0.3  # chance: 1/33


def test_the_adapter_is_a_grafting_prefix_cache_over_the_action_bins(model64: CausalLMTokenModel, trained) -> None:
    _, layout, _ = trained
    assert isinstance(model64, TokenModel) and isinstance(model64, PrefixCacheModel) and isinstance(model64, GraftingPrefixCache)
    assert (model64.vocab_size, model64.chunk_len) == (33, 8)
    assert model64.action_ids.tolist() == list(range(layout.first_action_id, layout.vocab_size))  # the vocabulary's last ids


def test_cached_logits_are_the_uncached_ones_in_the_models_own_float32(trained, contexts) -> None:
    model, layout, _ = trained
    adapter = llama_token_model(model, layout)
    tokens = torch.randint(0, 33, (12, 7), generator=torch.Generator().manual_seed(0))
    state, logits = adapter.start(contexts)
    for t in range(8):
        torch.testing.assert_close(logits, adapter.next_logits(contexts, tokens[:, :t]), rtol=1e-4, atol=1e-4)
        if t < 7:
            state, logits = adapter.extend(state, tokens[:, t])


def test_a_left_padded_prompt_gets_the_logits_of_the_same_prompt_alone(model64: CausalLMTokenModel, contexts) -> None:
    padded = [b for b in range(12) if not bool(contexts["attention_mask"][b].all())]
    assert padded  # the batch does pad some rows
    prefix = torch.randint(0, 33, (12, 3), generator=torch.Generator().manual_seed(1))
    batch = model64.next_logits(contexts, prefix)
    for b in padded:
        width = int(contexts["attention_mask"][b].sum())
        alone = {k: v[b : b + 1, -width:] for k, v in contexts.items()}
        torch.testing.assert_close(model64.next_logits(alone, prefix[b : b + 1])[0], batch[b], rtol=0, atol=1e-12)


CONFIGS = [preset("caps_always", n_mcmc=12), preset("caps", n_mcmc=8), preset("best_of_n", n_mcmc=6), preset("sample")]


def gated_at_the_median(model, contexts, config: CapsConfig) -> CapsConfig:
    """``config`` with gamma at the median gate value of these contexts, so that half the items enter System 2."""
    if config.gate == "always" or config.method != "caps":
        return config
    values = decode_chunk(model, contexts, CapsConfig(method="greedy", gate=config.gate), seeds=torch.arange(12)).gate_value
    return config.with_(gamma=float(values.median()))


@pytest.mark.parametrize("config", CONFIGS, ids=lambda c: c.method + "-" + c.gate)
def test_decisions_with_the_models_past_key_values_are_those_without_a_cache(model64, contexts, config: CapsConfig) -> None:
    config, seeds = gated_at_the_median(model64, contexts, config), torch.arange(12) * 7919
    cached = decode_chunk(model64, contexts, config, seeds=seeds)
    uncached = decode_chunk(model64, contexts, config.with_(use_prefix_cache=False), seeds=seeds)
    assert same_decision(cached, uncached)
    if config.gate != "always" and config.method == "caps":
        assert 0 < int(cached.gate_fired.sum()) < 12  # the gated config does gate some items and not others


def test_every_item_makes_the_reference_chains_choices_through_the_cache(model64, contexts) -> None:
    config = CapsConfig(alpha=3.0, gate="always", n_mcmc=10)
    decision = decode_chunk(model64, contexts, config, seeds=torch.arange(12) + 100)
    assert int(decision.diagnostics.moves.sum()) > 0  # chains do move: the comparison covers accepted proposals
    for b in range(12):
        ref = reference_mh(model64, item(contexts, b), config, int(decision.seeds[b]))
        assert torch.equal(decision.greedy_tokens[b], ref.greedy)
        assert torch.equal(decision.system2.cut[:, b], ref.cut)
        assert torch.equal(decision.system2.proposal[:, b], ref.proposal)
        assert torch.equal(decision.system2.chain[:, b], ref.chain)
        torch.testing.assert_close(decision.system2.accept_prob[:, b], ref.accept_prob, rtol=0, atol=1e-9)


@pytest.mark.parametrize("config", CONFIGS[:2], ids=lambda c: c.method + "-" + c.gate)
def test_a_batch_decides_as_its_items_alone_with_the_matching_seeds(model64, contexts, config: CapsConfig) -> None:
    config = gated_at_the_median(model64, contexts, config)
    batch = decode_chunk(model64, contexts, config, generator=torch.Generator().manual_seed(3))
    for b in range(12):
        width = int(contexts["attention_mask"][b].sum())  # alone, a prompt has no padding
        single = decode_chunk(model64, {k: v[b : b + 1, -width:] for k, v in contexts.items()}, config, seeds=batch.seeds[b : b + 1])
        assert torch.equal(single.tokens[0], batch.tokens[b])
        assert torch.equal(single.system2.chain[:, 0], batch.system2.chain[:, b])


def test_the_same_keys_give_the_same_decisions_and_other_keys_other_chains(model64, contexts) -> None:
    config = CapsConfig(alpha=2.0, gate="always", n_mcmc=8)
    first = decode_chunk(model64, contexts, config, generator=torch.Generator().manual_seed(11))
    again = decode_chunk(model64, contexts, config, generator=torch.Generator().manual_seed(11))
    other = decode_chunk(model64, contexts, config, generator=torch.Generator().manual_seed(12))
    assert same_decision(first, again)
    assert not torch.equal(first.system2.proposal, other.system2.proposal)


def test_graft_holds_rows_of_both_states_and_leaves_the_donor_usable(model64, contexts) -> None:
    prefix = torch.randint(0, 33, (12, 4), generator=torch.Generator().manual_seed(2))
    state, _ = model64.start(contexts)
    for t in range(4):
        state, _ = model64.extend(state, prefix[:, t])
    donor, _ = model64.start(contexts)
    for t in range(2):
        donor, _ = model64.extend(donor, prefix[:, t].flip(0))
    grafted = model64.graft(state, torch.tensor([0, 5]), donor, torch.tensor([3, 3, 7]), 2)
    grafted, logits = model64.extend(grafted, torch.tensor([1, 2, 3, 4, 5]))
    rows, first = torch.tensor([0, 5, 3, 3, 7]), torch.cat([prefix[[0, 5], :2], prefix.flip(0)[[3, 3, 7], :2]])
    expected = model64.next_logits(item_rows(contexts, rows), torch.cat([first, torch.tensor([[1], [2], [3], [4], [5]])], dim=1))
    torch.testing.assert_close(logits, expected, rtol=0, atol=1e-12)
    again = model64.graft(None, torch.empty(0, dtype=torch.int64), donor, torch.tensor([1]), 1)  # the donor is still whole
    _, logits = model64.extend(again, torch.tensor([6]))
    torch.testing.assert_close(logits, model64.next_logits(item_rows(contexts, torch.tensor([1])), torch.tensor([[prefix.flip(0)[1, 0], 6]])), rtol=0, atol=1e-12)


def item_rows(context: dict[str, torch.Tensor], rows: torch.Tensor) -> dict[str, torch.Tensor]:
    return {k: v[rows] for k, v in context.items()}


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
def test_on_cuda_cached_decisions_are_the_uncached_ones(trained, contexts) -> None:
    model, layout, _ = trained
    adapter = llama_token_model(copy.deepcopy(model).double(), layout, device="cuda")
    config = CapsConfig(alpha=2.0, gate="always", n_mcmc=8)
    cached = decode_chunk(adapter, contexts, config, seeds=torch.arange(12))
    uncached = decode_chunk(adapter, contexts, config.with_(use_prefix_cache=False), seeds=torch.arange(12))
    assert cached.tokens.device.type == "cuda" and same_decision(cached, uncached)


def test_a_model_with_sliding_window_layers_is_told_to_decode_without_the_cache() -> None:
    from transformers import MistralConfig, MistralForCausalLM

    torch.manual_seed(0)
    config = MistralConfig(vocab_size=40, hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2,
                           num_key_value_heads=1, sliding_window=4, max_position_embeddings=32)  # fmt: skip
    adapter = CausalLMTokenModel(MistralForCausalLM(config), n_bins=5, chunk_len=3)
    context = {"input_ids": torch.randint(0, 35, (2, 6))}
    with pytest.raises(CapsInputError, match=r"full-attention layers.*use_prefix_cache=False"):
        decode_chunk(adapter, context, CapsConfig(method="greedy"))
    assert decode_chunk(adapter, context, CapsConfig(method="greedy", use_prefix_cache=False)).tokens.shape == (2, 3)


@pytest.mark.parametrize(
    ("context", "message"),
    [
        (torch.zeros(2, 3, dtype=torch.int64), 'must be a dict with "input_ids"'),
        ({"input_ids": torch.zeros(2, 3)}, "integer tensor"),
        ({"input_ids": torch.ones(2, 3, dtype=torch.int64), "attention_mask": torch.ones(2, 4)}, "attention_mask has shape"),
        ({"input_ids": torch.ones(2, 3, dtype=torch.int64), "attention_mask": torch.tensor([[1, 1, 0], [1, 1, 1]])}, "left-padded"),
    ],
)
def test_a_bad_prompt_gets_one_clear_error(model64, context, message: str) -> None:
    with pytest.raises(CapsInputError, match=message):
        decode_chunk(model64, context, CapsConfig(method="greedy"))


def test_action_ids_outside_the_vocabulary_are_refused(trained) -> None:
    model, layout, _ = trained
    with pytest.raises(CapsInputError, match="action_ids must be 33 distinct token ids"):
        CausalLMTokenModel(model, n_bins=33, chunk_len=8, action_ids=range(layout.vocab_size - 32, layout.vocab_size + 1))


# -- FAST-style variable-length chunks: LeRobot's DCT+BPE action tokenizer, a stop token ---------------------


@pytest.fixture(scope="session")
def fast_trained(demo_dataset: Path):
    """A Llama trained for 100 steps on 20 fork episodes' chunks of 8 actions, tokenized by LeRobot's
    ``UniversalActionProcessor`` (DCT + BPE, fitted here on the same chunks), each followed by a stop token."""
    import logging

    from lerobot.policies.molmoact2.molmoact2_hf_model.action_tokenizer import UniversalActionProcessor

    from capsviz.policy.hf_recipe import fast_targets

    logging.getLogger("lerobot").setLevel(logging.ERROR)
    demos = load_demonstrations(demo_dataset, actions_per_chunk=8)
    processor = UniversalActionProcessor.fit([a.numpy() for a in demos.actions], scale=10, vocab_size=256, time_horizon=8, action_dim=2)
    targets = fast_targets(demos, processor, 16)
    model, layout, report = train_llama(demos, fast=targets, steps=100, seed=0)
    contexts = layout.encode(demos.state[::70], demos.instruction[::70])  # 12 frames across the episodes
    used = ~targets[1].all(1)
    lengths = chunk_lengths(targets[0][used], targets[2]).tolist()  # the demonstrations' chunk lengths, stop included
    return llama_token_model(copy.deepcopy(model).double(), layout), layout, report, processor, contexts, lengths


def test_a_fast_llama_learns_chunks_that_end_at_its_stop_token(fast_trained) -> None:
    model, layout, report, processor, contexts, target_lengths = fast_trained
    assert layout.stop_token == len(processor.bpe_tokenizer) and model.stop_token == layout.stop_token
    assert report.val_loss < 0.7 * math.log(layout.action_bins)  # chance: log(257) = 5.5 nats
    decision = decode_chunk(model, contexts, preset("greedy"), seeds=torch.arange(12))
    lengths = decision.lengths
    assert lengths.unique().numel() > 2 and bool((lengths < layout.chunk_len).all())  # several lengths, each ended by the stop token
    assert max(target_lengths) < layout.chunk_len and len(set(target_lengths)) > 2  # the targets: several lengths, all within L
    before_stop = torch.arange(layout.chunk_len) < (lengths - 1).unsqueeze(1)
    assert bool((decision.tokens[before_stop] < layout.stop_token).all())  # BPE ids, then the stop token
    # The DCT+BPE detokenizer takes them; 100 steps do not teach this model to emit exactly 16 coefficients,
    # so a chunk may decode to the detokenizer's zeros (the model's quality, not the decoder's).
    decoded = processor.decode([decision.tokens[b, : int(lengths[b]) - 1].tolist() for b in range(12)], time_horizon=8, action_dim=2)
    assert decoded.shape == (12, 8, 2)


@pytest.mark.parametrize("config", CONFIGS[:3], ids=lambda c: c.method + "-" + c.gate)
def test_fast_decisions_with_the_models_past_key_values_are_those_without_a_cache(fast_trained, config: CapsConfig) -> None:
    model, _, _, _, contexts, _ = fast_trained
    config, seeds = gated_at_the_median(model, contexts, config), torch.arange(12) * 7919
    cached = decode_chunk(model, contexts, config, seeds=seeds)
    uncached = decode_chunk(model, contexts, config.with_(use_prefix_cache=False), seeds=seeds)
    assert same_decision(cached, uncached)


def test_fast_chains_make_the_reference_chains_choices_and_keep_the_seeding_rule(fast_trained) -> None:
    model, _, _, _, contexts, _ = fast_trained
    config = CapsConfig(alpha=3.0, gate="always", n_mcmc=8)
    decision = decode_chunk(model, contexts, config, generator=torch.Generator().manual_seed(21))
    assert int(decision.diagnostics.moves.sum()) > 0
    assert chunk_lengths(decision.system2.chain, model.stop_token).unique().numel() > 2  # the chains visit several lengths
    for b in range(0, 12, 2):
        ref = reference_mh(model, item(contexts, b), config, int(decision.seeds[b]))
        assert torch.equal(decision.system2.cut[:, b], ref.cut) and torch.equal(decision.system2.proposal[:, b], ref.proposal)
        assert torch.equal(decision.system2.chain[:, b], ref.chain)
        torch.testing.assert_close(decision.system2.accept_prob[:, b], ref.accept_prob, rtol=0, atol=1e-9)
        alone = decode_chunk(model, item(contexts, b), config, seeds=decision.seeds[b : b + 1])
        assert torch.equal(alone.system2.chain[:, 0], decision.system2.chain[:, b])
