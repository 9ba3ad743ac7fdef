"""Tokenizers of the built-in policy: action bins (per dimension, OpenVLA-style) and instruction words."""

from __future__ import annotations

import re
from collections.abc import Sequence

import torch

from capsviz.caps.errors import CapsInputError

PAD, UNKNOWN = 0, 1
"""Reserved instruction word ids."""


class ActionTokenizer:
    """Actions in [-1, 1] <-> tokens: ``n_bins`` uniform bins per dimension, shared by every dimension.

    A chunk of ``actions_per_chunk`` actions of ``action_dim`` dims is ``L = actions_per_chunk * action_dim``
    tokens, action-major (token ``a * action_dim + d`` is dimension d of action a).

    With ``stop_token`` (variable-length chunks, ``docs/variable-length-chunks.md``) the vocabulary is the
    ``n_bins`` bins plus the stop token, which takes id ``stop_token`` (the bins above it move up by one).
    A chunk's own actions are its tokens before the stop (``tokens_per_action`` = ``action_dim`` tokens an
    action); ``decode`` still returns ``actions_per_chunk`` actions, each position after the chunk's end
    holding its dimension's last own value (0, the bins' centre, where the chunk has none).
    """

    def __init__(self, n_bins: int, action_dim: int, actions_per_chunk: int, *, stop_token: int | None = None) -> None:
        if n_bins < 2:
            raise CapsInputError(f"ActionTokenizer n_bins must be >= 2 (got {n_bins})")
        if stop_token is not None and not 0 <= stop_token <= n_bins:
            raise CapsInputError(f"ActionTokenizer stop_token must be in [0, n_bins] = [0, {n_bins}] (got {stop_token})")
        self.n_bins, self.action_dim, self.actions_per_chunk = n_bins, action_dim, actions_per_chunk
        self.stop_token = stop_token

    @property
    def chunk_len(self) -> int:
        return self.action_dim * self.actions_per_chunk

    @property
    def tokens_per_action(self) -> int:
        """Tokens of one action: a variable-length chunk of n own tokens has ``ceil(n / tokens_per_action)`` own actions."""
        return self.action_dim

    def centers(self) -> torch.Tensor:
        """``[n_bins]`` float32 bin centres in [-1, 1]."""
        return torch.linspace(-1.0, 1.0, self.n_bins)

    def encode(self, actions: torch.Tensor) -> torch.Tensor:
        """``[B, A, D]`` float actions (clipped to [-1, 1]) -> ``[B, A * D]`` int64 tokens (nearest bin)."""
        scaled = (actions.clamp(-1.0, 1.0) + 1.0) * 0.5 * (self.n_bins - 1)
        bins = scaled.round().to(torch.int64).reshape(actions.shape[0], -1)
        return bins if self.stop_token is None else bins + (bins >= self.stop_token).to(torch.int64)

    def decode(self, tokens: torch.Tensor) -> torch.Tensor:
        """``[B, L]`` int64 tokens -> ``[B, A, D]`` float32 actions at the bin centres (with a stop token: its
        positions and those after it hold the chunk's last own action, see the class docstring)."""
        vocab = self.n_bins + (self.stop_token is not None)
        if int(tokens.min()) < 0 or int(tokens.max()) >= vocab:
            raise CapsInputError(f"action tokens must be in [0, {vocab}) (got [{int(tokens.min())}, {int(tokens.max())}])")
        bins = tokens if self.stop_token is None else tokens - (tokens > self.stop_token).to(torch.int64)
        actions = bins.to(torch.float32) * (2.0 / (self.n_bins - 1)) - 1.0
        if self.stop_token is not None:
            actions = _hold_after_stop(actions, tokens == self.stop_token, self.action_dim)
        return actions.reshape(tokens.shape[0], self.actions_per_chunk, self.action_dim)


def _hold_after_stop(values: torch.Tensor, is_stop: torch.Tensor, dims: int) -> torch.Tensor:
    """``[B, L]`` per-token action values with every position from the first stop on replaced by the value of
    the last own position of the same dimension (``dims`` tokens an action), 0 where there is none."""
    own = (is_stop.cumsum(1) == 0).sum(1, keepdim=True)  # [B, 1] tokens before the first stop
    pos = torch.arange(values.shape[1], device=values.device).unsqueeze(0)
    back = torch.div(pos - own, dims, rounding_mode="floor") + 1  # whole actions to step back to an own position
    src = torch.where(pos < own, pos, pos - back * dims)
    held = values.gather(1, src.clamp(min=0))
    return torch.where(src >= 0, held, torch.zeros_like(held))


def words(text: str) -> list[str]:
    """Lower-case words of an instruction (punctuation dropped)."""
    return re.findall(r"[a-z0-9]+", text.lower())


class InstructionTokenizer:
    """Instruction text -> word ids over a fixed vocabulary (0 = padding, 1 = unknown word).

    Words in ``skip`` are dropped before encoding (e.g. the words every instruction of a task has, which
    carry no information and only lengthen the sequence)."""

    def __init__(self, vocabulary: Sequence[str], max_len: int, skip: Sequence[str] = ()) -> None:
        self.vocabulary = list(vocabulary)
        self.max_len = max_len
        self.skip = frozenset(skip)
        self._ids = {word: i + 2 for i, word in enumerate(self.vocabulary)}

    @classmethod
    def from_instructions(cls, instructions: Sequence[str], max_len: int = 16) -> InstructionTokenizer:
        vocabulary = sorted({w for text in instructions for w in words(text)})
        return cls(vocabulary, max_len)

    @staticmethod
    def common_words(instructions: Sequence[str]) -> list[str]:
        """Sorted words that occur at the same positions in every instruction (and in at least one): they tell
        the instructions nothing apart. A word every instruction has once but in different places (each
        colour in ``sort``'s "red ... then green ... then blue", in any order) says the order, so it stays."""
        places = [{w: tuple(i for i, x in enumerate(words(text)) if x == w) for w in set(words(text))} for text in instructions]
        if not places:
            return []
        return sorted(w for w, at in places[0].items() if all(other.get(w) == at for other in places[1:]))

    def words_of(self, text: str) -> list[str]:
        """The words of ``text`` that get encoded (``skip`` dropped)."""
        return [w for w in words(text) if w not in self.skip]

    def word_id(self, word: str) -> int:
        """Id of one word (``UNKNOWN`` if not in the vocabulary)."""
        return self._ids.get(word, UNKNOWN)

    @property
    def size(self) -> int:
        return len(self.vocabulary) + 2

    def encode(self, instructions: Sequence[str]) -> torch.Tensor:
        """``B`` strings -> ``[B, max_len]`` int64 word ids, right-padded with 0."""
        out = torch.zeros((len(instructions), self.max_len), dtype=torch.int64)
        for i, text in enumerate(instructions):
            ids = [self._ids.get(w, UNKNOWN) for w in self.words_of(text)]
            if len(ids) > self.max_len:
                raise CapsInputError(f"instruction has {len(ids)} words, more than the policy's {self.max_len}: {text!r}")
            out[i, : len(ids)] = torch.tensor(ids, dtype=torch.int64)
        return out
