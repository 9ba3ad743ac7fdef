"""Chunk lengths of a recorded episode (variable-length chunks, ``docs/variable-length-chunks.md``), from its
tokens and its ``EpisodeStarted``'s ``stop_token`` and ``tokens_per_action``: what the views draw and list."""

from __future__ import annotations

import numpy as np


def token_lengths(tokens: np.ndarray, stop_token: int | None) -> np.ndarray:
    """``[..., L]`` int64 tokens -> ``[...]`` int64 chunk lengths: 1 + the first stop's position, else L
    (``capsviz.caps.stopping.chunk_lengths`` in numpy)."""
    length = tokens.shape[-1]
    if stop_token is None:
        return np.full(tokens.shape[:-1], length, np.int64)
    is_stop = tokens == stop_token
    return np.where(is_stop.any(-1), is_stop.argmax(-1) + 1, length).astype(np.int64)


def own_actions(tokens: np.ndarray, stop_token: int | None, tokens_per_action: int | None, actions: int) -> np.ndarray:
    """``[..., L]`` tokens -> ``[...]`` int64: how many of a chunk's ``actions`` are its own, those of its tokens
    before the stop (``ceil(own tokens / tokens_per_action)``); the rest hold its last action. Every one is
    its own for fixed-length chunks, and for a tokenizer that decodes a chunk into all of them (FAST:
    ``tokens_per_action`` None)."""
    if stop_token is None or tokens_per_action is None:
        return np.full(tokens.shape[:-1], actions, np.int64)
    own_tokens = token_lengths(tokens, stop_token) - (tokens == stop_token).any(-1)
    return np.minimum(-(-own_tokens // tokens_per_action), actions).astype(np.int64)
