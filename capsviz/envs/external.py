"""A MuJoCo environment capsviz did not write, run by capsviz's control loop like a bundled task.

``ExternalEnv`` wraps a gymnasium environment (``capsviz.factories.load_env``: a registered id or
``module:factory``) whose ``unwrapped`` holds MuJoCo ``model`` and ``data``. It gives the loop what a
``CapsEnv`` gives: observations as ``{"state": [S] float32}`` (the env's observation, flattened), actions in
[-1, 1] (scaled to the env's action bounds), the scene as a file, the bodies' poses, an end reason; and,
for gymnasium's own ``MujocoEnv`` subclasses, a ``Physics`` for ghost-path roll-outs (``GymPhysics``).

Task signals the env does not have are absent, not invented: ``task_signals`` reads ``success``
(or ``is_success``), ``progress``, ``subgoal``, ``subgoal_index`` and ``subgoal_distance`` from ``info`` when
they are there; the recording leaves the rest out and the views say so.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from capsviz.envs.endings import EndCode, EndReason
from capsviz.factories import FactoryError, load_env, mujoco_of
from capsviz.sim import save_compiled

DEFAULT_MAX_STEPS = 1000
"""Step limit of an env that sets none (no gymnasium ``TimeLimit``): an episode must end."""
SIGNAL_KEYS = ("success", "progress", "subgoal", "subgoal_index", "subgoal_distance")
"""The ``info`` keys read as task signals (``is_success`` counts as ``success``: gymnasium-robotics' name)."""


def scene_cache_dir() -> Path:
    """Where compiled scenes of external envs are kept (``CAPSVIZ_SCENE_CACHE``, else the user's cache)."""
    base = os.environ.get("CAPSVIZ_SCENE_CACHE") or os.path.join(os.environ.get("XDG_CACHE_HOME") or "~/.cache", "capsviz", "scenes")
    return Path(base).expanduser()


def task_signals(info: dict[str, Any] | None) -> dict[str, Any]:
    """The task signals present in ``info`` (see ``SIGNAL_KEYS``), as plain Python values; absent ones are left out."""
    info = info or {}
    out: dict[str, Any] = {}
    success = info.get("success", info.get("is_success"))
    if success is not None:
        out["success"] = bool(success)
    if info.get("progress") is not None:
        out["progress"] = float(info["progress"])
    if info.get("subgoal") is not None:
        out["subgoal"] = str(info["subgoal"])
    if info.get("subgoal_index") is not None:
        out["subgoal_index"] = int(info["subgoal_index"])
    if info.get("subgoal_distance") is not None:
        out["subgoal_distance"] = float(info["subgoal_distance"])
    return out


def end_reason(step: int, *, success: bool | None, terminated: bool, max_steps: int | None = None) -> EndReason:
    """Why an external env's episode ended after step ``step`` (its last step's signals)."""
    if success:
        return EndReason(EndCode.SUCCESS, f"the environment reported success at step {step}", step)
    if terminated:
        said = "" if success is None else " without success"
        return EndReason(EndCode.TERMINATED, f"the environment terminated the episode{said} at step {step}", step)
    limit = f" ({max_steps} steps)" if max_steps else ""
    return EndReason(EndCode.TIMEOUT, f"the step limit{limit} ended the episode at step {step}", step)


def deepest_body(model: mujoco.MjModel) -> int:
    """The body furthest down the kinematic tree (most ancestors; the lowest id on a tie), not a mocap body:
    the tip of the longest chain, which stands in for an end effector when the user names none."""
    best, best_depth = 0, -1
    for body in range(1, model.nbody):
        depth, parent = 0, body
        while parent != 0:
            parent, depth = int(model.body_parentid[parent]), depth + 1
        if depth > best_depth and int(model.body_mocapid[body]) < 0:
            best, best_depth = body, depth
    return best


def end_effector(model: mujoco.MjModel, name: str | None) -> tuple[int, int]:
    """``(site id, body id)`` of the end effector named ``name`` (a site or a body; -1 for the other), or the
    ``deepest_body`` when ``name`` is None.

    Raises:
        FactoryError: ``model`` has no site or body called ``name``.
    """
    if name is None:
        return -1, deepest_body(model)
    site = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name))
    if site >= 0:
        return site, -1
    body = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name))
    if body >= 0:
        return -1, body
    raise FactoryError(f"end effector {name!r}: the model has no site or body of that name")


@dataclass
class GymPhysics:
    """The action -> physics map of gymnasium's ``MujocoEnv`` (``do_simulation``): ``ctrl = action``, then
    ``frame_skip`` ``mj_step``s and ``mj_rnePostConstraint``. Positions are left as gymnasium leaves them (it
    runs no ``mj_forward`` after stepping), so a roll-out reads what the live env would.

    Args:
        low, high: ``[D]`` action bounds: actions in [-1, 1] are scaled to them first; None: applied as given.
    """

    model: mujoco.MjModel
    n_substeps: int
    ee_site: int = -1
    ee_body: int = -1
    low: np.ndarray | None = None
    high: np.ndarray | None = None
    _ctrl: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._ctrl = np.zeros(self.model.nu)

    def ctrl(self, action: np.ndarray) -> np.ndarray:
        """``[nu]`` float64 controls of ``[D]`` action ``action``."""
        a = np.asarray(action, np.float64).reshape(-1)
        if self.low is not None and self.high is not None:
            a = self.low + (np.clip(a, -1.0, 1.0) + 1.0) * 0.5 * (self.high - self.low)
        return a

    def step(self, data: mujoco.MjData, action: np.ndarray) -> None:
        data.ctrl[:] = self.ctrl(action)
        mujoco.mj_step(self.model, data, nstep=self.n_substeps)
        mujoco.mj_rnePostConstraint(self.model, data)


def gym_physics(env: Any, *, ee: str | None = None, unit_actions: bool = False) -> GymPhysics | None:
    """A ``GymPhysics`` for ``env`` when its ``unwrapped`` is a gymnasium ``MujocoEnv`` (whose stepping is
    known), else None (no roll-outs: no ghost paths). ``unit_actions``: actions come in [-1, 1]."""
    from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

    unwrapped = getattr(env, "unwrapped", env)
    if not isinstance(unwrapped, MujocoEnv):
        return None
    site, body = end_effector(unwrapped.model, ee)
    low, high = action_bounds(env) if unit_actions else (None, None)
    return GymPhysics(unwrapped.model, int(unwrapped.frame_skip), ee_site=site, ee_body=body, low=low, high=high)


def action_bounds(env: Any) -> tuple[np.ndarray | None, np.ndarray | None]:
    """``[D]`` finite bounds of ``env.action_space`` (a Box), or (None, None) when it has none."""
    space = env.action_space
    low, high = getattr(space, "low", None), getattr(space, "high", None)
    if low is None or high is None or not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        return None, None
    return np.asarray(low, np.float64).reshape(-1), np.asarray(high, np.float64).reshape(-1)


def flat_observation(env: Any, obs: Any) -> np.ndarray:
    """``[S]`` float32: the observation flattened (a dict observation by its space, gymnasium's order)."""
    if isinstance(obs, dict):
        import gymnasium

        return np.asarray(gymnasium.spaces.flatten(env.observation_space, obs), np.float32)
    return np.asarray(obs, np.float32).reshape(-1)


class ExternalEnv:
    """A gymnasium MuJoCo env behind the interface capsviz's control loop drives (see the module docstring).

    Args:
        spec: what ``capsviz.factories.load_env`` loads: a registered gymnasium id or ``module:factory``; also
            the episodes' task name.
        env: an environment already made (``spec`` then only names it).
        ee: site or body whose position is the end effector (ghost paths, the trail); None: ``deepest_body``.
        scene: ignored unless it is this env's own scene file (the loop passes the recorded one back).

    Raises:
        FactoryError: the env cannot be made or has no MuJoCo model/data, or cameras were asked for.
    """

    def __init__(self, spec: str, *, env: Any = None, ee: str | None = None, render_camera: bool = False,
                 scene: str | Path | None = None, **_: Any) -> None:  # fmt: skip
        if render_camera:
            raise FactoryError(f"--env {spec}: --cameras records the bundled tasks' top camera; it is not available for --env")
        self.task = spec
        self.env = env if env is not None else load_env(spec)
        self.model, self.data = mujoco_of(self.env, f"--env {spec}")
        self.physics: GymPhysics | None = gym_physics(self.env, ee=ee, unit_actions=True)
        self._site, self._body = (self.physics.ee_site, self.physics.ee_body) if self.physics else end_effector(self.model, ee)
        self._low, self._high = action_bounds(self.env)
        self.scene_file: Path = save_compiled(self.model, scene_cache_dir())
        """The compiled model (``.mjb``), which the sinks and viewers load like an MJCF file."""
        unwrapped = self.env.unwrapped
        frame_skip = int(getattr(unwrapped, "frame_skip", 1) or 1)
        self.control_dt: float = float(getattr(unwrapped, "dt", self.model.opt.timestep * frame_skip))
        self.instruction: str = str(getattr(unwrapped, "instruction", "") or "")
        spec_steps = getattr(getattr(self.env, "spec", None), "max_episode_steps", None)
        self.max_steps: int = int(spec_steps or DEFAULT_MAX_STEPS)
        self.action_dim: int = int(np.prod(self.env.action_space.shape))
        self.steps = 0
        self.ending: EndReason | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self.steps, self.ending = 0, None
        return {"state": flat_observation(self.env, obs)}, dict(info)

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """One env step of ``[D]`` action in [-1, 1] (scaled to the env's bounds); ``info`` keeps the env's
        keys, and gets ``end_reason`` on the last step."""
        a = np.asarray(action, np.float64).reshape(-1)
        if self._low is not None and self._high is not None:
            a = self._low + (np.clip(a, -1.0, 1.0) + 1.0) * 0.5 * (self._high - self._low)
        obs, reward, terminated, truncated, info = self.env.step(a.astype(self.env.action_space.dtype, copy=False))
        self.steps += 1
        info = dict(info)
        success = task_signals(info).get("success")
        terminated = bool(terminated) or bool(success)
        truncated = not terminated and (bool(truncated) or self.steps >= self.max_steps)
        if terminated or truncated:
            self.ending = info["end_reason"] = end_reason(self.steps - 1, success=success, terminated=terminated,
                                                          max_steps=self.max_steps)  # fmt: skip
        return {"state": flat_observation(self.env, obs)}, float(reward), terminated, truncated, info

    def ee_position(self) -> np.ndarray:
        """``[3]`` end-effector position in the live data, metres."""
        return (self.data.site_xpos[self._site] if self._site >= 0 else self.data.xpos[self._body]).copy()

    def close(self) -> None:
        self.env.close()
