"""``stack``: precision. "stack the red block on the blue block", within ``TOLERANCE`` m."""

from __future__ import annotations

import itertools
from typing import ClassVar

import numpy as np

from capsviz.envs.base import Progress
from capsviz.envs.tabletop import BLOCK_HALF, BLOCKS, Move, PickPlaceExpert, TabletopEnv, sample_block_xy

TOLERANCE = 0.01  # m, largest horizontal offset of the top block's centre from the bottom block's
RELEASE_GAP = 0.003  # m dropped at release
SPAWN_LOW, SPAWN_HIGH = (-0.2, -0.15), (0.2, 0.12)

# instruction -> (top block index, bottom block index)
_SPECS: dict[str, tuple[int, int]] = {
    f"stack the {BLOCKS[top]} block on the {BLOCKS[bottom]} block": (top, bottom)
    for top, bottom in itertools.permutations(range(len(BLOCKS)), 2)
}


class StackEnv(TabletopEnv):
    """One pick-and-place onto another block; success needs it resting, centred within ``TOLERANCE``."""

    task: ClassVar[str] = "stack"
    scene_name: ClassVar[str] = "stack"
    INSTRUCTIONS: ClassVar[tuple[str, ...]] = tuple(_SPECS)
    max_steps: ClassVar[int] = 60

    @property
    def spec(self) -> tuple[int, int]:
        """The instruction as ``(top block index, bottom block index)``."""
        return _SPECS[self.instruction]

    @property
    def subgoals(self) -> tuple[str, ...]:
        top, bottom = self.spec
        return (f"grasp {BLOCKS[top]}", f"put {BLOCKS[top]} on {BLOCKS[bottom]}")

    def _reset_scene(self, rng: np.random.Generator) -> None:
        self._place_gripper(rng)
        xy = sample_block_xy(rng, SPAWN_LOW, SPAWN_HIGH, len(BLOCKS), spacing=0.08)
        for i, p in enumerate(xy):
            self._place_block(i, np.array([*p, BLOCK_HALF]))

    def plan(self, blocks: np.ndarray) -> list[Move]:
        top, bottom = self.spec
        return [Move(top, blocks[bottom] + np.array([0.0, 0.0, 2 * BLOCK_HALF + RELEASE_GAP]))]

    def is_success(self) -> bool:
        top, bottom = self.spec
        blocks = self.blocks()
        offset = blocks[top] - blocks[bottom]
        return (
            self.held() is None
            and float(np.linalg.norm(offset[:2])) < TOLERANCE
            and abs(offset[2] - 2 * BLOCK_HALF) < 0.005
            and blocks[bottom][2] < BLOCK_HALF + 0.005
            and bool(self.block_speeds()[[top, bottom]].max() < 0.02)
        )

    def progress(self) -> Progress:
        top, bottom = self.spec
        blocks = self.blocks()
        on_top = self.held() is None and np.linalg.norm(blocks[top] - blocks[bottom] - [0, 0, 2 * BLOCK_HALF]) < 0.02
        if self.held() == top or on_top:  # carrying it, or it already sits on the bottom block
            target = blocks[bottom] + np.array([0.0, 0.0, 2 * BLOCK_HALF])
            return Progress.from_distances(1, self.subgoals, float(np.linalg.norm(blocks[top] - target)), 0.4)
        return Progress.from_distances(0, self.subgoals, float(np.linalg.norm(self.ee() - blocks[top])), 0.3)

    def expert(self, noise: float = 0.0) -> PickPlaceExpert:
        return PickPlaceExpert(self, noise=noise)
