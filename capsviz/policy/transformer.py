"""``ActionTokenTransformer``: a small causal transformer over action tokens, with a KV prefix cache.

The sequence is ``[state token, instruction tokens..., chunk tokens...]``. The state vector is projected to
one token; instruction words are embedded; chunk token t is embedded with its own position, so the model
knows which action and which dimension it is decoding (OpenVLA-style per-dimension bins share one vocab).
It implements ``capsviz.caps.TokenModel`` and ``PrefixCacheModel``: ``next_logits`` recomputes the whole
sequence, while ``start``/``extend``/``fork`` (and ``graft``, ``GraftingPrefixCache``) keep per-layer keys and values.

Context: ``{"state": [B, state_dim] float, "instruction": [B, I] int64 word ids (0 = padding)}``, with object
tokens also ``"objects"`` (and, with ``object_mentions``, ``"object_mentions"``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from capsviz.caps.errors import CapsInputError


@dataclass(frozen=True)
class TransformerConfig:
    state_dim: int
    """Size of the observation state vector."""
    vocab_size: int
    """Action tokens (bins per dimension)."""
    chunk_len: int
    """L: tokens per chunk (actions per chunk x action dims)."""
    instruction_vocab: int = 64
    """Instruction word ids, 0 being padding."""
    max_instruction_len: int = 16
    n_objects: int = 0
    """Object tokens: ``context["objects"]`` ``[B, n_objects, object_dim]`` (object minus end-effector position,
    in units of 10 cm), one token each, so instruction words can attend the object they name."""
    object_dim: int = 3
    """Features per object token (3: the offset only; 6: the offset, then the object's own position)."""
    object_mentions: bool = False
    """Object tokens add an embedding of ``context["object_mentions"]`` ``[B, n_objects]`` int64: 1 + the
    instruction position where the object's name first occurs, 0 where it does not occur."""
    d_model: int = 96
    n_heads: int = 4
    n_layers: int = 3
    dropout: float = 0.0

    def __post_init__(self) -> None:
        if self.d_model % self.n_heads:
            raise CapsInputError(f"TransformerConfig.d_model ({self.d_model}) must be divisible by n_heads ({self.n_heads})")


@dataclass(frozen=True)
class KVCache:
    """Keys and values of every layer for a batch of prefixes of one common length.

    ``kv``: one ``[2 * layers, capacity >= B, heads, context_len + chunk_len, head_dim]`` buffer, layer i's
    keys at ``kv[i]`` and its values at ``kv[layers + i]``, of which the first B rows and
    ``context_len + 1 + length`` positions are filled (context, BOS, then ``length`` tokens). ``extend``
    writes the next position in place, and ``fork`` appends rows in place (one copy for every layer) when
    it keeps every row in order, so a state is used once (as ``PrefixCacheModel`` allows).
    ``mask``: ``[B, context_len]`` bool, True where the context position is padding (never attended);
    ``bias``: the same as an additive ``[B, 1, 1, context_len]`` attention bias (0 or -inf)."""

    kv: torch.Tensor
    mask: torch.Tensor
    bias: torch.Tensor
    context_len: int
    length: int

    @property
    def batch(self) -> int:
        return int(self.mask.shape[0])

    @property
    def filled(self) -> int:
        """Positions holding keys and values: the context, BOS and ``length`` tokens."""
        return self.context_len + 1 + self.length


class _Block(nn.Module):
    def __init__(self, cfg: TransformerConfig) -> None:
        super().__init__()
        self.n_heads = cfg.n_heads
        self.ln1 = nn.LayerNorm(cfg.d_model)
        self.qkv = nn.Linear(cfg.d_model, 3 * cfg.d_model)
        self.proj = nn.Linear(cfg.d_model, cfg.d_model)
        self.ln2 = nn.LayerNorm(cfg.d_model)
        self.mlp = nn.Sequential(nn.Linear(cfg.d_model, 4 * cfg.d_model), nn.GELU(), nn.Linear(4 * cfg.d_model, cfg.d_model))
        self.dropout = cfg.dropout

    def _split(self, x: torch.Tensor) -> torch.Tensor:  # [B, T, D] -> [B, H, T, D/H]
        b, t, d = x.shape
        return x.view(b, t, self.n_heads, d // self.n_heads).transpose(1, 2)

    def forward(self, x: torch.Tensor, past: tuple[torch.Tensor, torch.Tensor, int] | None, attn_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """x: ``[B, T, D]`` new positions; past: cached ``(k, v, n)`` buffers with n positions filled, to
        which the new keys and values are written in place; attn_mask: ``[B, 1, T, n + T]``, bool (True =
        may attend) or an additive float bias. Returns the output and the keys and values so far."""
        q, k, v = self.qkv(self.ln1(x)).chunk(3, dim=-1)
        q, k, v = self._split(q), self._split(k), self._split(v)
        if past is not None:
            keys, values, n = past
            keys[:, :, n : n + k.shape[2]] = k
            values[:, :, n : n + v.shape[2]] = v
            k, v = keys[:, :, : n + k.shape[2]], values[:, :, : n + v.shape[2]]
        # SDPA for every shape: with an additive bias (see ``_run``) it beats two batched matmuls even for one
        # query per row (``capsviz bench decoder`` measures the decode).
        attn = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, dropout_p=self.dropout if self.training else 0.0)
        b, _, t, _ = attn.shape
        x = x + self.proj(attn.transpose(1, 2).reshape(b, t, -1))
        x = x + self.mlp(self.ln2(x))
        return x, k, v


class ActionTokenTransformer(nn.Module):
    """Causal transformer over ``[state, instruction, chunk]`` tokens; see the module docstring."""

    def __init__(self, cfg: TransformerConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.vocab_size = cfg.vocab_size
        self.chunk_len = cfg.chunk_len
        d = cfg.d_model
        self.state_proj = nn.Sequential(nn.Linear(cfg.state_dim, d), nn.GELU(), nn.Linear(d, d))
        self.word_emb = nn.Embedding(cfg.instruction_vocab, d, padding_idx=0)
        self.context_pos = nn.Parameter(torch.zeros(1 + cfg.n_objects + cfg.max_instruction_len, d))
        if cfg.n_objects:
            self.object_proj = nn.Sequential(nn.Linear(cfg.object_dim, d), nn.GELU(), nn.Linear(d, d))
            self.object_id = nn.Parameter(torch.zeros(cfg.n_objects, d))
            nn.init.normal_(self.object_id, std=0.02)
            if cfg.object_mentions:
                self.mention_emb = nn.Embedding(cfg.max_instruction_len + 1, d)
        self.token_emb = nn.Embedding(cfg.vocab_size, d)
        self.chunk_pos = nn.Parameter(torch.zeros(cfg.chunk_len, d))
        self.bos = nn.Parameter(torch.zeros(d))  # input at the first chunk position
        self.blocks = nn.ModuleList(_Block(cfg) for _ in range(cfg.n_layers))
        self.ln_f = nn.LayerNorm(d)
        self.head = nn.Linear(d, cfg.vocab_size)
        nn.init.normal_(self.context_pos, std=0.02)
        nn.init.normal_(self.chunk_pos, std=0.02)
        nn.init.normal_(self.bos, std=0.02)

    # -- embeddings -----------------------------------------------------------------------------------
    def _context(self, context: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """``[B, C, D]`` context embeddings and ``[B, C]`` padding mask (True = padding)."""
        state, words = context["state"], context["instruction"]
        if words.shape[1] > self.cfg.max_instruction_len:
            raise CapsInputError(f"instruction has {words.shape[1]} words; the model takes at most {self.cfg.max_instruction_len}")
        param = self.head.weight
        parts = [self.state_proj(state.to(param)).unsqueeze(1)]
        if self.cfg.n_objects:
            objects = self.object_proj(context["objects"].to(param)) + self.object_id
            if self.cfg.object_mentions:
                objects = objects + self.mention_emb(context["object_mentions"])
            parts.append(objects)
        parts.append(self.word_emb(words))
        x = torch.cat(parts, dim=1)
        x = x + self.context_pos[: x.shape[1]]
        fixed = torch.zeros((words.shape[0], 1 + self.cfg.n_objects), dtype=torch.bool, device=words.device)
        pad = torch.cat([fixed, words == 0], dim=1)
        return x, pad

    def _chunk_inputs(self, tokens: torch.Tensor, start: int) -> torch.Tensor:
        """Inputs for chunk positions ``start .. start + T - 1`` given the previous tokens ``[B, T]``
        (position 0's input is the learned BOS; position t's is token t - 1)."""
        b, t = tokens.shape
        if start == 0:
            prev = torch.cat([self.bos.expand(b, 1, -1), self.token_emb(tokens[:, :-1])], dim=1)
        else:
            prev = self.token_emb(tokens)
        return prev + self.chunk_pos[start : start + t]

    def _run(self, x: torch.Tensor, pad: torch.Tensor, past: KVCache | None) -> tuple[torch.Tensor, list[torch.Tensor], list[torch.Tensor]]:
        """Run new positions ``x`` ``[B, T, D]`` after ``past`` (or from scratch); causal, padding masked."""
        b, t, _ = x.shape
        if past is not None and t == 1:  # one new query attends every cached position: padding only
            # An additive bias: SDPA's CPU kernel is several times faster with it than with a bool mask.
            mask = F.pad(past.bias, (0, past.filled + 1 - past.context_len))
        else:
            past_len = 0 if past is None else past.filled
            total = past_len + t
            causal = torch.ones(t, total, dtype=torch.bool, device=x.device).tril(diagonal=past_len)
            key_ok = torch.ones(b, total, dtype=torch.bool, device=x.device)
            key_ok[:, : pad.shape[1]] = ~pad
            mask = (causal.unsqueeze(0) & key_ok.unsqueeze(1)).unsqueeze(1)  # [B, 1, T, total]
        keys, values = [], []
        for i, block in enumerate(self.blocks):
            x, k, v = block(x, None if past is None else (past.kv[i, :b], past.kv[len(self.blocks) + i, :b], past.filled), mask)
            keys.append(k)
            values.append(v)
        return self.ln_f(x), keys, values

    # -- training --------------------------------------------------------------------------------------
    def forward(self, context: dict[str, torch.Tensor], tokens: torch.Tensor) -> torch.Tensor:
        """Teacher-forced logits ``[B, L, V]`` for target chunks ``tokens`` ``[B, L]``."""
        ctx, pad = self._context(context)
        x = torch.cat([ctx, self._chunk_inputs(tokens, 0)], dim=1)
        h, _, _ = self._run(x, pad, None)
        return self.head(h[:, ctx.shape[1] :])

    # -- capsviz.caps.TokenModel -----------------------------------------------------------------------
    @torch.no_grad()
    def next_logits(self, context: dict[str, torch.Tensor], prefix: torch.Tensor) -> torch.Tensor:
        """``[B, V]`` logits of chunk token t after ``prefix`` ``[B, t]``: the whole sequence recomputed."""
        ctx, pad = self._context(context)
        dummy = torch.cat([prefix, prefix.new_zeros(prefix.shape[0], 1)], dim=1)  # input at t needs token t-1 only
        x = torch.cat([ctx, self._chunk_inputs(dummy, 0)], dim=1)
        h, _, _ = self._run(x, pad, None)
        return self.head(h[:, -1])

    # -- capsviz.caps.PrefixCacheModel -----------------------------------------------------------------
    @torch.no_grad()
    def start(self, context: dict[str, torch.Tensor]) -> tuple[KVCache, torch.Tensor]:
        ctx, pad = self._context(context)
        b = ctx.shape[0]
        x = torch.cat([ctx, (self.bos + self.chunk_pos[0]).expand(b, 1, -1)], dim=1)
        h, keys, values = self._run(x, pad, None)
        # The cache holds the context and the BOS position (chunk position 0): "length 0" is that.
        capacity = ctx.shape[1] + self.chunk_len  # context, BOS, tokens 0 .. L - 2
        first = keys[0]
        kv = first.new_empty((2 * len(keys), *first.shape[:2], capacity, first.shape[3]))
        kv[:, :, :, : first.shape[2]] = torch.stack([*keys, *values])
        bias = torch.zeros(pad.shape, dtype=h.dtype, device=h.device).masked_fill_(pad, float("-inf"))[:, None, None, :]
        state = KVCache(kv, pad, bias, ctx.shape[1], 0)
        return state, self.head(h[:, -1])

    @torch.no_grad()
    def extend(self, state: KVCache, tokens: torch.Tensor) -> tuple[KVCache, torch.Tensor]:
        t = state.length + 1  # the new token is chunk token t - 1, fed as the input of position t
        x = (self.token_emb(tokens) + self.chunk_pos[t]).unsqueeze(1)
        h, _, _ = self._run(x, state.mask, state)
        return KVCache(state.kv, state.mask, state.bias, state.context_len, t), self.head(h[:, -1])

    def fork(self, state: KVCache, rows: torch.Tensor, length: int) -> KVCache:
        # Positions past `length` tokens are simply no longer counted as filled. Keeping rows 0 .. B - 1 in
        # order and appending some (what pre-fetched MH does as proposals join) copies only the new rows,
        # into the buffers' spare capacity; anything else copies the rows into new buffers with room to grow.
        rows = rows.to(state.mask.device)
        kv = _rows_into(state.kv, rows, rows.numel(), kept=state.batch)
        return KVCache(kv, state.mask[rows], state.bias[rows], state.context_len, length)

    def graft(self, state: KVCache | None, rows: torch.Tensor, donor: KVCache, donor_rows: torch.Tensor, length: int) -> KVCache:
        # Like fork (in place when ``state`` keeps its rows in order and has room), the donor's rows after
        # ``state``'s; the donor's buffer is only read (a new state never shares it).
        donor_rows = donor_rows.to(donor.mask.device)
        if state is None:
            kv = _rows_into(donor.kv, donor_rows, donor_rows.numel(), kept=None)
            return KVCache(kv, donor.mask[donor_rows], donor.bias[donor_rows], donor.context_len, length)
        rows = rows.to(state.mask.device)
        own, total = rows.numel(), rows.numel() + donor_rows.numel()
        kv = _rows_into(state.kv, rows, total, kept=state.batch)
        kv[:, own:total] = donor.kv[:, donor_rows]
        mask = torch.cat([state.mask[rows], donor.mask[donor_rows]])
        bias = torch.cat([state.bias[rows], donor.bias[donor_rows]])
        return KVCache(kv, mask, bias, state.context_len, length)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())


def _rows_into(kv: torch.Tensor, rows: torch.Tensor, total: int, kept: int | None) -> torch.Tensor:
    """A ``KVCache.kv`` buffer whose first ``rows.numel()`` rows are ``kv``'s rows ``rows``, with room for
    ``total`` rows: ``kv`` itself, the rows after the first ``kept`` appended in place, when ``rows`` begins
    with rows 0 .. ``kept`` - 1 in order and ``kv`` has the room; otherwise a new buffer (always, for
    ``kept`` None), with room to grow."""
    n = rows.numel()
    if kept is not None and kept <= n and total <= kv.shape[1] and torch.equal(rows[:kept], torch.arange(kept, device=rows.device)):
        kv[:, kept:n] = kv[:, rows[kept:]]
        return kv
    copy = kv.new_empty((kv.shape[0], max(4 * total, 64), *kv.shape[2:]))
    copy[:, :n] = kv[:, rows]
    return copy
