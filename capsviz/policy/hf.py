"""``CausalLMTokenModel``: any Hugging Face ``AutoModelForCausalLM`` as a CAPS ``TokenModel``, the OpenVLA way.

Actions are discretised into ``n_bins`` bins per dimension and bin k is the vocabulary token
``action_ids[k]`` (by default the last ``n_bins`` ids of the model's output vocabulary). The context is the
user's prompt as token ids, left-padded:

    {"input_ids": [B, P] int64, "attention_mask": [B, P] int64 or bool (optional; 1 = real token)}

and the chunk's tokens follow it. Logits are the model's, restricted to the action ids (``[B, n_bins]``).

The prefix cache is the model's own ``past_key_values`` (a transformers ``DynamicCache`` of full-attention
layers): ``start`` encodes the prompt, ``extend`` appends one token per row, ``fork`` and ``graft`` select rows
of every layer's keys and values and cut them to the prompt plus ``length`` tokens. ``next_logits`` is the
reference path: it runs the whole prompt and prefix with no cache.
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from transformers import DynamicCache, PreTrainedModel
from transformers.cache_utils import DynamicLayer

from capsviz.caps.errors import CapsInputError


@dataclass(frozen=True)
class CausalLMCache:
    """A batch of prefixes of one common length in the model's own cache.

    ``past``: the model's ``DynamicCache``, every layer's keys and values ``[B, kv_heads, P + length, head_dim]``
    (the prompt, then ``length`` chunk tokens). ``prompt_mask``: ``[B, P]`` int64, 0 at left padding.
    ``next_position``: ``[B]`` int64 position id of the next input (real tokens so far)."""

    past: DynamicCache
    prompt_mask: torch.Tensor
    next_position: torch.Tensor
    length: int


class CausalLMTokenModel:
    """A causal language model deciding action chunks of ``chunk_len`` tokens over ``n_bins`` action ids."""

    def __init__(
        self,
        model: PreTrainedModel,
        *,
        n_bins: int,
        chunk_len: int,
        action_ids: Sequence[int] | torch.Tensor | None = None,
        stop_token: int | None = None,
        device: str | torch.device | None = None,
    ) -> None:
        """``model``: an ``AutoModelForCausalLM`` (moved to ``device`` when given, and set to eval mode).
        ``action_ids``: ``[n_bins]`` token ids, bin k's at k (default: the last ``n_bins`` output ids, in order).
        ``stop_token``: the action token (an index into ``action_ids``, e.g. the one of the model's end-of-chunk
        id) that ends a variable-length chunk (FAST-style; ``capsviz.caps.stopping``); None: chunks of
        ``chunk_len`` tokens."""
        if isinstance(n_bins, bool) or not isinstance(n_bins, int) or n_bins < 2:
            raise CapsInputError(f"CausalLMTokenModel n_bins must be an int >= 2 (got {n_bins!r})")
        if isinstance(chunk_len, bool) or not isinstance(chunk_len, int) or chunk_len < 1:
            raise CapsInputError(f"CausalLMTokenModel chunk_len must be a positive int (got {chunk_len!r})")
        head = model.get_output_embeddings()
        vocab = int(head.weight.shape[0]) if head is not None else int(model.config.get_text_config().vocab_size)
        ids = torch.arange(vocab - n_bins, vocab) if action_ids is None else torch.as_tensor(action_ids, dtype=torch.int64)
        if ids.shape != (n_bins,) or int(ids.min()) < 0 or int(ids.max()) >= vocab or ids.unique().numel() != n_bins:
            raise CapsInputError(f"CausalLMTokenModel action_ids must be {n_bins} distinct token ids in [0, {vocab}) (got shape {tuple(ids.shape)})")
        self.model = (model.to(device) if device is not None else model).eval()
        self.device = self.model.device
        self.vocab_size, self.chunk_len, self.stop_token = n_bins, chunk_len, stop_token
        self.action_ids = ids.to(self.device)
        # Only the last position's logits are needed; models whose forward takes logits_to_keep skip the rest.
        self._keep_last = {"logits_to_keep": 1} if "logits_to_keep" in inspect.signature(self.model.forward).parameters else {}

    # -- the prompt ------------------------------------------------------------------------------------
    def _prompt(self, context: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
        """``[B, P]`` int64 ids and mask on the model's device, checked."""
        if not isinstance(context, dict) or not isinstance(context.get("input_ids"), torch.Tensor):
            raise CapsInputError('CausalLMTokenModel context must be a dict with "input_ids" [B, P] int64 (and optionally "attention_mask")')
        ids = context["input_ids"]
        if ids.ndim != 2 or ids.shape[1] == 0 or ids.dtype not in (torch.int64, torch.int32):
            raise CapsInputError(f"CausalLMTokenModel input_ids must be a [B, P] integer tensor with P >= 1 (got {tuple(ids.shape)} {ids.dtype})")
        mask = context.get("attention_mask")
        mask = torch.ones_like(ids) if mask is None else mask
        if tuple(mask.shape) != tuple(ids.shape):
            raise CapsInputError(f"CausalLMTokenModel attention_mask has shape {tuple(mask.shape)}; input_ids has {tuple(ids.shape)}")
        ids, mask = ids.to(self.device, torch.int64), mask.to(self.device, torch.int64)
        if not bool(mask[:, -1].all()):
            raise CapsInputError("CausalLMTokenModel prompts must be left-padded: attention_mask's last column must be all 1")
        return ids, mask

    def _action_logits(self, logits: torch.Tensor) -> torch.Tensor:
        """``[B, T, vocab]`` model logits -> ``[B, n_bins]`` action logits at the last position."""
        return logits[:, -1].index_select(-1, self.action_ids)

    # -- capsviz.caps.TokenModel -----------------------------------------------------------------------
    @torch.no_grad()
    def next_logits(self, context: dict[str, Any], prefix: torch.Tensor) -> torch.Tensor:
        """``[B, n_bins]`` logits of chunk token t after ``prefix`` ``[B, t]`` bins: the whole sequence, no cache."""
        ids, mask = self._prompt(context)
        prefix = prefix.to(self.device)
        ids = torch.cat([ids, self.action_ids[prefix]], dim=1)
        mask = torch.cat([mask, torch.ones_like(prefix)], dim=1)
        out = self.model(input_ids=ids, attention_mask=mask, position_ids=_positions(mask), use_cache=False, **self._keep_last)
        return self._action_logits(out.logits)

    # -- capsviz.caps.PrefixCacheModel -----------------------------------------------------------------
    @torch.no_grad()
    def start(self, context: dict[str, Any]) -> tuple[CausalLMCache, torch.Tensor]:
        ids, mask = self._prompt(context)
        past = DynamicCache(config=self.model.config)
        out = self.model(input_ids=ids, attention_mask=mask, position_ids=_positions(mask), past_key_values=past, use_cache=True, **self._keep_last)
        _check_full_attention(out.past_key_values)
        return CausalLMCache(out.past_key_values, mask, mask.sum(1), 0), self._action_logits(out.logits)

    @torch.no_grad()
    def extend(self, state: CausalLMCache, tokens: torch.Tensor) -> tuple[CausalLMCache, torch.Tensor]:
        ids = self.action_ids[tokens.to(self.device)].unsqueeze(1)
        batch = ids.shape[0]
        mask = torch.cat([state.prompt_mask, state.prompt_mask.new_ones(batch, state.length + 1)], dim=1)
        out = self.model(
            input_ids=ids, attention_mask=mask, position_ids=state.next_position.unsqueeze(1), past_key_values=state.past,
            use_cache=True, **self._keep_last,
        )  # fmt: skip
        return CausalLMCache(out.past_key_values, state.prompt_mask, state.next_position + 1, state.length + 1), self._action_logits(out.logits)

    def fork(self, state: CausalLMCache, rows: torch.Tensor, length: int) -> CausalLMCache:
        rows = rows.to(self.device)
        keep = state.prompt_mask.shape[1] + length
        past = DynamicCache([(layer.keys[rows, :, :keep], layer.values[rows, :, :keep]) for layer in state.past.layers])
        return CausalLMCache(past, state.prompt_mask[rows], state.next_position[rows] - (state.length - length), length)

    def graft(self, state: CausalLMCache | None, rows: torch.Tensor, donor: CausalLMCache, donor_rows: torch.Tensor, length: int) -> CausalLMCache:
        # Indexing copies, so the donor's tensors are only read and stay valid for later grafts.
        grafted = self.fork(donor, donor_rows, length)
        if state is None:
            return grafted
        kept = self.fork(state, rows, length)
        if kept.prompt_mask.shape[1] != grafted.prompt_mask.shape[1]:
            raise CapsInputError("CausalLMTokenModel.graft: the two states hold prompts of different widths")
        layers = [(torch.cat([a.keys, b.keys]), torch.cat([a.values, b.values])) for a, b in zip(kept.past.layers, grafted.past.layers, strict=True)]
        return CausalLMCache(
            DynamicCache(layers), torch.cat([kept.prompt_mask, grafted.prompt_mask]),
            torch.cat([kept.next_position, grafted.next_position]), length,
        )  # fmt: skip


def _positions(mask: torch.Tensor) -> torch.Tensor:
    """``[B, T]`` position ids of a left-padded mask: 0 at the first real token (padding: 0 too, never attended)."""
    return (mask.cumsum(1) - 1).clamp(min=0)


def _check_full_attention(past: object) -> None:
    """Cutting a prefix is slicing keys and values only for full-attention layers (not sliding windows or states)."""
    layers = getattr(past, "layers", None)
    if not isinstance(past, DynamicCache) or not layers or any(type(layer) is not DynamicLayer for layer in layers):
        kinds = sorted({type(layer).__name__ for layer in layers or []}) or [type(past).__name__]
        raise CapsInputError(f"CausalLMTokenModel's prefix cache needs a DynamicCache of full-attention layers (the model returned {', '.join(kinds)}); decode with CapsConfig(use_prefix_cache=False)")
