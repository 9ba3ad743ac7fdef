"""``Recorder``: capsviz inside **your** control loop: your MuJoCo env, your ``TokenModel``, your stepping.

You keep the loop; the recorder makes each CAPS decision (``capsviz.caps.decode_chunk``) and writes the
same recording ``capsviz record`` writes (``docs/recording-schema.md``): the scene's meshes from the compiled
model (mesh assets included), every body's pose each step, the entropy, the gate, every System-2 proposal,
and ghost paths when a roll-out is possible (gymnasium's ``MujocoEnv``, or a ``physics`` you give). Task
signals (success, progress, subgoals) come from ``info`` keys (``capsviz.envs.external.SIGNAL_KEYS``) or a
``signals`` callback; what is absent is left out, and ``capsviz inspect`` and the views say so.

Sinks are the ones the CLI uses: ``RerunSink`` to ``out/episode_NNNN.rrd`` (and a running Rerun viewer with
``connect``), the viser ``TraceView`` with ``viser_port``. The events are the control loop's
(``capsviz.runtime.events``), built by the loop's own helpers.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import mujoco
import numpy as np
import torch

from capsviz.caps import CapsConfig, decode_chunk
from capsviz.caps.errors import CapsInputError
from capsviz.caps.model import Context, TokenModel, check_model, context_batch_size
from capsviz.caps.stopping import stop_token_of
from capsviz.envs.external import end_effector, end_reason, gym_physics, scene_cache_dir, task_signals
from capsviz.factories import FactoryError, mujoco_of
from capsviz.runtime.events import EpisodeEnded, EpisodeStarted, Event, StepTaken
from capsviz.runtime.loop import BinTable, DecisionArrays, chunk_event, chunk_seed, step_signals
from capsviz.sim import Lookahead, Physics, model_hash, save_compiled
from capsviz.trace.schema import EPISODE_GLOB, episode_file

Detokenizer = Callable[[torch.Tensor], Any]
"""``[B, L]`` int64 tokens -> ``[B, A, D]`` actions (tensor or array) as your env takes them."""


class _Detokenize:
    """A detokenizer callable (or an object with ``decode``) behind what the loop's event helpers call."""

    def __init__(self, detokenize: Detokenizer | Any, model: TokenModel) -> None:
        method = getattr(detokenize, "decode", None)
        self.decode: Detokenizer = method if callable(method) else detokenize
        if not callable(self.decode):
            raise CapsInputError(f"detokenize must be callable (tokens [B, L] -> actions [B, A, D]), got {type(detokenize).__name__}")
        probe = np.asarray(self.decode(torch.zeros((1, model.chunk_len), dtype=torch.int64)), np.float32)
        if probe.ndim != 3 or probe.shape[0] != 1:
            raise CapsInputError(f"detokenize must return [B, A, D] actions; for [1, {model.chunk_len}] tokens it returned shape {probe.shape}")
        self.actions_per_chunk, self.action_dim = int(probe.shape[1]), int(probe.shape[2])
        self.chunk_len = model.chunk_len
        owner = getattr(self.decode, "__self__", detokenize)  # ``bins.decode`` -> ``bins``
        self.tokens_per_action: int | None = getattr(owner, "tokens_per_action", None)
        """Tokens of one action, for a tokenizer that has them (bins); None: a chunk's actions are all its own."""
        bins = getattr(owner, "n_bins", None)
        if isinstance(bins, int) and getattr(owner, "stop_token", None) is None and self.decode == getattr(owner, "decode", None):
            self.n_bins = bins  # per-token bins as they are: ``BinTable`` decodes them by table lookup


class Recorder:
    """Record your own loop; see the module docstring and the README's "Your own loop".

    Args:
        env: a gymnasium env whose ``unwrapped`` holds MuJoCo ``model`` and ``data``, or an ``MjModel`` (then
            pass ``data``).
        model: your ``TokenModel`` (``capsviz.caps.TokenModel``).
        detokenize: ``[B, L]`` tokens -> ``[B, A, D]`` actions, as your env takes them (or an object with ``decode``).
        config: the decoding settings (``capsviz.caps.CapsConfig`` or ``preset(...)``).
        out: directory for ``episode_NNNN.rrd`` (created) and the compiled scene; None: no files.
        connect: URL of a running Rerun viewer to stream to (``rerun+http://127.0.0.1:9876/proxy``).
        viser_port: serve the viser view of the running episode on this port (None: no view).
        task, method, policy_name: names stored in each recording.
        ee: site or body standing for the end effector (ghost paths, trail); None: the deepest body.
        physics: your action -> physics map (``capsviz.sim.Physics``) for ghost paths; default: gymnasium's
            ``MujocoEnv`` stepping when ``env`` is one, else no ghost paths.
        lookahead: roll proposals out for ghost paths when a physics is known.
        signals: ``info -> dict`` of task signals (``success``, ``progress``, ``subgoal``, ``subgoal_index``,
            ``subgoal_distance``); default: those keys of ``info``.

    Raises:
        FactoryError: ``env`` holds no MuJoCo model/data; CapsInputError: ``model`` or ``detokenize`` is unusable.
    """

    def __init__(
        self,
        env: Any,
        model: TokenModel,
        detokenize: Detokenizer | Any,
        config: CapsConfig = CapsConfig(),
        *,
        data: mujoco.MjData | None = None,
        out: str | Path | None = None,
        connect: str | None = None,
        viser_port: int | None = None,
        task: str = "custom",
        method: str = "custom",
        policy_name: str = "",
        ee: str | None = None,
        physics: Physics | None = None,
        lookahead: bool = True,
        signals: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
    ) -> None:
        if isinstance(env, mujoco.MjModel):
            if not isinstance(data, mujoco.MjData):
                raise FactoryError("Recorder(model, ...): pass data=mujoco.MjData(model) with an MjModel")
            self.mj_model, self.mj_data = env, data
        else:
            self.mj_model, self.mj_data = mujoco_of(env, f"Recorder({type(env).__name__})")
        check_model(model)
        self.model, self.config = model, config
        self.detokenize = _Detokenize(detokenize, model)
        self._stop = stop_token_of(model)
        self._table = BinTable(self.detokenize)
        self.task, self.method, self.policy_name = task, method, policy_name
        self.signals = signals or task_signals
        if physics is None and lookahead and not isinstance(env, mujoco.MjModel):
            physics = gym_physics(env, ee=ee)
        self.physics = physics
        self.looker = Lookahead(physics) if physics is not None and lookahead else None
        site, body = (physics.ee_site, getattr(physics, "ee_body", -1)) if physics is not None else end_effector(self.mj_model, ee)
        self._ee = (self.mj_data.site_xpos, site) if site >= 0 else (self.mj_data.xpos, body)
        frame_skip = int(getattr(getattr(env, "unwrapped", None), "frame_skip", 0) or getattr(physics, "n_substeps", 1))
        self.control_dt = float(self.mj_model.opt.timestep * frame_skip)
        self.out = Path(out).expanduser() if out is not None else None
        if self.out is not None and self.out.is_dir() and any(self.out.glob(EPISODE_GLOB)):
            raise FileExistsError(f"{self.out} already holds recordings ({EPISODE_GLOB}); give Recorder another out directory")
        self.scene_file = save_compiled(self.mj_model, self.out if self.out is not None else scene_cache_dir())
        """The compiled model (``.mjb``), beside the recordings: what ``inspect`` and the viser review load."""
        self._hash = model_hash(self.mj_model)
        self._names = tuple(self.mj_model.body(b).name for b in range(self.mj_model.nbody))
        self._live = SimpleNamespace(model=self.mj_model, data=self.mj_data)  # what the loop's event helper reads
        self.sinks: list[Callable[[Event], None]] = []
        self._rerun: Any = None
        self._server: Any = None
        self._view: Any = None
        if self.out is not None or connect is not None:
            self._rerun = _rerun_sink(self.out, connect)
            self.sinks.append(self._rerun)
        if viser_port is not None:
            self._start_viser(viser_port)
        self.episode = -1
        self._open = False
        self.recordings: list[Path] = []
        """The ``.rrd`` file of every episode started so far (none without ``out``), in order."""
        self.event_seconds = 0.0
        """Wall seconds spent building events and in the sinks (``capsviz bench recording`` reports it per step)."""

    # -- the loop's calls ---------------------------------------------------------------------------

    def start_episode(self, *, seed: int = 0, instruction: str = "", obs: Any = None) -> None:
        """Begin an episode (after your ``env.reset``); ``obs``: the first observation (recorded as the state)."""
        if self._open:
            self.end_episode()
        self.episode += 1
        self._open, self._seed, self._steps, self._chunks, self._gated = True, int(seed), 0, 0, 0
        self._proposals = self._accepted = self._changed = 0
        self._decision_ms, self._t0 = 0.0, time.perf_counter()
        self._state = _flat(obs)
        self._success: bool | None = None
        if self.out is not None:
            self.recordings.append(self.out / episode_file(self.episode))
        self._emit(EpisodeStarted(episode=self.episode, seed=int(seed), task=self.task, instruction=instruction, method=self.method,
                                  config=asdict(self.config), policy=self.policy_name, scene=str(self.scene_file),
                                  control_dt=self.control_dt, body_names=self._names, model_hash=self._hash,
                                  stop_token=self._stop, tokens_per_action=self.detokenize.tokens_per_action if self._stop is not None else None))  # fmt: skip

    @torch.no_grad()
    def decide(self, context: Context) -> np.ndarray:
        """One CAPS decision for the current state: ``context`` (batch of one, your model's context) ->
        ``[A, D]`` float32 actions to execute, the chunk recorded with its gate, proposals and ghost paths."""
        if not self._open:
            raise RuntimeError("Recorder.decide before start_episode")
        if context_batch_size(context) != 1:
            raise CapsInputError(f"Recorder.decide takes the context of one state (batch 1), got batch {context_batch_size(context)}")
        seed = chunk_seed(self._seed, self._chunks)
        decision = decode_chunk(self.model, context, self.config, seeds=torch.tensor([seed], dtype=torch.int64))
        chunks = self._table(decision.tokens.numpy()) if self._table.values is not None else self.detokenize.decode(decision.tokens)
        actions = np.asarray(chunks, np.float32)[0]
        self._gated += bool(decision.gate_fired[0])
        self._proposals += int((decision.system2.cut[:, 0] >= 0).sum())
        self._accepted += int(decision.system2.accepted[:, 0].sum())
        self._changed += bool(decision.changed[0])
        self._decision_ms += 1e3 * (decision.system1_seconds + decision.system2_seconds)
        if self.sinks:
            t = time.perf_counter()
            arrays = DecisionArrays.of(decision, self._table, actions[None])
            event = chunk_event(self.episode, self._steps, self._chunks, arrays, 0, actions, self.config, self._live,
                                 self.looker, seed)  # fmt: skip
            self.event_seconds += time.perf_counter() - t
            self._emit(event)
        self._chunks += 1
        return actions

    def step(self, action: Any, *, obs: Any = None, info: dict[str, Any] | None = None) -> None:
        """Record the step just taken (after your ``env.step(action)``): ``obs`` and ``info`` are what it returned."""
        if not self._open:
            raise RuntimeError("Recorder.step before start_episode")
        signals = self.signals(info or {})
        if "success" in signals:
            self._success = bool(signals["success"])
        if self.sinks:
            t = time.perf_counter()
            points, row = self._ee
            d = self.mj_data
            event = StepTaken(episode=self.episode, step=self._steps, sim_time=float(d.time),
                              action=np.asarray(action, np.float32).reshape(-1), state=self._state, ee_pos=points[row].copy(),
                              body_pos=d.xpos.copy(), body_quat=d.xquat.copy(), **step_signals(signals))  # fmt: skip
            self.event_seconds += time.perf_counter() - t
            self._emit(event)
        self._state = _flat(obs) if obs is not None else self._state
        self._steps += 1

    def end_episode(self, *, terminated: bool = False, success: bool | None = None, info: dict[str, Any] | None = None) -> EpisodeEnded | None:
        """End the episode: ``terminated`` as your env said (else a step limit); ``success`` (or ``info``'s
        signal, or the last step's) None when your env has none. Returns its summary (None if none is open)."""
        if not self._open:
            return None
        if success is None:
            success = self.signals(info or {}).get("success", self._success)
        step = max(self._steps - 1, 0)
        end = EpisodeEnded(episode=self.episode, seed=self._seed, success=success, steps=self._steps, chunks=self._chunks,
                           gated_chunks=self._gated, proposals=self._proposals, accepted=self._accepted,
                           changed_chunks=self._changed, decision_ms=self._decision_ms, wall_seconds=time.perf_counter() - self._t0,
                           reason=end_reason(step, success=success, terminated=terminated))  # fmt: skip
        self._open = False
        self._emit(end)
        return end

    def close(self) -> None:
        """End an open episode as interrupted, finalise the files, stop the viser view. Safe to call twice."""
        if self._rerun is not None:
            self._rerun.close("interrupted: the Recorder was closed mid-episode" if self._open else "closed")
        self._open = False
        if self._server is not None:
            self._server.stop()
            self._server = None

    def report(self) -> str:
        """What the recorder wrote and the commands that open it, in a few lines (for your loop to print)."""
        if not self.recordings:
            where = "streamed to the Rerun viewer, no files (out=None)" if self._rerun is not None else "nothing (no out, no connect)"
            return f"capsviz.Recorder: {self.episode + 1} episode(s), {where}"
        out, first = self.recordings[0].parent, self.recordings[0]
        names = ", ".join(p.name for p in self.recordings[:3]) + (f", ... ({len(self.recordings)} files)" if len(self.recordings) > 3 else "")
        return "\n".join([
            f"capsviz.Recorder wrote {len(self.recordings)} episode(s) to {out}/: {names} (scene: {self.scene_file.name})",
            f"  in Rerun:         rerun {first}",
            f"  summary:          capsviz inspect {out} --summary",
            f"  viser review:     capsviz inspect {out}",
        ])  # fmt: skip

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def viser_url(self) -> str | None:
        return None if self._server is None else f"http://127.0.0.1:{self._server.get_port()}"

    # -- helpers ------------------------------------------------------------------------------------

    def _emit(self, event: Event) -> None:
        t = time.perf_counter()
        for sink in self.sinks:
            sink(event)
        self.event_seconds += time.perf_counter() - t

    def _start_viser(self, port: int) -> None:
        import viser

        from capsviz.trace import TraceCollector
        from capsviz.viewer import TraceView

        self._server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
        self._view = TraceView(self._server)
        collector = TraceCollector("live")

        def show(event: Event) -> None:
            collector(event)
            trace = collector.traces.get(event.episode)
            if trace is None:
                return
            if isinstance(event, EpisodeStarted):
                self._view.set_trace(trace)
            elif isinstance(event, (StepTaken, EpisodeEnded)):
                self._view.show(trace.n_steps - 1)

        self.sinks.append(show)


def _flat(obs: Any) -> np.ndarray:
    """``[S]`` float32 observation (an empty one when there is none, or it is not an array)."""
    if obs is None or isinstance(obs, dict):
        return np.zeros(0, np.float32) if obs is None else np.concatenate([np.asarray(v, np.float32).reshape(-1) for v in obs.values()])
    return np.asarray(obs, np.float32).reshape(-1)


def _rerun_sink(out: Path | None, connect: str | None) -> Any:
    """A ``RerunSink`` writing ``out/episode_NNNN.rrd`` and/or streaming to ``connect``, the blueprint embedded."""
    import uuid

    import rerun as rr

    from capsviz.sinks.run_dir import episode_file
    from capsviz.sinks import APPLICATION_ID, DefaultBlueprint, RerunSink, build_blueprint

    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    blueprint = DefaultBlueprint(build_blueprint(), APPLICATION_ID)
    run = uuid.uuid4().hex

    def open_recording(e: EpisodeStarted) -> rr.RecordingStream:
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=str(uuid.uuid5(uuid.NAMESPACE_URL, f"capsviz/{run}/{e.episode}")))
        sinks: list[Any] = [rr.GrpcSink(connect)] if connect is not None else []
        if out is not None:
            sinks.append(rr.FileSink(str(out / episode_file(e.episode))))
        blueprint.set_sinks(rec, *sinks)
        return rec

    return RerunSink(open_recording, run_id=run, flush_seconds=1.0, properties={"mode": "instrumented"})
