"""``TokenPolicy``: capsviz's built-in action-token policy as a plain ``torch.nn.Module`` that is also a
``capsviz.caps.TokenModel`` with a prefix cache, so CAPS decodes it directly; and ``TokenPolicyConfig``,
its shape, read from a checkpoint's ``config.json`` without LeRobot.

Running a policy needs neither LeRobot nor its configuration parser: importing LeRobot's policy package
costs a fresh process more than torch itself, and every command, Ray worker and replay is one. Training
and saving go through ``CapsTokenPolicy``, the same module as a LeRobot ``PreTrainedPolicy``
(``capsviz.policy.modeling_caps_token``); both read and write the same checkpoint.

Batches follow LeRobot's keys: ``observation.state`` ``[B, state_dim]``, ``task`` (B instruction strings),
and for training ``action`` ``[B, actions_per_chunk, action_dim]`` with ``action_is_pad``
``[B, actions_per_chunk]``.
"""

from __future__ import annotations

import json
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import torch
from torch import Tensor
from torch.nn import functional as F

from capsviz.caps import CapsConfig, ChunkDecision, decode_chunk
from capsviz.policy.tokenizer import ActionTokenizer, InstructionTokenizer
from capsviz.policy.transformer import ActionTokenTransformer, KVCache, TransformerConfig

POLICY_TYPE = "capsviz_token"
"""The ``type`` a checkpoint's ``config.json`` names (LeRobot's registry name of ``CapsTokenConfig``)."""


@dataclass
class TokenPolicyConfig:
    """An autoregressive transformer over discretised action chunks, conditioned on the state vector and
    the instruction. Shapes are fixed by the task: ``state_dim``, ``action_dim``; a chunk is
    ``actions_per_chunk * action_dim`` tokens over ``n_bins`` bins."""

    task: str = ""
    """The capsviz task it was trained on; ``eval``, ``record`` and ``live`` refuse to run it on another
    (``capsviz.policy.checkpoints.check_policy_task``; "" = unnamed, refused by those commands)."""
    state_dim: int = 0
    action_dim: int = 0
    actions_per_chunk: int = 4
    """Actions per decoded (and executed) chunk."""
    n_bins: int = 33
    """Bins per action dimension (odd, so that 0 is a bin centre)."""
    vocabulary: list[str] = field(default_factory=list)
    """Instruction words known to the policy."""
    instruction_skip: list[str] = field(default_factory=list)
    """Words dropped from instructions before encoding (empty: every word is a token)."""
    max_instruction_len: int = 16
    """Instruction words the context holds (right-padded); ``train`` sets the task's longest instruction."""
    d_model: int = 96
    n_heads: int = 4
    n_layers: int = 3
    dropout: float = 0.0
    ee_index: int = 0
    """Index of the end effector's x in the state vector (y and z follow)."""
    object_indices: list[int] = field(default_factory=list)
    """Indices of each object's x in the state (y, z follow): one object token each (empty: none)."""
    object_words: list[str] = field(default_factory=list)
    """The instruction word naming each object (empty: none). When set, each object token also gets an
    embedding of where that word first occurs in the instruction (or that it does not occur)."""
    object_absolute: bool = False
    """Object tokens also carry the object's own position (not only its offset from the end effector)."""
    state_mean: list[float] = field(default_factory=list)
    """Normalisation of the state vector, fitted on the training set."""
    state_std: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        for name in ("state_dim", "action_dim", "actions_per_chunk", "n_bins", "d_model", "n_heads", "n_layers"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{type(self).__name__}.{name} must be a positive int (got {value!r})")
        if self.d_model % self.n_heads:
            raise ValueError(f"{type(self).__name__}.d_model ({self.d_model}) must be divisible by n_heads ({self.n_heads})")
        if self.object_words and len(self.object_words) != len(self.object_indices):
            raise ValueError(f"{type(self).__name__}.object_words has {len(self.object_words)} entries for {len(self.object_indices)} objects")
        for name in ("state_mean", "state_std"):
            value = getattr(self, name)
            if value and len(value) != self.state_dim:
                raise ValueError(f"{type(self).__name__}.{name} has {len(value)} entries; state_dim is {self.state_dim}")

    @property
    def chunk_len(self) -> int:
        return self.actions_per_chunk * self.action_dim

    @classmethod
    def from_json(cls, path: str | Path) -> TokenPolicyConfig:
        """The policy fields of a checkpoint's ``config.json`` (LeRobot's own keys are not needed to run it).

        Raises:
            ValueError: the file is not JSON, names another policy type, or holds an invalid value.
        """
        path = Path(path)
        try:
            saved = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path} is not JSON ({exc})") from None
        if not isinstance(saved, dict) or saved.get("type") != POLICY_TYPE:
            found = saved.get("type") if isinstance(saved, dict) else None
            raise ValueError(f"{path} describes a {found!r} policy, not a {POLICY_TYPE!r} one (written by `capsviz train`)")
        return cls(**{f.name: saved[f.name] for f in fields(TokenPolicyConfig) if f.name in saved})


class TokenPolicy(torch.nn.Module):
    """Autoregressive transformer over action tokens, conditioned on state and instruction."""

    def __init__(self, config: TokenPolicyConfig) -> None:
        super().__init__()
        self._build(config)

    def _build(self, config: TokenPolicyConfig) -> None:
        """The modules and buffers (one layout, so that ``CapsTokenPolicy`` reads the same checkpoint)."""
        self.config = config
        self.action_tokenizer = ActionTokenizer(config.n_bins, config.action_dim, config.actions_per_chunk)
        self.instruction_tokenizer = InstructionTokenizer(config.vocabulary, config.max_instruction_len, config.instruction_skip)
        self.net = ActionTokenTransformer(
            TransformerConfig(
                state_dim=config.state_dim,
                vocab_size=config.n_bins,
                chunk_len=config.chunk_len,
                instruction_vocab=self.instruction_tokenizer.size,
                max_instruction_len=config.max_instruction_len,
                n_objects=len(config.object_indices),
                object_dim=6 if config.object_absolute else 3,
                object_mentions=bool(config.object_words),
                d_model=config.d_model,
                n_heads=config.n_heads,
                n_layers=config.n_layers,
                dropout=config.dropout,
            )
        )
        mean = torch.tensor(config.state_mean or [0.0] * config.state_dim, dtype=torch.float32)
        std = torch.tensor(config.state_std or [1.0] * config.state_dim, dtype=torch.float32)
        self.register_buffer("state_mean", mean)
        self.register_buffer("state_std", std)
        self.vocab_size = config.n_bins
        self.chunk_len = config.chunk_len
        self.decoding = CapsConfig(method="greedy")
        """How ``predict_action_chunk``/``select_action`` decode (greedy unless set to a CAPS config)."""
        self._queue: deque[Tensor] = deque()

    # -- context ---------------------------------------------------------------------------------------
    def make_context(self, state: Tensor, instructions: Sequence[str]) -> dict[str, Tensor]:
        """The ``TokenModel`` context for ``[B, state_dim]`` states and B instructions."""
        device = self.state_mean.device
        raw = state.to(device=device, dtype=torch.float32)
        words = self.instruction_tokenizer.encode(list(instructions)).to(device)
        context = {"state": (raw - self.state_mean) / self.state_std, "instruction": words}
        if self.config.object_indices:
            ee = raw[:, self.config.ee_index : self.config.ee_index + 3]
            objects = torch.stack([raw[:, i : i + 3] - ee for i in self.config.object_indices], dim=1)
            if self.config.object_absolute:
                own = torch.stack([raw[:, i : i + 3] for i in self.config.object_indices], dim=1)
                objects = torch.cat([objects, own], dim=2)
            context["objects"] = objects / 0.1  # [B, n_objects, 3 or 6], units of 10 cm
        if self.config.object_words:
            ids = torch.tensor([self.instruction_tokenizer.word_id(w) for w in self.config.object_words], device=device)
            match = words.unsqueeze(1) == ids.view(1, -1, 1)  # [B, n_objects, I]
            context["object_mentions"] = torch.where(match.any(2), match.to(torch.int64).argmax(2) + 1, 0)
        return context

    def context_from_batch(self, batch: dict[str, Any]) -> dict[str, Tensor]:
        tasks = batch["task"]
        return self.make_context(batch["observation.state"], [tasks] if isinstance(tasks, str) else tasks)

    # -- capsviz.caps.TokenModel (and prefix cache) ------------------------------------------------------
    def next_logits(self, context: dict[str, Tensor], prefix: Tensor) -> Tensor:
        return self.net.next_logits(context, prefix.to(self.state_mean.device))

    def start(self, context: dict[str, Tensor]) -> tuple[KVCache, Tensor]:
        return self.net.start(context)

    def extend(self, state: KVCache, tokens: Tensor) -> tuple[KVCache, Tensor]:
        return self.net.extend(state, tokens.to(self.state_mean.device))

    def fork(self, state: KVCache, rows: Tensor, length: int) -> KVCache:
        return self.net.fork(state, rows, length)

    def graft(self, state: KVCache | None, rows: Tensor, donor: KVCache, donor_rows: Tensor, length: int) -> KVCache:
        return self.net.graft(state, rows, donor, donor_rows, length)

    def reset(self) -> None:
        self._queue.clear()

    def forward(self, batch: dict[str, Any]) -> tuple[Tensor, dict | None]:
        """Teacher-forced cross-entropy over the chunk's tokens (padded actions masked out)."""
        context = self.context_from_batch(batch)
        actions = batch["action"].to(self.state_mean.device)
        tokens = self.action_tokenizer.encode(actions)  # [B, L]
        logits = self.net(context, tokens)  # [B, L, V]
        loss = F.cross_entropy(logits.flatten(0, 1), tokens.flatten(), reduction="none").view_as(tokens)
        pad = batch.get("action_is_pad")
        if pad is None:
            weight = torch.ones_like(loss)
        else:
            weight = (~pad.to(loss.device)).repeat_interleave(self.config.action_dim, dim=1).to(loss.dtype)
        loss = (loss * weight).sum() / weight.sum().clamp(min=1.0)
        accuracy = ((logits.argmax(-1) == tokens).to(loss.dtype) * weight).sum() / weight.sum().clamp(min=1.0)
        return loss, {"token_accuracy": float(accuracy)}

    @torch.no_grad()
    def decide(self, batch: dict[str, Any], config: CapsConfig | None = None, **kwargs: Any) -> ChunkDecision:
        """Decode one chunk per batch item with CAPS (``config``, default ``self.decoding``)."""
        return decode_chunk(self, self.context_from_batch(batch), config or self.decoding, **kwargs)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Any], **kwargs: Any) -> Tensor:
        """``[B, actions_per_chunk, action_dim]`` actions in [-1, 1]."""
        return self.action_tokenizer.decode(self.decide(batch).tokens)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Any], **kwargs: Any) -> Tensor:
        """``[B, action_dim]``: the next action of the current chunk, decoding a new chunk when it runs out."""
        if not self._queue:
            self._queue.extend(self.predict_action_chunk(batch).transpose(0, 1))
        return self._queue.popleft()
