"""Typed trace events of the CAPS control loop. The loop emits them; sinks (Rerun, viser) consume them.

Arrays are numpy, one episode per event (the loop splits batched decisions per episode). Shapes: L tokens
per chunk, A actions per chunk, D action dims, N System-2 iterations, S state dims, K ghost paths.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from capsviz.envs.endings import EndReason, unknown_reason
from capsviz.runtime.determinism import DecisionSettings


@dataclass(frozen=True, kw_only=True)
class EpisodeStarted:
    episode: int
    """Index of the episode within the run."""
    seed: int
    task: str
    instruction: str
    method: str
    """Name of the decoding method (a ``capsviz.caps.PRESETS`` key or "custom")."""
    config: dict[str, Any]
    """The ``CapsConfig`` as a plain dict."""
    policy: str
    """Where the policy came from (checkpoint folder)."""
    scene: str
    """Path of the MJCF scene (sinks load it once for static meshes)."""
    control_dt: float
    """Simulated seconds per control step."""
    body_names: tuple[str, ...]
    """MuJoCo body names, in body id order (``StepTaken.body_pos`` rows)."""
    model_hash: str = ""
    """``capsviz.sim.model_hash`` of the compiled scene the episode ran in ("" when unknown: schema 2)."""
    stop_token: int | None = None
    """The policy's stop token when its chunks have variable length (``capsviz.caps.stopping``): a chunk's
    ``[L]`` tokens end at its first stop token and hold the stop token after it. None: fixed-length chunks."""
    tokens_per_action: int | None = None
    """With ``stop_token``: a chunk's own actions are its tokens before the stop, this many an action (a bin
    tokenizer's ``action_dim``), and its later actions hold its last one (``capsviz.trace.lengths``). None:
    the detokenizer makes all of a chunk's actions from its tokens (FAST), or fixed-length chunks."""
    decided_with: DecisionSettings | None = None
    """What the decisions' floats depend on (``capsviz.runtime.determinism``); None when nothing was decided
    (a scripted or replayed run, a user's own loop) or for a recording made before they were stored."""


@dataclass(frozen=True, kw_only=True)
class ChunkDecided:
    """One CAPS decision: System 1's greedy chunk, the gate, System 2's trace, the executed chunk."""

    episode: int
    step: int
    """Control step at which the chunk starts executing."""
    chunk: int
    """Chunk index within the episode."""
    tokens: np.ndarray
    """``[L]`` int64 executed chunk."""
    greedy_tokens: np.ndarray
    """``[L]`` int64 greedy chunk."""
    actions: np.ndarray
    """``[A, D]`` float32 executed actions (decoded tokens)."""
    greedy_actions: np.ndarray
    """``[A, D]`` float32 greedy actions."""
    entropy: np.ndarray
    """``[L]`` float64 per-token entropy (nats) along the greedy chunk."""
    gate_value: float
    gate_fired: bool
    gamma: float
    proposals: np.ndarray
    """``[N, L]`` int64 System-2 proposals (empty ``[0, L]`` when the gate did not fire)."""
    proposal_actions: np.ndarray
    """``[N, A, D]`` float32 decoded proposals."""
    cut: np.ndarray
    """``[N]`` int64."""
    logp_new: np.ndarray
    logp_old: np.ndarray
    logq_fwd: np.ndarray
    logq_rev: np.ndarray
    accept_prob: np.ndarray
    accepted: np.ndarray
    """``[N]`` bool."""
    system1_ms: float
    system2_ms: float
    """Wall time of this chunk's batched decision, milliseconds (shared by the episodes decided together)."""
    ghost_paths: np.ndarray | None = None
    """``[N, T, 3]`` predicted end-effector paths of the proposals (lookahead), when requested: T >= A control
    steps, the first A under the chunk's actions, the rest (``horizon_steps``) holding its last action
    (``capsviz.sim.GHOST_HORIZON``; recordings made before it have T = A)."""
    executed_path: np.ndarray | None = None
    """``[T, 3]`` predicted end-effector path of the executed chunk (as ``ghost_paths``), when requested."""
    greedy_path: np.ndarray | None = None
    """``[T, 3]`` predicted end-effector path of the greedy chunk (as ``ghost_paths``), when requested."""
    sim_state: np.ndarray | None = None
    """``[S]`` float64 MuJoCo integration state at the decision, before the chunk's first action
    (``capsviz.sim.integration_state``): what restores the episode here, and what a sink stage rolls the
    ghost paths out from (``capsviz.sinks.GhostPaths``). Attached whenever the loop has sinks."""
    decoder_seed: int | None = None
    """Seed the decoder drew this chunk's randomness from (``capsviz.runtime.loop.chunk_seed``)."""

    @property
    def changed(self) -> bool:
        return bool((self.tokens != self.greedy_tokens).any())

    @property
    def horizon_steps(self) -> int:
        """Control steps of the predicted paths past the chunk's own (its last action held); 0 without paths."""
        path = self.executed_path
        if path is None and self.ghost_paths is not None and len(self.ghost_paths):
            path = self.ghost_paths[0]
        return 0 if path is None else max(len(path) - len(self.actions), 0)


@dataclass(frozen=True, kw_only=True)
class StepTaken:
    episode: int
    step: int
    """Control step index (0 = the first action)."""
    sim_time: float
    """Simulated time after the step, seconds."""
    action: np.ndarray
    """``[D]`` float32 executed action."""
    state: np.ndarray
    """``[S]`` float32 observation state before the action."""
    ee_pos: np.ndarray
    """``[3]`` end-effector position after the step, metres."""
    body_pos: np.ndarray
    """``[nbody, 3]`` world positions of every body after the step."""
    body_quat: np.ndarray
    """``[nbody, 4]`` world orientations (w, x, y, z)."""
    subgoal: str | None = None
    """Name of the current subgoal. This and the next three are the task's signals: None when the
    environment has none (one capsviz did not write), and then absent from the recording."""
    subgoal_index: int | None = None
    subgoal_distance: float | None = None
    """Metres still to cover for the current subgoal."""
    progress: float | None = None
    """Fraction of the episode done, in [0, 1]."""
    image: np.ndarray | None = None
    """``[H, W, 3]`` uint8 camera image, when cameras are on."""


@dataclass(frozen=True, kw_only=True)
class EpisodeEnded:
    episode: int
    seed: int
    success: bool | None
    """None when the environment reports no success signal (one capsviz did not write)."""
    steps: int
    chunks: int
    gated_chunks: int
    proposals: int
    accepted: int
    changed_chunks: int
    decision_ms: float
    """Sum of this episode's decision wall times, milliseconds."""
    wall_seconds: float
    extra: dict[str, Any] = field(default_factory=dict)
    reason: EndReason = field(default_factory=unknown_reason)
    """Why it ended (``capsviz.envs.endings``): success, timeout, or the task's failure mode, with its step."""

    @property
    def trigger_rate(self) -> float:
        return self.gated_chunks / self.chunks if self.chunks else 0.0

    @property
    def acceptance(self) -> float:
        return self.accepted / self.proposals if self.proposals else float("nan")


@dataclass(frozen=True, kw_only=True)
class ConfigChanged:
    """The decoding settings changed mid-episode (a viewer replaced them): they apply from chunk ``chunk``
    (which starts at control step ``step``) on, until the next change. Emitted just before that chunk's
    ``ChunkDecided``; the settings at the start are in ``EpisodeStarted``."""

    episode: int
    step: int
    chunk: int
    method: str
    config: dict[str, Any]
    """The new ``CapsConfig`` as a plain dict."""
    previous: dict[str, Any]
    """The settings they replace."""

    @property
    def changes(self) -> dict[str, tuple[Any, Any]]:
        """Field -> (old, new) for the fields that differ."""
        return {k: (self.previous.get(k), v) for k, v in self.config.items() if self.previous.get(k) != v}


Event = EpisodeStarted | ChunkDecided | StepTaken | EpisodeEnded | ConfigChanged
