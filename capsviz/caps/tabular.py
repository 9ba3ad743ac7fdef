"""``TabularTokenModel``: a small enumerable autoregressive model, for checking samplers exactly.

Every prefix of length t < L owns one row of a logits table, so the model's chunk distribution p(tau)
and the power distribution ``p(tau)^alpha / Z`` can be enumerated over all ``V**L`` chunks. It implements
both the plain ``TokenModel`` path and a prefix cache (which tracks table rows incrementally), so the
two paths of the decoder can be compared on it.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import torch

from capsviz.caps.errors import CapsInputError
from capsviz.caps.model import Context, context_batch_size


PIVOT_GOOD, PIVOT_BAD = 0, 1
"""First tokens of ``TabularTokenModel.pivotal_window``: a_good and a_bad."""


@dataclass(frozen=True)
class _TableState:
    rows: torch.Tensor  # [B] int64 table row of each item's current prefix
    length: int


class TabularTokenModel:
    """An autoregressive model given by a table of logits, one row per prefix.

    Args:
        logits: ``[sum_{t<L} V**t, V]`` float table; row ``offset(t) + code(prefix)`` holds the logits of
            token t after ``prefix`` (``code`` reads the prefix as a base-V number, first token most
            significant). Build one with ``random`` or ``from_conditionals``.
        chunk_len: L.
        stop_token: chunks end at this token (variable length, ``capsviz.caps.stopping``); the table's rows of
            prefixes holding it are never used. None: every chunk holds L tokens.
    """

    def __init__(self, logits: torch.Tensor, chunk_len: int, stop_token: int | None = None) -> None:
        vocab = logits.shape[-1]
        expected = sum(vocab**t for t in range(chunk_len))
        if logits.ndim != 2 or logits.shape[0] != expected:
            raise CapsInputError(f"TabularTokenModel logits must be [{expected}, {vocab}] for L={chunk_len} (got {tuple(logits.shape)})")
        self.table = logits
        self.vocab_size = int(vocab)
        self.chunk_len = int(chunk_len)
        self.stop_token = stop_token
        self._offsets = [sum(vocab**s for s in range(t)) for t in range(chunk_len + 1)]

    @classmethod
    def random(cls, vocab_size: int, chunk_len: int, generator: torch.Generator, scale: float = 1.5, *, stop_token: int | None = None) -> TabularTokenModel:
        """Logits drawn i.i.d. from ``N(0, scale**2)`` for every prefix."""
        rows = sum(vocab_size**t for t in range(chunk_len))
        return cls(torch.randn(rows, vocab_size, generator=generator, dtype=torch.float64) * scale, chunk_len, stop_token)

    @classmethod
    def from_conditionals(cls, vocab_size: int, chunk_len: int, probs: dict[tuple[int, ...], list[float]]) -> TabularTokenModel:
        """Build from next-token probabilities for chosen prefixes; other prefixes get uniform logits.
        Zero probabilities become a logit of -60 (finite, as the ``TokenModel`` contract asks)."""
        model = cls(torch.zeros(sum(vocab_size**t for t in range(chunk_len)), vocab_size, dtype=torch.float64), chunk_len)
        for prefix, p in probs.items():
            row = model.row_of(prefix)
            dist = torch.tensor(p, dtype=torch.float64)
            model.table[row] = torch.where(dist > 0, dist.clamp(min=1e-300).log(), torch.tensor(-60.0, dtype=torch.float64))
        return model

    @classmethod
    def pivotal_window(cls, eps: float, eps_bad: float, n_futures: int) -> TabularTokenModel:
        """The paper's negative pivotal window (appendix on global sharpening), as a 3-token chunk model.

        Token 0 of the first action is a_good (probability ``eps``), followed by one certain future; token 1
        is a_bad (``eps_bad``), followed by ``n_futures`` equally likely futures. Greedy decoding takes
        a_bad whenever ``eps_bad > eps``; the power distribution puts mass
        ``eps**a / (eps**a + n_futures**(1 - a) * eps_bad**a)`` on a_good.
        """
        if not (0 < eps < 1 and 0 < eps_bad < 1 and abs(eps + eps_bad - 1) < 1e-9 and n_futures >= 2):
            raise CapsInputError(f"pivotal_window needs eps + eps_bad = 1, both in (0, 1), and n_futures >= 2 (got {eps}, {eps_bad}, {n_futures})")
        vocab = n_futures
        certain = [1.0] + [0.0] * (vocab - 1)
        probs: dict[tuple[int, ...], list[float]] = {(): [eps, eps_bad] + [0.0] * (vocab - 2)}
        probs[(PIVOT_GOOD,)] = certain
        probs[(PIVOT_BAD,)] = [1.0 / n_futures] * n_futures
        for first in range(vocab):
            for second in range(vocab):
                probs[(first, second)] = certain
        return cls.from_conditionals(vocab, 3, probs)

    def row_of(self, prefix: tuple[int, ...]) -> int:
        code = 0
        for token in prefix:
            code = code * self.vocab_size + token
        return self._offsets[len(prefix)] + code

    # -- TokenModel --------------------------------------------------------------------------------------
    def next_logits(self, context: Context, prefix: torch.Tensor) -> torch.Tensor:
        """``[B, V]`` logits of token t after ``prefix`` ``[B, t]``; the context only sets B."""
        batch, t = prefix.shape
        if batch != context_batch_size(context):
            raise CapsInputError(f"prefix has {batch} rows but the context has {context_batch_size(context)}")
        weights = self.vocab_size ** torch.arange(t - 1, -1, -1, dtype=torch.int64)
        code = (prefix.to(torch.int64) * weights).sum(-1) if t else torch.zeros(batch, dtype=torch.int64)
        return self.table[self._offsets[t] + code]

    # -- prefix cache --------------------------------------------------------------------------------------
    def start(self, context: Context) -> tuple[_TableState, torch.Tensor]:
        rows = torch.zeros(context_batch_size(context), dtype=torch.int64)
        return _TableState(rows, 0), self.table[rows]

    def extend(self, state: _TableState, tokens: torch.Tensor) -> tuple[_TableState, torch.Tensor]:
        t = state.length
        code = state.rows - self._offsets[t]
        rows = self._offsets[t + 1] + code * self.vocab_size + tokens.to(torch.int64)
        return _TableState(rows, t + 1), self.table[rows]

    def fork(self, state: _TableState, rows: torch.Tensor, length: int) -> _TableState:
        code = state.rows[rows] - self._offsets[state.length]
        code = code // self.vocab_size ** (state.length - length)  # drop the last tokens
        return _TableState(self._offsets[length] + code, length)

    def graft(self, state: _TableState | None, rows: torch.Tensor, donor: _TableState, donor_rows: torch.Tensor, length: int) -> _TableState:
        grafted = self.fork(donor, donor_rows, length).rows
        kept = self.fork(state, rows, length).rows if state is not None else grafted[:0]
        return _TableState(torch.cat([kept, grafted]), length)

    # -- exact distributions -----------------------------------------------------------------------------
    def all_chunks(self) -> torch.Tensor:
        """``[V**L, L]`` int64: every chunk, in base-V order."""
        return torch.tensor(list(itertools.product(range(self.vocab_size), repeat=self.chunk_len)), dtype=torch.int64)

    def chunk_log_prob(self, chunks: torch.Tensor) -> torch.Tensor:
        """``[M, L]`` chunks -> ``[M]`` float64 log p(chunk). With a stop token, the product runs through the
        first stop token, and a chunk whose positions after it are not all the stop token has probability 0
        (log -inf): it is not a chunk, only a way of writing one."""
        total = torch.zeros(chunks.shape[0], dtype=torch.float64)
        ended = torch.zeros(chunks.shape[0], dtype=torch.bool)
        for t in range(self.chunk_len):
            logits = self.next_logits(torch.zeros(chunks.shape[0]), chunks[:, :t]).to(torch.float64)
            token_lp = torch.log_softmax(logits, -1).gather(-1, chunks[:, t : t + 1]).squeeze(-1)
            if self.stop_token is None:
                total += token_lp
                continue
            filler = torch.where(chunks[:, t] == self.stop_token, 0.0, -math.inf)
            total += torch.where(ended, filler, token_lp)
            ended |= chunks[:, t] == self.stop_token
        return total

    def power_distribution(self, alpha: float) -> torch.Tensor:
        """``[V**L]`` float64: ``p(tau)^alpha / Z`` over ``all_chunks()``."""
        return torch.softmax(alpha * self.chunk_log_prob(self.all_chunks()), dim=0)

    def chunk_index(self, chunks: torch.Tensor) -> torch.Tensor:
        """``[..., L]`` chunks -> their ``[...]`` index in ``all_chunks()``."""
        weights = self.vocab_size ** torch.arange(self.chunk_len - 1, -1, -1, dtype=torch.int64)
        return (chunks.to(torch.int64) * weights).sum(-1)
