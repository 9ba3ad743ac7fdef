"""System 2 by sequential Monte Carlo: particles over the chunk's tokens targeting ``p(tau)^alpha``.

The power distribution factorises over the tokens, ``p(tau)^alpha = prod_t p(x_t | x_<t)^alpha``, so K
particles grow the chunk one token at a time: each draws ``x_t`` from the proposal ``q_t`` (the base
conditional at temperature T, default ``1 / alpha``) and multiplies its weight by
``p(x_t | x_<t)^alpha / q_t(x_t | x_<t)``; at T = 1 / alpha that is ``sum_v p(v | x_<t)^alpha``, the same for
every token, the locally optimal proposal (Power-SMC, arXiv 2602.10273). When an item's effective sample
size falls below ``RESAMPLE_ESS`` of its particles, they are resampled (systematic resampling) and their
weights reset. At the end one particle is picked in proportion to its weight: as K grows, the picked chunk's
distribution converges to ``p(tau)^alpha``.

It costs the model calls of one chunk, L - 1 extends of G * K rows, like best-of-K. Every draw is keyed
(``capsviz.caps.rng``) by the item's seed and the draw's coordinates (particle, position), so an item
decides alike in any batch. The trace holds the K final particles as the proposals (cut 0); ``accepted``
marks the one picked.

Variable-length chunks (a ``stop_token``) need nothing here: the decoder hands it a ``StoppingPrefix``, whose
point mass after a particle's stop gives increments of exactly 0, so each weight covers the particle's own
length, the stop token's factor included (``docs/variable-length-chunks.md``).
"""

from __future__ import annotations

from typing import Any

import torch

from capsviz.caps import rng
from capsviz.caps._buffers import CallCounter, System2Result
from capsviz.caps.config import CapsConfig
from capsviz.caps.decision import System2Trace
from capsviz.caps.model import PrefixInterface, check_finite, check_logits

RESAMPLE_ESS = 0.5
"""Resample an item's particles when their effective sample size is below this fraction of K (a common
default: resampling every step would add noise, never resampling would let a few particles carry all weight)."""


def power_smc(
    iface: PrefixInterface,
    state: Any,
    base_lp: torch.Tensor,
    seeds: torch.Tensor,
    config: CapsConfig,
    where: str,
    calls: CallCounter,
) -> System2Result:
    """``config.n_mcmc`` particles per item; returns the picked chunks and the trace of the final particles.

    Args:
        state: cache state of the G gated items (any prefix length; forked to the empty prefix).
        base_lp: ``[G, L, V]`` float64 base log-probs along the greedy chunks; only position 0 is read.
        seeds: ``[G]`` int64 per-item seeds.
    """
    items, length, vocab = base_lp.shape
    device = base_lp.device
    n_particles, alpha, temp = config.n_mcmc, config.alpha, config.temperature
    rows = torch.arange(items, device=device).repeat_interleave(n_particles)  # row -> item
    particle = torch.arange(n_particles, device=device).repeat(items)  # row -> particle slot
    row_seed = seeds[rows]
    grid = torch.arange(items, device=device).unsqueeze(1) * n_particles  # [G, 1] first row of each item

    smc_state = iface.fork(state, rows, 0)
    tokens = torch.zeros((rows.numel(), length), dtype=torch.int64, device=device)
    lp_tok = torch.zeros((rows.numel(), length), dtype=torch.float64, device=device)
    lq_tok = torch.zeros((rows.numel(), length), dtype=torch.float64, device=device)
    log_w = torch.zeros((items, n_particles), dtype=torch.float64, device=device)
    lp_t = base_lp[rows, 0]
    outputs = []
    for t in range(length):
        lq_t = torch.log_softmax(lp_t / temp, dim=-1)
        tokens[:, t] = rng.sample_categorical(lq_t, rng.uniform(row_seed, rng.STREAM_SMC_TOKEN, particle, t))
        lp_tok[:, t] = lp_t.gather(-1, tokens[:, t : t + 1]).squeeze(-1)
        lq_tok[:, t] = lq_t.gather(-1, tokens[:, t : t + 1]).squeeze(-1)
        log_w = log_w + incremental_log_weight(alpha, lp_tok[:, t], lq_tok[:, t]).view(items, n_particles)
        if t == length - 1:
            break
        ancestors = _resample(log_w, seeds, t)  # [G, K] particle slots, identity where no resampling
        resampled = (ancestors != torch.arange(n_particles, device=device)).any(1)
        if bool(resampled.any()):
            source = (grid + ancestors).reshape(-1)
            tokens, lp_tok, lq_tok = tokens[source], lp_tok[source], lq_tok[source]
            log_w = torch.where(resampled.unsqueeze(1), 0.0, log_w)
            smc_state = iface.fork(smc_state, source, t)
        smc_state, logits = iface.extend(smc_state, tokens[:, t])
        calls.count += 1
        logits = check_logits(logits, rows.numel(), vocab, where)
        outputs.append(logits)
        lp_t = torch.log_softmax(logits.to(torch.float64), dim=-1)
    check_finite(outputs, where, calls.count - len(outputs))

    weights = torch.softmax(log_w, dim=1)  # [G, K]
    pick = rng.sample_categorical(weights.log(), rng.uniform(seeds, rng.STREAM_SMC_PICK))  # [G]
    particles = tokens.view(items, n_particles, length)
    chosen = particles[torch.arange(items, device=device), pick]
    score = lp_tok.sum(-1).view(items, n_particles)
    trace = System2Trace.empty(n_particles, items, length, device)
    trace.cut.zero_()
    trace.proposal.copy_(particles.transpose(0, 1))
    trace.logp_new.copy_(score.T)
    trace.logq_fwd.copy_(lq_tok.sum(-1).view(items, n_particles).T)
    trace.accepted.copy_(torch.arange(n_particles, device=device).unsqueeze(1) == pick.unsqueeze(0))
    trace.chain.copy_(chosen.unsqueeze(0).expand(n_particles, -1, -1))
    return System2Result(chosen, score.gather(1, pick.unsqueeze(1)).squeeze(1), trace)


def incremental_log_weight(alpha: float, lp: torch.Tensor, lq: torch.Tensor) -> torch.Tensor:
    """log of ``p(x_t | x_<t)^alpha / q_t(x_t | x_<t)``: the token's factor of the target over the proposal's."""
    return alpha * lp - lq


def _resample(log_w: torch.Tensor, seeds: torch.Tensor, t: int) -> torch.Tensor:
    """``[G, K]`` ancestor slots: systematic resampling for the items whose effective sample size is below
    ``RESAMPLE_ESS * K`` (one keyed uniform per item and position), the identity for the others."""
    items, k = log_w.shape
    w = torch.softmax(log_w, dim=1)
    ess = 1.0 / (w * w).sum(1)
    identity = torch.arange(k, device=log_w.device).expand(items, k)
    low = ess < RESAMPLE_ESS * k
    if not bool(low.any()):
        return identity
    u0 = rng.uniform(seeds, rng.STREAM_SMC_RESAMPLE, t)  # [G]
    points = (u0.unsqueeze(1) + torch.arange(k, device=log_w.device, dtype=torch.float64)) / k
    cdf = w.cumsum(1)
    ancestors = torch.searchsorted(cdf, points * cdf[:, -1:], right=True).clamp_(max=k - 1)
    return torch.where(low.unsqueeze(1), ancestors, identity)


__all__ = ["RESAMPLE_ESS", "incremental_log_weight", "power_smc"]
