"""Variable-length chunks (FAST-style): a chunk ends at the model's stop token, so it holds 1 .. L tokens.

A ``TokenModel`` with an int attribute ``stop_token`` (in [0, V)) decodes chunks that end at the first stop
token (included in the chunk); a chunk with no stop token ends at L tokens. A chunk is still stored as
``[L]`` tokens: the positions after its end hold the stop token again (``fill``). The decoder sees such a
model through ``StoppingPrefix``, whose next-token distribution after the end is a point mass on the stop
token (``after_stop``): every fixed-length [L] path then samples, scores and enumerates variable-length
chunks (a filled position has log-probability 0 and entropy 0). What depends on the length beyond that is
MH's cut, drawn within the current chunk (``capsviz.caps.mh``; its Hastings term is derived in
docs/variable-length-chunks.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from capsviz.caps.model import Context, GraftingInterface, PrefixInterface, grafting

MASKED_LOGIT = -1.0e4
"""Logit of every token but the stop token after a chunk's end: finite (the ``TokenModel`` contract), and
``exp(MASKED_LOGIT)`` is 0 in float64, so the point mass is exact."""

NO_STOP = 1 << 30
"""``stop_at`` of a row whose prefix holds no stop token."""


def stop_token_of(model: object) -> int | None:
    """The model's ``stop_token`` attribute, or None for a fixed-length model."""
    return getattr(model, "stop_token", None)


def chunk_lengths(tokens: torch.Tensor, stop_token: int | None) -> torch.Tensor:
    """``[..., L]`` int64 tokens -> ``[...]`` int64 chunk lengths: 1 + the first stop's position, else L."""
    length = tokens.shape[-1]
    if stop_token is None:
        return torch.full(tokens.shape[:-1], length, dtype=torch.int64, device=tokens.device)
    is_stop = tokens == stop_token
    first = torch.where(is_stop.any(-1), is_stop.to(torch.int8).argmax(-1), length - 1)
    return first + 1


def after_stop(logits: torch.Tensor, ended: torch.Tensor, stop_token: int) -> torch.Tensor:
    """``[B, V]`` logits with the rows where ``ended`` (``[B]`` bool: the prefix holds a stop token) replaced
    by a point mass on ``stop_token`` (0 there, ``MASKED_LOGIT`` elsewhere). Logits that break the contract
    are returned as they are, for the decoder's checks to name."""
    if not isinstance(logits, torch.Tensor) or logits.ndim != 2 or logits.shape[0] != ended.shape[0] or not logits.is_floating_point():
        return logits
    point = torch.full((logits.shape[-1],), MASKED_LOGIT, dtype=logits.dtype, device=logits.device)
    point[stop_token] = 0.0
    return torch.where(ended.to(logits.device).unsqueeze(1), point, logits)


def stopped_logits(logits: torch.Tensor, prefix: torch.Tensor, stop_token: int) -> torch.Tensor:
    """``after_stop`` for a ``[B, t]`` prefix given whole (the no-cache path)."""
    return after_stop(logits, (prefix == stop_token).any(1), stop_token)


@dataclass(frozen=True)
class _StopState:
    inner: Any
    stop_at: torch.Tensor
    """``[B]`` int64 position of the first stop token within the prefix, or ``NO_STOP``."""
    length: int


class StoppingPrefix:
    """The prefix-cache interface of a stop-token model (its own cache, or ``UncachedPrefix``), with the
    point mass after each row's end. Has ``graft`` when the interface it wraps has it (``StoppingGraft``)."""

    def __init__(self, inner: PrefixInterface, stop_token: int) -> None:
        self.inner, self.stop_token = inner, stop_token
        self.vocab_size, self.chunk_len = inner.vocab_size, inner.chunk_len

    def start(self, context: Context) -> tuple[_StopState, torch.Tensor]:
        state, logits = self.inner.start(context)
        rows, device = (logits.shape[0], logits.device) if isinstance(logits, torch.Tensor) and logits.ndim else (0, None)
        stop_at = torch.full((rows,), NO_STOP, dtype=torch.int64, device=device)
        return _StopState(state, stop_at, 0), logits  # the empty prefix holds no stop token

    def extend(self, state: _StopState, tokens: torch.Tensor) -> tuple[_StopState, torch.Tensor]:
        inner, logits = self.inner.extend(state.inner, tokens)
        tokens = tokens.to(state.stop_at.device)
        stop_at = torch.where((state.stop_at == NO_STOP) & (tokens == self.stop_token), state.length, state.stop_at)
        return _StopState(inner, stop_at, state.length + 1), after_stop(logits, stop_at < NO_STOP, self.stop_token)

    def fork(self, state: _StopState, rows: torch.Tensor, length: int) -> _StopState:
        stop_at = state.stop_at[rows.to(state.stop_at.device)]
        return _StopState(self.inner.fork(state.inner, rows, length), torch.where(stop_at < length, stop_at, NO_STOP), length)


class StoppingGraft(StoppingPrefix):
    def __init__(self, inner: GraftingInterface, stop_token: int) -> None:
        super().__init__(inner, stop_token)
        self.grafter = inner

    def graft(self, state: _StopState | None, rows: torch.Tensor, donor: _StopState, donor_rows: torch.Tensor, length: int) -> _StopState:
        inner = self.grafter.graft(None if state is None else state.inner, rows, donor.inner, donor_rows, length)
        parts = [donor.stop_at[donor_rows.to(donor.stop_at.device)]]
        if state is not None:
            parts.insert(0, state.stop_at[rows.to(state.stop_at.device)])
        stop_at = torch.cat(parts)
        return _StopState(inner, torch.where(stop_at < length, stop_at, NO_STOP), length)


def stopping_interface(iface: PrefixInterface, stop_token: int) -> StoppingPrefix:
    grafter = grafting(iface)
    return StoppingGraft(grafter, stop_token) if grafter is not None else StoppingPrefix(iface, stop_token)
