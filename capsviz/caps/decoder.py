"""``decode_chunk``: System 1 (greedy decode + gate), then System 2 on the gated items: exact
power-sampling MH (``capsviz.caps.mh``) or a sampling baseline.

The whole batch moves together: System 1 decodes B greedy chunks with one model call per token; System 2
runs for the gated items only, all of them in the same batched model calls.
"""

from __future__ import annotations

import math
import os
import time
from typing import Any

import torch

from capsviz.caps import rng
from capsviz.caps._buffers import CallCounter, System2Result
from capsviz.caps.config import CapsConfig
from capsviz.caps.decision import ChunkDecision, Diagnostics, System2Trace
from capsviz.caps.errors import CapsInputError
from capsviz.caps.gate import gate_fires, gate_value, token_entropy
from capsviz.caps.model import (
    Context,
    PrefixInterface,
    TokenModel,
    UncachedPrefix,
    check_finite,
    check_logits,
    context_batch_size,
    context_device,
    prefix_interface,
)
from capsviz.caps.mh import metropolis_hastings
from capsviz.caps.smc import power_smc
from capsviz.caps.stopping import stop_token_of, stopping_interface


def decode_chunk(
    model: TokenModel,
    context: Context,
    config: CapsConfig = CapsConfig(),
    generator: torch.Generator | None = None,
    *,
    seeds: torch.Tensor | None = None,
) -> ChunkDecision:
    """Decide one action chunk for each of B contexts.

    Args:
        model: a ``TokenModel``; its prefix cache is used when it has one (and ``config.use_prefix_cache``).
        context: the model's context, a tensor or nested dict of tensors with leading dim B.
        config: the method, gate and MH settings.
        generator: source of the per-item seeds (``[B]`` int64 drawn from it); torch's default if None.
        seeds: ``[B]`` int64 per-item seeds instead of ``generator``. Seeding rule: every random draw of item
            b is a function of ``seeds[b]`` alone, so item b decides identically in any batch, and a batch
            decides as B batch-1 calls with ``seeds=decision.seeds[b:b+1]``.

    Returns:
        The ``ChunkDecision``: executed and greedy chunks, gate, System-2 trace, diagnostics, timings.

    Raises:
        CapsInputError: an empty batch, NaN/inf logits, logits not ``[B, vocab_size]`` (B the context's rows) or
            not on a real device, bad seeds, ``cut_probs`` of the wrong length, or a System-2 trace
            (``n_mcmc`` x B x L) larger than the memory available.
    """
    if not isinstance(config, CapsConfig):
        raise CapsInputError(f"decode_chunk config must be a CapsConfig (got {type(config).__name__})")
    iface = prefix_interface(model, config.use_prefix_cache)
    vocab, length = model.vocab_size, model.chunk_len
    if config.cut_probs is not None and len(config.cut_probs) != length:
        raise CapsInputError(f"CapsConfig.cut_probs has {len(config.cut_probs)} entries; the model's chunk_len is {length}")
    rows = _context_rows(context)
    check_system2_memory(config, rows, length, context_device(context))
    where = f"{type(model).__name__}.{'next_logits' if isinstance(iface, UncachedPrefix) else 'start/extend'}"
    stop = stop_token_of(model)
    if stop is not None:  # variable-length chunks: a point mass on the stop token after each chunk's end
        if config.cut_probs is not None and config.cut_probs[0] <= 0:
            raise CapsInputError("CapsConfig.cut_probs[0] must be > 0 for a model with a stop_token (a chunk of one token has only cut 0)")
        iface = stopping_interface(iface, stop)
    calls = CallCounter()

    t_start = time.perf_counter()
    # With a stop token MH's cut depends on the current chunk's length, so the greedy chunk must be known first.
    if config.method == "caps" and config.gate == "always" and config.n_mcmc > 0 and stop is None:
        # Every item enters System 2, which is known before System 1 runs: System 1 runs inside it.
        seeds, result = _always_on(iface, context, config, generator, seeds, where, calls, rows)
        greedy, base_lp, t_system1 = result.greedy, result.greedy_lp, result.first_pass_end
        assert greedy is not None and base_lp is not None  # decode_greedy returns them
        batch, device = greedy.shape[0], greedy.device
        entropy, greedy_logp, value, fired = _gate(config, base_lp, greedy, seeds)
        tokens, tokens_logp, trace, ran = result.tokens, result.tokens_logp, result.trace, True
    else:
        state, base_lp, greedy = _system1(iface, context, vocab, length, where, calls, rows)
        batch, device = greedy.shape[0], greedy.device
        seeds = _resolve_seeds(seeds, generator, batch, device)
        entropy, greedy_logp, value, fired = _gate(config, base_lp, greedy, seeds)
        _sync(device)
        t_system1 = time.perf_counter()

        gated = fired.nonzero().squeeze(1)  # [G]
        n_iter = 1 if config.method == "sample" else config.n_mcmc
        trace = System2Trace.empty(n_iter, batch, length, device)
        tokens, tokens_logp = greedy.clone(), greedy_logp.sum(-1)
        ran = gated.numel() > 0 and n_iter > 0
        if ran:
            sub_state = iface.fork(state, gated, length - 1)
            if config.method == "caps":
                result = metropolis_hastings(iface, sub_state, greedy[gated], base_lp[gated], seeds[gated], config, where, calls)
            elif config.method == "smc":
                result = power_smc(iface, sub_state, base_lp[gated], seeds[gated], config, where, calls)
            else:
                result = _sample_chunks(iface, sub_state, base_lp[gated], seeds[gated], n_iter, where, calls)
            tokens[gated], tokens_logp[gated] = result.tokens, result.tokens_logp
            trace.scatter_items(gated, result.trace)
    _sync(device)
    t_system2 = time.perf_counter()

    return ChunkDecision(
        tokens=tokens,
        greedy_tokens=greedy,
        entropy=entropy,
        greedy_logp=greedy_logp,
        tokens_logp=tokens_logp,
        gate_value=value,
        gate_fired=fired,
        seeds=seeds,
        system2=trace,
        diagnostics=_diagnostics(trace, greedy, tokens, config.method == "caps") if ran else _without_system2(batch, length, device),
        config=config,
        system1_seconds=t_system1 - t_start,
        system2_seconds=t_system2 - t_system1 if ran else 0.0,
        model_calls=calls.count,
        stop_token=stop,
    )


def _always_on(
    iface: PrefixInterface,
    context: Context,
    config: CapsConfig,
    generator: torch.Generator | None,
    seeds: torch.Tensor | None,
    where: str,
    calls: CallCounter,
    rows: int,
) -> tuple[torch.Tensor, System2Result]:
    """System 1 and 2 of CAPS with gate ``always``: the greedy chunks are decoded inside System 2's first
    pre-fetch pass (``decode_greedy``), in the same model calls as its proposals; the chain is the same as
    after a separate System 1. Returns the ``[B]`` seeds and the result, greedy chunks included; its
    ``first_pass_end`` is where ``system1_seconds`` ends (that shared pass) and ``system2_seconds`` starts."""
    vocab, length = iface.vocab_size, iface.chunk_len
    state, logits = iface.start(context)
    calls.count += 1
    logits = check_logits(logits, rows, vocab, where)
    check_finite([logits], where)
    batch, device = logits.shape[0], logits.device
    seeds = _resolve_seeds(seeds, generator, batch, device)
    first_lp = torch.zeros((batch, length, vocab), dtype=torch.float64, device=device)
    first_lp[:, 0] = torch.log_softmax(logits.to(torch.float64), dim=-1)
    return seeds, metropolis_hastings(iface, state, None, first_lp, seeds, config, where, calls, decode_greedy=True)


def _gate(config: CapsConfig, base_lp: torch.Tensor, greedy: torch.Tensor, seeds: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The gate on the greedy chunks: ``[B, L]`` per-token entropy and greedy log-probs, ``[B]`` gate
    value and ``[B]`` bool fired, from ``[B, L, V]`` base log-probs and ``[B, L]`` greedy tokens."""
    entropy = token_entropy(base_lp)
    greedy_logp = base_lp.gather(-1, greedy.unsqueeze(-1)).squeeze(-1)
    value = gate_value(config.gate, entropy, greedy_logp, seeds)
    return entropy, greedy_logp, value, gate_fires(config, value)


def _system1(
    iface: PrefixInterface, context: Context, vocab: int, length: int, where: str, calls: CallCounter,
    rows: int,
) -> tuple[object, torch.Tensor, torch.Tensor]:  # fmt: skip
    """Greedy decode of the context's ``rows`` items. Returns the cache state (prefix length L - 1), ``[B, L, V]``
    float64 base log-probs along the greedy chunk and the ``[B, L]`` greedy tokens."""
    state, logits = iface.start(context)
    calls.count += 1
    logits = check_logits(logits, rows, vocab, where)
    batch = logits.shape[0]
    base_lp = torch.empty((batch, length, vocab), dtype=torch.float64, device=logits.device)
    greedy = torch.empty((batch, length), dtype=torch.int64, device=logits.device)
    outputs = []
    for t in range(length):
        outputs.append(logits)
        base_lp[:, t] = torch.log_softmax(logits.to(torch.float64), dim=-1)
        greedy[:, t] = base_lp[:, t].argmax(dim=-1)
        if t < length - 1:
            state, logits = iface.extend(state, greedy[:, t])
            calls.count += 1
            logits = check_logits(logits, batch, vocab, where)
    check_finite(outputs, where, calls.count - len(outputs))
    return state, base_lp, greedy


def _sample_chunks(
    iface: PrefixInterface,
    state: Any,
    base_lp: torch.Tensor,
    seeds: torch.Tensor,
    n_samples: int,
    where: str,
    calls: CallCounter,
) -> System2Result:
    """``n_samples`` temperature-1 chunks per item; the one of highest base log-prob wins (best-of-N).

    Args:
        state: cache state of G greedy chunks (any prefix length; forked to the empty prefix).
        base_lp: ``[G, L, V]`` float64; only position 0 (the empty prefix) is used.
    """
    chains, length, vocab = base_lp.shape
    device = base_lp.device
    rows = torch.arange(chains, device=device).repeat_interleave(n_samples)
    sample_index = torch.arange(n_samples, device=device).repeat(chains)
    row_seed = seeds[rows]
    sample_state = iface.fork(state, rows, 0)
    tokens = torch.empty((rows.numel(), length), dtype=torch.int64, device=device)
    lp_tok = torch.empty((rows.numel(), length), dtype=torch.float64, device=device)
    lp_p = base_lp[rows, 0]
    outputs = []
    for p in range(length):
        tokens[:, p] = rng.sample_categorical(lp_p, rng.uniform(row_seed, rng.STREAM_SAMPLE_TOKEN, sample_index, p))
        lp_tok[:, p] = lp_p.gather(-1, tokens[:, p : p + 1]).squeeze(-1)
        if p < length - 1:
            sample_state, logits = iface.extend(sample_state, tokens[:, p])
            calls.count += 1
            logits = check_logits(logits, rows.numel(), vocab, where)
            outputs.append(logits)
            lp_p = torch.log_softmax(logits.to(torch.float64), dim=-1)
    check_finite(outputs, where, calls.count - len(outputs))

    score = lp_tok.sum(-1).reshape(chains, n_samples)  # [G, N]
    samples = tokens.reshape(chains, n_samples, length)
    best = score.argmax(1)  # first of equals
    trace = System2Trace.empty(n_samples, chains, length, device)
    trace.cut.zero_()
    trace.proposal.copy_(samples.transpose(0, 1))
    trace.logp_new.copy_(score.T)
    trace.logq_fwd.copy_(score.T)  # the proposal is the base model itself
    trace.accepted.copy_((torch.arange(n_samples, device=device).unsqueeze(1) == best.unsqueeze(0)))
    best_so_far = torch.zeros(chains, dtype=torch.int64, device=device)
    for m in range(n_samples):  # running winner, for viewers stepping through the samples
        better = score[:, m] > score.gather(1, best_so_far.unsqueeze(1)).squeeze(1)
        best_so_far = torch.where(better, m, best_so_far)
        trace.chain[m] = samples[torch.arange(chains, device=device), best_so_far]
    chosen = samples[torch.arange(chains, device=device), best]
    return System2Result(chosen, score.gather(1, best.unsqueeze(1)).squeeze(1), trace)


def _chunk_hash(tokens: torch.Tensor) -> torch.Tensor:
    """``[..., L]`` int64 -> ``[...]`` int64: a random linear hash modulo 2**64 (int64 arithmetic wraps),
    so two different chunks collide with probability about 2**-63."""
    weights = _HASH_WEIGHTS[: tokens.shape[-1]].to(tokens.device)
    return (tokens * weights).sum(-1)


_HASH_WEIGHTS = torch.randint(-(1 << 62), 1 << 62, (4096,), generator=torch.Generator().manual_seed(0x5EED)) * 2 + 1


def _count_distinct(hashes: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Distinct values per column of ``[M, B]`` hashes, counting only entries where ``mask`` ``[M, B]``."""
    fill = torch.iinfo(torch.int64).min
    ordered = torch.where(mask, hashes, fill).sort(dim=0).values
    is_new = torch.ones_like(ordered, dtype=torch.bool)
    is_new[1:] = ordered[1:] != ordered[:-1]
    return (is_new & (ordered != fill)).sum(0)


def _diagnostics(trace: System2Trace, greedy: torch.Tensor, tokens: torch.Tensor, is_mh: bool) -> Diagnostics:
    batch, length = greedy.shape
    device = greedy.device
    ran = trace.cut >= 0  # [N, B]
    ran_any = ran.any(0)
    proposals = _count_distinct(_chunk_hash(trace.proposal), ran)
    if is_mh:
        previous = torch.cat([greedy.unsqueeze(0), trace.chain[:-1]])  # state each proposal was drawn from
        moves = (trace.accepted & (trace.proposal != previous).any(-1)).sum(0)
        visited = torch.cat([greedy.unsqueeze(0), trace.chain])  # [N + 1, B, L]
        visited_mask = torch.cat([torch.ones_like(ran[:1]), ran])
        distinct = _count_distinct(_chunk_hash(visited), visited_mask)
        acceptance = torch.where(ran_any, trace.accepted.to(torch.float64).sum(0) / ran.sum(0).clamp(min=1), math.nan)
    else:  # sampling baselines: what they "visit" is their samples
        moves = torch.zeros(batch, dtype=torch.int64, device=device)
        visited = torch.cat([greedy.unsqueeze(0), trace.proposal.clamp(min=0)])
        visited_mask = torch.cat([torch.ones_like(ran[:1]), ran])
        distinct = torch.where(ran_any, proposals, 1)
        acceptance = torch.full((batch,), math.nan, dtype=torch.float64, device=device)
    cut_hist = torch.zeros((batch, length), dtype=torch.int64, device=device)
    cut_hist.scatter_add_(1, trace.cut.clamp(min=0).T, ran.T.to(torch.int64))
    return Diagnostics(
        acceptance_rate=acceptance,
        moves=moves,
        distinct_chunks=distinct,
        distinct_proposals=proposals,
        hamming_from_greedy=(tokens != greedy).sum(-1),
        first_token_changed=((visited[..., 0] != greedy[:, 0]) & visited_mask).any(0),
        cut_histogram=cut_hist,
    )


def _without_system2(batch: int, length: int, device: torch.device) -> Diagnostics:
    """What ``_diagnostics`` reports when System 2 ran for no item, without computing it."""
    zeros = torch.zeros(batch, dtype=torch.int64, device=device)
    return Diagnostics(
        acceptance_rate=torch.full((batch,), math.nan, dtype=torch.float64, device=device),
        moves=zeros,
        distinct_chunks=torch.ones(batch, dtype=torch.int64, device=device),
        distinct_proposals=zeros.clone(),
        hamming_from_greedy=zeros.clone(),
        first_token_changed=torch.zeros(batch, dtype=torch.bool, device=device),
        cut_histogram=torch.zeros((batch, length), dtype=torch.int64, device=device),
    )


def _context_rows(context: Context) -> int:
    """B, the context's batch size; refuses an empty batch or a context with no batch dimension."""
    if not isinstance(context, (torch.Tensor, dict)):
        raise CapsInputError(f"decode_chunk context must be a tensor or a dict of tensors (got {type(context).__name__})")
    rows = context_batch_size(context)
    if rows == 0:
        raise CapsInputError("decode_chunk got an empty batch (the context has 0 rows); pass at least one context")
    return rows


SYSTEM2_BYTES_PER_TOKEN, SYSTEM2_BYTES_PER_ITERATION = 40, 120
"""Memory of System 2 per iteration and item: the trace's proposal and chain chunks, their copies for the gated
items and the MH draws (per token), and the per-iteration scalars (cut, log-probs, acceptance)."""


def system2_bytes(n_iter: int, batch: int, length: int) -> int:
    """Estimated peak memory of System 2 on ``batch`` items of ``length`` tokens for ``n_iter`` iterations."""
    return n_iter * batch * (SYSTEM2_BYTES_PER_ITERATION + SYSTEM2_BYTES_PER_TOKEN * length)


def check_system2_memory(config: CapsConfig, batch: int, length: int, device: torch.device) -> None:
    """Refuse up front a System 2 whose trace cannot fit the memory available, instead of running out mid-way."""
    if config.method == "greedy" or config.gate == "never":
        return
    n_iter = 1 if config.method == "sample" else config.n_mcmc
    need = system2_bytes(n_iter, batch, length)
    if need < 1 << 28:  # small enough never to matter: skip asking the system
        return
    available = _available_bytes(device)
    if available is not None and need > available:
        raise CapsInputError(
            f"CapsConfig.n_mcmc = {config.n_mcmc} needs about {need / 1e9:.1f} GB for the System-2 trace of {batch} "
            f"item(s) of {length} tokens, more than the {available / 1e9:.1f} GB available on {device}; lower n_mcmc "
            "or decode fewer items at once"
        )


def _available_bytes(device: torch.device) -> int | None:
    """Memory free for new tensors on ``device`` (None when unknown)."""
    if device.type == "cuda":
        return int(torch.cuda.mem_get_info(device)[0])
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def _resolve_seeds(seeds: torch.Tensor | None, generator: torch.Generator | None, batch: int, device: torch.device) -> torch.Tensor:
    if seeds is None:
        return rng.draw_seeds(batch, generator, device)
    if generator is not None:
        raise CapsInputError("decode_chunk takes a generator or seeds, not both")
    seeds = torch.as_tensor(seeds)
    if seeds.dtype not in (torch.int64, torch.int32) or tuple(seeds.shape) != (batch,):
        raise CapsInputError(f"decode_chunk seeds must be an int64 tensor of shape [{batch}] (got {seeds.dtype} {tuple(seeds.shape)})")
    return seeds.to(device=device, dtype=torch.int64)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
