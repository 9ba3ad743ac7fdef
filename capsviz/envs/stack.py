"""``stack``: precision. "stack the red block on the blue block", within ``TOLERANCE`` m."""

from __future__ import annotations

import itertools
from typing import ClassVar

import mujoco
import numpy as np

from capsviz.envs.base import Progress
from capsviz.envs.endings import EndCode, EndReason, at, point
from capsviz.envs.tabletop import BLOCK_HALF, BLOCKS, Move, PickPlaceExpert, TabletopEnv, sample_block_xy

TOLERANCE = 0.01  # m, largest horizontal offset of the top block's centre from the bottom block's
RELEASE_GAP = 0.003  # m dropped at release
SPAWN_LOW, SPAWN_HIGH = (-0.2, -0.15), (0.2, 0.12)
TIPPED_COS = float(np.cos(np.radians(20.0)))  # a block whose up axis leans more than 20 degrees has tipped over
PUSHED_M = 0.02  # m the bottom block may be pushed from where it started before the tower counts as knocked

# instruction -> (top block index, bottom block index)
_SPECS: dict[str, tuple[int, int]] = {f"stack the {BLOCKS[top]} block on the {BLOCKS[bottom]} block": (top, bottom) for top, bottom in itertools.permutations(range(len(BLOCKS)), 2)}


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

    def _success_text(self) -> str:
        top, bottom = self.spec
        return f"the {BLOCKS[top]} block rests centred on the {BLOCKS[bottom]} block"

    def _on_bottom(self) -> bool:
        """The top block rests on the bottom one (anywhere on its face), released."""
        top, bottom = self.spec
        offset = self.blocks()[top] - self.blocks()[bottom]
        return self.held() != top and abs(offset[2] - 2 * BLOCK_HALF) < 0.008 and float(np.abs(offset[:2]).max()) < 2 * BLOCK_HALF

    def _reset_tracking(self) -> None:
        super()._reset_tracking()
        self.toppled: EndReason | None = None
        """The first time the tower fell or its bottom block tipped or was pushed away, when it did."""
        self._stood = False

    def _track(self) -> None:
        super()._track()
        if self.toppled is not None:
            return
        step, (top, bottom), blocks = self.steps - 1, self.spec, self.blocks()
        up = self.data.xmat[self.physics.model.jnt_bodyid[self._bottom_joint]].reshape(3, 3)[2, 2]
        pushed = float(np.linalg.norm(blocks[bottom][:2] - self.start_blocks[bottom][:2]))
        name, where = BLOCKS[bottom], point(blocks[bottom])
        carried = any(h.kind == "grasp" and h.block == bottom for h in self.handled)  # moved on purpose: a wrong block
        if carried:
            return
        if up < TIPPED_COS:
            text = f"the {name} block (the bottom) tipped over at step {step} {at(where)}"
        elif pushed > PUSHED_M and self.held() != bottom:
            text = f"the {name} block (the bottom) was pushed {pushed * 100:.1f} cm from where it stood, by step {step} {at(where)}"
        elif self._stood and not self._on_bottom() and self.held() != top:
            name, where = BLOCKS[top], point(blocks[top])
            text = f"the {name} block fell off the {BLOCKS[bottom]} block at step {step} {at(where)}"
        else:
            self._stood = self._stood or self._on_bottom()
            return
        self.toppled = EndReason(EndCode.TOPPLED, text, step, where, name, ended_episode=False)

    @property
    def _bottom_joint(self) -> int:
        return int(mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, BLOCKS[self.spec[1]]))

    def _timeout_reason(self, step: int) -> EndReason:
        # The tower's fall first (it undoes everything), then what kept the top block from resting centred.
        top, bottom = self.spec
        cause = self._top_block_cause(step)
        if self.toppled is not None and (cause.code == EndCode.TIMEOUT or self.toppled.step <= cause.step):
            return self.toppled
        return cause

    def _top_block_cause(self, step: int) -> EndReason:
        top, bottom = self.spec
        release = self.last("release", top)
        if release is not None and self.held() != top and self._on_bottom():
            offset = float(np.linalg.norm((self.blocks()[top] - self.blocks()[bottom])[:2]))
            if offset >= TOLERANCE:
                return EndReason(EndCode.MISALIGNED, f"the {BLOCKS[top]} block was put down on the {BLOCKS[bottom]} block at "
                                 f"step {release.step} {at(release.position)}, {offset * 100:.1f} cm off centre (at most "
                                 f"{TOLERANCE * 100:.0f} cm)", release.step, release.position, BLOCKS[top], ended_episode=False)  # fmt: skip
            return self.timeout(step, f"the {BLOCKS[top]} block sits on the {BLOCKS[bottom]} block but had not settled")
        return self._unfinished(top, f"on the {BLOCKS[bottom]} block", step, {top})

    def expert(self, noise: float = 0.0) -> PickPlaceExpert:
        return PickPlaceExpert(self, noise=noise)
