"""``sequential``: instruction drift. "put the red block in the left bin, then the blue block in the right bin".

Three blocks, two bins. The instruction names two different blocks, a bin for each, and the order
(24 instructions). The third block is a distractor that sometimes (``P_PREPLACED``) starts in a bin,
so a scene with one block in a bin appears both at the start of some episodes and after stage one of
others: only the instruction tells what comes next. The state holds positions only, never the stage.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from typing import ClassVar

import numpy as np

from capsviz.envs.base import Progress
from capsviz.envs.endings import EndCode, EndReason, at, point
from capsviz.envs.tabletop import BLOCK_HALF, BLOCKS, Move, PickPlaceExpert, TabletopEnv, sample_block_xy

BINS: dict[str, np.ndarray] = {"left": np.array([-0.2, 0.15]), "right": np.array([0.2, 0.15])}
BIN_FLOOR = 0.005  # m, top of a bin's floor
BIN_INNER_HALF = 0.06  # m, half width of a bin's inside
SLOTS = np.array([[-0.03, -0.03], [0.03, -0.03], [-0.03, 0.03], [0.03, 0.03]])  # block spots in a bin (m)
RELEASE_GAP = 0.005  # m dropped at release
P_PREPLACED = 0.25
SPAWN_LOW, SPAWN_HIGH = (-0.18, -0.17), (0.18, 0.0)


def _instruction(first: tuple[str, str], second: tuple[str, str]) -> str:
    return f"put the {first[0]} block in the {first[1]} bin, then the {second[0]} block in the {second[1]} bin"


# instruction -> ((block index, bin name), (block index, bin name)), in order
_SPECS: dict[str, tuple[tuple[int, str], tuple[int, str]]] = {
    _instruction((BLOCKS[a], bin_a), (BLOCKS[b], bin_b)): ((a, bin_a), (b, bin_b)) for a, b in itertools.permutations(range(len(BLOCKS)), 2) for bin_a, bin_b in itertools.product(BINS, repeat=2)
}


def in_bin(xyz: np.ndarray, bin_name: str, bins: dict[str, np.ndarray] = BINS) -> bool:
    """Whether a block centre ``xyz`` (m) lies inside ``bins[bin_name]``, resting low."""
    offset = np.abs(xyz[:2] - bins[bin_name])
    return bool(offset.max() < BIN_INNER_HALF - 0.005 and xyz[2] < BIN_FLOOR + BLOCK_HALF + 0.015)


class SequentialEnv(TabletopEnv):
    """Two pick-and-places in the order the instruction gives; 120 control steps at most.

    A task with other bins or more stages subclasses it, setting ``BINS``, ``SPECS`` and its scene reset.
    """

    task: ClassVar[str] = "sequential"
    scene_name: ClassVar[str] = "sequential"
    BINS: ClassVar[dict[str, np.ndarray]] = BINS
    """Bin name -> ``[2]`` centre of its floor (m), as in the scene."""
    SPECS: ClassVar[Mapping[str, tuple[tuple[int, str], ...]]] = _SPECS
    """Instruction -> its stages in order, each ``(block index, bin name)``."""
    INSTRUCTIONS: ClassVar[tuple[str, ...]] = tuple(_SPECS)
    max_steps: ClassVar[int] = 120

    @property
    def spec(self) -> tuple[tuple[int, str], ...]:
        """The instruction as its stages ``((block index, bin), (block index, bin), ...)``."""
        return self.SPECS[self.instruction]

    def in_bin(self, xyz: np.ndarray, bin_name: str) -> bool:
        """Whether a block centre ``xyz`` (m) lies inside this task's ``bin_name``, resting low."""
        return in_bin(xyz, bin_name, self.BINS)

    @property
    def subgoals(self) -> tuple[str, ...]:
        return tuple(name for block, bin_name in self.spec for name in (f"grasp {BLOCKS[block]}", f"put {BLOCKS[block]} in {bin_name} bin"))

    def _reset_scene(self, rng: np.random.Generator) -> None:
        self._place_gripper(rng)
        xy = sample_block_xy(rng, SPAWN_LOW, SPAWN_HIGH, len(BLOCKS), spacing=0.07)
        for i, p in enumerate(xy):
            self._place_block(i, np.array([*p, BLOCK_HALF]))
        preplace, bin_index, slot = rng.random() < P_PREPLACED, rng.integers(len(BINS)), rng.integers(len(SLOTS))
        if preplace:
            distractor = ({0, 1, 2} - {b for b, _ in self.spec}).pop()
            centre = list(BINS.values())[int(bin_index)] + SLOTS[int(slot)]
            self._place_block(distractor, np.array([*centre, BIN_FLOOR + BLOCK_HALF]))
        self._stage = 0

    def plan(self, blocks: np.ndarray) -> list[Move]:
        moves = []
        for block, bin_name in self.spec:
            others = np.delete(blocks, block, axis=0)
            spots = self.BINS[bin_name] + SLOTS
            free = [s for s in spots if np.linalg.norm(others[:, :2] - s, axis=1).min() > 0.03]
            spot = free[0] if free else spots[0]
            moves.append(Move(block, np.array([*spot, BIN_FLOOR + BLOCK_HALF + RELEASE_GAP])))
        return moves

    def move_done(self, index: int, move: Move, blocks: np.ndarray, held: int | None) -> bool:
        return held != move.block and self.in_bin(blocks[move.block], self.spec[index][1])

    def _placed(self, stage: int) -> bool:
        block, bin_name = self.spec[stage]
        return self.held() != block and self.in_bin(self.blocks()[block], bin_name)

    def is_success(self) -> bool:
        return all(self._placed(stage) for stage in range(len(self.spec))) and bool(self.block_speeds().max() < 0.05)

    def progress(self) -> Progress:
        # The stage only moves forward (a block taken out of its bin again does not send it back).
        while self._stage < len(self.spec) - 1 and self._placed(self._stage):
            self._stage += 1
        block, bin_name = self.spec[self._stage]
        blocks = self.blocks()
        if self.held() == block or self._placed(self._stage):  # carrying it, or it already lies in its bin
            target = np.array([*self.BINS[bin_name], BIN_FLOOR + BLOCK_HALF])
            distance = float(np.linalg.norm(blocks[block] - target))
            return Progress.from_distances(2 * self._stage + 1, self.subgoals, distance, reference=0.4)
        distance = float(np.linalg.norm(self.ee() - blocks[block]))
        return Progress.from_distances(2 * self._stage, self.subgoals, distance, reference=0.3)

    def _success_text(self) -> str:
        parts = [f"the {BLOCKS[block]} block {'is ' if i == 0 else ''}in the {bin_name} bin" for i, (block, bin_name) in enumerate(self.spec)]
        return f"{', '.join(parts[:-1])} and {parts[-1]}"

    def _timeout_reason(self, step: int) -> EndReason:
        # A block put where the instruction puts nothing first (the distractor in a bin, a block in the other
        # bin), then the first unfinished stage: what kept its block from its bin.
        blocks = self.blocks()
        asked = {block for block, _ in self.spec}
        for block in range(len(BLOCKS)):
            target = dict(self.spec).get(block)
            for bin_name in self.BINS:
                if bin_name == target or not self.in_bin(blocks[block], bin_name) or self.in_bin(self.start_blocks[block], bin_name):
                    continue
                release = self.last("release", block)
                when, where = (release.step, release.position) if release else (-1, point(blocks[block]))
                name = BLOCKS[block]
                if target is None:
                    return EndReason(EndCode.WRONG_BLOCK, f"the {name} block, which the instruction does not name, was put "
                                     f"into the {bin_name} bin at step {when} {at(where)}", when, where, name, ended_episode=False)  # fmt: skip
                return EndReason(EndCode.WRONG_BIN, f"the {name} block was put into the {bin_name} bin at step {when} "
                                 f"{at(where)}, not the {target} bin", when, where, name, ended_episode=False)  # fmt: skip
        for stage, (block, bin_name) in enumerate(self.spec):
            if not self._placed(stage):
                return self._unfinished(block, f"in the {bin_name} bin", step, asked)
        every = "both blocks" if len(self.spec) == 2 else f"all {len(self.spec)} blocks"
        return self.timeout(step, f"{every} lie in their bins but were still moving")

    def expert(self, noise: float = 0.0) -> PickPlaceExpert:
        return PickPlaceExpert(self, noise=noise)
