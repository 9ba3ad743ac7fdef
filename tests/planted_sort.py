"""A scripted sort policy with one planted late decision, as a token model that ``capsviz explain`` can branch.

The policy is ``ReactivePickPlaceExpert``'s controller made into a chunked policy that sees only the state:
what it holds is read from the state (the gripper closed with a block's centre within the magnet's reach),
and each chunk's four actions come from running the controller on a kinematic model of the gripper over the
chunk. Its logits are one-hot on those tokens everywhere except in one planted band: carrying the last
stage's block at travel height with the end effector's y in ``band`` (on the way to the bin, before it), the
first action's grip token opens (p 0.7, the greedy choice: the block is let go over the table) or stays closed
(p 0.3, on to the bin). A block let go beyond the blocks' spawning area and outside every bin is not picked
up again, so the greedy branch fails by the step limit, its end reason the drop, chunks after the decision.
"""

from __future__ import annotations

import numpy as np
import torch

from capsviz.caps import decode_chunk, preset
from capsviz.envs.sequential import BIN_INNER_HALF
from capsviz.envs.sort import BINS, SPAWN_HIGH, SortEnv
from capsviz.envs.tabletop import CAPTURE_RADIUS, CARRY_HEIGHT, MAX_STEP, WORKSPACE_HIGH, WORKSPACE_LOW, ReactivePickPlaceExpert
from capsviz.policy.tokenizer import ActionTokenizer

N_BINS, D, A = 33, 4, 4
P_RELEASE = 0.7
"""Probability of the planted early release (the greedy choice)."""


class _StatePlanner:
    """What ``ReactivePickPlaceExpert`` asks of its environment, answered from a state and an instruction."""

    def __init__(self) -> None:
        self.env = SortEnv()
        self.holding: int | None = None

    def held(self) -> int | None:
        return self.holding

    def plan(self, blocks: np.ndarray):
        return self.env.plan(blocks)

    def move_done(self, index: int, move, blocks: np.ndarray, held: int | None) -> bool:
        return self.env.move_done(index, move, blocks, held)


def held_in(state: np.ndarray) -> int | None:
    """The block a state shows held: the gripper closed and a block's centre within the magnet's reach."""
    if state[3] < 0.5:
        return None
    distances = np.linalg.norm(state[4:].reshape(-1, 3) - state[:3], axis=1)
    nearest = int(np.argmin(distances))
    return nearest if distances[nearest] < CAPTURE_RADIUS + 0.005 else None


def quantised(action: np.ndarray) -> np.ndarray:
    """``action`` at the centre of its token's bin (``ActionTokenizer.encode`` then ``decode``)."""
    return np.round((np.clip(action, -1.0, 1.0) + 1.0) * 0.5 * (N_BINS - 1)) / (N_BINS - 1) * 2.0 - 1.0


def beyond_reach(xyz: np.ndarray) -> bool:
    """A block lying past the spawning area and outside every bin: only a drop puts one there."""
    in_a_bin = any(float(np.abs(xyz[:2] - centre).max()) < BIN_INNER_HALF for centre in BINS.values())
    return bool(xyz[1] > SPAWN_HIGH[1] + 0.01 and not in_a_bin)


class PlantedSortPolicy:
    """The scripted sort policy; ``band`` (m, of the end effector's y) is where the planted choice is made
    (None: nowhere, a deterministic policy)."""

    vocab_size = N_BINS
    chunk_len = A * D

    def __init__(self, band: tuple[float, float] | None = None) -> None:
        self.band = band
        self.action_tokenizer = ActionTokenizer(N_BINS, D, A)
        self.planner = _StatePlanner()
        self.expert = ReactivePickPlaceExpert(self.planner)  # type: ignore[arg-type]  # duck-typed: held, plan, move_done
        self._cache: dict[bytes, tuple[list[int], list[int] | None]] = {}

    def context_from_batch(self, batch: dict) -> torch.Tensor:
        """``[B, state_dim + 1]``: the state and the instruction's index in ``SortEnv.INSTRUCTIONS``."""
        tasks = batch["task"]
        index = [SortEnv.INSTRUCTIONS.index(t) for t in ([tasks] if isinstance(tasks, str) else tasks)]
        state = torch.as_tensor(batch["observation.state"], dtype=torch.float64)
        return torch.cat([state, torch.tensor(index, dtype=torch.float64).unsqueeze(1)], dim=1)

    @torch.no_grad()
    def decide(self, batch: dict, config=None, **kwargs):
        return decode_chunk(self, self.context_from_batch(batch), config or preset("greedy"), **kwargs)

    def actions(self, state: np.ndarray, instruction: str) -> np.ndarray:
        """``[A, 4]``: the controller run over the chunk on a kinematic model of the gripper and what it holds."""
        self.planner.env.instruction = instruction
        state = state.astype(np.float64).copy()
        held = held_in(state)
        out = []
        for _ in range(A):
            blocks = state[4:].reshape(-1, 3)
            self.planner.holding = held
            moves = self.planner.plan(blocks)
            current = next((m for i, m in enumerate(moves) if not self.planner.move_done(i, m, blocks, held)), None)
            if current is not None and held is None and beyond_reach(blocks[current.block]):
                action = np.array([0.0, 0.0, 0.0, -1.0])  # a dropped block is not picked up again
            else:
                action = self.expert.clean_action(state.astype(np.float32)).astype(np.float64)
            action = quantised(action)  # what the environment executes: the bin centre of its token
            out.append(action)
            start = state[:3].copy()
            state[:3] = np.clip(start + action[:3] * MAX_STEP, WORKSPACE_LOW, WORKSPACE_HIGH)
            closing, was_closed = action[3] > 0, state[3] > 0.5
            if not closing:
                held = None
            elif not was_closed:
                distances = np.linalg.norm(blocks - start, axis=1)
                held = int(np.argmin(distances)) if distances.min() < CAPTURE_RADIUS else None
            if held is not None:
                state[4 + 3 * held : 7 + 3 * held] += state[:3] - start
            state[3] = 1.0 if closing else 0.0
        return np.array(out)

    def planted(self, state: np.ndarray, instruction: str) -> bool:
        """Whether a chunk from ``state`` makes the planted choice."""
        if self.band is None:
            return False
        last_block = SortEnv.SPECS[instruction][-1][0]
        ee = state[:3]
        return held_in(state) == last_block and ee[2] > CARRY_HEIGHT - 0.01 and self.band[0] < ee[1] <= self.band[1]

    def _tokens(self, actions: np.ndarray) -> list[int]:
        return self.action_tokenizer.encode(torch.as_tensor(actions, dtype=torch.float32).unsqueeze(0)).reshape(-1).tolist()

    def chunk_tokens(self, context: torch.Tensor) -> tuple[list[int], list[int] | None]:
        """(the chunk's tokens, the early release's tokens or None) for one context row."""
        key = context.numpy().tobytes()
        if key not in self._cache:
            state, instruction = context[:-1].numpy(), SortEnv.INSTRUCTIONS[int(context[-1])]
            actions = self.actions(state, instruction)
            release = None
            if self.planted(state, instruction):
                let_go = actions.copy()
                let_go[:, 3] = -1.0
                release = self._tokens(let_go)
            self._cache[key] = (self._tokens(actions), release)
        return self._cache[key]

    def next_logits(self, context: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        b, t = context.shape[0], prefix.shape[1]
        logits = torch.full((b, N_BINS), -30.0)
        for row in range(b):
            keep, release = self.chunk_tokens(context[row])
            if release is not None and t == D - 1:  # the planted choice: the first action's grip
                logits[row, release[t]], logits[row, keep[t]] = float(np.log(P_RELEASE)), float(np.log(1 - P_RELEASE))
                continue
            target = release if release is not None and t >= D and int(prefix[row, D - 1]) == release[D - 1] else keep
            logits[row, target[t]] = 0.0
        return logits
