"""``sort``: instruction drift over a long horizon. "put the red block in the left bin, then the green block in
the middle bin, then the blue block in the left bin".

Three blocks, three bins in a row, three pick-and-places in the order the instruction gives (162
instructions: every order of the blocks, any bin for each, a bin may take two or three). At every stage the
next block and its bin come from the instruction alone: no bin is implied by the ones already used, and with
probability ``P_PREPLACED`` one block starts in a bin (sometimes its own, so that stage is done before it
starts; sometimes another, so it has to be taken out again), so the scene of a stage's start is also the
scene of another stage or instruction. The state holds positions only, never the stage.
"""

from __future__ import annotations

import itertools
from typing import ClassVar

import numpy as np

from capsviz.envs.sequential import BIN_FLOOR, SLOTS, SequentialEnv
from capsviz.envs.tabletop import BLOCK_HALF, BLOCKS, sample_block_xy

BINS: dict[str, np.ndarray] = {
    "left": np.array([-0.24, 0.15]),
    "middle": np.array([0.0, 0.15]),
    "right": np.array([0.24, 0.15]),
}
P_PREPLACED = 0.3
SPAWN_LOW, SPAWN_HIGH = (-0.2, -0.17), (0.2, 0.0)


def _instruction(stages: tuple[tuple[int, str], ...]) -> str:
    first, *rest = (f"the {BLOCKS[block]} block in the {bin_name} bin" for block, bin_name in stages)
    return ", then ".join([f"put {first}", *rest])


# instruction -> ((block index, bin name), ...), three stages in order
_SPECS: dict[str, tuple[tuple[int, str], ...]] = {
    _instruction(stages): stages for order in itertools.permutations(range(len(BLOCKS))) for bins in itertools.product(BINS, repeat=len(BLOCKS)) for stages in [tuple(zip(order, bins, strict=True))]
}


class SortEnv(SequentialEnv):
    """Three pick-and-places into three bins, in the instruction's order; 180 control steps at most."""

    task: ClassVar[str] = "sort"
    scene_name: ClassVar[str] = "sort"
    BINS: ClassVar[dict[str, np.ndarray]] = BINS
    SPECS: ClassVar[dict[str, tuple[tuple[int, str], ...]]] = _SPECS
    INSTRUCTIONS: ClassVar[tuple[str, ...]] = tuple(_SPECS)
    max_steps: ClassVar[int] = 180

    def _reset_scene(self, rng: np.random.Generator) -> None:
        self._place_gripper(rng)
        xy = sample_block_xy(rng, SPAWN_LOW, SPAWN_HIGH, len(BLOCKS), spacing=0.07)
        for i, p in enumerate(xy):
            self._place_block(i, np.array([*p, BLOCK_HALF]))
        preplace, block = rng.random() < P_PREPLACED, rng.integers(len(BLOCKS))
        bin_index, slot = rng.integers(len(BINS)), rng.integers(len(SLOTS))
        if preplace:
            centre = list(BINS.values())[int(bin_index)] + SLOTS[int(slot)]
            self._place_block(int(block), np.array([*centre, BIN_FLOOR + BLOCK_HALF]))
        self._stage = 0
