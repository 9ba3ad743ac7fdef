"""What the decoder needs from a policy: the ``TokenModel`` protocol and its optional prefix cache.

A ``Context`` is whatever conditions the policy (observation, instruction, history): a tensor or a
(nested) dict of tensors whose leading dimension is the batch B. The decoder only ever indexes it along
dim 0, e.g. to run System 2 on the gated items alone.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, TypeAlias, cast, runtime_checkable

import torch

from capsviz.caps.errors import CapsInputError

Context: TypeAlias = torch.Tensor | dict[str, Any]


@runtime_checkable
class TokenModel(Protocol):
    """An autoregressive action-token policy over chunks of ``chunk_len`` tokens.

    Optional attribute ``stop_token`` (an int in [0, V)): chunks end at the first stop token, so they hold
    1 .. L tokens (``capsviz.caps.stopping``); without it (or None), every chunk holds L tokens."""

    vocab_size: int
    """V: number of action tokens."""
    chunk_len: int
    """L: tokens per action chunk."""

    def next_logits(self, context: Context, prefix: torch.Tensor) -> torch.Tensor:
        """Logits of chunk token t given the context and the first t tokens.

        Args:
            context: tensor or nested dict of tensors, leading dim B.
            prefix: ``[B, t]`` int64 token ids, ``0 <= t < L``.

        Returns:
            ``[B, V]`` float logits for token t (finite: mask with large negative values, not -inf).
        """
        ...


@runtime_checkable
class PrefixCacheModel(TokenModel, Protocol):
    """A ``TokenModel`` with an incremental path. Cache states are opaque to the decoder, which uses each
    state exactly once (start -> extend -> ... -> fork -> extend ...), so a model may update them in place.
    Decisions with and without the cache are identical (up to the model's own float rounding)."""

    def start(self, context: Context) -> tuple[Any, torch.Tensor]:
        """Encode the context. Returns ``(state, logits)`` with the state holding the empty prefix and
        ``[B, V]`` logits of token 0."""
        ...

    def extend(self, state: Any, tokens: torch.Tensor) -> tuple[Any, torch.Tensor]:
        """Append ``[B]`` int64 tokens (one per row) to every row's prefix, of common length t < L - 1.
        Returns ``(state, logits)`` with ``[B, V]`` logits of token t + 1."""
        ...

    def fork(self, state: Any, rows: torch.Tensor, length: int) -> Any:
        """A state whose row k is row ``rows[k]`` of ``state`` cut to its first ``length`` tokens.
        ``rows`` is ``[K]`` int64 (repeats allowed); ``0 <= length <=`` the state's prefix length."""
        ...


@runtime_checkable
class GraftingPrefixCache(PrefixCacheModel, Protocol):
    """A prefix cache that can also combine two states. Optional: with it, MH does not re-run the model on
    the current chunks in each pre-fetch pass (their cache is kept and proposals fork from it directly);
    decisions are the same either way."""

    def graft(self, state: Any | None, rows: torch.Tensor, donor: Any, donor_rows: torch.Tensor, length: int) -> Any:
        """A state holding rows ``rows`` of ``state`` followed by rows ``donor_rows`` of ``donor``, every row cut
        to its first ``length`` tokens. ``state`` (None: no rows from it) is used up as by ``fork``; ``donor``
        is only read and stays valid: the decoder grafts from it again. ``length`` is at most each state's
        prefix length."""
        ...


class PrefixInterface(Protocol):
    """What the decoder drives: ``PrefixCacheModel``'s incremental path (a model's own cache, ``UncachedPrefix``
    or ``capsviz.caps.stopping.StoppingPrefix`` around either). States are opaque to the decoder."""

    vocab_size: int
    chunk_len: int

    def start(self, context: Context) -> tuple[Any, torch.Tensor]: ...

    def extend(self, state: Any, tokens: torch.Tensor) -> tuple[Any, torch.Tensor]: ...

    def fork(self, state: Any, rows: torch.Tensor, length: int) -> Any: ...


class GraftingInterface(PrefixInterface, Protocol):
    """A ``PrefixInterface`` with ``GraftingPrefixCache.graft``."""

    def graft(self, state: Any | None, rows: torch.Tensor, donor: Any, donor_rows: torch.Tensor, length: int) -> Any: ...


def context_batch_size(context: Context) -> int:
    """B: the leading dimension shared by every tensor in the context."""
    if any(leaf.ndim == 0 for leaf in _leaves(context)):
        raise CapsInputError("context tensors need a leading batch dimension (got a 0-d tensor)")
    sizes = {leaf.shape[0] for leaf in _leaves(context)}
    if len(sizes) != 1:
        raise CapsInputError(
            f"context tensors must share one leading batch dimension (got sizes {sorted(sizes)})"
            if sizes
            else "context holds no tensor: pass a tensor or a dict of tensors with a leading batch dimension"
        )
    return sizes.pop()


def context_device(context: Context) -> torch.device:
    """Device of the context's first tensor."""
    return next(iter(_leaves(context))).device


def index_context(context: Context, rows: torch.Tensor) -> Context:
    """The context with every tensor indexed by ``rows`` (``[K]`` int64) along dim 0."""
    if isinstance(context, torch.Tensor):
        return context.index_select(0, rows.to(context.device))
    if isinstance(context, dict):
        return {key: index_context(value, rows) for key, value in context.items()}
    return context  # non-tensor leaves (e.g. a shared string) are shared by every row


def concat_context(first: Context, second: Context) -> Context:
    """The rows of ``first`` followed by those of ``second`` (two contexts of the same structure)."""
    if isinstance(first, torch.Tensor):
        return torch.cat([first, cast(torch.Tensor, second).to(first.device)])
    if isinstance(first, dict):
        return {key: concat_context(value, second[key]) for key, value in first.items()}
    return first


def grafting(iface: PrefixInterface) -> GraftingInterface | None:
    """``iface`` when it has ``graft`` (``GraftingPrefixCache``), else None."""
    return cast(GraftingInterface, iface) if callable(getattr(iface, "graft", None)) else None


def _leaves(context: Context) -> list[torch.Tensor]:
    if isinstance(context, torch.Tensor):
        return [context]
    if isinstance(context, dict):
        return [leaf for value in context.values() for leaf in _leaves(value)]
    return []


def check_model(model: object) -> None:
    """Raise ``CapsInputError`` unless ``model`` looks like a ``TokenModel``."""
    for name in ("vocab_size", "chunk_len"):
        value = getattr(model, name, None)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise CapsInputError(f"{type(model).__name__}.{name} must be a positive int (got {value!r})")
    if not callable(getattr(model, "next_logits", None)):
        raise CapsInputError(f"{type(model).__name__} has no next_logits(context, prefix) method")
    stop, vocab = getattr(model, "stop_token", None), getattr(model, "vocab_size")
    if stop is not None and (isinstance(stop, bool) or not isinstance(stop, int) or not 0 <= stop < vocab):
        raise CapsInputError(f"{type(model).__name__}.stop_token must be None or a token id in [0, vocab_size) (got {stop!r})")


def check_logits(logits: object, batch: int | None, vocab_size: int, where: str) -> torch.Tensor:
    """Validate one model output: a float tensor ``[batch, vocab_size]``. NaN/inf are checked separately,
    once per phase (``check_finite``), so that this stays free of device syncs."""
    if not isinstance(logits, torch.Tensor) or not logits.is_floating_point():
        raise CapsInputError(f"{where} must return a float tensor of logits (got {type(logits).__name__})")
    if logits.device.type == "meta":
        raise CapsInputError(f"{where} returned logits on the meta device (no values); run the model on a real device")
    expected = (batch if batch is not None else logits.shape[0], vocab_size)
    if logits.ndim != 2 or tuple(logits.shape) != expected:
        raise CapsInputError(f"{where} returned logits of shape {tuple(logits.shape)}; expected [B, vocab_size] = {list(expected)}")
    return logits


def check_finite(outputs: list[torch.Tensor], where: str, first_call: int = 0) -> None:
    """Raise unless every logit is finite. ``outputs[t]`` is the ``[R_t, V]`` logits of a phase's t-th
    model call, which is the decision's call ``first_call + t`` (the number the error reports); they are
    checked together, once per phase, and located only when one is bad."""
    if not outputs or bool(torch.isfinite(torch.cat(outputs)).all()):
        return
    for call, logits in enumerate(outputs):
        rows = (~torch.isfinite(logits).all(dim=-1)).nonzero()
        if rows.numel() > 0:
            raise CapsInputError(
                f"{where} returned NaN or inf logits (first at model call {first_call + call}, row {int(rows[0])}); "
                "a TokenModel must return finite logits (mask tokens with a large negative value, not -inf)"
            )


@dataclass(frozen=True)
class _UncachedState:
    context: Context
    prefix: torch.Tensor  # [B, t] int64


class UncachedPrefix:
    """The prefix-cache interface on top of ``next_logits`` alone: every call recomputes the prefix.
    The decoder drives every model through this interface, so both paths run the same decoder code."""

    def __init__(self, model: TokenModel) -> None:
        self.model = model
        self.vocab_size = model.vocab_size
        self.chunk_len = model.chunk_len

    def start(self, context: Context) -> tuple[_UncachedState, torch.Tensor]:
        batch = context_batch_size(context)
        prefix = torch.zeros((batch, 0), dtype=torch.int64, device=context_device(context))
        return _UncachedState(context, prefix), self.model.next_logits(context, prefix)

    def extend(self, state: _UncachedState, tokens: torch.Tensor) -> tuple[_UncachedState, torch.Tensor]:
        prefix = torch.cat([state.prefix, tokens.to(state.prefix.device).unsqueeze(1)], dim=1)
        return _UncachedState(state.context, prefix), self.model.next_logits(state.context, prefix)

    def fork(self, state: _UncachedState, rows: torch.Tensor, length: int) -> _UncachedState:
        rows = rows.to(state.prefix.device)
        return _UncachedState(index_context(state.context, rows), state.prefix[rows, :length])

    def graft(self, state: _UncachedState | None, rows: torch.Tensor, donor: _UncachedState, donor_rows: torch.Tensor, length: int) -> _UncachedState:
        grafted = self.fork(donor, donor_rows, length)
        if state is None:
            return grafted
        kept = self.fork(state, rows, length)
        return _UncachedState(concat_context(kept.context, grafted.context), torch.cat([kept.prefix, grafted.prefix]))


def prefix_interface(model: TokenModel, use_cache: bool) -> PrefixInterface:
    """The model itself when it has a prefix cache and ``use_cache``; otherwise an ``UncachedPrefix``."""
    check_model(model)
    has_cache = all(callable(getattr(model, name, None)) for name in ("start", "extend", "fork"))
    return cast(PrefixCacheModel, model) if (use_cache and has_cache) else UncachedPrefix(model)
