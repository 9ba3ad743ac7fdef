"""``fork``: a negative pivotal window. One early route choice decides the episode.

A puck starts below a barrier and must reach the goal above it. Two routes:

- **channel** (the expert's majority, 60 %): straight through a 5 cm channel in the barrier (1 cm
  clearance a side) where a sideways gust pushes the puck; its direction (+x or -x) is drawn per
  episode and not observed. Touching any wall fails the episode. The expert commits with the same
  first actions every time, then wanders: a random via point, a random cruise speed and a random
  channel speed; in the channel it counters the gust it knows about (a scripted expert may cheat), so
  its channel actions split by the hidden gust direction: dispersed demonstrations.
- **around** (the minority, 40 %): around the barrier's left end through a wide passage. Longer, but
  the expert drives it the same way every time, so its demonstrations are consistent.

A policy decoding greedily follows the majority's sharp first action into the dispersed, risky
route, where an open-loop chunk of 4 actions drifts about 2.4 cm before the policy sees the gust; a
sampler scoring whole chunks prefers the consistent one. Actions are ``[vx, vy]`` in
[-1, 1], scaled to at most ``MAX_SPEED`` m/s (2 cm per control step).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import mujoco
import numpy as np

from capsviz.envs.base import CapsEnv, Expert, Obs, Progress, SceneCheck
from capsviz.envs.endings import EndCode, EndReason, at, point

MAX_SPEED = 0.4  # m/s at |action| = 1
START = np.array([0.0, -0.2])
START_JITTER = 0.005  # m, uniform per axis: a near-fixed start
GOAL = np.array([0.0, 0.2])
GOAL_RADIUS = 0.02  # m
CHANNEL_X = 0.12  # channel centre line; walls at 0.095 and 0.145
CHANNEL_ZONE = (0.08, 0.16, -0.075, 0.075)  # x0, x1, y0, y1 where the disturbance acts (m)
DISTURBANCE = 1.2  # N sideways gust (servo kv 10 N s/m: 12 cm/s drift, 6 mm per control step, if uncorrected)
SERVO_KV = 10.0  # N s/m, the velocity servos' gain in scenes/fork.xml
BARRIER_TOP = 0.075  # puck centre y above which it has passed the barrier (barrier top + radius)
AROUND_X = -0.31  # centre line of the wide passage
SUBGOALS = ("pass barrier", "reach goal")
EXITS = np.array([[CHANNEL_X, 0.09], [AROUND_X, 0.09]])  # where each route clears the barrier


@dataclass(frozen=True, eq=False)
class PuckPhysics:
    """Velocity-servoed planar puck. The gust depends on position and on the episode's gust direction,
    kept in ``data.userdata[1]`` (so a lookahead on copied data sees it).

    ``data.userdata[0]`` becomes 1 the first substep the puck touches a wall (only puck-wall pairs collide).
    """

    model: mujoco.MjModel
    n_substeps: int = 10
    ee_site: int = field(init=False)
    puck_body: int = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "ee_site", mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "ee"))
        object.__setattr__(self, "puck_body", mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "puck"))

    def step(self, data: mujoco.MjData, action: np.ndarray, *, on_contact: Callable[[mujoco.MjData], None] | None = None) -> None:
        """One control step; ``on_contact(data)`` is called at the substep of the first wall contact, while
        ``data.contact`` holds it (the live env names the wall; a lookahead passes none)."""
        action = np.clip(np.asarray(action, dtype=np.float64)[:2], -1.0, 1.0)
        data.ctrl[:2] = action * MAX_SPEED
        for _ in range(self.n_substeps):
            data.xfrc_applied[self.puck_body, 0] = disturbance(data.qpos[0], data.qpos[1], data.userdata[1])
            mujoco.mj_step(self.model, data)
            if data.ncon:
                if on_contact is not None and data.userdata[0] < 0.5:
                    on_contact(data)
                data.userdata[0] = 1.0
        mujoco.mj_kinematics(self.model, data)


@dataclass(frozen=True)
class WallContact:
    """The first contact of the puck with a wall."""

    geom: str
    """Name of the wall geom (``wall_*`` in ``scenes/fork.xml``)."""
    position: tuple[float, float, float]
    """Contact point (m, world frame)."""


def first_wall_contact(model: mujoco.MjModel, data: mujoco.MjData, puck_geom: int) -> WallContact:
    """The wall contact in ``data.contact`` (only puck-wall pairs collide: the first one's other geom)."""
    contact = data.contact[0]
    other = int(contact.geom2 if contact.geom1 == puck_geom else contact.geom1)
    name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, other) or f"geom {other}"
    return WallContact(name, (float(contact.pos[0]), float(contact.pos[1]), float(contact.pos[2])))


def describe_wall(geom: str, position: tuple[float, float, float]) -> str:
    """The wall in words: the channel's sides are parts of the barrier's blocks facing the channel."""
    x, y = position[0], position[1]
    x0, x1, y0, y1 = CHANNEL_ZONE
    if geom.startswith("wall_barrier_") and x0 <= x <= x1 and y0 <= y <= y1 and abs(x - CHANNEL_X) > 0.02:
        part = " at its entrance" if y < -0.055 else (" at its exit" if y > 0.055 else "")
        return f"the channel's {'left' if x < CHANNEL_X else 'right'} wall{part}"
    names = {"wall_barrier_left": "the barrier's left block", "wall_barrier_right": "the barrier's right block",
             "wall_left": "the arena's left wall", "wall_right": "the arena's right wall",
             "wall_back": "the arena's back wall", "wall_front": "the arena's front wall"}  # fmt: skip
    return names.get(geom, f"the wall {geom!r}")


def disturbance(x: float, y: float, direction: float) -> float:
    """Sideways force (N, along x) on the puck at ``(x, y)`` m: the gust, only inside the channel."""
    x0, x1, y0, y1 = CHANNEL_ZONE
    if not (x0 <= x <= x1 and y0 <= y <= y1):
        return 0.0
    return DISTURBANCE * float(np.sign(direction))


class ForkEnv(CapsEnv):
    """Reach the goal past the barrier; touching a wall fails. State ``[x, y, z, vx, vy]`` (m, m/s)."""

    task: ClassVar[str] = "fork"
    scene_name: ClassVar[str] = "fork"
    INSTRUCTIONS: ClassVar[tuple[str, ...]] = ("move the puck to the green goal",)
    STATE_NAMES: ClassVar[tuple[str, ...]] = ("ee_x", "ee_y", "ee_z", "ee_vx", "ee_vy")
    ACTION_NAMES: ClassVar[tuple[str, ...]] = ("vx", "vy")
    max_steps: ClassVar[int] = 80
    action_dim: ClassVar[int] = 2
    state_dim: ClassVar[int] = 5
    has_gripper: ClassVar[bool] = False
    physics: PuckPhysics

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.route: str | None = None
        """Route the puck took: ``"channel"``, ``"around"``, or None while undecided."""
        self.contact: WallContact | None = None
        """The puck's first wall contact in this episode, with ``contact_step`` its control step."""
        self.contact_step = -1
        self._puck_geom = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "puck")

    def _check_scene_parts(self, check: SceneCheck) -> None:
        # PuckPhysics and the state read qpos[:2] / qvel[:2] as the puck's x, y and write ctrl[:2] as its servos.
        m = check.model
        check.find("body", "puck")
        check.find("site", "ee")
        for index, joint in enumerate(("puck_x", "puck_y")):
            if (j := check.find("joint", joint)) >= 0:
                slide = m.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE
                check.require(slide, f"joint {joint!r} must be a slide joint")
                check.require(not slide or (m.jnt_qposadr[j] == index and m.jnt_dofadr[j] == index),
                              f"joint {joint!r} must be joint {index} of the model (it is joint {j})")  # fmt: skip
        for index, actuator in enumerate(("vx", "vy")):
            if (a := check.find("actuator", actuator)) >= 0:
                check.require(a == index, f"actuator {actuator!r} must be actuator {index} of the model (it is {a})")
        check.require(m.nuserdata >= 2, f'it needs <size nuserdata="2"/> for the gust and wall flags (it has {m.nuserdata})')

    def _make_physics(self, model: mujoco.MjModel) -> PuckPhysics:
        return PuckPhysics(model)

    def _reset_scene(self, rng: np.random.Generator) -> None:
        self.data.qpos[:2] = START + rng.uniform(-START_JITTER, START_JITTER, 2)
        self.data.userdata[1] = 1.0 if rng.random() < 0.5 else -1.0  # the episode's gust direction
        self.route = None

    def state(self) -> np.ndarray:
        ee = self.data.site_xpos[self.physics.ee_site]
        return np.concatenate([ee, self.data.qvel[:2]]).astype(np.float32)

    def _position(self) -> np.ndarray:
        return self.data.qpos[:2].copy()

    def touched_wall(self) -> bool:
        return bool(self.data.userdata[0] > 0.5)

    def _physics_step(self, action: np.ndarray) -> None:
        self.physics.step(self.data, action, on_contact=self._on_contact)

    def _on_contact(self, data: mujoco.MjData) -> None:
        self.contact, self.contact_step = first_wall_contact(self.model, data, self._puck_geom), self.steps

    def _reset_tracking(self) -> None:
        self.contact, self.contact_step = None, -1

    def _failure_reason(self, step: int) -> EndReason:
        if self.contact is None:  # the wall flag came with the state (a restored episode): no contact seen
            pos = point(self.data.site_xpos[self.physics.ee_site])
            return EndReason(EndCode.WALL_CONTACT, f"the puck touched a wall by step {step} {at(pos)}", step, pos)
        c = self.contact
        wall = describe_wall(c.geom, c.position)
        return EndReason(EndCode.WALL_CONTACT, f"the puck touched {wall} at step {self.contact_step} {at(c.position)}",
                         self.contact_step, c.position, c.geom)  # fmt: skip

    def _success_text(self) -> str:
        return f"the puck reached the goal by the {self.route or 'unknown'} route"

    def _timeout_reason(self, step: int) -> EndReason:
        pos = self._position()
        return self.timeout(step, f"the puck is {float(np.linalg.norm(pos - GOAL)) * 100:.1f} cm from the goal")

    def is_success(self) -> bool:
        return not self.touched_wall() and float(np.linalg.norm(self._position() - GOAL)) < GOAL_RADIUS

    def is_failure(self) -> bool:
        return self.touched_wall()

    def progress(self) -> Progress:
        pos = self._position()
        if self.route is None and pos[1] > -BARRIER_TOP:
            # The first time the puck reaches the barrier's height, its x says which passage it is in.
            self.route = "channel" if pos[0] > -0.1 else "around"
        if pos[1] < BARRIER_TOP:
            distance = float(np.min(np.linalg.norm(EXITS - pos, axis=1)))
            return Progress.from_distances(0, SUBGOALS, distance, reference=0.5)
        return Progress.from_distances(1, SUBGOALS, float(np.linalg.norm(GOAL - pos)), reference=0.45)

    def _extra_info(self) -> dict[str, Any]:
        return {"route": self.route, "touched_wall": self.touched_wall()}

    def expert(self, noise: float = 0.0) -> ForkExpert:
        return ForkExpert(self, noise=noise)


@dataclass(frozen=True)
class Leg:
    """One leg of the expert's plan."""

    waypoint: np.ndarray
    """``[2]`` target position (m)."""
    speed: float
    """Fraction of full speed, in (0, 1]."""
    tolerance: float
    """Distance (m) at which the leg counts as done (0: never, the last leg)."""
    hold_x: float | None = None
    """Keep this x (m) at full gain while advancing at ``speed`` along y (the channel)."""


class ForkExpert(Expert):
    """Scripted fork expert: takes the channel with probability ``p_channel``, else goes around.

    Closed-loop waypoint following on the observed state; noise is added after the controller, so
    the expert corrects both its own noise and the disturbance.
    """

    COMMIT_STEPS = 2
    # The route is chosen by these first actions. They are noise-free and unsaturated, so each route's
    # first action is one sharp mode whose weight is that route's share of the demonstrations.
    COMMIT_ACTION = {"channel": np.array([0.8, 0.6]), "around": np.array([-0.9, 0.3])}

    def __init__(self, env: ForkEnv, noise: float = 0.0, p_channel: float = 0.6) -> None:
        self.env = env
        self.max_step = MAX_SPEED * env.control_dt  # m per control step at |action| = 1
        self.noise = noise
        self.p_channel = p_channel
        self.rng = np.random.default_rng()
        self.route = "channel"
        """Route of the current episode's plan."""
        self._plan: list[Leg] = []
        self._t = 0

    def reset(self, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(seed)
        self._t = 0
        if self.rng.random() < self.p_channel:
            self.route = "channel"
            cruise = self.rng.uniform(0.6, 1.0)
            through = self.rng.uniform(0.4, 0.7)
            via_in = np.array([self.rng.uniform(0.0, 0.26), self.rng.uniform(-0.17, -0.12)])
            via_out = np.array([self.rng.uniform(0.0, 0.2), self.rng.uniform(0.11, 0.19)])
            self._plan = [
                Leg(via_in, cruise, 0.01),
                Leg(np.array([CHANNEL_X, -0.10]), cruise, 0.003),  # line up before entering
                Leg(np.array([CHANNEL_X, 0.10]), through, 0.01, hold_x=CHANNEL_X),
                Leg(via_out, cruise, 0.01),
                Leg(GOAL, cruise, 0.0),
            ]
        else:
            self.route = "around"
            self._plan = [
                Leg(np.array([AROUND_X, -0.10]), 1.0, 0.01),
                Leg(np.array([AROUND_X, 0.10]), 1.0, 0.01),
                Leg(GOAL, 1.0, 0.0),
            ]

    def act(self, obs: Obs) -> np.ndarray:
        self._t += 1
        if self._t <= self.COMMIT_STEPS:
            return self.COMMIT_ACTION[self.route].astype(np.float32)
        pos = obs["state"][:2].astype(np.float64)
        while len(self._plan) > 1 and np.linalg.norm(self._plan[0].waypoint - pos) < self._plan[0].tolerance:
            self._plan.pop(0)
        leg = self._plan[0]
        if leg.hold_x is not None:
            # counter the gust (privileged: the expert reads its direction) on top of the feedback
            x, y = pos
            gust = disturbance(x, y, self.env.data.userdata[1]) / SERVO_KV / MAX_SPEED
            action = np.array([(leg.hold_x - pos[0]) / self.max_step - gust, leg.speed])
        else:
            action = _steer(pos, leg.waypoint, leg.speed, self.max_step)
        if self.noise > 0:
            action = action + self.rng.normal(0.0, self.noise, 2)
        return np.clip(action, -1.0, 1.0).astype(np.float32)


def _steer(pos: np.ndarray, waypoint: np.ndarray, speed: float, max_step: float) -> np.ndarray:
    """Action from ``pos`` towards ``waypoint`` (m) at most ``speed`` of full speed; arrives in one step when close."""
    command = (waypoint - pos) / max_step
    largest = float(np.max(np.abs(command)))
    return command * (speed / largest) if largest > speed else command
