"""Factories a user would write, named on the command line as ``--env byo_factories:...`` and
``--policy byo_factories:...`` (this folder is on the test's Python path): good ones and broken ones."""

from __future__ import annotations

import gymnasium
import torch

N_BINS = 11


class LinearTokenPolicy:
    """A small ``TokenModel`` for any observation size: a fixed random linear read-out of the observation
    into ``N_BINS`` logits per token, plus a pull of each token towards the one before (an autoregressive chunk)."""

    vocab_size = N_BINS

    def __init__(self, chunk_len: int) -> None:
        self.chunk_len = chunk_len
        self._weights: dict[int, torch.Tensor] = {}

    def next_logits(self, context: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        x = context.to(torch.float32)
        size = x.shape[1]
        if size not in self._weights:  # made once per observation size, from a fixed seed
            self._weights[size] = torch.randn(size, self.chunk_len, N_BINS, generator=torch.Generator().manual_seed(size))
        logits = torch.einsum("bs,slv->blv", x, self._weights[size])[:, prefix.shape[1]]
        if prefix.shape[1]:
            logits = logits + 2.0 * torch.nn.functional.one_hot(prefix[:, -1], N_BINS).to(torch.float32)
        return logits


def short_pendulum() -> gymnasium.Env:
    """gymnasium's InvertedPendulum-v5, cut to 30 steps."""
    return gymnasium.make("InvertedPendulum-v5", max_episode_steps=30)


def pendulum_policy() -> LinearTokenPolicy:
    """Two 1-dim actions a chunk."""
    return LinearTokenPolicy(chunk_len=2)


def reacher_policy() -> LinearTokenPolicy:
    """Reacher-v5 takes 2-dim actions: one action (two tokens) a chunk."""
    return LinearTokenPolicy(chunk_len=2)


def raising_env() -> gymnasium.Env:
    raise RuntimeError("the robot is not plugged in")


def not_an_env() -> str:
    return "InvertedPendulum-v5"


def cartpole() -> gymnasium.Env:
    """A gymnasium env without MuJoCo."""
    return gymnasium.make("CartPole-v1")


def raising_policy() -> LinearTokenPolicy:
    raise FileNotFoundError("weights.safetensors")


def not_a_policy() -> dict:
    return {"vocab_size": 11}


def odd_chunk_policy() -> LinearTokenPolicy:
    """Three tokens a chunk: not a whole number of Reacher's 2-dim actions."""
    return LinearTokenPolicy(chunk_len=3)
