"""``RerunSink``: turns the control loop's trace events into Rerun recordings, one recording per episode.

Per-step and per-chunk data are buffered as rows and sent columnar (``send_columns``) every
``flush_steps`` steps, at least every ``flush_seconds`` of wall time, and at the end of the episode;
rare events (the scene, the instruction, properties) use ``rr.log`` once. Paths and timelines are those of
``capsviz.trace.schema`` (documented in ``docs/recording-schema.md``).
"""

from __future__ import annotations

import bisect
import errno
import json
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun_bindings

import capsviz
from capsviz import palette
from capsviz.runtime.events import (
    ConfigChanged,
    ChunkDecided,
    EpisodeEnded,
    EpisodeStarted,
    Event,
    StepTaken,
)
from capsviz.trace import schema as s
from capsviz.sinks.provenance import git_commit, new_run_id
from capsviz.sinks.scene import log_scene, scene_model

OpenRecording = Callable[[EpisodeStarted], rr.RecordingStream]
"""Makes the recording stream of one episode, its sinks (file, gRPC) already set."""

ACCEPTED_RGBA = palette.rgba(palette.ACCEPTED)
REJECTED_RGBA = palette.rgba(palette.REJECTED, 160)
EXECUTED_RGBA = palette.rgba(palette.EXECUTED)
GREEDY_RGBA = palette.rgba(palette.GREEDY)
SUCCESS_RGBA = palette.rgba(palette.SUCCESS)
FAILURE_RGBA = palette.rgba(palette.FAILURE)
END_RADIUS = 0.012
"""Radius of the end-reason marker, metres."""
GHOST_RADIUS = 0.005
"""Line radius of ghost paths, metres."""

_Columns = list[Any]
_Maker = Callable[[dict[str, list[Any]]], _Columns]


def recording_name(e: EpisodeStarted, outcome: str = "") -> str:
    """Short, distinct recording name: what tells episodes apart comes first (viewer lists cut names short)."""
    return f"ep {e.episode:03d} · seed {e.seed}{' · ' + outcome if outcome else ''} · {e.task} {e.method}"


class _Rows:
    """Rows of one entity over one set of timelines, sent in a single ``send_columns`` call."""

    def __init__(self, path: str, timelines: tuple[str, ...], make: _Maker) -> None:
        self.path, self.timelines, self.make = path, timelines, make
        self.times: dict[str, list[float | int]] = {t: [] for t in timelines}
        self.fields: dict[str, list[Any]] = {}

    def add(self, times: dict[str, float | int], **fields: Any) -> None:
        for name, value in fields.items():
            self.fields.setdefault(name, []).append(value)
        for timeline in self.timelines:  # times last: a row interrupted halfway is dropped by ``send``
            self.times[timeline].append(times[timeline])

    def __len__(self) -> int:
        return len(self.times[self.timelines[0]])

    def send(self, rec: rr.RecordingStream, time_columns: dict[tuple[str, tuple[float | int, ...]], rr.TimeColumn]) -> None:
        """Send the complete rows; ``time_columns`` caches the time columns of one ``_Episode.send``, which
        most entities share (every per-step entity has the same steps)."""
        n = min([len(v) for v in self.times.values()] + [len(v) for v in self.fields.values()])
        if n:
            indexes = []
            for timeline, values in self.times.items():
                key = (timeline, tuple(values[:n]))
                column = time_columns.get(key)
                if column is None:
                    column = time_columns[key] = (
                        rr.TimeColumn(timeline, duration=np.asarray(key[1], np.float64)) if timeline == s.SIM_TIME
                        else rr.TimeColumn(timeline, sequence=np.asarray(key[1], np.int64))
                    )  # fmt: skip
                indexes.append(column)
            rec.send_columns(self.path, indexes=indexes, columns=self.make({k: v[:n] for k, v in self.fields.items()}))
        for v in self.times.values():
            v.clear()
        for v in self.fields.values():
            v.clear()


def _scalars(f: dict[str, list[Any]]) -> _Columns:
    """Rows of ``[D]`` (or scalar) values -> a Scalars column of D scalars per row."""
    values = np.asarray(f["v"], np.float64)
    return rr.Scalars.columns(scalars=values if values.ndim == 2 else values[:, None])


def _transforms(f: dict[str, list[Any]]) -> _Columns:
    return rr.Transform3D.columns(translation=np.asarray(f["t"], np.float32), quaternion=np.asarray(f["q"], np.float32))


def _points(f: dict[str, list[Any]]) -> _Columns:
    return rr.Points3D.columns(positions=np.asarray(f["p"], np.float32)).partition([1] * len(f["p"]))


def _strips(f: dict[str, list[Any]]) -> _Columns:
    """Rows of a list of ``[A, 3]`` strips each (possibly empty, which clears the entity at that row)."""
    lengths = [len(row) for row in f["strips"]]
    flat = [strip for row in f["strips"] for strip in row]
    # One [S, A, 3] array takes rerun's vectorised path (every strip of an entity has the chunk's length A).
    strips = np.stack(flat).astype(np.float32) if flat else np.zeros((0, 1, 3), np.float32)
    colors = np.asarray([c for row in f["colors"] for c in row], np.uint8).reshape(-1, 4)
    cols = rr.LineStrips3D.columns(strips=strips, colors=colors, radii=np.full(len(flat), GHOST_RADIUS, np.float32))
    return cols.partition(lengths)


def _labelled_point(f: dict[str, list[Any]]) -> _Columns:
    n = len(f["p"])
    return rr.Points3D.columns(positions=np.asarray(f["p"], np.float32), labels=f["label"],
                               colors=np.asarray(f["color"], np.uint8), radii=np.full(n, END_RADIUS, np.float32)).partition([1] * n)  # fmt: skip


def _text_log(f: dict[str, list[Any]]) -> _Columns:
    return rr.TextLog.columns(text=f["text"], level=f["level"])


def _text_document(f: dict[str, list[Any]]) -> _Columns:
    return rr.TextDocument.columns(text=f["text"])


def _jpeg(f: dict[str, list[Any]]) -> _Columns:
    return rr.EncodedImage.columns(blob=f["jpeg"], media_type=["image/jpeg"] * len(f["jpeg"]))


def _dynamic(path: str, archetype: str, f: dict[str, list[Any]]) -> _Columns:
    """Columns of a dynamic archetype, field by field as the recording contract declares them (``s.ENTITIES``):
    a ``dtype[]`` field is a ``[W]`` list per row (W fixed per field), any other one value per row; ``f``
    holds the buffered rows."""
    fields = s.entity(path, archetype).fields
    lists = {name: np.dtype(kind.removesuffix("[]")) for name, kind in fields.items() if kind.endswith("[]")}
    scalars = {name: np.dtype(kind) for name, kind in fields.items() if not kind.endswith("[]")}
    arrays = {name: np.asarray(f[name], dtype) for name, dtype in lists.items()}
    n = len(next(iter(arrays.values())))
    flat = rr.DynamicArchetype.columns(archetype=archetype, components={k: v.reshape(-1) for k, v in arrays.items()})
    single = rr.DynamicArchetype.columns(archetype=archetype, components={k: np.asarray(f[k], d) for k, d in scalars.items()})
    return [col.partition([v.shape[1]] * n) for col, v in zip(flat, arrays.values(), strict=True)] + list(single)


def _proposal(f: dict[str, list[Any]]) -> _Columns:
    """One row per System-2 iteration: tokens ``[L]`` and actions ``[A*D]`` as lists, the rest scalars."""
    return _dynamic(s.PROPOSAL, "Proposal", f)


def _chunk_decision(f: dict[str, list[Any]]) -> _Columns:
    """One row per chunk: executed and greedy tokens ``[L]``, actions ``[A*D]``, entropy ``[L]``, the gate."""
    return _dynamic(s.CHUNK_DECISION, "Chunk", f)


def _sim_state(f: dict[str, list[Any]]) -> _Columns:
    """One row per chunk: the integration state ``[S]`` as a list, the episode's and the decoder's seeds."""
    return _dynamic(s.SIM_STATE, "SimState", f)


STEP_TIMES = (s.STEP, s.CHUNK, s.SIM_TIME)
CHUNK_TIMES = (s.STEP, s.CHUNK, s.SIM_TIME, s.MCMC_ITER)
CHAIN_TIMES = (s.MCMC_ITER,)


_DISCONNECT_POLL_SECONDS = 1.0
_FULL_DISK_BYTES = 64 << 10
"""Free space below which a file system counts as full: what is left after a write failed with ENOSPC."""


def _disconnect(rec: rr.RecordingStream, storage: Path | None) -> None:
    """``rec.disconnect()`` (flush, footer, close); with ``storage``, raise ``OSError(ENOSPC)`` once that file
    system fills instead of waiting: rerun's file writer stops at ENOSPC, and its flush and disconnect (and
    its exit hook) then never return, so the caller must also leave the process with ``os._exit``."""
    if storage is None:
        rec.disconnect()
        return
    done, failed = threading.Event(), []

    def run() -> None:
        try:
            rec.disconnect()
        except BaseException as exc:  # noqa: BLE001 - raised in the caller's thread
            failed.append(exc)
        finally:
            done.set()

    closer = threading.Thread(target=run, name="capsviz-rerun-disconnect", daemon=True)
    closer.start()
    while not done.wait(_DISCONNECT_POLL_SECONDS):
        stat = os.statvfs(storage)
        if stat.f_bavail * stat.f_frsize < _FULL_DISK_BYTES:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC) + " (a recording could not be completed)", str(storage))
    closer.join()  # gone before the caller counts threads: a finished episode leaves none behind
    if failed:
        raise failed[0]


class _Episode:
    """Buffers of one episode's recording."""

    def __init__(self, rec: rr.RecordingStream, started: EpisodeStarted, body_paths: list[str], storage: Path | None = None) -> None:
        self.rec, self.started, self.body_paths, self.storage = rec, started, body_paths, storage
        self.rows: dict[tuple[str, tuple[str, ...]], _Rows] = {}
        self.chunk: ChunkDecided | None = None
        self.chunk_entropy: np.ndarray = np.zeros((1, 1))
        self.stride = max(int(started.config.get("n_mcmc", 1) or 1), 1)
        self.last_step: StepTaken | None = None
        self.pending_chain_start: int | None = None
        self.subgoal = ""
        self.chunk_steps: list[int] = []
        """First step of each chunk so far, in order (the chunk of a step, for the end reason's row)."""
        self.steps_buffered = 0
        self.last_flush = time.monotonic()

    def row(self, path: str, timelines: tuple[str, ...], make: _Maker) -> _Rows:
        key = (path, timelines)
        rows = self.rows.get(key)
        if rows is None:
            rows = self.rows[key] = _Rows(path, timelines, make)
        return rows

    def send(self) -> None:
        time_columns: dict[tuple[str, tuple[float | int, ...]], rr.TimeColumn] = {}
        for rows in self.rows.values():
            rows.send(self.rec, time_columns)
        self.steps_buffered = 0

    def close(self) -> None:
        """Send what is buffered, flush and close the recording (a file gets its footer), and free it."""
        self.send()
        _disconnect(self.rec, self.storage)
        del self.rec  # its last reference: the stream is now "orphaned" ...
        # ... and rerun keeps an orphaned stream, with its batcher threads, until a sweep (``rr.init`` runs
        # one; a ``RecordingStream`` per episode never does): without it, every episode of a long run would
        # leave two threads behind, each waking 5 times a second.
        rerun_bindings.flush_and_cleanup_orphaned_recordings()


class RerunSink:
    """A control-loop sink (``sink(event)``) writing one Rerun recording per episode.

    Args:
        open_recording: makes each episode's ``RecordingStream`` with its sinks set (and the default
            blueprint embedded); the sink logs to it and disconnects it when the episode ends.
        run_id: stored in every recording's properties; one per ``capsviz record``/``live`` run.
        flush_steps: send the buffered columns every this many control steps.
        flush_seconds: ... and at least this often (wall seconds), so a crash loses at most that much.
        jpeg_quality: JPEG quality of camera images (1-100).
        properties: extra entries for the ``capsviz`` recording property.
        background_flush: also flush from a daemon thread when no event came for ``flush_seconds`` (a
            slow decision), so the file on disk is never more than about ``flush_seconds`` behind.
        storage: the directory the recordings are files in: closing one raises ``OSError(ENOSPC)`` when
            its file system fills, where rerun would wait forever. None: recordings that are not files.
    """

    def __init__(
        self,
        open_recording: OpenRecording,
        *,
        run_id: str | None = None,
        flush_steps: int = 100,
        flush_seconds: float = 1.0,
        jpeg_quality: int = 85,
        properties: dict[str, Any] | None = None,
        background_flush: bool = False,
        storage: Path | None = None,
    ) -> None:
        self.open_recording = open_recording
        self.storage = storage
        self.run_id = run_id or new_run_id()
        self.flush_steps = flush_steps
        self.flush_seconds = flush_seconds
        self.jpeg_quality = jpeg_quality
        self.properties = dict(properties or {})
        self._episodes: dict[int, _Episode] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        if background_flush:
            threading.Thread(target=self._flush_when_idle, name="capsviz-rerun-flush", daemon=True).start()

    def __call__(self, event: Event) -> None:
        with self._lock:
            if isinstance(event, StepTaken):
                self._step(event)
            elif isinstance(event, ChunkDecided):
                self._chunk(event)
            elif isinstance(event, EpisodeStarted):
                self._start(event)
            elif isinstance(event, EpisodeEnded):
                self._end(event)
            elif isinstance(event, ConfigChanged):
                self._config_changed(event)

    @property
    def open_episodes(self) -> int:
        """Episodes whose recording is still open."""
        return len(self._episodes)

    # -- episode boundaries -------------------------------------------------------------------------

    def _start(self, e: EpisodeStarted) -> None:
        rec = self.open_recording(e)
        rec.send_recording_name(recording_name(e))
        rec.send_property(s.PROPERTY, rr.AnyValues(**self._properties(e)))
        body_paths = log_scene(rec, scene_model(e.scene), e.body_names)
        rec.log(s.INSTRUCTION, rr.TextDocument(e.instruction, media_type=rr.MediaType.MARKDOWN), static=True)
        rec.log(s.GAMMA, rr.SeriesLines(colors=[palette.GAMMA_SERIES], names=["gamma"], widths=[2.0]), static=True)
        rec.log(s.GATE_VALUE, rr.SeriesLines(colors=[palette.GATE_VALUE_SERIES], names=["gate value"], widths=[2.0]), static=True)
        rec.log(s.GATE_SYSTEM, rr.SeriesLines(names=["system (0 = System 1, 1 = System 2)"]), static=True)
        rec.log(s.EE, rr.Points3D.from_fields(radii=[0.008], colors=[EXECUTED_RGBA]), static=True)
        self._episodes[e.episode] = _Episode(rec, e, body_paths, self.storage)

    def _end(self, e: EpisodeEnded) -> None:
        ep = self._episodes.pop(e.episode, None)
        if ep is None:
            return
        step, chunk = max(e.steps - 1, 0), max(e.chunks - 1, 0)
        times = {s.STEP: step, s.CHUNK: chunk, s.SIM_TIME: step * ep.started.control_dt, s.MCMC_ITER: chunk * ep.stride}
        if e.success is not None:  # an env without a success signal has no /task/success
            ep.row(s.SUCCESS, CHUNK_TIMES, _scalars).add(times, v=float(e.success))
        outcome = {True: "success", False: "failure", None: "ended"}[e.success]
        level = "WARN" if e.success is False else "INFO"
        ep.row(s.EVENTS, CHUNK_TIMES, _text_log).add(times, level=level,
            text=f"episode {e.episode} (seed {e.seed}): {outcome} after {e.steps} steps ({e.reason.code.value}); "
                 f"{e.gated_chunks}/{e.chunks} chunks gated, {e.accepted}/{e.proposals} proposals accepted, "
                 f"{e.changed_chunks} chunks changed")  # fmt: skip
        self._end_reason(ep, e, level)
        ep.rec.send_recording_name(recording_name(ep.started, outcome))
        known = {} if e.success is None else {"success": bool(e.success)}  # an env without a success signal: absent
        ep.rec.send_property("outcome", rr.AnyValues(**known, steps=e.steps, chunks=e.chunks,
            gated_chunks=e.gated_chunks, trigger_rate=float(e.trigger_rate), proposals=e.proposals, accepted=e.accepted,
            changed_chunks=e.changed_chunks,
            decision_ms=e.decision_ms, wall_seconds=e.wall_seconds, **e.reason.to_fields()))  # fmt: skip
        ep.close()

    def _end_reason(self, ep: _Episode, e: EpisodeEnded, level: str) -> None:
        """The end reason at the step it happened: a ``/log/events`` line and, where it has a place, a
        labelled point at ``/world/end_reason``."""
        r = e.reason
        step = r.step if r.step >= 0 else max(e.steps - 1, 0)
        chunk = max(bisect.bisect_right(ep.chunk_steps, step) - 1, 0)
        times = {s.STEP: step, s.CHUNK: chunk, s.SIM_TIME: step * ep.started.control_dt, s.MCMC_ITER: chunk * ep.stride}
        ep.row(s.EVENTS, CHUNK_TIMES, _text_log).add(times, level=level, text=f"step {step}: end reason {r.code.value}: {r.text}")
        if r.position is not None:
            ep.row(s.END_REASON, CHUNK_TIMES, _labelled_point).add(times, p=r.position, label=r.code.value,
                                                                    color=SUCCESS_RGBA if e.success else FAILURE_RGBA)  # fmt: skip

    def close(self, reason: str = "interrupted") -> None:
        """Finalise every open recording (send what is buffered, log ``reason``, flush, disconnect) and stop
        the background flusher. Safe to call more than once."""
        self._stop.set()
        with self._lock:
            self._close_open(reason)

    def interrupt(self, episode: int, reason: str) -> None:
        """Finalise one open episode's recording as interrupted (``reason`` logged and stored in its
        ``outcome`` property); the others stay open. No-op for an episode that is not open."""
        with self._lock:
            self._close_open(reason, only=episode)

    def _close_open(self, reason: str, only: int | None = None) -> None:
        for index, ep in list(self._episodes.items()):
            if only is not None and index != only:
                continue
            last = ep.last_step
            step = last.step if last else 0
            chunk = ep.chunk.chunk if ep.chunk else 0
            times = {s.STEP: step, s.CHUNK: chunk, s.SIM_TIME: step * ep.started.control_dt, s.MCMC_ITER: chunk * ep.stride}
            ep.row(s.EVENTS, CHUNK_TIMES, _text_log).add(times, level="ERROR", text=f"episode {ep.started.episode}: {reason}")
            ep.rec.send_property("outcome", rr.AnyValues(interrupted=reason))
            ep.close()
            del self._episodes[index]

    # -- per chunk ----------------------------------------------------------------------------------

    def _config_changed(self, e: ConfigChanged) -> None:
        ep = self._episodes.get(e.episode)
        if ep is None:
            return
        # mcmc_iter = chunk * stride + k stays non-overlapping if the stride only grows
        ep.stride = max(ep.stride, int(e.config.get("n_mcmc", 1) or 1))
        times = {s.STEP: e.step, s.CHUNK: e.chunk, s.SIM_TIME: e.step * ep.started.control_dt, s.MCMC_ITER: e.chunk * ep.stride}
        changes = ", ".join(f"{name} {old!r} -> {new!r}" for name, (old, new) in e.changes.items())
        ep.row(s.EVENTS, CHUNK_TIMES, _text_log).add(times, level="WARN",
            text=f"chunk {e.chunk} at step {e.step}: settings changed to {e.method}: {changes or 'same values'}")  # fmt: skip
        ep.row(s.CONFIG, CHUNK_TIMES, _text_document).add(times, text=json.dumps({"method": e.method, "config": e.config}))

    def _chunk(self, e: ChunkDecided) -> None:
        ep = self._episodes.get(e.episode)
        if ep is None:
            return
        ep.chunk = e
        ep.chunk_steps.append(e.step)
        a, d = e.actions.shape
        ep.chunk_entropy = e.entropy.reshape(a, d) if e.entropy.size == a * d else np.full((a, 1), e.entropy.mean())
        first_iter = e.chunk * ep.stride
        times = {s.STEP: e.step, s.CHUNK: e.chunk, s.SIM_TIME: e.step * ep.started.control_dt, s.MCMC_ITER: first_iter}
        n = len(e.cut)
        system = "System 2" if e.gate_fired else "System 1"
        text = f"chunk {e.chunk} at step {e.step}: {system} (gate {e.gate_value:.3f} {'>' if e.gate_fired else '<='} gamma {e.gamma:.3f})"
        if e.gate_fired:
            text += f"; {n} proposals, {int(e.accepted.sum())} accepted; {'changed' if e.changed else 'kept'} the greedy chunk"
        ep.row(s.EVENTS, CHUNK_TIMES, _text_log).add(times, text=text, level="INFO")
        ep.row(s.LATENCY, CHUNK_TIMES, _scalars).add(times, v=[e.system1_ms, e.system2_ms])
        ep.row(s.CHUNK_DECISION, CHUNK_TIMES, _chunk_decision).add(
            times, tokens=e.tokens, greedy_tokens=e.greedy_tokens, actions=e.actions.reshape(-1),
            greedy_actions=e.greedy_actions.reshape(-1), entropy=e.entropy, gate_value=e.gate_value, gamma=e.gamma,
            gate_fired=bool(e.gate_fired), changed=e.changed, n_proposals=n)  # fmt: skip
        if e.sim_state is not None:
            ep.row(s.SIM_STATE, CHUNK_TIMES, _sim_state).add(times, state=e.sim_state, episode_seed=ep.started.seed,
                                                             decoder_seed=-1 if e.decoder_seed is None else e.decoder_seed)  # fmt: skip
        if e.executed_path is not None:
            ep.row(s.GHOST_EXECUTED, CHUNK_TIMES, _strips).add(times, strips=[e.executed_path], colors=[EXECUTED_RGBA])
            changed = e.changed and e.greedy_path is not None
            ep.row(s.GHOST_GREEDY, CHUNK_TIMES, _strips).add(times, strips=[e.greedy_path] if changed else [],
                                                             colors=[GREEDY_RGBA] if changed else [])  # fmt: skip
        ghosts = e.ghost_paths if e.ghost_paths is not None and len(e.ghost_paths) == n else None
        colors = [ACCEPTED_RGBA if ok else REJECTED_RGBA for ok in e.accepted]
        if e.executed_path is not None:
            ep.row(s.GHOST_PROPOSALS, CHUNK_TIMES, _strips).add(times, strips=list(ghosts) if ghosts is not None else [],
                                                                colors=colors if ghosts is not None else [])  # fmt: skip
        if n:
            proposal = ep.row(s.PROPOSAL, CHUNK_TIMES, _proposal)
            accept, logp, accepted = (ep.row(p, CHUNK_TIMES, _scalars) for p in (s.ACCEPT_PROB, s.LOGP, s.ACCEPTED))
            chain = ep.row(s.GHOST_CHAIN, CHUNK_TIMES, _strips) if ghosts is not None else None
            for k in range(n):
                t = times | {s.MCMC_ITER: first_iter + k}
                proposal.add(t, iteration=k, tokens=e.proposals[k], actions=e.proposal_actions[k].reshape(-1),
                             cut=e.cut[k], logp_new=e.logp_new[k], logp_old=e.logp_old[k], logq_fwd=e.logq_fwd[k],
                             logq_rev=e.logq_rev[k], accept_prob=e.accept_prob[k], accepted=bool(e.accepted[k]))  # fmt: skip
                accept.add(t, v=e.accept_prob[k])
                logp.add(t, v=[e.logp_new[k], e.logp_old[k]])
                accepted.add(t, v=float(e.accepted[k]))
                if chain is not None and ghosts is not None:
                    chain.add(t, strips=[ghosts[k]], colors=[colors[k]])
        # The world at the decision, on the mcmc_iter timeline, so scrubbing a chain keeps the scene in place.
        if ep.last_step is not None:
            self._chain_world(ep, ep.last_step, first_iter)
        else:
            ep.pending_chain_start = first_iter
        self._maybe_flush(ep)

    def _chain_world(self, ep: _Episode, step: StepTaken, mcmc_iter: int) -> None:
        t: dict[str, float | int] = {s.MCMC_ITER: mcmc_iter}
        for b, path in enumerate(ep.body_paths[1:], start=1):
            w, x, y, z = step.body_quat[b]
            ep.row(path, CHAIN_TIMES, _transforms).add(t, t=step.body_pos[b], q=(x, y, z, w))
        ep.row(s.EE, CHAIN_TIMES, _points).add(t, p=step.ee_pos)

    # -- per step -----------------------------------------------------------------------------------

    def _step(self, e: StepTaken) -> None:
        ep = self._episodes.get(e.episode)
        if ep is None:
            return
        c = ep.chunk
        chunk_index = c.chunk if c else 0
        times = {s.STEP: e.step, s.CHUNK: chunk_index, s.SIM_TIME: e.step * ep.started.control_dt}
        pos, quat = e.body_pos, e.body_quat
        for b, path in enumerate(ep.body_paths[1:], start=1):
            w, x, y, z = quat[b]
            ep.row(path, STEP_TIMES, _transforms).add(times, t=pos[b], q=(x, y, z, w))
        ep.row(s.EE, STEP_TIMES, _points).add(times, p=e.ee_pos)
        ep.row(s.ACTION, STEP_TIMES, _scalars).add(times, v=e.action)
        ep.row(s.STATE, STEP_TIMES, _scalars).add(times, v=e.state)
        # Task signals an env does not have (None) are left out of the recording, not written as zeros.
        if e.progress is not None:
            ep.row(s.PROGRESS, STEP_TIMES, _scalars).add(times, v=e.progress)
        if e.subgoal_distance is not None:
            ep.row(s.SUBGOAL_DISTANCE, STEP_TIMES, _scalars).add(times, v=e.subgoal_distance)
        if e.subgoal_index is not None:
            ep.row(s.SUBGOAL_INDEX, STEP_TIMES, _scalars).add(times, v=float(e.subgoal_index))
        if c is not None:
            j = min(max(e.step - c.step, 0), len(ep.chunk_entropy) - 1)
            ep.row(s.ENTROPY, STEP_TIMES, _scalars).add(times, v=ep.chunk_entropy[j])
            ep.row(s.GATE_VALUE, STEP_TIMES, _scalars).add(times, v=c.gate_value)
            ep.row(s.GAMMA, STEP_TIMES, _scalars).add(times, v=c.gamma)
            ep.row(s.GATE_SYSTEM, STEP_TIMES, _scalars).add(times, v=float(c.gate_fired))
        if e.subgoal is not None and e.subgoal != ep.subgoal:
            ep.subgoal = e.subgoal
            ep.row(s.EVENTS, CHUNK_TIMES, _text_log).add(times | {s.MCMC_ITER: chunk_index * ep.stride},
                                                         text=f"step {e.step}: subgoal {e.subgoal_index}: {e.subgoal}", level="INFO")  # fmt: skip
        if e.image is not None:
            ep.row(s.CAMERA, STEP_TIMES, _jpeg).add(times, jpeg=self._encode_jpeg(e.image))
        if ep.pending_chain_start is not None:
            self._chain_world(ep, e, ep.pending_chain_start)
            ep.pending_chain_start = None
        ep.last_step = e
        ep.steps_buffered += 1
        self._maybe_flush(ep)

    # -- helpers ------------------------------------------------------------------------------------

    def _flush_when_idle(self) -> None:
        while not self._stop.wait(self.flush_seconds / 2):
            with self._lock:
                for ep in self._episodes.values():
                    self._maybe_flush(ep, idle_only=True)

    def _maybe_flush(self, ep: _Episode, idle_only: bool = False) -> None:
        now = time.monotonic()
        due = now - ep.last_flush >= self.flush_seconds
        if idle_only:
            due = due and any(len(rows) for rows in ep.rows.values())
        if ep.steps_buffered >= self.flush_steps or due:
            ep.send()
            ep.rec.flush(timeout_sec=0.0)  # start writing now; do not wait for the file
            ep.last_flush = now

    def _encode_jpeg(self, image: np.ndarray) -> bytes:
        import cv2

        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(image[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        return buf.tobytes()

    def _properties(self, e: EpisodeStarted) -> dict[str, Any]:
        return {
            "schema_version": s.SCHEMA_VERSION,
            "run_id": self.run_id,
            "episode": e.episode,
            "seed": e.seed,
            "task": e.task,
            "instruction": e.instruction,
            "method": e.method,
            "policy": e.policy,
            "config": json.dumps(e.config, default=str, sort_keys=True),
            "control_dt": e.control_dt,
            "scene": e.scene,
            "model_hash": e.model_hash,
            **({"stop_token": e.stop_token} if e.stop_token is not None else {}),  # variable-length chunks only
            **({"tokens_per_action": e.tokens_per_action} if e.stop_token is not None and e.tokens_per_action is not None else {}),
            **(e.decided_with.as_properties() if e.decided_with is not None else {}),  # the determinism contract
            "package_version": capsviz.__version__,
            "git_commit": git_commit(),
            **self.properties,
        }
