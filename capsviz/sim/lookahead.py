"""Predict where K candidate action chunks would take the robot, without touching the live simulation.

A CAPS decoder proposes K action chunks; a viewer wants to draw the end-effector path each would
produce. ``Lookahead`` copies the current ``MjData`` into one preallocated scratch ``MjData`` per
candidate roll-out (``mujoco.mj_copyData``) and steps it with the environment's own action -> physics
map, so a prediction equals what stepping the chunk for real would do. It can also start from an
``integration_state`` vector taken earlier or in another process (``mujoco.mj_setState``): the
physics maps read only that state, so the prediction is the same.

Candidates often share leading actions (an MH proposal keeps the prefix before its cut; the executed
chunk is one of the proposals or the greedy chunk), so the chunks are rolled out as a prefix tree:
in lexicographic order, each one restarts from the saved integration state after the actions it
shares with the previous one, and a chunk equal to the previous one costs nothing. The results are
those of rolling every chunk out from the start, bit for bit, at the cost of the distinct prefixes.

A chunk is a few control steps, too short to show where it leads, so the ghost paths viewers draw are
rolled out to ``GHOST_HORIZON`` control steps: the chunk, then its last action held until the horizon
(``horizon=``). That continuation is an extrapolation of the chunk's last motion under the real physics,
not a prediction of what the policy would do next; viewers draw and label it apart from the chunk.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import mujoco
import numpy as np


@runtime_checkable
class Physics(Protocol):
    """An environment's action -> physics map: a pure function of (model, data, action).

    ``step`` applies one control step (action scaling, grasp switching, disturbance forces and all
    physics substeps) to ``data`` in place and leaves positions (``site_xpos``, ``xpos``) current.
    """

    @property
    def model(self) -> mujoco.MjModel: ...

    @property
    def ee_site(self) -> int:
        """Site id of the end effector (-1 when it is a body: ``ee_body``)."""
        ...

    @property
    def n_substeps(self) -> int:
        """MuJoCo timesteps per control step."""
        ...

    def step(self, data: mujoco.MjData, action: np.ndarray) -> None:
        """Advance ``data`` by one control step under ``action`` (``[action_dim]`` in [-1, 1])."""
        ...


class _HasPhysics(Protocol):
    @property
    def physics(self) -> Physics: ...


@dataclass(frozen=True)
class LookaheadResult:
    """Predicted outcome of K action chunks rolled out from one state."""

    ee_path: np.ndarray
    """``[K, T, 3]`` float64 end-effector site position (world frame, m) after each control step: T = the
    chunk's steps, or the ``horizon`` when longer (the chunk's first, then its held last action)."""
    body_pos: np.ndarray | None
    """``[K, T, nbody, 3]`` float64 body positions (``MjData.xpos``, m) after each control step, when asked."""
    final_qpos: np.ndarray
    """``[K, nq]`` float64 joint positions after the last control step rolled out."""
    final_mocap_pos: np.ndarray
    """``[K, nmocap, 3]`` float64 mocap body positions after the last control step (``nmocap`` may be 0)."""


GHOST_HORIZON = 16
"""Control steps the ghost paths of a decision cover (``Lookahead(..., horizon=GHOST_HORIZON)``): the chunk's
actions, then its last action held. ``capsviz bench lookahead`` measures what the longer roll-out costs."""


def hold_last_action(chunks: np.ndarray, horizon: int | None) -> np.ndarray:
    """``[K, steps, D]`` chunks -> ``[K, max(steps, horizon), D]``: each chunk, then its last action repeated
    up to ``horizon`` control steps (None, or a horizon no longer than the chunk: the chunks as they are)."""
    steps = chunks.shape[1]
    if horizon is None or horizon <= steps or steps == 0:
        return chunks
    return np.concatenate([chunks, np.repeat(chunks[:, -1:], horizon - steps, axis=1)], axis=1)


INTEGRATION_STATE = int(mujoco.mjtState.mjSTATE_INTEGRATION)
"""What ``mj_step`` reads of ``MjData`` (time, qpos, qvel, act, warm start, ctrl, applied forces, active
equalities, mocap poses, userdata): with it a roll-out is reproduced exactly. A plain int: the bindings
take it in half the time they take the enum (``integration_state`` runs once per chunk in the loop)."""


def integration_state(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """``[S]`` float64 ``mj_getState(..., mjSTATE_INTEGRATION)`` of ``data``, which ``Lookahead`` rolls out from."""
    state = np.empty(mujoco.mj_stateSize(model, INTEGRATION_STATE))
    mujoco.mj_getState(model, data, state, INTEGRATION_STATE)
    return state


def model_hash(model: mujoco.MjModel) -> str:
    """Hex sha256 of the compiled model (``mj_saveModel``'s bytes): equal for the same scene on the same
    MuJoCo version in any process, different once the scene file compiles to anything else."""
    buffer = np.empty(mujoco.mj_sizeModel(model), np.uint8)
    mujoco.mj_saveModel(model, None, buffer)
    return hashlib.sha256(buffer.tobytes()).hexdigest()


class Lookahead:
    """Reusable roll-out of candidate chunks, owning its scratch ``MjData``.

    Args:
        physics: the environment's action -> physics map, or an object with a ``physics`` attribute
            (every ``capsviz.envs`` environment).
    """

    def __init__(self, physics: Physics | _HasPhysics) -> None:
        self.physics: Physics = _resolve(physics)
        self._scratch = mujoco.MjData(self.physics.model)

    def __call__(self, data: mujoco.MjData | np.ndarray, chunks: np.ndarray, *, bodies: bool = False,
                 horizon: int | None = None) -> LookaheadResult:  # fmt: skip
        """Roll each chunk out from the state in ``data``; ``data`` itself is only read.

        Args:
            data: the live simulation state (``MjData`` of ``physics.model``), or its ``integration_state``.
            chunks: ``[K, steps, action_dim]`` actions in [-1, 1] (``[steps, action_dim]`` means K = 1).
            bodies: also return every body's position after every action.
            horizon: roll out this many control steps: the chunk, then its last action held
                (``hold_last_action``); None or no longer than the chunk: the chunk alone.
        """
        model = self.physics.model
        chunks = np.asarray(chunks, dtype=np.float64)
        if chunks.ndim == 2:
            chunks = chunks[None]
        if chunks.ndim != 3:
            raise ValueError(f"chunks must be [K, steps, action_dim], got shape {chunks.shape}")
        chunks = hold_last_action(chunks, horizon)
        k_count, steps, _ = chunks.shape
        if isinstance(data, mujoco.MjData):
            reset = lambda: mujoco.mj_copyData(self._scratch, model, data)  # noqa: E731
        else:
            state = np.asarray(data, dtype=np.float64)
            if state.shape != (mujoco.mj_stateSize(model, INTEGRATION_STATE),):
                raise ValueError(f"an integration state of this model has {mujoco.mj_stateSize(model, INTEGRATION_STATE)} "
                                 f"values, got shape {state.shape}")  # fmt: skip
            reset = lambda: mujoco.mj_setState(model, self._scratch, state, INTEGRATION_STATE)  # noqa: E731
        scratch = self._scratch
        points, ee = ee_point(self.physics, scratch)  # a view into scratch: read after each step
        ee_path = np.empty((k_count, steps, 3))
        body_pos = np.empty((k_count, steps, model.nbody, 3)) if bodies else None
        final_qpos = np.empty((k_count, model.nq))
        final_mocap = np.empty((k_count, model.nmocap, 3))
        # saved[t]: the integration state after the first t actions of the chunk rolled out last (t >= 1)
        saved = np.empty((steps, mujoco.mj_stateSize(model, INTEGRATION_STATE)))
        previous = -1
        for k, shared in _prefix_order(chunks):
            if shared:
                ee_path[k, :shared] = ee_path[previous, :shared]
                if body_pos is not None:
                    body_pos[k, :shared] = body_pos[previous, :shared]
            if shared == steps and previous >= 0:
                final_qpos[k], final_mocap[k] = final_qpos[previous], final_mocap[previous]
                previous = k
                continue
            if shared:
                mujoco.mj_setState(model, scratch, saved[shared], INTEGRATION_STATE)
            else:
                reset()
            for t in range(shared, steps):
                self.physics.step(scratch, chunks[k, t])
                ee_path[k, t] = points[ee]
                if body_pos is not None:
                    body_pos[k, t] = scratch.xpos
                if t + 1 < steps:
                    mujoco.mj_getState(model, scratch, saved[t + 1], INTEGRATION_STATE)
            final_qpos[k] = scratch.qpos
            final_mocap[k] = scratch.mocap_pos
            previous = k
        return LookaheadResult(ee_path=ee_path, body_pos=body_pos, final_qpos=final_qpos, final_mocap_pos=final_mocap)


def ee_point(physics: Physics, data: mujoco.MjData) -> tuple[np.ndarray, int]:
    """``(array, row)`` such that ``array[row]`` is the end effector's world position in ``data``: the
    ``site_xpos`` row of ``physics.ee_site``, or the ``xpos`` row of ``physics.ee_body`` for a physics whose
    end effector is a body (environments capsviz did not write often name no site)."""
    body = getattr(physics, "ee_body", None)
    return (data.xpos, int(body)) if body is not None and body >= 0 else (data.site_xpos, int(physics.ee_site))


def lookahead(
    physics: Physics | _HasPhysics,
    data: mujoco.MjData,
    chunks: np.ndarray,
    *,
    bodies: bool = False,
    horizon: int | None = None,
) -> LookaheadResult:
    """One-off ``Lookahead(physics)(data, chunks, ...)``; keep a ``Lookahead`` to reuse its scratch."""
    return Lookahead(physics)(data, chunks, bodies=bodies, horizon=horizon)


def _prefix_order(chunks: np.ndarray) -> list[tuple[int, int]]:
    """(chunk index, leading actions it shares with the chunk before it) in lexicographic order of
    ``chunks`` ``[K, steps, D]``, comparing bit patterns (so only bit-identical actions are shared);
    the first chunk shares none."""
    k_count, steps, _ = chunks.shape
    bits = np.ascontiguousarray(chunks).view(np.uint64).reshape(k_count, steps, -1)
    order = sorted(range(k_count), key=lambda k: bits[k].tobytes())
    out = [(order[0], 0)] if k_count else []
    for before, k in zip(order, order[1:]):
        same = np.all(bits[k] == bits[before], axis=1)  # [steps]
        out.append((k, steps if same.all() else int(np.argmin(same))))
    return out


def _resolve(physics: Physics | _HasPhysics) -> Physics:
    inner = getattr(physics, "physics", None)
    if isinstance(inner, Physics):
        return inner
    if isinstance(physics, Physics):
        return physics
    raise TypeError(f"expected a Physics or an environment with .physics, got {type(physics).__name__}")
