"""A small action-token policy for gymnasium's ``InvertedPendulum-v5``, to run through capsviz.

``make_policy`` returns a ``TokenModel`` (``capsviz.caps.TokenModel``): a linear feedback law on the
observation, read out as a softmax over ``N_BINS`` uniform action bins in [-1, 1] (capsviz's default
detokenizer; the env scales [-1, 1] to its force range). Each of the chunk's actions is one token; later
tokens are pulled towards the first (an autoregressive chunk), and ``SPREAD`` sets how wide each
token's distribution is, so the CAPS gate sees real entropy.

    capsviz record --env InvertedPendulum-v5 --policy examples.gym_token_policy:make_policy --episodes 2 --out runs/pendulum
"""

from __future__ import annotations

import torch

N_BINS = 21
"""Action bins (tokens) per action dimension."""
ACTIONS_PER_CHUNK = 2
"""Actions per chunk: the chunk is ``ACTIONS_PER_CHUNK`` tokens of the 1-dim action."""
GAINS = (1.0, 5.0, 0.0, 0.5)
"""Feedback gains on (cart position, pole angle, cart velocity, pole angular velocity), action units per unit."""
SPREAD = 1.5
"""Width (standard deviation, in bins) of each token's distribution around its target, so tokens are not one-hot."""


class PendulumTokenPolicy:
    """A ``TokenModel``: ``next_logits(context [B, 4] float32 observations, prefix [B, t] int64) -> [B, N_BINS]``."""

    vocab_size = N_BINS
    chunk_len = ACTIONS_PER_CHUNK

    def __init__(self) -> None:
        self.gains = torch.tensor(GAINS, dtype=torch.float32)
        self.centres = torch.linspace(-1.0, 1.0, N_BINS)

    def next_logits(self, context: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        target = torch.tanh(context.to(torch.float32) @ self.gains)  # [B] in (-1, 1)
        if prefix.shape[1]:  # later tokens lean towards the chunk's first action
            first = self.centres[prefix[:, 0]]
            target = 0.5 * (target + first)
        distance = (self.centres[None, :] - target[:, None]) * (N_BINS - 1) / 2.0  # [B, V], in bins
        return -(distance**2) / (2.0 * SPREAD**2)


def make_policy() -> PendulumTokenPolicy:
    """The factory ``--policy examples.gym_token_policy:make_policy`` names."""
    return PendulumTokenPolicy()


class ReacherTokenPolicy:
    """A ``TokenModel`` for ``Reacher-v5`` (10-dim observation, 2-dim action in [-1, 1]): a proportional
    step of both joints towards the target, read out over ``N_BINS`` bins per dimension, one action a chunk."""

    vocab_size = N_BINS
    chunk_len = 2

    def __init__(self) -> None:
        self.centres = torch.linspace(-1.0, 1.0, N_BINS)

    def next_logits(self, context: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        x = context.to(torch.float32)
        to_target = x[:, 8:10]  # fingertip - target (x, y), metres
        angles = torch.atan2(x[:, 2:4], x[:, 0:2])  # the two joint angles
        push = torch.stack([-(to_target[:, 0] * -torch.sin(angles[:, 0]) + to_target[:, 1] * torch.cos(angles[:, 0])),
                            -(to_target[:, 0] * -torch.sin(angles.sum(1)) + to_target[:, 1] * torch.cos(angles.sum(1)))], 1)
        target = torch.tanh(10.0 * push[:, prefix.shape[1]])  # [B]: the torque of this token's joint
        distance = (self.centres[None, :] - target[:, None]) * (N_BINS - 1) / 2.0
        return -(distance**2) / (2.0 * SPREAD**2)


def make_reacher_policy() -> ReacherTokenPolicy:
    """The factory ``--policy examples.gym_token_policy:make_reacher_policy`` names."""
    return ReacherTokenPolicy()



STOP = N_BINS
"""The stop token of ``StopTokenReacherPolicy``: the id after the bins."""


class StopTokenReacherPolicy(ReacherTokenPolicy):
    """``ReacherTokenPolicy`` with variable-length chunks (FAST-style, ``docs/variable-length-chunks.md``): up
    to 4 two-dim actions (8 tokens) a chunk, ended by the stop token ``STOP`` (id ``N_BINS``) after a whole
    action, more likely the longer the chunk, so chunks of 1 to 4 actions occur. capsviz's default bins for
    a stop-token model read the other ids as the bins; a chunk's steps after its end hold its last action.

        capsviz record --env Reacher-v5 --policy examples.gym_token_policy:make_stop_token_policy --out runs/reacher-varlen
    """

    vocab_size = N_BINS + 1
    chunk_len = 8
    stop_token = STOP

    def next_logits(self, context: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        joint = prefix[:, : prefix.shape[1] % 2]  # the token's joint: the policy's two-token chunk, one action at a time
        bins = super().next_logits(context, joint)
        t = prefix.shape[1]
        stop = -2.0 + 0.7 * t if t and t % 2 == 0 else -30.0  # only after a whole action, never an empty chunk
        return torch.cat([bins, torch.full((bins.shape[0], 1), stop)], 1)


def make_stop_token_policy() -> StopTokenReacherPolicy:
    """The factory ``--policy examples.gym_token_policy:make_stop_token_policy`` names."""
    return StopTokenReacherPolicy()
