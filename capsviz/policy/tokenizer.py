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
    """

    def __init__(self, n_bins: int, action_dim: int, actions_per_chunk: int) -> None:
        if n_bins < 2:
            raise CapsInputError(f"ActionTokenizer n_bins must be >= 2 (got {n_bins})")
        self.n_bins, self.action_dim, self.actions_per_chunk = n_bins, action_dim, actions_per_chunk

    @property
    def chunk_len(self) -> int:
        return self.action_dim * self.actions_per_chunk

    def centers(self) -> torch.Tensor:
        """``[n_bins]`` float32 bin centres in [-1, 1]."""
        return torch.linspace(-1.0, 1.0, self.n_bins)

    def encode(self, actions: torch.Tensor) -> torch.Tensor:
        """``[B, A, D]`` float actions (clipped to [-1, 1]) -> ``[B, A * D]`` int64 tokens (nearest bin)."""
        scaled = (actions.clamp(-1.0, 1.0) + 1.0) * 0.5 * (self.n_bins - 1)
        return scaled.round().to(torch.int64).reshape(actions.shape[0], -1)

    def decode(self, tokens: torch.Tensor) -> torch.Tensor:
        """``[B, L]`` int64 tokens -> ``[B, A, D]`` float32 actions at the bin centres."""
        if int(tokens.min()) < 0 or int(tokens.max()) >= self.n_bins:
            raise CapsInputError(f"action tokens must be in [0, {self.n_bins}) (got [{int(tokens.min())}, {int(tokens.max())}])")
        actions = tokens.to(torch.float32) * (2.0 / (self.n_bins - 1)) - 1.0
        return actions.reshape(tokens.shape[0], self.actions_per_chunk, self.action_dim)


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
