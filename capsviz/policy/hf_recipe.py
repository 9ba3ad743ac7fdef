"""The OpenVLA recipe on a small ``LlamaForCausalLM``: prompt tokens from a bundled task's state and
instruction, action bins as the last ids of the vocabulary, trained on ``capsviz demos`` demonstrations.

It is what the transformers adapter (``capsviz.policy.hf``) is tested and measured on, and an example of
the layout a user's own causal LM follows. Vocabulary, in order::

    0 padding | 1 BOS | instruction words | state bins (shared by every state dimension) | action bins (last)

Prompt: ``[BOS, words of the instruction..., one bin token per state dimension]``, left-padded to the batch's
longest. The chunk then follows, ``actions_per_chunk * action_dim`` action tokens, action-major.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from torch.nn import functional as F
from transformers import LlamaConfig, LlamaForCausalLM

from capsviz.policy.hf import CausalLMTokenModel
from capsviz.policy.tokenizer import ActionTokenizer, words
from capsviz.policy.training import Demonstrations

PAD, BOS = 0, 1
LAYOUT_FILE = "capsviz_prompt.json"
"""The layout's file next to the model's ``config.json`` and ``model.safetensors``."""


@dataclass(frozen=True)
class PromptLayout:
    """Where each kind of token lives in the vocabulary, and how a state is binned."""

    words: tuple[str, ...]
    """Instruction words (an unknown word is dropped)."""
    state_mean: tuple[float, ...]
    state_std: tuple[float, ...]
    """Per-dimension normalisation: a state bin covers ``6 / (state_bins - 1)`` standard deviations of [-3, 3]."""
    action_dim: int
    actions_per_chunk: int
    state_bins: int = 64
    action_bins: int = 33
    """Action ids (the vocabulary's last): bins per dimension, or a FAST tokenizer's BPE ids and a stop token."""
    stop_token: int | None = None
    """FAST-style chunks: the action id that ends a chunk (``capsviz.caps.stopping``); None: bins, L per chunk."""
    max_chunk_tokens: int | None = None
    """FAST-style chunks: the most tokens a chunk holds, its stop token included (the decoder's L)."""

    @property
    def state_dim(self) -> int:
        return len(self.state_mean)

    @property
    def chunk_len(self) -> int:
        return self.max_chunk_tokens if self.max_chunk_tokens is not None else self.actions_per_chunk * self.action_dim

    @property
    def first_state_id(self) -> int:
        return 2 + len(self.words)

    @property
    def first_action_id(self) -> int:
        return self.first_state_id + self.state_bins

    @property
    def vocab_size(self) -> int:
        return self.first_action_id + self.action_bins

    def actions(self) -> ActionTokenizer:
        return ActionTokenizer(self.action_bins, self.action_dim, self.actions_per_chunk)

    def encode(self, state: torch.Tensor, instructions: Sequence[str]) -> dict[str, torch.Tensor]:
        """``[B, state_dim]`` float states and B instructions -> ``{"input_ids", "attention_mask"}`` ``[B, P]`` int64."""
        mean, std = torch.tensor(self.state_mean), torch.tensor(self.state_std)
        z = ((state.to(torch.float32).cpu() - mean) / std).clamp(-3.0, 3.0)
        bins = ((z + 3.0) / 6.0 * (self.state_bins - 1)).round().to(torch.int64) + self.first_state_id  # [B, S]
        ids = {w: i + 2 for i, w in enumerate(self.words)}
        prompts = [[BOS, *(ids[w] for w in words(text) if w in ids)] for text in instructions]
        width = max(len(p) for p in prompts) + self.state_dim
        input_ids = torch.full((len(prompts), width), PAD, dtype=torch.int64)
        mask = torch.zeros((len(prompts), width), dtype=torch.int64)
        for b, prompt in enumerate(prompts):
            row = torch.cat([torch.tensor(prompt, dtype=torch.int64), bins[b]])
            input_ids[b, width - row.numel() :], mask[b, width - row.numel() :] = row, 1
        return {"input_ids": input_ids, "attention_mask": mask}

    def save(self, folder: str | Path) -> None:
        (Path(folder) / LAYOUT_FILE).write_text(json.dumps(asdict(self), indent=1) + "\n")

    @classmethod
    def load(cls, folder: str | Path) -> PromptLayout:
        fields: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in json.loads((Path(folder) / LAYOUT_FILE).read_text()).items()}
        return cls(**fields)


def tiny_llama(layout: PromptLayout, *, hidden: int = 64, layers: int = 2, heads: int = 4, seed: int = 0) -> LlamaForCausalLM:
    """A small Llama over the layout's vocabulary, from a config (nothing downloaded), float32, seeded."""
    torch.manual_seed(seed)
    config = LlamaConfig(
        vocab_size=layout.vocab_size, hidden_size=hidden, intermediate_size=2 * hidden, num_hidden_layers=layers,
        num_attention_heads=heads, num_key_value_heads=heads, max_position_embeddings=128, tie_word_embeddings=True,
        pad_token_id=PAD, bos_token_id=BOS, eos_token_id=None,
    )  # fmt: skip
    return LlamaForCausalLM(config)


@dataclass(frozen=True)
class LlamaTrainingReport:
    steps: int
    seconds: float
    train_loss: float
    val_loss: float
    """Cross-entropy over the action bins (chance: log(action_bins))."""
    val_token_accuracy: float


def layout_for(demos: Demonstrations, *, actions_per_chunk: int, state_bins: int = 64, action_bins: int = 33) -> PromptLayout:
    vocabulary = sorted({w for text in demos.instruction for w in words(text)})
    mean, std = demos.state.mean(0), demos.state.std(0).clamp(min=1e-3)
    return PromptLayout(tuple(vocabulary), tuple(mean.tolist()), tuple(std.tolist()), demos.actions.shape[2], actions_per_chunk, state_bins, action_bins)


def chunk_loss(model: LlamaForCausalLM, layout: PromptLayout, prompt: dict[str, torch.Tensor], tokens: torch.Tensor, pad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Teacher-forced cross-entropy over the action bins of ``tokens`` ``[B, L]`` bins (``pad`` ``[B, L]``: not
    counted), and the ``[B, L]`` argmax bins."""
    width, length = prompt["input_ids"].shape[1], tokens.shape[1]
    ids = torch.cat([prompt["input_ids"], tokens[:, :-1] + layout.first_action_id], dim=1)
    mask = torch.cat([prompt["attention_mask"], torch.ones_like(tokens[:, :-1])], dim=1)
    logits = model(input_ids=ids, attention_mask=mask, position_ids=(mask.cumsum(1) - 1).clamp(min=0)).logits
    action_logits = logits[:, width - 1 : width - 1 + length, layout.first_action_id :]  # [B, L, bins]
    loss = F.cross_entropy(action_logits.reshape(-1, layout.action_bins), tokens.reshape(-1), reduction="none")
    keep = (~pad).reshape(-1).to(loss.dtype)
    return (loss * keep).sum() / keep.sum().clamp(min=1), action_logits.argmax(-1)


def fast_targets(demos: Demonstrations, processor: Any, max_chunk_tokens: int) -> tuple[torch.Tensor, torch.Tensor, int]:
    """FAST-style targets: each frame's action chunk as the DCT+BPE tokens of ``processor`` (LeRobot's
    ``UniversalActionProcessor``), then a stop token (id ``len(processor.bpe_tokenizer)``), padded with the
    stop token to ``max_chunk_tokens``. Returns ``[N, L]`` int64 tokens, ``[N, L]`` bool padding (positions
    after the stop token, and frames whose chunk runs past the episode's end or does not fit) and the stop id."""
    stop = len(processor.bpe_tokenizer)
    encoded = processor(demos.actions.numpy())
    tokens = torch.full((len(encoded), max_chunk_tokens), stop, dtype=torch.int64)
    pad = torch.ones((len(encoded), max_chunk_tokens), dtype=torch.bool)
    for i, ids in enumerate(encoded):
        if len(ids) < max_chunk_tokens and not bool(demos.pad[i].any()):
            tokens[i, : len(ids)] = torch.tensor(ids, dtype=torch.int64)
            pad[i, : len(ids) + 1] = False  # the stop token is a target too
    return tokens, pad, stop


def train_llama(
    demos: Demonstrations,
    *,
    fast: tuple[torch.Tensor, torch.Tensor, int] | None = None,
    steps: int = 300,
    batch_size: int = 128,
    lr: float = 3e-3,
    seed: int = 0,
    hidden: int = 64,
    layers: int = 2,
    val_fraction: float = 0.1,
) -> tuple[LlamaForCausalLM, PromptLayout, LlamaTrainingReport]:
    """Train a ``tiny_llama`` on demonstrations (chunks of ``demos.actions.shape[1]`` actions), from ``seed``:
    on their binned actions, or with ``fast`` (``fast_targets``) on FAST-style variable-length chunks."""
    layout = layout_for(demos, actions_per_chunk=demos.actions.shape[1])
    if fast is None:
        tokens = layout.actions().encode(demos.actions)  # [N, L]
        pad = demos.pad.repeat_interleave(layout.action_dim, dim=1)  # [N, L]
    else:
        tokens, pad, stop = fast
        layout = dataclasses.replace(layout, action_bins=stop + 1, stop_token=stop, max_chunk_tokens=tokens.shape[1])
    model = tiny_llama(layout, hidden=hidden, layers=layers, seed=seed)
    prompts = layout.encode(demos.state, demos.instruction)
    episodes = demos.episode.unique()
    generator = torch.Generator().manual_seed(seed)
    n_val = max(1, round(val_fraction * episodes.numel())) if episodes.numel() > 1 else 0
    is_val = torch.isin(demos.episode, episodes[torch.randperm(episodes.numel(), generator=generator)[:n_val]])
    usable = ~pad.all(1)  # a FAST target that does not fit has nothing to learn
    train_idx, val_idx = (~is_val & usable).nonzero().squeeze(1), (is_val & usable).nonzero().squeeze(1)

    def rows(index: torch.Tensor) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
        return {k: v[index] for k, v in prompts.items()}, tokens[index], pad[index]

    optimizer = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=0.01)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(s / steps, 1.0))))
    start, running = time.perf_counter(), math.nan
    model.train()
    for _ in range(steps):
        loss, _ = chunk_loss(model, layout, *rows(train_idx[torch.randint(0, train_idx.numel(), (batch_size,), generator=generator)]))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimizer.step()
        schedule.step()
        value = float(loss.detach())
        running = value if math.isnan(running) else 0.95 * running + 0.05 * value
    model.eval()
    val_loss, val_acc = math.nan, math.nan
    if val_idx.numel():
        with torch.no_grad():
            prompt, target, target_pad = rows(val_idx)
            loss, predicted = chunk_loss(model, layout, prompt, target, target_pad)
        val_loss, val_acc = float(loss), float((predicted == target)[~target_pad].to(torch.float64).mean())
    return model, layout, LlamaTrainingReport(steps, time.perf_counter() - start, running, val_loss, val_acc)


def llama_token_model(model: LlamaForCausalLM, layout: PromptLayout, *, device: str | torch.device | None = None) -> CausalLMTokenModel:
    """The trained model as a CAPS ``TokenModel``: action bins at the layout's last ids."""
    return CausalLMTokenModel(model, n_bins=layout.action_bins, chunk_len=layout.chunk_len, stop_token=layout.stop_token, device=device)
