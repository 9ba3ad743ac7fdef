"""Shared parts of the tabletop tasks (``sequential``, ``stack``, ``sort``): the mocap gripper's physics, the
state layout, and a pick-and-place expert.

The gripper is a mocap body; an action ``[dx, dy, dz, grip]`` in [-1, 1] moves it by up to
``MAX_STEP`` m per axis per control step (interpolated over the substeps so a held block follows
smoothly). Grasping is magnetic: when ``grip`` goes from open (<= 0) to closed (> 0) with a block's
centre within ``CAPTURE_RADIUS`` of the end effector, that block's weld switches on; opening switches
every weld off. The previous grip command lives in ``data.ctrl`` (the visual fingers' target), so the
whole map is a pure function of (model, data, action).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import mujoco
import numpy as np

from capsviz.envs.base import CapsEnv, Expert, Obs, SceneCheck
from capsviz.envs.endings import EndCode, EndReason, at, point

BLOCKS: tuple[str, ...] = ("red", "green", "blue")
BLOCK_HALF = 0.02  # m, half edge of every block
MAX_STEP = 0.03  # m per axis per control step at |action| = 1
CAPTURE_RADIUS = 0.025  # m from the end effector to a block centre for the magnet to catch it
FINGER_TRAVEL = 0.007  # m, finger ctrl when closed
WORKSPACE_LOW = np.array([-0.35, -0.25, BLOCK_HALF])
WORKSPACE_HIGH = np.array([0.35, 0.25, 0.25])
HOME = np.array([0.0, -0.05, 0.15])
HOME_JITTER = 0.01  # m, uniform per axis
CARRY_HEIGHT = 0.12  # m, expert's travel height for the end effector


@dataclass(frozen=True, eq=False)
class GripperPhysics:
    """Mocap gripper with magnetic weld grasping (see module docstring)."""

    model: mujoco.MjModel
    n_substeps: int = 10
    ee_site: int = field(init=False)
    mocap: int = field(init=False)
    fingers: np.ndarray = field(init=False)
    """``[2]`` actuator ids of the visual fingers."""
    welds: np.ndarray = field(init=False)
    """``[n_blocks]`` equality ids, ``welds[i]`` holds ``BLOCKS[i]``."""
    block_qpos: np.ndarray = field(init=False)
    """``[n_blocks]`` qpos address of each block's free joint."""
    block_dof: np.ndarray = field(init=False)
    """``[n_blocks]`` qvel address of each block's free joint."""
    block_xyz: np.ndarray = field(init=False)
    """``[n_blocks, 3]`` qpos index of each block's centre (x, y, z): one gather reads every block."""

    def __post_init__(self) -> None:
        m = self.model
        obj = mujoco.mjtObj
        gripper = mujoco.mj_name2id(m, obj.mjOBJ_BODY, "gripper")
        sets = {
            "ee_site": mujoco.mj_name2id(m, obj.mjOBJ_SITE, "ee"),
            "mocap": int(m.body_mocapid[gripper]) if gripper >= 0 else -1,
            "fingers": np.array([mujoco.mj_name2id(m, obj.mjOBJ_ACTUATOR, f"finger_{s}") for s in ("left", "right")]),
            "welds": np.array([mujoco.mj_name2id(m, obj.mjOBJ_EQUALITY, f"grasp_{b}") for b in BLOCKS]),
            "block_qpos": np.array([m.jnt_qposadr[mujoco.mj_name2id(m, obj.mjOBJ_JOINT, b)] for b in BLOCKS]),
            "block_dof": np.array([m.jnt_dofadr[mujoco.mj_name2id(m, obj.mjOBJ_JOINT, b)] for b in BLOCKS]),
        }
        sets["block_xyz"] = sets["block_qpos"][:, None] + np.arange(3)
        for name, value in sets.items():
            object.__setattr__(self, name, value)
        if gripper < 0 or sets["mocap"] < 0 or (sets["welds"] < 0).any() or (sets["block_qpos"] < 0).any():
            raise ValueError("tabletop scene needs a mocap body 'gripper', site 'ee', blocks and grasp_* welds")

    def step(self, data: mujoco.MjData, action: np.ndarray) -> None:
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        start = data.mocap_pos[self.mocap].copy()
        target = np.clip(start + action[:3] * MAX_STEP, WORKSPACE_LOW, WORKSPACE_HIGH)
        close = bool(action[3] > 0.0)
        was_closed = bool(data.ctrl[self.fingers[0]] > 0.5 * FINGER_TRAVEL)
        if not close:
            data.eq_active[self.welds] = 0
        elif not was_closed:
            blocks = block_positions(self, data)
            distances = np.linalg.norm(blocks - start, axis=1)
            nearest = int(np.argmin(distances))
            if distances[nearest] < CAPTURE_RADIUS:
                data.eq_active[self.welds[nearest]] = 1
        data.ctrl[self.fingers] = FINGER_TRAVEL if close else 0.0
        fractions = np.arange(1, self.n_substeps + 1) / self.n_substeps
        mocap = data.mocap_pos[self.mocap]  # a view: assigning into it moves the body
        for position in start + (target - start) * fractions[:, None]:  # [n_substeps, 3], the same floats substep by substep
            mocap[:] = position
            mujoco.mj_step(self.model, data)
        mujoco.mj_kinematics(self.model, data)


def block_positions(physics: GripperPhysics, data: mujoco.MjData) -> np.ndarray:
    """``[n_blocks, 3]`` block centres (m), in ``BLOCKS`` order, from the free joints' qpos."""
    return data.qpos[physics.block_xyz]


def held_block(physics: GripperPhysics, data: mujoco.MjData) -> int | None:
    """Index in ``BLOCKS`` of the block whose weld is on, if any."""
    active = data.eq_active
    return next((i for i, weld in enumerate(physics.welds) if active[weld]), None)


def sample_block_xy(rng: np.random.Generator, low: tuple[float, float], high: tuple[float, float], count: int, spacing: float) -> np.ndarray:
    """``[count, 2]`` positions (m) uniform in the box ``low..high``, pairwise at least ``spacing`` apart."""
    while True:
        xy = rng.uniform(low, high, (count, 2))
        gaps = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(count)
        if gaps.min() >= spacing:
            return xy


@dataclass(frozen=True)
class Handling:
    """Something the gripper did to a block, noted at the step it happened (``TabletopEnv.handled``)."""

    kind: Literal["grasp", "release", "miss"]
    """A weld switched on (grasp) or off (release), or the gripper closed with no block in reach (miss)."""
    block: int
    """Index in ``BLOCKS`` (-1 for a miss)."""
    step: int
    """Control step (0-based) of the action that did it."""
    position: tuple[float, float, float]
    """The block's centre after the step (the end effector's for a miss), m."""


@dataclass(frozen=True)
class Move:
    """One pick-and-place of a block."""

    block: int
    """Index in ``BLOCKS``."""
    place: np.ndarray
    """``[3]`` position (m) of the block's centre at release."""


class TabletopEnv(CapsEnv):
    """Base for mocap-gripper tasks. State ``[ee xyz, grip, red xyz, green xyz, blue xyz]`` (m; grip 0/1).

    The state holds only what a camera could see: no stage counter and nothing from the instruction.
    """

    action_dim: ClassVar[int] = 4
    state_dim: ClassVar[int] = 4 + 3 * len(BLOCKS)
    STATE_NAMES: ClassVar[tuple[str, ...]] = (
        "ee_x", "ee_y", "ee_z", "grip", *(f"{b}_{axis}" for b in BLOCKS for axis in "xyz")
    )  # fmt: skip
    ACTION_NAMES: ClassVar[tuple[str, ...]] = ("dx", "dy", "dz", "grip")
    has_gripper: ClassVar[bool] = True
    physics: GripperPhysics

    def _check_scene_parts(self, check: SceneCheck) -> None:
        # GripperPhysics moves the mocap "gripper", drives the finger actuators, switches the grasp_* welds and
        # reads each block's pose from its free joint (7 qpos: xyz and quaternion).
        m = check.model
        if (gripper := check.find("body", "gripper")) >= 0:
            check.require(m.body_mocapid[gripper] >= 0, "body 'gripper' must be a mocap body (mocap=\"true\")")
        check.find("site", "ee")
        for side in ("left", "right"):
            check.find("actuator", f"finger_{side}")
        for block in BLOCKS:
            if (weld := check.find("equality", f"grasp_{block}")) >= 0:
                check.require(m.eq_type[weld] == mujoco.mjtEq.mjEQ_WELD, f"equality 'grasp_{block}' must be a weld")
        for block in BLOCKS:
            if (joint := check.find("joint", block)) >= 0:
                check.require(m.jnt_type[joint] == mujoco.mjtJoint.mjJNT_FREE, f"joint {block!r} must be a free joint")

    def _make_physics(self, model: mujoco.MjModel) -> GripperPhysics:
        return GripperPhysics(model)

    def _place_gripper(self, rng: np.random.Generator) -> None:
        self.data.mocap_pos[self.physics.mocap] = HOME + rng.uniform(-HOME_JITTER, HOME_JITTER, 3)

    def _place_block(self, index: int, xyz: np.ndarray) -> None:
        adr = self.physics.block_qpos[index]
        self.data.qpos[adr : adr + 3] = xyz
        self.data.qpos[adr + 3 : adr + 7] = (1.0, 0.0, 0.0, 0.0)

    def blocks(self) -> np.ndarray:
        """``[n_blocks, 3]`` block centres (m) in the live data."""
        return block_positions(self.physics, self.data)

    def block_speeds(self) -> np.ndarray:
        """``[n_blocks]`` linear speed (m/s) of each block."""
        return np.array([np.linalg.norm(self.data.qvel[a : a + 3]) for a in self.physics.block_dof])

    def held(self) -> int | None:
        """Index in ``BLOCKS`` of the block held by the gripper, if any."""
        return held_block(self.physics, self.data)

    def ee(self) -> np.ndarray:
        """``[3]`` end-effector position (m): the mocap body, whose origin is the "ee" site."""
        return self.data.mocap_pos[self.physics.mocap].copy()

    def state(self) -> np.ndarray:
        grip = float(self.data.ctrl[self.physics.fingers[0]] > 0.5 * FINGER_TRAVEL)
        return np.concatenate([self.ee(), [grip], self.blocks().reshape(-1)]).astype(np.float32)

    @abc.abstractmethod
    def plan(self, blocks: np.ndarray) -> list[Move]:
        """The moves that fulfil the instruction, for block centres ``blocks`` ``[n_blocks, 3]`` (m)."""

    def move_done(self, index: int, move: Move, blocks: np.ndarray, held: int | None) -> bool:
        """Whether move ``index`` of ``plan(blocks)`` is done (for ``ReactivePickPlaceExpert``): by default,
        its block rests, released, within 1 cm of the place position."""
        rest = move.place - np.array([0.0, 0.0, 0.005])
        return held != move.block and bool(np.max(np.abs(blocks[move.block] - rest)) < 0.01)

    def _extra_info(self) -> dict[str, Any]:
        held = self.held()
        return {"held": None if held is None else BLOCKS[held]}

    # ---- what happened to the blocks (for the end reason) -----------------------------------------

    def _gripper_closed(self) -> bool:
        return bool(self.data.ctrl[self.physics.fingers[0]] > 0.5 * FINGER_TRAVEL)

    def _reset_tracking(self) -> None:
        self.handled: list[Handling] = []
        """Grasps, releases and missed grasps of the episode, in order."""
        self.start_blocks: np.ndarray = self.blocks().copy()
        """``[n_blocks, 3]`` block centres (m) at the start of the episode."""
        self._held_before, self._closed_before = self.held(), self._gripper_closed()

    def _track(self) -> None:
        step, held, closed = self.steps - 1, self.held(), self._gripper_closed()
        if held != self._held_before:
            blocks = self.blocks()
            changes: tuple[tuple[Literal["release", "grasp"], int | None], ...] = (("release", self._held_before), ("grasp", held))
            for kind, block in changes:
                if block is not None:
                    self.handled.append(Handling(kind, block, step, point(blocks[block])))
        if closed and not self._closed_before and held is None:
            self.handled.append(Handling("miss", -1, step, point(self.ee())))
        self._held_before, self._closed_before = held, closed

    def last(self, kind: str, block: int | None = None) -> Handling | None:
        """The latest ``kind`` handling (of ``block``, when given), if any."""
        return next((h for h in reversed(self.handled) if h.kind == kind and (block is None or h.block == block)), None)

    def _unfinished(self, block: int, goal: str, step: int, allowed: set[int]) -> EndReason:
        """Why the step limit came before ``block`` reached ``goal`` (words, e.g. ``"in the left bin"``): a
        release elsewhere, a block outside ``allowed`` picked instead, a missed grasp, or plain slowness."""
        name, now = BLOCKS[block], self.blocks()[block]
        if self.held() == block:
            return self.timeout(step, f"still holding the {name} block")
        if (release := self.last("release", block)) is not None:
            resting = f"on another block {at(now)}" if now[2] > 3 * BLOCK_HALF else at(now)
            return EndReason(EndCode.BLOCK_DROPPED, f"the {name} block was let go at step {release.step} {at(release.position)} "
                             f"and came to rest {resting}, not {goal}", release.step, release.position, name, ended_episode=False)  # fmt: skip
        wrong = next((h for h in self.handled if h.kind == "grasp" and h.block not in allowed), None)
        if wrong is not None:
            other = BLOCKS[wrong.block]
            return EndReason(EndCode.WRONG_BLOCK, f"the {other} block was picked up at step {wrong.step} {at(wrong.position)}, "
                             f"and the {name} block never", wrong.step, wrong.position, other, ended_episode=False)  # fmt: skip
        if (miss := self.last("miss")) is not None:
            return EndReason(EndCode.MISSED_GRASP, f"the gripper closed on nothing at step {miss.step} {at(miss.position)}; "
                             f"the {name} block {at(now)} was never picked up", miss.step, miss.position, name, ended_episode=False)  # fmt: skip
        return self.timeout(step, f"the {name} block was never picked up")


class PickPlaceExpert(Expert):
    """Waypoint-following pick-and-place of ``env.plan(...)``'s moves, closed-loop on the observed state.

    Each move: above the block, down to its centre, close, lift, over the place position, down,
    open, up. A move's place position is fixed when the move starts (so a block already placed shapes
    the next target). Gaussian ``noise`` (std, action units) perturbs the xyz part only.
    """

    TOLERANCE = 0.003  # m to count a precise waypoint as reached
    HOLD_STEPS = 2  # control steps spent closing or opening in place

    def __init__(self, env: TabletopEnv, noise: float = 0.0) -> None:
        self.env = env
        self.noise = noise
        self.rng = np.random.default_rng()
        self._legs: list[tuple[str, np.ndarray | None, float]] = []  # (kind, waypoint, tolerance)
        self._move_index = 0  # next move of env.plan(...) to turn into legs
        self._hold = 0  # control steps spent in the current close/open leg

    def reset(self, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(seed)
        self._legs = []
        self._move_index = 0
        self._hold = 0

    def _plan_move(self, state: np.ndarray) -> None:
        blocks = state[4:].reshape(-1, 3).astype(np.float64)
        moves = self.env.plan(blocks)
        if self._move_index >= len(moves):
            self._legs = [("go", np.array([*state[:2], CARRY_HEIGHT]), 0.0)]
            return
        move = moves[self._move_index]
        pick = blocks[move.block]
        place = move.place
        self._legs = [
            ("go", np.array([*pick[:2], CARRY_HEIGHT]), self.TOLERANCE),
            ("go", pick.copy(), self.TOLERANCE),
            ("close", None, 0.0),
            ("go", np.array([*pick[:2], CARRY_HEIGHT]), 0.01),
            ("go", np.array([*place[:2], CARRY_HEIGHT]), self.TOLERANCE),
            ("go", place.copy(), self.TOLERANCE),
            ("open", None, 0.0),
            ("go", np.array([*place[:2], CARRY_HEIGHT]), 0.01),
        ]
        self._move_index += 1

    def act(self, obs: Obs) -> np.ndarray:
        state = obs["state"]
        ee = state[:3].astype(np.float64)
        if not self._legs:
            self._plan_move(state)
        kind, waypoint, tolerance = self._legs[0]
        if kind == "go" and waypoint is not None and np.max(np.abs(waypoint - ee)) < tolerance:
            self._legs.pop(0)
            if not self._legs:
                self._plan_move(state)
            kind, waypoint, tolerance = self._legs[0]
        grip = 1.0 if state[3] > 0.5 else -1.0
        move: np.ndarray = np.zeros(3)
        if kind == "go" and waypoint is not None:
            move = np.clip((waypoint - ee) / MAX_STEP, -1.0, 1.0)
        else:
            grip = 1.0 if kind == "close" else -1.0
            self._hold += 1
            if self._hold >= self.HOLD_STEPS:
                self._hold = 0
                self._legs.pop(0)
        if self.noise > 0:
            move = move + self.rng.normal(0.0, self.noise, 3)
        return np.clip(np.array([*move, grip]), -1.0, 1.0).astype(np.float32)


class ReactivePickPlaceExpert(Expert):
    """A memoryless pick-and-place expert: its clean action is a function of the current scene only, so it
    can label any state (its own after a perturbation, or a policy's), which ``PickPlaceExpert`` with its
    leg list cannot.

    The current move is the first of ``env.plan(...)`` that ``env.move_done`` does not count as done. For
    that move: holding another block, open; not over the target (pick, or place when carrying the move's
    block), rise straight up to ``CARRY_HEIGHT`` and then travel there; over it (within ``TOLERANCE``, or
    ``ALIGN`` once descending), descend onto it and close (pick) or open (place) once within ``TOLERANCE``.
    It uses the simulator's weld state to know what it holds (it is an oracle, not a policy).

    ``noise``: Gaussian std (action units) on the executed xyz. ``perturb``: per-step probability of a burst
    of ``PERTURB_STEPS`` steps of one random xyz action (uniform in [-1, 1]^3, the grip unchanged), the
    DART-style way to visit states off the expert's path. ``label`` holds the clean action of the last
    ``act`` (what a demonstration records) and ``deviated`` whether the executed action was a burst step.
    """

    TOLERANCE = 0.003  # m to count a precise waypoint as reached
    LIFT_TOLERANCE = 0.01  # m below CARRY_HEIGHT that counts as up
    ALIGN = 0.015  # m of horizontal error tolerated while descending (the descent corrects it)
    PERTURB_STEPS = (2, 6)  # burst length, uniform in [low, high)

    def __init__(self, env: TabletopEnv, noise: float = 0.0, perturb: float = 0.0) -> None:
        self.env = env
        self.noise = noise
        self.perturb = perturb
        self.rng = np.random.default_rng()
        self.label = np.zeros(4, dtype=np.float32)
        self.deviated = False
        self._burst = 0
        self._burst_move: np.ndarray = np.zeros(3)

    def reset(self, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(seed)
        self._burst = 0
        self.deviated = False

    def clean_action(self, state: np.ndarray) -> np.ndarray:
        """``[4]`` float32 action for ``state`` (the live env supplies what is held)."""
        ee = state[:3].astype(np.float64)
        blocks = state[4:].reshape(-1, 3).astype(np.float64)
        held = self.env.held()
        moves = self.env.plan(blocks)
        current = next((m for i, m in enumerate(moves) if not self.env.move_done(i, m, blocks, held)), None)
        if current is None:
            return self._toward(ee, np.array([*ee[:2], CARRY_HEIGHT]), -1.0)
        if held is not None and held != current.block:
            return np.array([0.0, 0.0, 0.0, -1.0], dtype=np.float32)
        carrying = held == current.block
        target = current.place if carrying else blocks[current.block]
        grip = 1.0 if carrying else -1.0
        offset_xy = float(np.max(np.abs(target[:2] - ee[:2])))
        descending = ee[2] < CARRY_HEIGHT - 0.005
        if offset_xy <= self.TOLERANCE or (descending and offset_xy < self.ALIGN):
            if float(np.max(np.abs(target - ee))) < self.TOLERANCE:
                return np.array([0.0, 0.0, 0.0, -1.0 if carrying else 1.0], dtype=np.float32)
            return self._toward(ee, target, grip)
        if ee[2] < CARRY_HEIGHT - self.LIFT_TOLERANCE:
            return self._toward(ee, np.array([*ee[:2], CARRY_HEIGHT]), grip)
        return self._toward(ee, np.array([*target[:2], CARRY_HEIGHT]), grip)

    @staticmethod
    def _toward(ee: np.ndarray, waypoint: np.ndarray, grip: float) -> np.ndarray:
        return np.array([*np.clip((waypoint - ee) / MAX_STEP, -1.0, 1.0), grip], dtype=np.float32)

    def act(self, obs: Obs) -> np.ndarray:
        state = obs["state"]
        self.label = self.clean_action(state)
        if self._burst == 0 and self.perturb > 0 and self.rng.random() < self.perturb:
            self._burst = int(self.rng.integers(*self.PERTURB_STEPS))
            self._burst_move = self.rng.uniform(-1.0, 1.0, 3)
        self.deviated = self._burst > 0
        if self.deviated:
            self._burst -= 1
            grip = 1.0 if state[3] > 0.5 else -1.0
            return np.array([*self._burst_move, grip], dtype=np.float32)
        move: np.ndarray = self.label[:3].astype(np.float64)
        if self.noise > 0:
            move = move + self.rng.normal(0.0, self.noise, 3)
        return np.clip(np.array([*move, self.label[3]]), -1.0, 1.0).astype(np.float32)
