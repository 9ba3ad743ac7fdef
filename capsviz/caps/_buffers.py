"""Mutable buffers that the decoder fills before freezing them into a ``ChunkDecision``."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from capsviz.caps.decision import System2Trace


@dataclass
class CallCounter:
    """Model calls (start/extend or next_logits) made for one decision."""

    count: int = 0


@dataclass
class TraceBuffer:
    """``System2Trace``'s fields, writable; see ``System2Trace`` for shapes and meanings."""

    cut: torch.Tensor
    proposal: torch.Tensor
    logp_new: torch.Tensor
    logp_old: torch.Tensor
    logq_fwd: torch.Tensor
    logq_rev: torch.Tensor
    accept_prob: torch.Tensor
    accepted: torch.Tensor
    chain: torch.Tensor

    @classmethod
    def empty(cls, n_iter: int, batch: int, length: int, device: torch.device) -> TraceBuffer:
        """Filled with the "did not run" values: -1 ints, NaN floats, False flags."""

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

    def scatter_items(self, items: torch.Tensor, other: TraceBuffer) -> None:
        """Write ``other`` (whose batch is ``items``) into columns ``items`` of this buffer."""
        for name, column in other.__dict__.items():
            getattr(self, name)[:, items] = column

    def freeze(self) -> System2Trace:
        return System2Trace(**self.__dict__)


@dataclass(frozen=True)
class System2Result:
    """What System 2 returns for its G gated items."""

    tokens: torch.Tensor
    """``[G, L]`` int64 chunks to execute."""
    tokens_logp: torch.Tensor
    """``[G]`` float64 log p of those chunks."""
    trace: TraceBuffer
    """The trace, batch G."""
