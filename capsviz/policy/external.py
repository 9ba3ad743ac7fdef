"""A user's ``TokenModel`` behind the interface capsviz's control loop drives (``decide``, ``action_tokenizer``).

The model may bring its own pieces, under the names the built-in policy uses:

- ``context_from_batch(batch) -> Context``: the context of a LeRobot-style batch (``observation.state``
  ``[B, S]`` float32, ``task`` B instruction strings). Default: ``observation.state`` itself, ``[B, S]``, on
  the model's device when it is a ``torch.nn.Module``.
- ``action_tokenizer``: an object with ``decode(tokens [B, L] int64) -> [B, A, D]`` actions in [-1, 1] (the
  env scales them to its bounds) and ``actions_per_chunk``, ``action_dim``. Default: OpenVLA-style uniform
  bins, ``ActionTokenizer(n_bins=vocab_size, action_dim=D, actions_per_chunk=chunk_len // D)`` (with a
  ``stop_token``: the other ``vocab_size - 1`` ids are the bins, and a chunk's actions after its end hold its last).
"""

from __future__ import annotations

from typing import Any

import torch

from capsviz.caps import CapsConfig, ChunkDecision, decode_chunk
from capsviz.caps.model import Context, TokenModel
from capsviz.caps.stopping import stop_token_of
from capsviz.factories import FactoryError
from capsviz.policy.tokenizer import ActionTokenizer


def bin_tokenizer(model: TokenModel, action_dim: int, name: str = "the policy") -> ActionTokenizer:
    """Uniform bins over [-1, 1], one token per action dimension, ``chunk_len // action_dim`` actions a chunk;
    for a model with a ``stop_token``, the bins are the other ``vocab_size - 1`` ids (variable-length chunks).

    Raises:
        FactoryError: ``chunk_len`` is not a multiple of ``action_dim``, or fewer than 2 bins.
    """
    if model.chunk_len % action_dim or model.vocab_size < 2 + (stop_token_of(model) is not None):
        raise FactoryError(f"{name}: chunk_len {model.chunk_len} with vocab_size {model.vocab_size} cannot be read as bins "
                           f"of a {action_dim}-dim action (chunk_len must be a multiple of {action_dim}, vocab_size >= 2); "
                           "or give the model an action_tokenizer")  # fmt: skip
    stop = stop_token_of(model)
    if stop is not None:
        return ActionTokenizer(model.vocab_size - 1, action_dim, model.chunk_len // action_dim, stop_token=stop)
    return ActionTokenizer(model.vocab_size, action_dim, model.chunk_len // action_dim)


class ExternalPolicy:
    """``model`` decoded by CAPS, for envs of ``action_dim``-dim actions (see the module docstring).

    Raises:
        FactoryError: the model's tokens cannot be read as actions of that size.
    """

    def __init__(self, model: TokenModel, action_dim: int, *, name: str = "the policy") -> None:
        self.model = model
        self.stop_token = stop_token_of(model)
        """The model's stop token (variable-length chunks; recorded with each episode), or None."""
        tokenizer = getattr(model, "action_tokenizer", None)
        self.action_tokenizer: Any = tokenizer if tokenizer is not None else bin_tokenizer(model, action_dim, name)
        dim = getattr(self.action_tokenizer, "action_dim", action_dim)
        if dim != action_dim:
            raise FactoryError(f"{name}: its action_tokenizer gives {dim}-dim actions; the environment takes {action_dim}")
        self._context = getattr(model, "context_from_batch", None)

    def context_from_batch(self, batch: dict[str, Any]) -> Context:
        if callable(self._context):
            return self._context(batch)
        state = torch.as_tensor(batch["observation.state"], dtype=torch.float32)
        if isinstance(self.model, torch.nn.Module):  # on the model's own device (a CUDA model gets a CUDA context)
            parameter = next(self.model.parameters(), None)
            state = state.to(parameter.device) if parameter is not None else state
        return state

    @torch.no_grad()
    def decide(self, batch: dict[str, Any], config: CapsConfig, **kwargs: Any) -> ChunkDecision:
        """One CAPS decision per batch item (``kwargs`` go to ``decode_chunk``: ``seeds``)."""
        return decode_chunk(self.model, self.context_from_batch(batch), config, **kwargs)
