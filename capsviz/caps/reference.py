"""The paper's System 2 as written: Metropolis-Hastings on ``p(tau)^alpha``, one proposal at a time.

This is the specification that ``capsviz.caps.mh.metropolis_hastings`` (batched, pre-fetching, cached) is
tested against for identical decisions; it runs the model on full prefixes, one chain and one token at a
time, and is far too slow to decode with. It draws from the same keyed uniforms (``capsviz.caps.rng``), so
a chain here and the same chain in the fast path must make every choice alike.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from capsviz.caps import rng
from capsviz.caps.config import CapsConfig
from capsviz.caps.model import Context, TokenModel
from capsviz.caps.stopping import stop_token_of, stopped_logits


@dataclass(frozen=True)
class ReferenceChain:
    """One chain of ``n_mcmc`` MH steps from the greedy chunk (N iterations, L tokens)."""

    greedy: torch.Tensor
    """``[L]`` int64: System 1's chunk, the warm start."""
    cut: torch.Tensor
    """``[N]`` int64: each proposal keeps the current chunk's first ``cut`` tokens."""
    proposal: torch.Tensor
    """``[N, L]`` int64: the proposed chunks."""
    accept_prob: torch.Tensor
    """``[N]`` float64: ``min(1, exp(log ratio))``."""
    accepted: torch.Tensor
    """``[N]`` bool."""
    chain: torch.Tensor
    """``[N, L]`` int64: the current chunk after each iteration; the last row is the executed chunk."""


def reference_mh(model: TokenModel, context: Context, config: CapsConfig, seed: int) -> ReferenceChain:
    """System 1 then ``config.n_mcmc`` MH steps for one item (``context`` has batch size 1). With a
    ``stop_token`` (variable-length chunks), the cut is drawn within the current chunk and q includes it."""
    length, alpha, temp = model.chunk_len, config.alpha, config.temperature
    seeds = torch.tensor([seed], dtype=torch.int64)
    positions = torch.arange(length)
    stop = stop_token_of(model)

    def log_p(chunk: torch.Tensor, t: int) -> torch.Tensor:
        """``[V]`` float64 log p(token t | context, chunk[:t]); after a stop token, a point mass on it."""
        logits = model.next_logits(context, chunk[:t].unsqueeze(0))
        if stop is not None:
            logits = stopped_logits(logits, chunk[:t].unsqueeze(0), stop)
        return torch.log_softmax(logits[0].to(torch.float64), dim=-1)

    def n_tokens(chunk: torch.Tensor) -> int:
        """The chunk's length: through its first stop token, else L."""
        ends = (chunk == stop).nonzero() if stop is not None else []
        return int(ends[0]) + 1 if len(ends) else length

    greedy = torch.zeros(length, dtype=torch.int64)
    for t in range(length):
        greedy[t] = log_p(greedy, t).argmax()

    cut_probs = config.cut_probs if config.cut_probs is not None else (1.0 / length,) * length
    cut_cdf = torch.tensor(cut_probs, dtype=torch.float64).cumsum(0)
    x = greedy.clone()
    x_lp = torch.stack([log_p(x, t) for t in range(length)])  # [L, V]
    cuts, proposals, probs, accepts, chain = [], [], [], [], []
    for m in range(config.n_mcmc):
        u_cut = rng.uniform(seeds, rng.STREAM_CUT, m)
        n_x = n_tokens(x)  # with a stop token, the cut falls within the current chunk: [0, n(x))
        cut = int(torch.searchsorted(cut_cdf, u_cut * cut_cdf[n_x - 1], right=True).clamp(max=n_x - 1))
        y, y_lp = x.clone(), x_lp.clone()
        for t in range(cut, length):  # keep x[:cut], resample the suffix at temperature T
            y_lp[t] = log_p(y, t)
            u_token = rng.uniform(seeds, rng.STREAM_PROPOSAL_TOKEN, m, t)
            y[t] = rng.sample_categorical((y_lp[t] / temp).unsqueeze(0), u_token)[0]
        suffix = positions >= cut
        zero = torch.zeros((), dtype=torch.float64)

        def suffix_sum(lp: torch.Tensor, chunk: torch.Tensor) -> torch.Tensor:
            return torch.where(suffix, lp.gather(-1, chunk.unsqueeze(-1)).squeeze(-1), zero).sum()

        logp_new, logp_old = suffix_sum(y_lp, y), suffix_sum(x_lp, x)
        logq_fwd = suffix_sum(torch.log_softmax(y_lp / temp, dim=-1), y)
        logq_rev = suffix_sum(torch.log_softmax(x_lp / temp, dim=-1), x)  # x's own conditionals
        if stop is not None:  # q includes the cut's probability, P(c | n) = cut_probs[c] / sum(cut_probs[:n])
            logq_fwd = logq_fwd + math.log(cut_probs[cut]) - math.log(sum(cut_probs[:n_x]))
            logq_rev = logq_rev + math.log(cut_probs[cut]) - math.log(sum(cut_probs[: n_tokens(y)]))
        log_ratio = alpha * (logp_new - logp_old) + logq_rev - logq_fwd
        accepted = bool(rng.uniform(seeds, rng.STREAM_ACCEPT, m).log() < log_ratio)
        if accepted:
            x, x_lp = y, y_lp
        cuts.append(cut)
        proposals.append(y)
        probs.append(log_ratio.clamp(max=0.0).exp())
        accepts.append(accepted)
        chain.append(x.clone())
    return ReferenceChain(
        greedy=greedy,
        cut=torch.tensor(cuts, dtype=torch.int64),
        proposal=torch.stack(proposals) if proposals else torch.empty((0, length), dtype=torch.int64),
        accept_prob=torch.stack(probs) if probs else torch.empty(0, dtype=torch.float64),
        accepted=torch.tensor(accepts, dtype=torch.bool),
        chain=torch.stack(chain) if chain else torch.empty((0, length), dtype=torch.int64),
    )
