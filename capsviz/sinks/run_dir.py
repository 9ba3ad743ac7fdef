"""A run directory's files, as sinks: one ``.rrd`` per episode (``RunRecorder``), ``results.json`` and
``results.parquet`` (``ResultsTable`` over ``ResultsFile``), ``progress.log`` (``ProgressLog``), and the
stages the loop hands its events to (``RecordingRun``: in this process or behind a ``ProcessSink``).

The recording process unpickles ``RunRecorder`` from here, so this module must not import torch.
"""

from __future__ import annotations

import errno
import fcntl
import json
import math
import os
import shlex
import socket
import sys
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from capsviz.runtime.events import ChunkDecided, EpisodeEnded, EpisodeStarted, Event, StepTaken
from capsviz.trace.schema import EPISODE_GLOB, JOURNAL_GLOB, episode_file

RESULTS_JSON = "results.json"
RESULTS_PARQUET = "results.parquet"
PROGRESS_LOG = "progress.log"
LOCK = ".capsviz-driver.lock"
"""Held (``lockf``) by the one process writing a run directory, with its host, pid and command in it."""


def recording_id(run_id: str, episode: int) -> str:
    """The Rerun recording id of episode ``episode`` of run ``run_id`` (distinct per run and episode)."""
    return str(uuid.uuid5(uuid.NAMESPACE_URL, f"capsviz/{run_id}/episode/{episode}"))


@dataclass(frozen=True)
class RunRecorder:
    """Makes the ``RerunSink`` of a run: one ``.rrd`` per episode in ``out``, the blueprint embedded; with
    ``ghosts``, behind a ``GhostPaths`` stage that rolls out the ghost paths from the MuJoCo states the
    loop attaches to each decision (``ChunkDecided.sim_state``), so that the roll-outs run where the recording is made. Picklable, so
    that it can be made in the recording process."""

    out: Path
    run_id: str
    cameras: bool = False
    ghosts: bool = False
    results: dict[str, Any] | None = None
    """The ``info`` of the run's results table: with it, the recorder also keeps ``results.json`` (a
    ``ResultsTable`` stage behind the ``RerunSink``), so the table is written where the files are made."""
    ghost_horizon: int | None = None
    """Control steps the ghost paths cover (``GhostPaths``); None: the chunk alone."""
    properties: dict[str, Any] | None = None
    """Extra entries of every recording's ``capsviz`` property (``capsviz branch`` names the parent here)."""

    def __call__(self) -> Any:  # RerunSink, behind its stages
        import rerun as rr

        from capsviz.sinks import APPLICATION_ID, DefaultBlueprint, GhostPaths, RerunSink, build_blueprint

        blueprint = DefaultBlueprint(build_blueprint(cameras=self.cameras), APPLICATION_ID)

        def open_recording(e: EpisodeStarted) -> rr.RecordingStream:
            rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id(self.run_id, e.episode))
            blueprint.save(rec, self.out / episode_file(e.episode))
            return rec

        sink: Any = RerunSink(open_recording, run_id=self.run_id, flush_seconds=1.0, background_flush=True, properties=self.properties, storage=self.out)
        if self.results is not None:  # go on with the table on disk (made again after a recording process died)
            table = ResultsFile.read(self.out) if (self.out / RESULTS_JSON).is_file() else ResultsFile(self.out, dict(self.results))
            sink = ResultsTable(sink, table)
        return GhostPaths(sink, self.ghost_horizon) if self.ghosts else sink


class RunDirError(OSError):
    """The run directory cannot be used; the message is one line naming it and the fix."""


class RunExistsError(RunDirError, FileExistsError):
    """The run directory exists and is not empty (pass ``overwrite=True`` to replace its recordings)."""


class RunBusyError(RunDirError):
    """Another process holds the run directory's lock."""


class RunLock:
    """A run directory's lock (``lockf`` on ``LOCK``), taken before anything there is written or removed;
    released when the process ends, however it ends (a second writer is refused, naming the holder)."""

    def __init__(self, out: Path) -> None:
        self.path, self._fd = out / LOCK, -1

    @staticmethod
    def check_free(out: Path) -> None:
        """Raise ``RunBusyError`` if a process holds ``out``'s lock (creates nothing)."""
        try:
            fd = os.open(out / LOCK, os.O_RDWR)
        except OSError:
            return
        try:
            _lock_or_raise(fd, out)
            fcntl.lockf(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)

    def acquire(self) -> None:
        """Take the lock (creating ``LOCK``) and write this process's host, pid and command in it; raises
        ``RunBusyError``."""
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            _lock_or_raise(fd, self.path.parent)
        except BaseException:
            os.close(fd)
            raise
        os.ftruncate(fd, 0)
        ours = sys.argv and Path(sys.argv[0]).name in ("capsviz", "__main__.py")  # the console script or python -m capsviz
        command = shlex.join(["capsviz", *sys.argv[1:]] if ours else sys.argv)
        os.write(fd, f"{socket.gethostname()} {os.getpid()} {command}\n".encode())
        self._fd = fd

    def release(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)  # closing releases the lock
            self._fd = -1


def _lock_or_raise(fd: int, out: Path) -> None:
    try:
        fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        if exc.errno not in (errno.EACCES, errno.EAGAIN):
            raise RunDirError(f"cannot lock run directory {out}: {exc.strerror or exc}") from None
        holder = os.pread(fd, 1000, 0).decode(errors="replace").strip().split(" ", 2)
        who = f" (pid {holder[1]} on {holder[0]}{': ' + holder[2] if len(holder) == 3 else ''})" if len(holder) >= 2 else ""
        raise RunBusyError(f"run directory {out} is in use by another capsviz process{who}; wait for it to end or use another --out") from None


_HELD: dict[Path, RunLock] = {}
"""The run directories this process prepared and is writing (``prepare_run_dir`` to ``release_run_dir``)."""


def release_run_dir(out: Path) -> None:
    """Release the lock ``prepare_run_dir`` took on ``out`` (the run in it ended); nothing when not held."""
    lock = _HELD.pop(out.resolve(), None)
    if lock is not None:
        lock.release()


def is_empty_run_dir(out: Path) -> bool:
    """Whether ``out`` holds nothing but a run lock (a missing directory is empty)."""
    return not out.is_dir() or not any(p.name != LOCK for p in out.iterdir())


def run_files(out: Path) -> list[Path]:
    """What a run writes in ``out`` (and ``overwrite`` removes)."""
    named = [out / RESULTS_JSON, out / RESULTS_PARQUET, out / PROGRESS_LOG, out / f".{RESULTS_JSON}.tmp"]
    return [*sorted(out.glob(EPISODE_GLOB)), *sorted(out.glob(JOURNAL_GLOB)), *(p for p in named if p.exists() or p.is_symlink())]


def make_writable(out: Path) -> None:
    """Create the run directory ``out`` (and its parents) and check that this process can write in it (a
    file is made and removed there).

    Raises:
        RunDirError: ``out`` cannot be created or written.
    """
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".capsviz-write-test-{os.getpid()}"
        probe.write_bytes(b"x")
        probe.unlink()
    except OSError as exc:
        raise RunDirError(f"cannot write in run directory {out}: {exc.strerror or exc}") from None


def prepare_run_dir(out: Path, overwrite: bool, *, resume: bool = False) -> Path:
    """Create and lock ``out`` (until ``release_run_dir``, or the end of this process); refuse a non-empty
    one unless ``overwrite``, which removes only what a run writes, or ``resume`` (the run in it goes on:
    nothing is removed here; ``capsviz.apps.resume.recover`` sorts out what it left).

    Everything is checked before anything is removed: that no other process holds the directory
    (``RunLock``), that it is one this process can write in (a file is made and removed there) and that
    every file to replace is a file.

    Raises:
        RunBusyError: another process is writing in ``out``.
        RunExistsError: ``out`` is not empty and not ``overwrite``, or is not a directory.
        RunDirError: ``out`` cannot be created or written, or holds a directory where a run writes a file.
    """
    if out.exists() and not out.is_dir():
        raise RunExistsError(f"{out} exists and is not a directory")
    if resume and overwrite:
        raise ValueError("prepare_run_dir: resume and overwrite exclude each other")
    if out.is_dir():
        RunLock.check_free(out)
        _replaceable(out, overwrite or resume)  # refused before anything is written, the lock file included
    make_writable(out)
    key = out.resolve()
    if key not in _HELD:
        lock = RunLock(out)
        lock.acquire()
        _HELD[key] = lock
    existing = _replaceable(out, overwrite or resume)  # again under the lock: another writer may have come in between
    if resume:
        return out
    try:
        for path in existing:
            path.unlink()
    except OSError as exc:
        raise RunDirError(f"cannot remove {exc.filename} from run directory {out}: {exc.strerror or exc}") from None
    return out


def not_empty_text(out: Path) -> str:
    """The refusal of a non-empty ``out``, naming the way on: ``--resume`` where it holds a stopped run."""
    stopped = (out / RESULTS_JSON).is_file()
    on = "pass --resume to go on with its run, or --overwrite to replace its recordings" if stopped else "pass --overwrite to replace its recordings"
    return f"run directory {out} is not empty; {on}"


def _replaceable(out: Path, overwrite: bool) -> list[Path]:
    """What ``prepare_run_dir`` removes from the directory ``out``; raises where it must refuse."""
    if not is_empty_run_dir(out) and not overwrite:
        raise RunExistsError(not_empty_text(out))
    existing = run_files(out)
    if bad := [p for p in existing if p.is_dir() and not p.is_symlink()]:
        raise RunDirError(f"{bad[0]} is a directory; --overwrite replaces only files: move it away")
    return existing


def _nan_to_none(x: float) -> float | None:
    return None if isinstance(x, float) and math.isnan(x) else x


def episode_row(end: EpisodeEnded, latencies: list[float], file: str, recording_id: str) -> dict[str, Any]:
    """One ``per_episode`` row of the results table."""
    lat = np.asarray(latencies or [math.nan])
    return {
        "episode_ix": end.episode,
        "seed": end.seed,
        "success": None if end.success is None else bool(end.success),  # None: the env has no success signal
        "steps": end.steps,
        "chunks": end.chunks,
        "gated_chunks": end.gated_chunks,
        "trigger_rate": end.trigger_rate,
        "proposals": end.proposals,
        "accepted": end.accepted,
        "acceptance": _nan_to_none(end.acceptance),
        "changed_chunks": end.changed_chunks,
        "decision_ms": end.decision_ms,
        "latency_ms_mean": _nan_to_none(float(np.mean(lat))),
        "latency_ms_p50": _nan_to_none(float(np.median(lat))),
        "latency_ms_max": _nan_to_none(float(np.max(lat))),
        "wall_seconds": end.wall_seconds,
        "end_reason": end.reason.code.value,
        "end_step": end.reason.step,
        "end_text": end.reason.text,
        "end_position": None if end.reason.position is None else list(end.reason.position),
        "file": file,
        "recording_id": recording_id,
    }


def aggregate(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Aggregates over the finished episodes (lerobot-eval names where it has one: ``pc_success``)."""
    n = len(rows)
    known = sum(r["success"] is not None for r in rows)  # pc_success only when every episode reports success
    chunks = sum(r["chunks"] for r in rows)
    proposals = sum(r["proposals"] for r in rows)
    return {
        "n_episodes": n,
        "pc_success": 100.0 * sum(bool(r["success"]) for r in rows) / n if n and known == n else None,
        "avg_steps": sum(r["steps"] for r in rows) / n if n else None,
        "trigger_rate": sum(r["gated_chunks"] for r in rows) / chunks if chunks else None,
        "acceptance": sum(r["accepted"] for r in rows) / proposals if proposals else None,
        "changed_chunk_rate": sum(r["changed_chunks"] for r in rows) / chunks if chunks else None,
        "decision_ms_per_chunk": sum(r["decision_ms"] for r in rows) / chunks if chunks else None,
        "eval_s": sum(r["wall_seconds"] for r in rows),
        "eval_ep_s": sum(r["wall_seconds"] for r in rows) / n if n else None,
    }


class ResultsFile:
    """``results.json`` of a run directory (and ``results.parquet`` on request), rewritten atomically (a
    crash leaves the previous complete table) whenever a row is added.

    Each row is serialised once, when it is added: serialising the whole table at every rewrite grows with
    the run, per episode, in the control loop's process. The file is the same as ``json.dumps(table, indent=2)``.
    """

    def __init__(self, out: Path, info: dict[str, Any]) -> None:
        self.out = out
        self.info = info
        """Written anew at every rewrite (``record`` sets its "interrupted" entry at the end)."""
        self.rows: list[dict[str, Any]] = []
        self._texts: list[str] = []  # each row's part of the file

    @classmethod
    def read(cls, out: Path) -> ResultsFile:
        """The table in ``out``'s ``results.json``, to go on writing it."""
        table = json.loads((out / RESULTS_JSON).read_text())
        results = cls(out, table["info"])
        for row in table["per_episode"]:
            results.rows.append(row)
            results._texts.append(_row_text(row))
        return results

    @classmethod
    def from_rows(cls, out: Path, info: dict[str, Any], rows: list[dict[str, Any]]) -> ResultsFile:
        """A table of ``rows`` (in that order), not yet written."""
        results = cls(out, info)
        results.rows, results._texts = list(rows), [_row_text(row) for row in rows]
        return results

    def add(self, row: dict[str, Any]) -> None:
        """Append one episode's row (or replace its row: an episode finished again from its journal after
        a recording process died) and rewrite the file."""
        same = [i for i, r in enumerate(self.rows) if r["episode_ix"] == row["episode_ix"]]
        if same:
            self.rows[same[0]], self._texts[same[0]] = row, _row_text(row)
        else:
            self.rows.append(row)
            self._texts.append(_row_text(row))
        self.write()

    def table(self) -> dict[str, Any]:
        return {"info": self.info, "aggregated": aggregate(self.rows), "per_episode": self.rows}

    def write(self, *, parquet: bool = False) -> None:
        head = json.dumps({"info": self.info, "aggregated": aggregate(self.rows)}, indent=2)
        rows = "[\n" + ",\n".join(self._texts) + "\n  ]" if self._texts else "[]"
        tmp = self.out / f".{RESULTS_JSON}.tmp"
        try:
            tmp.write_text(f'{head[:-2]},\n  "per_episode": {rows}\n}}')
            os.replace(tmp, self.out / RESULTS_JSON)
        except BaseException:  # a full disk: the previous complete table stays, and no half-written copy
            tmp.unlink(missing_ok=True)
            raise
        if parquet and self.rows:
            import pyarrow as pa
            import pyarrow.parquet as pq

            tmp = self.out / f".{RESULTS_PARQUET}.tmp"
            try:
                pq.write_table(pa.Table.from_pylist(self.rows), tmp)
                os.replace(tmp, self.out / RESULTS_PARQUET)
            except BaseException:
                tmp.unlink(missing_ok=True)
                raise


class ResultsTable:
    """A sink stage: passes every event on to ``sink`` (the run's ``RerunSink``), and once the sink has
    handled an episode's ``EpisodeEnded`` (its file is complete), adds the episode's row to ``results``.

    In ``capsviz record`` it runs in the recording process, beside the files it lists: the control loop's
    process only learns that an episode is finalised."""

    def __init__(self, sink: Callable[[Event], None], results: ResultsFile) -> None:
        self.sink, self.results = sink, results
        self._latency: dict[int, list[float]] = {}  # per episode: each chunk's decision time, ms

    def __call__(self, event: Event) -> None:
        self.sink(event)
        if isinstance(event, ChunkDecided):
            self._latency.setdefault(event.episode, []).append(event.system1_ms + event.system2_ms)
        elif isinstance(event, EpisodeEnded):
            _check_complete(self.results.out / episode_file(event.episode))
            run_id = self.results.info["run_id"]
            self.results.add(episode_row(event, self._latency.pop(event.episode, []), episode_file(event.episode),
                                         recording_id(run_id, event.episode)))  # fmt: skip

    def close(self, reason: str = "interrupted") -> None:
        if hasattr(self.sink, "close"):
            self.sink.close(reason)


def _check_complete(path: Path) -> None:
    """Raise ``OSError`` unless the finalised recording at ``path`` is complete: rerun reports a failed
    write (a full disk) only in its log, and a file is listed only once it is complete."""
    from capsviz.trace.rrd import has_footer

    if not has_footer(path):
        free = os.statvfs(path.parent)
        full = free.f_bavail * free.f_frsize < 1 << 20
        raise OSError(errno.ENOSPC if full else errno.EIO, os.strerror(errno.ENOSPC if full else errno.EIO) +
                      " (the recording was not written completely)", str(path))  # fmt: skip


def _row_text(row: dict[str, Any]) -> str:
    """A row as ``json.dumps(table, indent=2)`` writes it inside the table."""
    return "\n".join("    " + line for line in json.dumps(row, indent=2).splitlines())


class ProgressLog:
    """A sink that says what the control loop did, one JSON line per entry in ``progress.log``: each
    episode's start and end, its step at most every ``every`` seconds, and when its file is complete.

    Each line is one ``write`` to a file opened for appending (no buffer in this process), so a ``kill -9``
    loses none; nothing is fsynced (the promise is about killed processes, not a lost machine). Placed
    after the recorder in the loop's sinks, so that an "ended" line means the episode's end was handed over.
    Lines: ``{"time": unix seconds, "event": "started" | "step" | "ended" | "finalised", "episode": i,
    "step": k}`` (for "ended": the episode's step count).
    """

    def __init__(self, path: Path, *, every: float = 0.1) -> None:
        from capsviz.sinks import SinkProcessError

        self.path, self.every, self._last = path, every, 0.0
        try:
            self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        except OSError as exc:
            raise SinkProcessError(f"cannot write {path}: {exc.strerror or exc}", storage=True) from None

    def __call__(self, event: Event) -> None:
        if isinstance(event, StepTaken):
            now = time.monotonic()
            if now - self._last >= self.every:
                self._last = now
                self._write("step", event.episode, event.step)
        elif isinstance(event, EpisodeStarted):
            self._write("started", event.episode, 0)
        elif isinstance(event, EpisodeEnded):
            self._write("ended", event.episode, event.steps)

    def finalised(self, episode: int) -> None:
        self._write("finalised", episode, None)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def _write(self, kind: str, episode: int, step: int | None) -> None:
        from capsviz.sinks import SinkProcessError

        line = json.dumps({"time": round(time.time(), 4), "event": kind, "episode": episode, "step": step}) + "\n"
        try:
            os.write(self._fd, line.encode())
        except OSError as exc:
            raise SinkProcessError(f"cannot write {self.path}: {exc.strerror or exc}", storage=True) from None


def read_progress(out: Path) -> list[dict[str, Any]]:
    """The entries of ``out``'s ``progress.log`` (a line cut by a crash is left out)."""
    entries = []
    for line in (out / PROGRESS_LOG).read_text().splitlines():
        try:
            entries.append(json.loads(line))
        except json.JSONDecodeError:
            pass
    return entries


class RecordingRun:
    """What ``record`` attaches to the control loop (``sinks``): the run's recorder, in a child process
    (``ProcessSink``, which journals the events in the run directory) or in this one, which writes the
    files and the results table, and the run's ``ProgressLog``.

    Args:
        make_sink: the run's ``RunRecorder`` (with ``results``).
        recorder: "process" runs it in a child process, "loop" in this process.
        on_finalised: called with (episode, success) once the episode's file is complete and listed.
        on_event: called with every event, after the recorder.
        stall_seconds: a recording process silent for this long is taken for stopped (``ProcessSink``).
    """

    def __init__(
        self,
        make_sink: RunRecorder,
        recorder: str = "process",
        *,
        on_finalised: Callable[[int, bool], None] | None = None,
        on_event: Callable[[Event], None] | None = None,
        stall_seconds: float | None = None,
    ) -> None:
        from capsviz.sinks import ProcessSink
        from capsviz.sinks.process import STALL_SECONDS

        if recorder not in ("process", "loop"):
            raise ValueError(f"recorder must be 'process' or 'loop' (got {recorder!r})")
        if make_sink.results is None:
            raise ValueError("RecordingRun needs a RunRecorder with results (the info of the run's results table)")
        self.out, self.recorder, self._on_finalised, self._on_event = make_sink.out, recorder, on_finalised, on_event
        self.progress = ProgressLog(make_sink.out / PROGRESS_LOG)
        try:
            if not (make_sink.out / RESULTS_JSON).exists():  # the empty table, before the recorder starts (a resumed run has its own)
                ResultsFile(make_sink.out, dict(make_sink.results)).write()
        except OSError as exc:
            from capsviz.sinks import SinkProcessError

            raise SinkProcessError(f"cannot write {make_sink.out / RESULTS_JSON}: {exc.strerror or exc}", storage=True) from None
        if recorder == "process":
            self.sink: Any = ProcessSink(make_sink, journal=make_sink.out, on_finalised=self._finalised,
                                         stall_seconds=stall_seconds or STALL_SECONDS)  # fmt: skip
        else:
            self.sink = make_sink()
        self.sinks: list[Callable[[Event], None]] = [self.sink, self.progress, self._on_end]

    def close(self, reason: str) -> ResultsFile:
        """Finalise the open recordings (``reason`` logged in them), wait for them; returns the table.
        Raises ``SinkProcessError`` if the recorder failed (the table on disk is then as far as it got)."""
        try:
            self.sink.close(reason)
        finally:
            self.progress.close()
        return ResultsFile.read(self.out)

    def _finalised(self, episode: int, success: bool) -> None:
        self.progress.finalised(episode)
        if self._on_finalised is not None:
            self._on_finalised(episode, success)

    def _on_end(self, event: Event) -> None:
        if self._on_event is not None:
            self._on_event(event)
        if isinstance(event, EpisodeEnded) and self.recorder == "loop":  # the recorder has finalised the file already
            self._finalised(event.episode, bool(event.success))
