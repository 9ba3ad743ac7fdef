"""The environment base class shared by every capsviz task, and the scripted-expert protocol.

A task subclasses ``CapsEnv`` and supplies: its scene, its instructions, a ``Physics`` (the pure
action -> physics map that ``capsviz.sim.lookahead`` reuses on scratch data), a scene reset, the state
vector, a progress signal and an expert. ``CapsEnv`` owns the Gymnasium plumbing around them.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Protocol

import gymnasium
import mujoco
import numpy as np

from capsviz.envs.endings import EndCode, EndReason
from capsviz.sim import Physics, SceneError, load_mjcf, scene_path

Obs = dict[str, np.ndarray]

_OBJECT_TYPES: dict[str, mujoco.mjtObj] = {
    "body": mujoco.mjtObj.mjOBJ_BODY,
    "site": mujoco.mjtObj.mjOBJ_SITE,
    "joint": mujoco.mjtObj.mjOBJ_JOINT,
    "actuator": mujoco.mjtObj.mjOBJ_ACTUATOR,
    "equality": mujoco.mjtObj.mjOBJ_EQUALITY,
    "camera": mujoco.mjtObj.mjOBJ_CAMERA,
}


class SceneCheck:
    """What a model lacks to run a task: the named parts it does not have, and the parts it has that do
    not fit (wrong kind, order or size). A task fills one in ``CapsEnv._check_scene_parts``."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self.missing: list[str] = []
        """Named parts absent from the model, e.g. ``"body 'gripper'"``."""
        self.wrong: list[str] = []
        """Parts present but unfit, e.g. ``"joint 'red' must be a free joint"``."""

    def find(self, kind: str, name: str) -> int:
        """Id of the ``kind`` (body, site, joint, actuator, equality, camera) called ``name``; -1 when the
        model has none, which is noted as missing."""
        index = int(mujoco.mj_name2id(self.model, _OBJECT_TYPES[kind], name))
        if index < 0:
            self.missing.append(f"{kind} {name!r}")
        return index

    def require(self, ok: bool, problem: str) -> None:
        """Note ``problem`` (a phrase such as ``"body 'gripper' must be a mocap body"``) unless ``ok``."""
        if not ok:
            self.wrong.append(problem)

    def error(self, scene_file: Path, task: str, bundled: Path) -> SceneError | None:
        """The ``SceneError`` naming ``scene_file``, ``task`` and every problem noted; None when there is none."""
        problems = ([f"it has no {', '.join(self.missing)}"] if self.missing else []) + self.wrong
        if not problems:
            return None
        return SceneError(f"scene {scene_file} cannot run task {task!r}: {'; '.join(problems)} (a task's scene must keep the bundled scene's named parts; see {bundled})")


@dataclass(frozen=True)
class Progress:
    """Where an episode stands, reported in ``info`` after every reset and step."""

    subgoal: str
    """Name of the current subgoal, e.g. ``"grasp red"``."""
    subgoal_index: int
    """Index of the current subgoal in the episode's subgoal list (0-based)."""
    subgoal_distance: float
    """Distance (m) still to cover for the current subgoal."""
    progress: float
    """Fraction of the episode done, in [0, 1]; 1.0 exactly on success."""

    @staticmethod
    def from_distances(index: int, names: tuple[str, ...], distance: float, reference: float) -> Progress:
        """Progress at subgoal ``index`` of ``names``, ``distance`` m from it, ``reference`` m counting as 0 %."""
        within = 1.0 - min(max(distance / reference, 0.0), 1.0)
        return Progress(names[index], index, float(distance), float((index + within) / len(names)))


class Expert(Protocol):
    """A scripted demonstrator for one environment instance."""

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode; call right after ``env.reset`` (any seed: it only drives the expert's choices)."""
        ...

    def act(self, obs: Obs) -> np.ndarray:
        """``[action_dim]`` float32 action in [-1, 1] for the observation ``obs``."""
        ...


class CapsEnv(gymnasium.Env[Obs, np.ndarray], abc.ABC):
    """A short-horizon MuJoCo task with a natural-language instruction.

    Observations are ``{"state": [state_dim] float32}`` plus ``"image": [H, W, 3] uint8`` from the
    ``camera`` when built with ``render_camera=True``. Actions are ``[action_dim]`` float32 in
    [-1, 1]; the environment scales them to a bounded end-effector motion per control step.

    Args:
        render_camera: add ``"image"`` to every observation.
        camera: name of the MJCF camera to render.
        image_size: ``(height, width)`` in pixels of rendered images.
        scene: MJCF file to load instead of the bundled one. It must keep the named parts the task uses
            (bodies, sites, joints, actuators, equalities as in the bundled scene); anything else may change.

    Raises:
        SceneError: the scene file does not load, or lacks a part the task uses (the message names them).
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"]}

    task: ClassVar[str]
    """Registry name of the task."""
    scene_name: ClassVar[str]
    """Stem of the bundled scene file under ``scenes/``."""
    INSTRUCTIONS: ClassVar[tuple[str, ...]]
    """Every instruction the task can produce (a policy tokenizer builds its vocabulary from these)."""
    max_steps: ClassVar[int]
    """Control steps before an episode is truncated."""
    action_dim: ClassVar[int]
    state_dim: ClassVar[int]
    STATE_NAMES: ClassVar[tuple[str, ...]]
    """``[state_dim]`` names of the state vector's entries."""
    ACTION_NAMES: ClassVar[tuple[str, ...]]
    """``[action_dim]`` names of the action vector's entries."""
    has_gripper: ClassVar[bool]
    """Whether the last action dimension is the gripper (> 0 closes)."""

    def __init__(
        self,
        *,
        render_camera: bool = False,
        camera: str = "top",
        image_size: tuple[int, int] = (128, 128),
        scene: str | Path | None = None,
    ) -> None:
        self.scene_file: Path = self.scene_file_for(scene)
        """The MJCF file the model was loaded from, absolute (viewers reload it for meshes)."""
        self.model: mujoco.MjModel = load_mjcf(self.scene_file)
        self._check_scene(camera if render_camera else None)
        self.data: mujoco.MjData = mujoco.MjData(self.model)
        self.physics: Physics = self._make_physics(self.model)
        self.control_dt: float = float(self.model.opt.timestep * self.physics.n_substeps)
        """Seconds of simulated time per control step."""
        self.render_camera = render_camera
        self.camera = camera
        self.image_size = image_size
        self.instruction: str = self.INSTRUCTIONS[0]
        self.steps: int = 0
        """Control steps taken in the current episode."""
        self.ending: EndReason | None = None
        """Why the current episode ended; None while it runs (also in the last step's ``info["end_reason"]``)."""
        self._renderer: mujoco.Renderer | None = None
        spaces: dict[str, gymnasium.spaces.Space[Any]] = {"state": gymnasium.spaces.Box(-np.inf, np.inf, (self.state_dim,), np.float32)}
        if render_camera:
            spaces["image"] = gymnasium.spaces.Box(0, 255, (*image_size, 3), np.uint8)
        self.observation_space = gymnasium.spaces.Dict(spaces)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (self.action_dim,), np.float32)

    @classmethod
    def scene_file_for(cls, scene: str | Path | None) -> Path:
        """The absolute MJCF file an env made with ``scene`` runs in: ``scene`` itself, or the bundled scene."""
        if scene is None:
            return scene_path(cls.scene_name)
        try:
            return Path(scene).expanduser().resolve()
        except (RuntimeError, OSError) as exc:  # a symlink loop (RuntimeError before Python 3.13, OSError after)
            raise SceneError(f"cannot load MJCF scene {scene}: {exc}") from None

    # ---- what a task provides -------------------------------------------------------------------

    @abc.abstractmethod
    def _check_scene_parts(self, check: SceneCheck) -> None:
        """Note in ``check`` every part of ``check.model`` that the task's physics, reset and state use
        (``check.find`` each named part, ``check.require`` each kind, order or size they rely on)."""

    @abc.abstractmethod
    def _make_physics(self, model: mujoco.MjModel) -> Physics:
        """The task's action -> physics map, built once per model."""

    @abc.abstractmethod
    def _reset_scene(self, rng: np.random.Generator) -> None:
        """Place the scene for a new episode in ``self.data`` (already ``mj_resetData``-ed)."""

    @abc.abstractmethod
    def state(self) -> np.ndarray:
        """``[state_dim]`` float32 state vector of the live data."""

    @abc.abstractmethod
    def progress(self) -> Progress:
        """Progress signal of the live data (may advance the task's own subgoal bookkeeping)."""

    @abc.abstractmethod
    def is_success(self) -> bool:
        """Whether the instruction is fulfilled in the live data."""

    def is_failure(self) -> bool:
        """Whether the episode has failed irrecoverably (ends it with ``terminated=True``)."""
        return False

    def _failure_reason(self, step: int) -> EndReason:
        """The ``EndReason`` of the failure ``is_failure`` reports, which ended the episode at ``step``; a
        task with an ``is_failure`` must say which failure it was."""
        raise NotImplementedError(f"task {self.task!r} reports failures but not their end reason")

    def _timeout_reason(self, step: int) -> EndReason:
        """The ``EndReason`` when the step limit ends the episode at ``step``: by default a plain timeout; a
        task names the failure it recorded earlier that explains it (``ended_episode`` False)."""
        return self.timeout(step)

    def _track(self) -> None:
        """Note what happened in the step just taken (grasps, releases, ...) for ``_timeout_reason``; called
        after every step, with ``self.steps - 1`` the step's index."""

    def _reset_tracking(self) -> None:
        """Forget what ``_track`` noted; called at every reset, after the scene is placed."""

    def _physics_step(self, action: np.ndarray) -> None:
        """Apply one control step to the live data (a task may watch its substeps)."""
        self.physics.step(self.data, action)

    @abc.abstractmethod
    def expert(self, noise: float = 0.0) -> Expert:
        """A scripted expert for this instance; ``noise`` is the std of Gaussian noise added to its actions."""

    def _extra_info(self) -> dict[str, Any]:
        return {}

    # ---- Gymnasium API --------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Obs, dict[str, Any]]:
        """Start an episode. ``options={"instruction": text}`` picks the instruction instead of sampling it.

        The same ``seed`` gives the same scene and instruction. The scene and the instruction come from
        separate random streams, so a forced instruction leaves the scene of a seed unchanged.
        """
        super().reset(seed=seed)
        entropy = seed if seed is not None else int(self.np_random.integers(2**63))
        scene_seq, instruction_seq = np.random.SeedSequence(entropy).spawn(2)
        forced = (options or {}).get("instruction")
        if forced is not None:
            if forced not in self.INSTRUCTIONS:
                raise ValueError(f"unknown instruction for task {self.task!r}: {forced!r}")
            self.instruction = forced
        else:
            choice = np.random.default_rng(instruction_seq).integers(len(self.INSTRUCTIONS))
            self.instruction = self.INSTRUCTIONS[int(choice)]
        mujoco.mj_resetData(self.model, self.data)
        self.steps = 0
        self.ending = None
        self._reset_scene(np.random.default_rng(scene_seq))
        mujoco.mj_forward(self.model, self.data)
        self._reset_tracking()
        return self._observe(), self._info()

    def step(self, action: np.ndarray) -> tuple[Obs, float, bool, bool, dict[str, Any]]:
        action = np.asarray(action, dtype=np.float32).reshape(-1)
        if action.shape != (self.action_dim,):
            raise ValueError(f"{self.task}: action must have shape ({self.action_dim},), got {action.shape}")
        self._physics_step(action)
        self.steps += 1
        self._track()
        info = self._info()
        success = bool(info["success"])
        terminated = success or bool(info["failure"])
        truncated = not terminated and self.steps >= self.max_steps
        if terminated or truncated:
            self.ending = info["end_reason"] = self.end_reason(success=success, failure=bool(info["failure"]))
        return self._observe(), float(success), terminated, truncated, info

    def end_reason(self, *, success: bool, failure: bool) -> EndReason:
        """Why the episode ends after the step just taken (``success``, ``failure`` as in its ``info``)."""
        step = self.steps - 1
        if success:
            return EndReason(EndCode.SUCCESS, f"{self._success_text()} at step {step}", step)
        if failure:
            return self._failure_reason(step)
        return self._timeout_reason(step)

    def _success_text(self) -> str:
        return f"done: {self.instruction}"

    def timeout(self, step: int, why: str = "") -> EndReason:
        """A plain timeout at ``step``; ``why`` (e.g. ``"still holding red"``) ends the sentence."""
        progress = self.progress()
        text = f"the step limit ({self.max_steps} steps) ended the episode at step {step}, in subgoal {progress.subgoal!r}"
        return EndReason(EndCode.TIMEOUT, f"{text}: {why}" if why else text, step)

    def ee_position(self) -> np.ndarray:
        """``[3]`` end-effector position in the live data, metres."""
        return self.data.site_xpos[self.physics.ee_site].copy()

    def render(self) -> np.ndarray:
        """``[H, W, 3]`` uint8 image of the live data from ``self.camera``."""
        if self._renderer is None:
            height, width = self.image_size
            self._renderer = mujoco.Renderer(self.model, height=height, width=width)
        self._renderer.update_scene(self.data, camera=self.camera)
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ---- helpers --------------------------------------------------------------------------------

    def _check_scene(self, camera: str | None) -> None:
        """Raise ``SceneError`` when the loaded model lacks a part the task uses (or ``camera``, if given)."""
        check = SceneCheck(self.model)
        self._check_scene_parts(check)
        if camera is not None:
            check.find("camera", camera)
        if (error := check.error(self.scene_file, self.task, scene_path(self.scene_name))) is not None:
            raise error

    def _observe(self) -> Obs:
        obs: Obs = {"state": self.state()}
        if self.render_camera:
            obs["image"] = self.render()
        return obs

    def _info(self) -> dict[str, Any]:
        success = self.is_success()
        progress = self.progress()
        if success:
            progress = Progress(progress.subgoal, progress.subgoal_index, 0.0, 1.0)
        return {
            "subgoal": progress.subgoal,
            "subgoal_index": progress.subgoal_index,
            "subgoal_distance": progress.subgoal_distance,
            "progress": progress.progress,
            "success": success,
            "failure": (not success) and self.is_failure(),
            "instruction": self.instruction,
            **self._extra_info(),
        }
