"""``ChunkDecision``: everything ``decode_chunk`` decided for a batch, as tensors with documented shapes.

Shapes: B batch items, L tokens per chunk, N System-2 iterations (``config.n_mcmc``; 1 for ``sample``).
Rows of items whose gate did not fire hold fill values in the System-2 trace: -1 for ints, NaN for
floats, False for flags. Log-probabilities are natural logs under the base model at temperature 1
unless said otherwise; entropies are in nats.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch

from capsviz.caps.config import CapsConfig


@dataclass(frozen=True)
class System2Trace:
    """Every System-2 iteration of every batch item.

    For ``caps`` each iteration m is one Metropolis-Hastings step: a proposal that keeps the current chunk's
    first ``cut`` tokens and resamples the rest at the proposal temperature, accepted with
    ``min(1, exp(alpha * (logp_new - logp_old) + logq_rev - logq_fwd))``. For ``best_of_n``/``sample``
    each iteration is one temperature-1 sample of the whole chunk (``cut`` 0); ``accepted`` marks the
    winner and the MH-only fields (``logq_rev``, ``accept_prob``) are NaN.
    """

    cut: torch.Tensor
    """``[N, B]`` int64: first resampled token position, in [0, L)."""
    proposal: torch.Tensor
    """``[N, B, L]`` int64: the proposed chunk."""
    logp_new: torch.Tensor
    """``[N, B]`` float64: log p of the proposal's suffix (positions >= cut) given its prefix."""
    logp_old: torch.Tensor
    """``[N, B]`` float64: log p of the current chunk's suffix (positions >= cut)."""
    logq_fwd: torch.Tensor
    """``[N, B]`` float64: log q(new | old), the proposal's suffix under the proposal distribution."""
    logq_rev: torch.Tensor
    """``[N, B]`` float64: log q(old | new), the current suffix under its own proposal conditionals."""
    accept_prob: torch.Tensor
    """``[N, B]`` float64: the MH acceptance probability, in [0, 1]."""
    accepted: torch.Tensor
    """``[N, B]`` bool: the proposal was accepted (MH) or won (best-of-N)."""
    chain: torch.Tensor
    """``[N, B, L]`` int64: the chain's chunk after iteration m (MH); the best chunk so far (best-of-N)."""

    @property
    def num_iterations(self) -> int:
        return int(self.cut.shape[0])

    @classmethod
    def empty(cls, n_iter: int, batch: int, length: int, device: torch.device) -> System2Trace:
        """A trace filled with the "did not run" values (-1 ints, NaN floats, False flags). The decoder
        fills its tensors in place (the dataclass is frozen, its tensors are not)."""

        def floats() -> torch.Tensor:
            return torch.full((n_iter, batch), math.nan, dtype=torch.float64, device=device)

        def chunks() -> torch.Tensor:
            return torch.full((n_iter, batch, length), -1, dtype=torch.int64, device=device)

        return cls(
            cut=torch.full((n_iter, batch), -1, dtype=torch.int64, device=device),
            proposal=chunks(),
            logp_new=floats(),
            logp_old=floats(),
            logq_fwd=floats(),
            logq_rev=floats(),
            accept_prob=floats(),
            accepted=torch.zeros((n_iter, batch), dtype=torch.bool, device=device),
            chain=chunks(),
        )

    def scatter_items(self, items: torch.Tensor, other: System2Trace) -> None:
        """Write ``other`` (whose batch is ``items``) into columns ``items`` of this trace, in place."""
        for f in fields(self):
            getattr(self, f.name)[:, items] = getattr(other, f.name)


@dataclass(frozen=True)
class Diagnostics:
    """What the acceptance rate alone hides (tempered proposals often re-propose the same branch)."""

    acceptance_rate: torch.Tensor
    """``[B]`` float64: accepted / N over the item's MH iterations (NaN where System 2 did not run)."""
    moves: torch.Tensor
    """``[B]`` int64: accepted proposals that changed the chunk (an accepted identical chunk is no move)."""
    distinct_chunks: torch.Tensor
    """``[B]`` int64: distinct chunks the MH chain visited, its greedy start included; for the sampling
    baselines, distinct chunks sampled; 1 without System 2."""
    distinct_proposals: torch.Tensor
    """``[B]`` int64: distinct chunks proposed (0 without System 2)."""
    hamming_from_greedy: torch.Tensor
    """``[B]`` int64: positions where the final chunk differs from the greedy one."""
    first_token_changed: torch.Tensor
    """``[B]`` bool: some chunk the chain visited (the baselines: sampled) has a first token other than
    the greedy one."""
    cut_histogram: torch.Tensor
    """``[B, L]`` int64: how often each cut index was drawn."""


@dataclass(frozen=True)
class ChunkDecision:
    """The decision for one chunk of a batch of B contexts."""

    tokens: torch.Tensor
    """``[B, L]`` int64: the chunk to execute."""
    greedy_tokens: torch.Tensor
    """``[B, L]`` int64: System 1's greedy chunk."""
    entropy: torch.Tensor
    """``[B, L]`` float64: Shannon entropy (nats) of each token's distribution along the greedy chunk."""
    greedy_logp: torch.Tensor
    """``[B, L]`` float64: log p of each greedy token given the greedy prefix."""
    tokens_logp: torch.Tensor
    """``[B]`` float64: log p of the whole executed chunk."""
    gate_value: torch.Tensor
    """``[B]`` float64: the gate metric of the greedy chunk (see ``GateMetric``)."""
    gate_fired: torch.Tensor
    """``[B]`` bool: System 2 ran on this item."""
    seeds: torch.Tensor
    """``[B]`` int64: the per-item seeds; ``decode_chunk(..., seeds=seeds[b:b+1])`` on item b alone
    reproduces its decision exactly."""
    system2: System2Trace
    """The System-2 trace."""
    diagnostics: Diagnostics
    """Chain diagnostics."""
    config: CapsConfig
    """The config that made this decision."""
    system1_seconds: float
    """Wall time of System 1 (greedy decode and gate), seconds. With gate ``always`` (CAPS), System 2's
    first pre-fetch pass decodes the greedy chunk in the same model calls, and this is that pass's time."""
    system2_seconds: float
    """Wall time of System 2 (0 when no item was gated), seconds; with gate ``always``, what follows the
    shared first pass."""
    model_calls: int
    """Calls of start/extend (or next_logits) made for this decision, all phases."""
    stop_token: int | None = None
    """The model's stop token (variable-length chunks, ``capsviz.caps.stopping``): a chunk ends at its first
    stop token and the positions after it hold the stop token again. None: every chunk holds L tokens."""

    @property
    def batch_size(self) -> int:
        return int(self.tokens.shape[0])

    @property
    def lengths(self) -> torch.Tensor:
        """``[B]`` int64 tokens of each executed chunk, its stop token included (L without a stop token)."""
        from capsviz.caps.stopping import chunk_lengths

        return chunk_lengths(self.tokens, self.stop_token)

    @property
    def changed(self) -> torch.Tensor:
        """``[B]`` bool: the executed chunk differs from the greedy one."""
        return (self.tokens != self.greedy_tokens).any(dim=-1)
