"""``decode_chunk``: System 1 (greedy decode + gate) and System 2 (exact power-sampling MH, or a baseline).

The whole batch moves together: System 1 decodes B greedy chunks with one model call per token; System 2
runs one Metropolis-Hastings chain per gated item, all chains in the same batched model calls.

Pre-fetching MH. MH is sequential, yet a chain's next K proposals can all be drawn from its current chunk
in one batched pass, as if each were rejected, and consumed in order. The first *move* (an accepted
proposal that differs from the current chunk) makes the later ones stale: they are discarded and the next
pass starts from the new chunk. An accepted proposal identical to the current chunk changes nothing, so
the proposals after it stay valid. Because every draw is keyed by its MH iteration (``capsviz.caps.rng``),
the chain is not only unchanged in law: it is the same chain for every ``prefetch``.

One pass over rows with different cuts is kept in lock-step: every row starts at the smallest cut and
replays the current chunk's tokens until its own cut (teacher forcing), then samples. Each gated item also
keeps one replay-only row, so that the next pass can fork every chain, moved or not, from one state.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import torch

from capsviz.caps import rng
from capsviz.caps.config import CapsConfig
from capsviz.caps.decision import ChunkDecision, Diagnostics, System2Trace
from capsviz.caps.errors import CapsInputError
from capsviz.caps.gate import gate_fires, gate_value, token_entropy
from capsviz.caps.model import (
    Context,
    PrefixCacheModel,
    TokenModel,
    UncachedPrefix,
    check_finite,
    check_logits,
    prefix_interface,
)


def acceptance_log_ratio(
    alpha: float, logp_new: torch.Tensor, logp_old: torch.Tensor, logq_fwd: torch.Tensor, logq_rev: torch.Tensor
) -> torch.Tensor:
    """log of the Metropolis-Hastings ratio for the target ``p(tau)^alpha``:
    ``alpha * (log p(new suffix) - log p(old suffix)) + log q(old | new) - log q(new | old)``.
    The shared prefix and the (state-independent) cut probability cancel."""
    return alpha * (logp_new - logp_old) + logq_rev - logq_fwd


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
        CapsInputError: NaN/inf logits, logits not ``[B, vocab_size]``, bad seeds, or ``cut_probs`` of the
            wrong length.
    """
    if not isinstance(config, CapsConfig):
        raise CapsInputError(f"decode_chunk config must be a CapsConfig (got {type(config).__name__})")
    iface = prefix_interface(model, config.use_prefix_cache)
    vocab, length = model.vocab_size, model.chunk_len
    if config.cut_probs is not None and len(config.cut_probs) != length:
        raise CapsInputError(
            f"CapsConfig.cut_probs has {len(config.cut_probs)} entries; the model's chunk_len is {length}"
        )
    where = f"{type(model).__name__}.{'next_logits' if isinstance(iface, UncachedPrefix) else 'start/extend'}"
    calls = _Calls()

    t_start = time.perf_counter()
    state, base_lp, greedy = _system1(iface, context, vocab, length, where, calls)
    batch, device = greedy.shape[0], greedy.device
    seeds = _resolve_seeds(seeds, generator, batch, device)
    entropy = token_entropy(base_lp)  # [B, L]
    greedy_logp = base_lp.gather(-1, greedy.unsqueeze(-1)).squeeze(-1)  # [B, L]
    value = gate_value(config.gate, entropy, greedy_logp, seeds)
    fired = gate_fires(config, value)
    _sync(device)
    t_system1 = time.perf_counter()

    gated = fired.nonzero().squeeze(1)  # [G]
    n_iter = 1 if config.method == "sample" else config.n_mcmc
    trace = _empty_trace(n_iter, batch, length, device)
    tokens, tokens_logp = greedy.clone(), greedy_logp.sum(-1)
    if gated.numel() > 0 and n_iter > 0:
        sub_state = iface.fork(state, gated, length - 1)
        if config.method == "caps":
            result = _metropolis_hastings(iface, sub_state, greedy[gated], base_lp[gated], seeds[gated], config, where, calls)
        else:
            result = _sample_chunks(iface, sub_state, base_lp[gated], seeds[gated], n_iter, where, calls)
        tokens[gated], tokens_logp[gated] = result.tokens, result.tokens_logp
        for name, column in result.trace.items():
            getattr(trace, name)[:, gated] = column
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
        system2=trace.freeze(),
        diagnostics=_diagnostics(trace, greedy, tokens, fired, config.method == "caps", vocab),
        config=config,
        system1_seconds=t_system1 - t_start,
        system2_seconds=t_system2 - t_system1 if gated.numel() > 0 else 0.0,
        model_calls=calls.count,
    )


@dataclass
class _Calls:
    count: int = 0


@dataclass(frozen=True)
class _System2Result:
    tokens: torch.Tensor  # [G, L]
    tokens_logp: torch.Tensor  # [G]
    trace: dict[str, torch.Tensor]  # System2Trace field -> [N, G, ...]


def _system1(
    iface: PrefixCacheModel | UncachedPrefix, context: Context, vocab: int, length: int, where: str, calls: _Calls
) -> tuple[object, torch.Tensor, torch.Tensor]:
    """Greedy decode. Returns the cache state (prefix length L - 1), ``[B, L, V]`` float64 base log-probs
    along the greedy chunk and the ``[B, L]`` greedy tokens."""
    state, logits = iface.start(context)
    calls.count += 1
    logits = check_logits(logits, None, vocab, where)
    batch = logits.shape[0]
    base_lp = torch.empty((batch, length, vocab), dtype=torch.float64, device=logits.device)
    greedy = torch.empty((batch, length), dtype=torch.int64, device=logits.device)
    bad = []
    for t in range(length):
        bad.append(~torch.isfinite(logits).all(dim=-1))
        base_lp[:, t] = torch.log_softmax(logits.to(torch.float64), dim=-1)
        greedy[:, t] = base_lp[:, t].argmax(dim=-1)
        if t < length - 1:
            state, logits = iface.extend(state, greedy[:, t])
            calls.count += 1
            logits = check_logits(logits, batch, vocab, where)
    check_finite(bad, where)
    return state, base_lp, greedy


def _metropolis_hastings(
    iface: PrefixCacheModel | UncachedPrefix,
    state: object,
    chunk: torch.Tensor,
    base_lp: torch.Tensor,
    seeds: torch.Tensor,
    config: CapsConfig,
    where: str,
    calls: _Calls,
) -> _System2Result:
    """``config.n_mcmc`` MH steps on ``p(tau)^alpha`` for G chains started at their greedy chunks.

    Args:
        state: cache state of the G greedy chunks, prefix length L - 1.
        chunk: ``[G, L]`` int64 current chunks (greedy warm start).
        base_lp: ``[G, L, V]`` float64 base log-probs of each position given the chunk's prefix.
        seeds: ``[G]`` int64.
    """
    chains, length = chunk.shape
    device = chunk.device
    n_iter, alpha, temp = config.n_mcmc, config.alpha, config.temperature
    span = config.prefetch_size
    cut_probs = config.cut_probs if config.cut_probs is not None else (1.0 / length,) * length
    cut_cdf = torch.tensor(cut_probs, dtype=torch.float64, device=device).cumsum(0)
    positions = torch.arange(length, device=device)

    chunk, base_lp = chunk.clone(), base_lp.clone()
    # Per-token base and proposal log-probs of the current chunks; the warm start's come from its logits.
    lp_tok = base_lp.gather(-1, chunk.unsqueeze(-1)).squeeze(-1)  # [G, L]
    lq_tok = torch.log_softmax(base_lp / temp, dim=-1).gather(-1, chunk.unsqueeze(-1)).squeeze(-1)
    trace = _empty_trace(n_iter, chains, length, device)
    done = torch.zeros(chains, dtype=torch.int64, device=device)  # iterations consumed per chain
    active = torch.arange(chains, device=device)  # chains still running, in the row order of `state`
    offsets = torch.arange(span, device=device)

    while active.numel() > 0:
        n_active, width = active.numel(), span + 1
        iteration = done[active].unsqueeze(1) + offsets  # [A, K]
        valid = iteration < n_iter
        u_cut = rng.uniform(seeds[active].unsqueeze(1), rng.STREAM_CUT, iteration)
        cut = torch.searchsorted(cut_cdf, (u_cut * cut_cdf[-1]).contiguous(), right=True).clamp_(max=length - 1)
        cut = torch.where(valid, cut, length)
        # Rows [A, K + 1]: column 0 replays the current chunk (cut L); column k + 1 is iteration done + k.
        row_cut = torch.cat([torch.full((n_active, 1), length, device=device), cut], dim=1).reshape(-1)
        row_iter = torch.cat([torch.full((n_active, 1), -1, device=device), iteration], dim=1).reshape(-1)
        row_chain = active.repeat_interleave(width)
        row_seed = seeds[row_chain]
        start = int(row_cut.min())
        pass_state = iface.fork(state, torch.arange(n_active, device=device).repeat_interleave(width), start)
        current = chunk[row_chain]  # [R, L]
        proposal = current.clone()
        lp_rows = base_lp[row_chain]  # [R, L, V]; positions before a row's cut keep the chain's own values
        bad = []
        for p in range(start, length):
            resample = row_cut <= p
            u = rng.uniform(row_seed, rng.STREAM_PROPOSAL_TOKEN, row_iter, p)
            drawn = rng.sample_categorical(lp_rows[:, p] / temp, u)
            proposal[:, p] = torch.where(resample, drawn, current[:, p])
            if p < length - 1:
                pass_state, logits = iface.extend(pass_state, proposal[:, p])
                calls.count += 1
                logits = check_logits(logits, proposal.shape[0], base_lp.shape[-1], where)
                bad.append(~torch.isfinite(logits).all(dim=-1))
                fresh = torch.log_softmax(logits.to(torch.float64), dim=-1)
                lp_rows[:, p + 1] = torch.where(resample.unsqueeze(-1), fresh, lp_rows[:, p + 1])
        check_finite(bad, where)

        new_lp_tok = lp_rows.gather(-1, proposal.unsqueeze(-1)).squeeze(-1)  # [R, L]
        new_lq_tok = torch.log_softmax(lp_rows / temp, dim=-1).gather(-1, proposal.unsqueeze(-1)).squeeze(-1)
        suffix = positions.unsqueeze(0) >= row_cut.unsqueeze(1)  # [R, L]
        zero = torch.zeros((), dtype=torch.float64, device=device)
        logp_new = torch.where(suffix, new_lp_tok, zero).sum(-1)
        logq_fwd = torch.where(suffix, new_lq_tok, zero).sum(-1)
        logp_old = torch.where(suffix, lp_tok[row_chain], zero).sum(-1)
        logq_rev = torch.where(suffix, lq_tok[row_chain], zero).sum(-1)  # old chunk's own conditionals
        log_ratio = acceptance_log_ratio(alpha, logp_new, logp_old, logq_fwd, logq_rev)
        accept_prob = log_ratio.clamp(max=0.0).exp()
        accepted = rng.uniform(row_seed, rng.STREAM_ACCEPT, row_iter).log() < log_ratio

        def per_chain(x: torch.Tensor) -> torch.Tensor:  # [R, ...] -> [A, K, ...], dropping replay rows
            return x.reshape(n_active, width, *x.shape[1:])[:, 1:]

        acc = per_chain(accepted) & valid
        moves = acc & per_chain((proposal != current).any(-1))
        has_move = moves.any(1)
        first_move = torch.where(has_move, moves.to(torch.int8).argmax(1), span)  # [A]
        consumed = valid & (offsets.unsqueeze(0) <= first_move.unsqueeze(1))  # [A, K]
        sel_row = torch.arange(n_active, device=device) * width + torch.where(has_move, first_move + 1, 0)

        a_idx, k_idx = consumed.nonzero(as_tuple=True)
        rows = a_idx * width + 1 + k_idx
        m_idx, g_idx = iteration[a_idx, k_idx], active[a_idx]
        trace.cut[m_idx, g_idx] = row_cut[rows]
        trace.proposal[m_idx, g_idx] = proposal[rows]
        trace.logp_new[m_idx, g_idx] = logp_new[rows]
        trace.logp_old[m_idx, g_idx] = logp_old[rows]
        trace.logq_fwd[m_idx, g_idx] = logq_fwd[rows]
        trace.logq_rev[m_idx, g_idx] = logq_rev[rows]
        trace.accept_prob[m_idx, g_idx] = accept_prob[rows]
        trace.accepted[m_idx, g_idx] = acc[a_idx, k_idx]
        is_move = has_move[a_idx] & (k_idx == first_move[a_idx])
        trace.chain[m_idx, g_idx] = torch.where(is_move.unsqueeze(1), proposal[rows], current[rows])

        chunk[active] = proposal[sel_row]
        base_lp[active] = lp_rows[sel_row]
        lp_tok[active] = new_lp_tok[sel_row]
        lq_tok[active] = new_lq_tok[sel_row]
        done[active] += consumed.sum(1)
        keep = (done[active] < n_iter).nonzero().squeeze(1)
        if keep.numel() > 0:
            state = iface.fork(pass_state, sel_row[keep], length - 1)
        active = active[keep]

    return _System2Result(chunk, lp_tok.sum(-1), trace.as_dict())


def _sample_chunks(
    iface: PrefixCacheModel | UncachedPrefix,
    state: object,
    base_lp: torch.Tensor,
    seeds: torch.Tensor,
    n_samples: int,
    where: str,
    calls: _Calls,
) -> _System2Result:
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
    bad = []
    for p in range(length):
        tokens[:, p] = rng.sample_categorical(lp_p, rng.uniform(row_seed, rng.STREAM_SAMPLE_TOKEN, sample_index, p))
        lp_tok[:, p] = lp_p.gather(-1, tokens[:, p : p + 1]).squeeze(-1)
        if p < length - 1:
            sample_state, logits = iface.extend(sample_state, tokens[:, p])
            calls.count += 1
            logits = check_logits(logits, rows.numel(), vocab, where)
            bad.append(~torch.isfinite(logits).all(dim=-1))
            lp_p = torch.log_softmax(logits.to(torch.float64), dim=-1)
    check_finite(bad, where)

    score = lp_tok.sum(-1).reshape(chains, n_samples)  # [G, N]
    samples = tokens.reshape(chains, n_samples, length)
    best = score.argmax(1)  # first of equals
    trace = _empty_trace(n_samples, chains, length, device)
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
    return _System2Result(chosen, score.gather(1, best.unsqueeze(1)).squeeze(1), trace.as_dict())


@dataclass
class _MutableTrace:
    cut: torch.Tensor
    proposal: torch.Tensor
    logp_new: torch.Tensor
    logp_old: torch.Tensor
    logq_fwd: torch.Tensor
    logq_rev: torch.Tensor
    accept_prob: torch.Tensor
    accepted: torch.Tensor
    chain: torch.Tensor

    def as_dict(self) -> dict[str, torch.Tensor]:
        return dict(self.__dict__)

    def freeze(self) -> System2Trace:
        return System2Trace(**self.__dict__)


def _empty_trace(n_iter: int, batch: int, length: int, device: torch.device) -> _MutableTrace:
    def floats() -> torch.Tensor:
        return torch.full((n_iter, batch), math.nan, dtype=torch.float64, device=device)

    return _MutableTrace(
        cut=torch.full((n_iter, batch), -1, dtype=torch.int64, device=device),
        proposal=torch.full((n_iter, batch, length), -1, dtype=torch.int64, device=device),
        logp_new=floats(),
        logp_old=floats(),
        logq_fwd=floats(),
        logq_rev=floats(),
        accept_prob=floats(),
        accepted=torch.zeros((n_iter, batch), dtype=torch.bool, device=device),
        chain=torch.full((n_iter, batch, length), -1, dtype=torch.int64, device=device),
    )


def _chunk_hash(tokens: torch.Tensor) -> torch.Tensor:
    """``[..., L]`` int64 -> ``[...]`` int64 hash (collisions have probability ~2**-64)."""
    h = torch.zeros(tokens.shape[:-1], dtype=torch.int64, device=tokens.device)
    for t in range(tokens.shape[-1]):
        h = rng._mix64(h ^ rng._mix64(tokens[..., t] + t * 1_000_003))
    return h


def _count_distinct(hashes: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Distinct values per column of ``[M, B]`` hashes, counting only entries where ``mask`` ``[M, B]``."""
    fill = torch.iinfo(torch.int64).min
    ordered = torch.where(mask, hashes, fill).sort(dim=0).values
    is_new = torch.ones_like(ordered, dtype=torch.bool)
    is_new[1:] = ordered[1:] != ordered[:-1]
    return (is_new & (ordered != fill)).sum(0)


def _diagnostics(
    trace: _MutableTrace, greedy: torch.Tensor, tokens: torch.Tensor, fired: torch.Tensor, is_mh: bool, vocab: int
) -> Diagnostics:
    batch, length = greedy.shape
    ran = trace.cut >= 0  # [N, B]
    if is_mh:
        visited = torch.cat([greedy.unsqueeze(0), trace.chain], dim=0)  # [N + 1, B, L]
        visited_mask = torch.cat([torch.ones_like(ran[:1]), ran], dim=0)
    else:
        visited, visited_mask = torch.cat([greedy.unsqueeze(0), tokens.unsqueeze(0)]), torch.ones((2, batch), dtype=torch.bool, device=greedy.device)
    ran_any = ran.any(0)
    acceptance = torch.where(
        ran_any & torch.tensor(is_mh, device=greedy.device),
        trace.accepted.to(torch.float64).sum(0) / ran.sum(0).clamp(min=1),
        math.nan,
    )
    cut_hist = torch.zeros((batch, length), dtype=torch.int64, device=greedy.device)
    cut_hist.scatter_add_(1, trace.cut.clamp(min=0).T, ran.T.to(torch.int64))
    first_changed = ((visited[..., 0] != greedy[:, 0]) & visited_mask).any(0)
    return Diagnostics(
        acceptance_rate=acceptance,
        distinct_chunks=_count_distinct(_chunk_hash(visited), visited_mask),
        distinct_proposals=_count_distinct(_chunk_hash(trace.proposal), ran),
        hamming_from_greedy=(tokens != greedy).sum(-1),
        first_token_changed=first_changed,
        cut_histogram=cut_hist,
    )


def _resolve_seeds(
    seeds: torch.Tensor | None, generator: torch.Generator | None, batch: int, device: torch.device
) -> torch.Tensor:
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
