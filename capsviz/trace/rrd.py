"""Read a capsviz ``.rrd`` (schema version 3 or 2, ``docs/recording-schema.md``) back into an ``EpisodeTrace``.

``read_episode(path)`` rebuilds the trace events the loop emitted: ``EpisodeStarted`` from the recording
properties, one ``ChunkDecided`` per ``/caps/chunk`` row (with its ``/caps/system2/proposal`` rows and
ghost paths), one ``StepTaken`` per ``step`` row, and ``EpisodeEnded`` from the ``outcome`` property.
It costs one ``ChunkStore`` and four dataframe queries (static properties, the step, chunk and
``mcmc_iter`` timelines) plus one chunk scan of ``/log/events``, whatever the episode's length.

A file cut short by a crash (no footer) is read up to its last complete message and the trace says so in
``trace.warnings``. Anything that is not a capsviz recording this version understands raises
``RecordingError`` with one line naming the file and the problem.
"""

from __future__ import annotations

import json
import os
import re
import struct
import tempfile
import warnings
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from capsviz.envs.endings import EndReason
from capsviz.runtime.determinism import DecisionSettings
from capsviz.runtime.events import ChunkDecided, ConfigChanged, EpisodeEnded, EpisodeStarted, StepTaken
from capsviz.trace import schema as s
from capsviz.trace.schema import EPISODE_GLOB, JOURNAL_GLOB, JOURNAL_SUFFIX
from capsviz.trace.episode import EpisodeTrace

SUPPORTED_SCHEMA_VERSIONS: frozenset[int] = frozenset({2, 3})
"""Recording schema versions this reader understands (``capsviz.trace.schema.SCHEMA_VERSION`` and older
ones whose layout it still reads)."""


_MAGIC = b"RRF2"
"""FourCC every Rerun 0.41 ``.rrd`` starts with."""
_FOOTER_MAGIC = b"RRF2FOOT"
"""The stream footer a finalised ``.rrd`` ends with (followed by a 4-byte version)."""
_FILE_HEADER = 12
"""FourCC + version + options."""
_MESSAGE_HEADER = struct.Struct("<QQ")
"""Every message: ``kind`` (0 = End, then the footer) and payload length, little-endian u64."""

_SUBGOAL_EVENT = re.compile(r"^step (\d+): subgoal (-?\d+): (.*)$")
"""The ``/log/events`` line the sink writes when the subgoal changes."""


class RecordingError(ValueError):
    """A file that is not a capsviz recording this version can read; the message is one line naming the
    file, the problem and, where there is one, the fix."""


@dataclass(frozen=True)
class RecordingStore:
    """The checked contents of one capsviz ``.rrd``."""

    path: Path
    store: Any
    """``rerun.chunk.ChunkStore`` of its recording (the flushed part, when ``recovered``)."""
    application_id: str
    recording_id: str
    recovered: bool
    """The file had no footer (cut short); ``store`` holds its complete messages."""


# -- public API -------------------------------------------------------------------------------------------


def episode_files(paths: str | Path | Iterable[str | Path]) -> list[Path]:
    """The ``.rrd`` files named by ``paths``: files as given, run directories expanded into their sorted
    ``episode_*.rrd`` files (any ``*.rrd`` when none is named so); a file named twice (directly and through
    its directory, say) is listed once.

    Raises:
        RecordingError: a path does not exist, or a directory holds no ``.rrd``.
    """
    files: list[Path] = []
    seen: set[Path] = set()
    for path, _ in _sources(paths, journals=False):
        if path.resolve() not in seen:
            seen.add(path.resolve())
            files.append(path)
    return files


def _sources(paths: str | Path | Iterable[str | Path], *, journals: bool) -> list[tuple[Path, bool]]:
    """(file, found in a directory) for every ``.rrd`` named by ``paths``; with ``journals``, also every
    hand-over journal (``episode_*.journal``) of a run directory, in episode order with the files."""
    items = [paths] if isinstance(paths, (str, Path)) else list(paths)
    out: list[tuple[Path, bool]] = []
    for item in items:
        path = Path(item)
        if path.is_dir():
            found = sorted(path.glob(EPISODE_GLOB)) or sorted(path.glob("*.rrd"))
            extra = sorted(path.glob(JOURNAL_GLOB)) if journals else []
            if not found and not extra:
                raise RecordingError(f"{path}: no {EPISODE_GLOB} files in this directory; pass a run directory of `capsviz record`")
            out += [(p, True) for p in sorted([*found, *extra], key=lambda p: (p.name.split(".")[0], p.suffix))]
        elif not path.exists():
            raise RecordingError(f"{path}: no such file or directory")
        else:
            out.append((path, False))
    return out


def is_rrd(path: str | Path) -> bool:
    """Whether the file at ``path`` starts with Rerun's ``.rrd`` header (False when it cannot be read)."""
    try:
        with Path(path).open("rb") as f:
            return f.read(len(_MAGIC)) == _MAGIC
    except OSError:
        return False


def has_footer(path: str | Path) -> bool:
    """Whether the ``.rrd`` at ``path`` ends with Rerun's stream footer (it was finalised completely)."""
    path = Path(path)
    size = path.stat().st_size
    with path.open("rb") as f:
        f.seek(max(size - 12, 0))
        return f.read(12)[: len(_FOOTER_MAGIC)] == _FOOTER_MAGIC


def read_run(paths: str | Path | Iterable[str | Path]) -> list[EpisodeTrace]:
    """Every episode of one ``.rrd``, several, or run directories (see ``episode_files``), in file order.

    Raises:
        RecordingError: on the first file that cannot be read (its message names it).
    """
    return [read_episode(path) for path in episode_files(paths)]


def recover_run(paths: str | Path | Iterable[str | Path]) -> tuple[list[EpisodeTrace], list[str]]:
    """Every episode that can be read from ``paths`` (as ``read_run``), and one warning per file left out.

    In a run directory, an episode whose hand-over journal is still there (its recording process was
    killed before it finished the episode, ``capsviz.trace.journal``) is read from the journal, which
    holds all the loop handed over, instead of its cut ``.rrd``; a file of the directory that cannot be
    read is named in a warning and left out. A file named explicitly must be readable; each file is read
    once however often it is named.

    Raises:
        RecordingError: a file named explicitly cannot be read, or nothing at all can.
    """
    from capsviz.trace.journal import read_journal_trace

    traces: list[EpisodeTrace] = []
    problems: list[str] = []
    seen: set[Path] = set()
    sources = _sources(paths, journals=True)
    for i, (path, in_directory) in enumerate(sources):
        key = path.resolve()
        if key in seen:
            continue
        seen.add(key)
        if path.suffix == JOURNAL_SUFFIX:
            cut = path.with_name(path.name.split(".")[0] + ".rrd")
            recorded = cut if (cut.resolve(), True) in {(p.resolve(), d) for p, d in sources[i + 1 :]} else None
            try:
                trace = read_episode(recorded) if recorded is not None else None
            except RecordingError:
                trace = None
            if trace is not None and trace.ended is not None and not trace.warnings:
                continue  # the recording was complete; the process was killed before it removed the journal
            if recorded is not None:
                seen.add(recorded.resolve())  # the cut file the killed recording process was writing: the journal holds more
        try:
            traces.append(read_journal_trace(path) if path.suffix == JOURNAL_SUFFIX else read_episode(path))
        except RecordingError as exc:
            if not in_directory:
                raise
            problems.append(f"{exc}; left out")
    if not traces:
        raise RecordingError(problems[0].removesuffix("; left out") if problems else "no episode to read")
    return traces, problems


def open_recording(path: str | Path) -> RecordingStore:
    """Open and check one capsviz ``.rrd``: its recording's ``ChunkStore`` (also for a file cut short).

    Raises:
        RecordingError: as ``read_episode``.
    """
    path = Path(path)
    store, entry, recovered = _open_store(path)
    _properties(store, path, recovered)
    return RecordingStore(path, store, entry.application_id, entry.recording_id, recovered)


def read_episode(path: str | Path) -> EpisodeTrace:
    """The ``EpisodeTrace`` of one capsviz recording.

    ``trace.ended`` is None when the recording has no outcome (interrupted, or cut short by a crash);
    ``trace.warnings`` says what was recovered. ``StepTaken.image`` is None (camera frames stay in the file).

    Raises:
        RecordingError: missing file, not an ``.rrd``, corrupt, a foreign Rerun recording, or an
            unsupported schema version.
    """
    path = Path(path)
    store, entry, recovered = _open_store(path)
    paths = {str(p) for p in store.schema().entity_paths()}
    timelines = {_index_name(c) for c in store.schema().index_columns()}
    props = _properties(store, path, recovered)
    started, body_entities, guessed = _started(props, paths, path)
    trace = EpisodeTrace(started, source=str(path), recording_id=entry.recording_id,
                         schema_version=int(_one(props, f"property:{s.PROPERTY}:schema_version")))  # fmt: skip
    branch = lambda name, default: _one(props, f"property:{s.PROPERTY}:{name}", default)  # noqa: E731
    trace.parent_recording_id, trace.branch_label = str(branch("parent_recording_id", "")), str(branch("branch", ""))
    trace.branch_chunk, trace.branch_step = int(branch("branch_chunk", -1)), int(branch("branch_step", -1))
    if guessed:
        trace.warnings.append(f"{path}: neither the recorded scene {started.scene or '(none)'} nor the bundled {started.task!r} "
                              "scene matches the recorded bodies; body names and order come from the /world/bodies entities")  # fmt: skip

    steps = _read_steps(store, started, body_entities, paths, timelines)
    action_dim = _action_dim(steps, started)
    trace.chunks = _read_chunks(store, started, action_dim, paths, timelines)
    changes = _subgoal_changes(store, paths)
    trace.steps = _build_steps(steps, started, changes)
    trace.config_changes = _config_changes(store, started, paths)
    for step in trace.steps:
        if step.subgoal_index is not None:
            trace.subgoals.setdefault(step.subgoal_index, step.subgoal or "")

    if "property:outcome:success" in props or "property:outcome:steps" in props:  # no success: an env without the signal
        trace.ended = _ended(props, started)
    elif "property:outcome:interrupted" in props:
        trace.warnings.append(f"{path}: the episode was {_one(props, 'property:outcome:interrupted')} after "
                              f"{trace.n_steps} steps; its outcome is unknown")  # fmt: skip
    if recovered:
        trace.warnings.append(f"{path}: the file has no footer (cut short, e.g. by a crash or kill -9): recovered up to its "
                              f"last flushed chunk: {trace.n_steps} steps, {len(trace.chunks)} chunks"
                              f"{'' if trace.ended else ', no outcome'}")  # fmt: skip
    elif trace.ended is None and "property:outcome:interrupted" not in props:
        trace.warnings.append(f"{path}: no outcome recorded (the episode had not ended): {trace.n_steps} steps")
    if trace.n_steps < len(steps["step"]):
        trace.warnings.append(f"{path}: steps are not contiguous from 0; kept the first {trace.n_steps} of {len(steps['step'])}")
    return trace


# -- opening and checking the file ------------------------------------------------------------------------


def _open_store(path: Path) -> tuple[Any, Any, bool]:
    """(the collected ``ChunkStore`` of the file's capsviz recording, its ``StoreEntry``, whether it had to
    be recovered)."""
    from rerun.chunk import RrdReader

    if not path.exists():
        raise RecordingError(f"{path}: no such file")
    if not path.is_file():
        raise RecordingError(f"{path}: not a file (pass an .rrd file or a run directory)")
    size = path.stat().st_size
    with path.open("rb") as f:
        head = f.read(len(_MAGIC))
        f.seek(max(size - 12, 0))
        tail = f.read(12)
    if head != _MAGIC:
        what = "it is empty" if size == 0 else f"it does not start with Rerun's {_MAGIC.decode()} header"
        raise RecordingError(f"{path}: not an .rrd file ({what})")
    has_footer = tail[: len(_FOOTER_MAGIC)] == _FOOTER_MAGIC
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*no footer.*")  # RrdReader warns on every footer-less file
        try:
            reader = RrdReader(str(path))
            entries = reader.recordings()
            store = reader.stream().collect()
        except (RuntimeError, ValueError) as exc:
            if has_footer and "no recording store" in str(exc).lower():
                raise RecordingError(f"{path}: the .rrd holds no recording (a blueprint only?)") from None
            if has_footer:
                raise RecordingError(f"{path}: corrupt .rrd ({_first_line(exc)}); re-record it") from None
            # Cut inside a message: keep the complete messages before it.
            entries, store = _read_prefix(path, exc)
    return store, _check_recording(path, entries), not has_footer


def _read_prefix(path: Path, error: Exception) -> tuple[list[Any], Any]:
    """(recordings, store) of the longest prefix of ``path`` made of complete messages."""
    from rerun.chunk import RrdReader

    end = _complete_prefix(path)
    if end <= _FILE_HEADER:
        raise RecordingError(f"{path}: cut short before its first complete message ({_first_line(error)}); nothing to recover")
    fd, tmp = tempfile.mkstemp(suffix=".rrd", prefix="capsviz-recovered-")
    try:
        with os.fdopen(fd, "wb") as out, path.open("rb") as f:
            out.write(f.read(end))
        try:
            reader = RrdReader(tmp)
            return reader.recordings(), reader.stream().collect()
        except (RuntimeError, ValueError) as exc:
            raise RecordingError(f"{path}: cut short before any recording data was flushed ({_first_line(exc)}); nothing to recover") from None
    finally:
        os.unlink(tmp)


def _complete_prefix(path: Path) -> int:
    """Byte length of the file header plus every complete message before the first cut (or End)."""
    size = path.stat().st_size
    offset = _FILE_HEADER
    with path.open("rb") as f:
        while offset + _MESSAGE_HEADER.size <= size:
            f.seek(offset)
            kind, length = _MESSAGE_HEADER.unpack(f.read(_MESSAGE_HEADER.size))
            end = offset + _MESSAGE_HEADER.size + length
            if kind == 0 or end > size:  # End (the footer follows) or a message cut short
                break
            offset = end
    return offset


def _check_recording(path: Path, entries: list[Any]) -> Any:
    """The one capsviz ``StoreEntry`` of the file."""
    if not entries:
        raise RecordingError(f"{path}: the .rrd holds no recording")
    ids = {e.application_id for e in entries}
    if ids == {s.COMPARE_APPLICATION_ID}:
        raise RecordingError(f"{path}: a comparison of two runs written by `capsviz inspect --merge-out`; open it with "
                             f"`rerun {path}`, or inspect the recordings it was made from")  # fmt: skip
    if s.APPLICATION_ID not in ids:
        raise RecordingError(f"{path}: a foreign Rerun recording (application id {', '.join(sorted(map(repr, ids)))}), "
                             f"not one of capsviz ({s.APPLICATION_ID!r}); open it in the Rerun viewer instead")  # fmt: skip
    if len(entries) > 1:
        raise RecordingError(f"{path}: holds {len(entries)} recordings; capsviz writes one episode per file")
    return entries[0]


def _properties(store: Any, path: Path, recovered: bool = False) -> dict[str, Any]:
    """The static properties row (``property:<name>:<field>`` -> list), after the schema version check."""
    table = store.reader(index=None, contents=["/__properties/**"]).to_arrow_table()
    props = table.to_pylist()[0] if table.num_rows else {}
    props = {k: v for k, v in props.items() if v is not None}
    key = f"property:{s.PROPERTY}:schema_version"
    if key not in props and recovered:
        raise RecordingError(f"{path}: cut short before its recording properties were flushed; nothing to recover")
    if key not in props:
        raise RecordingError(f"{path}: not a capsviz recording (application id {s.APPLICATION_ID!r} but no {key}); "
                             "record it with `capsviz record`")  # fmt: skip
    version = int(props[key][0])
    if version not in SUPPORTED_SCHEMA_VERSIONS:
        reads = ", ".join(map(str, sorted(SUPPORTED_SCHEMA_VERSIONS)))
        fix = "upgrade capsviz" if version > max(SUPPORTED_SCHEMA_VERSIONS) else "re-record it with this capsviz"
        raise RecordingError(f"{path}: unsupported schema version {version} (this capsviz reads {reads}); {fix}")
    return props


def _one(props: dict[str, Any], key: str, default: Any = None) -> Any:
    value = props.get(key)
    return default if not value else value[0]


def _started(props: dict[str, Any], paths: set[str], path: Path) -> tuple[EpisodeStarted, list[str], bool]:
    """The ``EpisodeStarted``, the entity path of every body (in body id order), and whether the body
    names had to be guessed from the entity paths."""
    p = lambda name, default=None: _one(props, f"property:{s.PROPERTY}:{name}", default)
    task, scene = str(p("task", "")), str(p("scene", ""))
    config = json.loads(p("config", "{}") or "{}")
    names, guessed = _body_names(task, scene, paths)
    stop, per_action = p("stop_token"), p("tokens_per_action")  # absent: fixed-length chunks; all of a chunk's actions its own
    started = EpisodeStarted(episode=int(p("episode", 0)), seed=int(p("seed", 0)), task=task, instruction=str(p("instruction", "")), method=str(p("method", "")),
                             config=config, policy=str(p("policy", "")), scene=scene, control_dt=float(p("control_dt", 0.0)), body_names=names,
                             model_hash=str(p("model_hash", "")), stop_token=None if stop is None else int(stop),
                             tokens_per_action=None if per_action is None else int(per_action),
                             decided_with=DecisionSettings.from_properties(p))  # fmt: skip
    return started, s.body_paths(names), guessed


def _body_names(task: str, scene: str, paths: set[str]) -> tuple[tuple[str, ...], bool]:
    """MuJoCo body names in id order: from the recorded scene file, else the bundled task's scene, else
    (order unknown) the ``/world/bodies/*`` entities. A scene whose bodies do not match the recorded
    entities is skipped."""
    moving = {p for p in paths if p.startswith(s.BODIES + "/") and p.count("/") == 3}
    for candidate in _scene_candidates(task, scene):
        try:
            from capsviz.sim import load_mjcf

            model = load_mjcf(candidate)
        except Exception:  # noqa: BLE001 - a missing or broken scene just moves on to the next source
            continue
        names = tuple(model.body(b).name for b in range(model.nbody))
        if not moving or set(s.body_paths(names)[1:]) == moving:
            return names, False
    # Fallback: the world body, then the moving bodies in name order.
    parts = sorted({p.split("/")[3] for p in paths if p.startswith(s.BODIES + "/")})
    world = next((b for b in parts if f"{s.BODIES}/{b}" not in moving), "world")
    return (world, *[b for b in parts if f"{s.BODIES}/{b}" in moving]), True


def _scene_candidates(task: str, scene: str) -> list[str]:
    out = [scene] if scene and Path(scene).is_file() else []
    try:
        from capsviz.envs import env_class
        from capsviz.sim import scene_path

        out.append(str(scene_path(env_class(task).scene_name)))
    except Exception:  # noqa: BLE001 - unknown task: no bundled scene
        pass
    return out


def _ended(props: dict[str, Any], started: EpisodeStarted) -> EpisodeEnded:
    o = lambda name, default=0: _one(props, f"property:outcome:{name}", default)
    reason = {k: o(k, None) for k in ("end_reason", "end_step", "end_text", "end_subject", "end_ended_episode")}
    reason["end_position"] = props.get("property:outcome:end_position")  # the whole [3] list, not its first value
    success = None if "property:outcome:success" not in props else bool(o("success", False))  # None: no success signal
    return EpisodeEnded(episode=started.episode, seed=started.seed, success=success, steps=int(o("steps")), chunks=int(o("chunks")),
                        gated_chunks=int(o("gated_chunks")), proposals=int(o("proposals")), accepted=int(o("accepted")), changed_chunks=int(o("changed_chunks")),
                        decision_ms=float(o("decision_ms", 0.0)), wall_seconds=float(o("wall_seconds", 0.0)),
                        reason=EndReason.from_fields({k: v for k, v in reason.items() if v is not None}))  # fmt: skip


# -- the four timelines -----------------------------------------------------------------------------------


def _index_name(column: Any) -> str:
    text = str(column)
    return text.split("timeline:", 1)[1].rstrip(")") if "timeline:" in text else text


def _query(store: Any, index: str, entities: list[str], paths: set[str], timelines: set[str]) -> pa.Table | None:
    present = [e for e in entities if e in paths]
    if index not in timelines or not present:
        return None
    return store.reader(index=index, contents=present, include_semantically_empty_columns=True).to_arrow_table()


def _read_steps(store: Any, started: EpisodeStarted, bodies: list[str], paths: set[str], timelines: set[str]) -> dict[str, Any]:
    """Per-step arrays, ``[T, ...]`` over the rows that have an action."""
    entities = [s.ACTION, s.STATE, s.EE, s.PROGRESS, s.SUBGOAL_DISTANCE, s.SUBGOAL_INDEX, *bodies[1:]]
    table = _query(store, s.STEP, entities, paths, timelines)
    action_col = s.column(s.ACTION, "scalars")
    if table is None or action_col not in table.column_names:
        return {"step": np.zeros(0, np.int64)}
    table = table.filter(pc.is_valid(table.column(action_col)))
    steps = table.column(s.STEP).to_numpy()
    n = len(steps)
    d = _width(table.column(action_col))
    out: dict[str, Any] = {"step": steps, "action": _fixed(table.column(action_col), d, np.float32)}
    out["state"] = _fixed(_col(table, s.column(s.STATE, "scalars")), None, np.float32, n)
    out["ee"] = _fixed(_col(table, s.column(s.EE, "positions")), 3, np.float64, n, depth=2)
    for key, path in (("progress", s.PROGRESS), ("distance", s.SUBGOAL_DISTANCE), ("subgoal", s.SUBGOAL_INDEX)):
        column = _col(table, s.column(path, "scalars"))
        # a signal the env did not have was not recorded: None in every step, not NaN
        out[key] = None if column is None else _fixed(column, 1, np.float64, n)[:, 0]
    nbody = len(bodies)
    pos = np.zeros((n, nbody, 3))
    quat = np.zeros((n, nbody, 4))
    quat[:, :, 0] = 1.0  # identity (w, x, y, z): body 0, and any body without a transform
    for b, body in enumerate(bodies[1:], start=1):
        t = _col(table, s.column(body, "translation"))
        q = _col(table, s.column(body, "quaternion"))
        if t is not None:
            pos[:, b] = _fixed(t, 3, np.float64, n, depth=2, fill=0.0)
        if q is not None:
            xyzw = _fixed(q, 4, np.float64, n, depth=2, fill=np.nan)
            ok = ~np.isnan(xyzw).any(axis=1)
            quat[ok, b] = xyzw[ok][:, [3, 0, 1, 2]]
    out["pos"], out["quat"] = pos, quat
    return out


def _action_dim(steps: dict[str, Any], started: EpisodeStarted) -> int:
    """D: the width of ``/action``; without steps, the task's action dimension (else 1)."""
    if "action" in steps and steps["action"].shape[1]:
        return int(steps["action"].shape[1])
    try:
        from capsviz.envs import env_class

        return int(env_class(started.task).action_dim)
    except Exception:  # noqa: BLE001
        return 1


def _build_steps(steps: dict[str, Any], started: EpisodeStarted, changes: list[tuple[int, int, str]]) -> list[StepTaken]:
    """``StepTaken`` events of the contiguous steps from 0 (a crash may leave a ragged end)."""
    index = steps["step"]
    n = len(index)
    contiguous = int(np.argmin(index == np.arange(n))) if n and not (index == np.arange(n)).all() else n
    change_steps = np.asarray([c[0] for c in changes], np.int64)
    names = {k: name for _, k, name in changes}
    out: list[StepTaken] = []
    dt = started.control_dt
    subgoals, distance, progress = steps.get("subgoal"), steps.get("distance"), steps.get("progress")
    for i in range(contiguous):
        step = int(index[i])
        k = name = None
        if subgoals is not None:
            k = int(subgoals[i]) if np.isfinite(subgoals[i]) else -1
            j = int(np.searchsorted(change_steps, step, side="right")) - 1
            name = changes[j][2] if j >= 0 and changes[j][1] == k else names.get(k, "")
        out.append(StepTaken(episode=started.episode, step=step, sim_time=(step + 1) * dt, action=steps["action"][i], state=steps["state"][i], ee_pos=steps["ee"][i],
                             body_pos=steps["pos"][i], body_quat=steps["quat"][i], subgoal=name, subgoal_index=k,
                             subgoal_distance=None if distance is None else float(distance[i]),
                             progress=None if progress is None else float(progress[i])))  # fmt: skip
    return out


def _read_chunks(store: Any, started: EpisodeStarted, d: int, paths: set[str], timelines: set[str]) -> list[ChunkDecided]:
    """``ChunkDecided`` events from ``/caps/chunk``, their proposals and ghost paths."""
    ghosts = [s.GHOST_PROPOSALS, s.GHOST_EXECUTED, s.GHOST_GREEDY]
    table = _query(store, s.CHUNK, [s.CHUNK_DECISION, s.LATENCY, s.SIM_STATE, *ghosts], paths, timelines)
    c = lambda name: s.column(s.CHUNK_DECISION, name)
    if table is None or c("tokens") not in table.column_names:
        return []
    table = table.filter(pc.is_valid(table.column(c("tokens"))))
    n = table.num_rows
    if not n:
        return []
    chunk_ix, step_ix = table.column(s.CHUNK).to_numpy(), table.column(s.STEP).to_numpy()
    length = _width(table.column(c("tokens")))
    tokens, greedy = _fixed(table.column(c("tokens")), length, np.int64), _fixed(table.column(c("greedy_tokens")), length, np.int64)
    actions = _fixed(table.column(c("actions")), length, np.float32)
    greedy_actions = _fixed(table.column(c("greedy_actions")), length, np.float32)
    entropy = _fixed(table.column(c("entropy")), None, np.float64, n)
    scalar = {k: _fixed(_col(table, c(k)), 1, np.float64, n)[:, 0] for k in ("gate_value", "gamma", "gate_fired")}
    latency = _fixed(_col(table, s.column(s.LATENCY, "scalars")), 2, np.float64, n, fill=0.0)
    lookahead = s.GHOST_EXECUTED in paths
    strips = {g: _strips(_col(table, s.column(g, "strips")), n) for g in ghosts} if lookahead else {}
    a = max(length // max(d, 1), 1)
    props = _read_proposals(store, length, paths, timelines)
    states, decoder_seeds = _sim_states(table, n)
    out: list[ChunkDecided] = []
    for i in range(n):
        k = int(chunk_ix[i])
        pr = props.get(k) or _no_proposals(length)
        executed = greedy_path = ghost = None
        if lookahead:
            executed_rows, greedy_rows, ghost_rows = strips[s.GHOST_EXECUTED][i], strips[s.GHOST_GREEDY][i], strips[s.GHOST_PROPOSALS][i]
            executed = executed_rows[0] if len(executed_rows) else None
            changed = bool((tokens[i] != greedy[i]).any())
            # The greedy path is logged only when CAPS changed the chunk; otherwise it is the executed path.
            greedy_path = greedy_rows[0] if len(greedy_rows) else (None if changed else executed)
            ghost = ghost_rows if len(ghost_rows) == len(pr["cut"]) else None
            if ghost is not None and not len(ghost):
                ghost = np.zeros((0, a, 3), np.float32)
        out.append(ChunkDecided(
            episode=started.episode, step=int(step_ix[i]), chunk=k, tokens=tokens[i], greedy_tokens=greedy[i], actions=actions[i].reshape(a, d), greedy_actions=greedy_actions[i].reshape(a, d),
            entropy=entropy[i], gate_value=float(scalar["gate_value"][i]), gate_fired=bool(scalar["gate_fired"][i] > 0.5), gamma=float(scalar["gamma"][i]),
            proposals=pr["tokens"], proposal_actions=pr["actions"].reshape(-1, a, d), cut=pr["cut"], logp_new=pr["logp_new"], logp_old=pr["logp_old"], logq_fwd=pr["logq_fwd"],
            logq_rev=pr["logq_rev"], accept_prob=pr["accept_prob"], accepted=pr["accepted"], system1_ms=float(latency[i, 0]), system2_ms=float(latency[i, 1]), ghost_paths=ghost, executed_path=executed,
            greedy_path=greedy_path, sim_state=states[i], decoder_seed=decoder_seeds[i],
        ))  # fmt: skip
    return out


def _sim_states(table: pa.Table, n: int) -> tuple[list[np.ndarray | None], list[int | None]]:
    """Per chunk row: its ``/sim/state`` integration state ``[S]`` float64 and decoder seed (None where the
    row has none: schema 2, or a row cut short)."""
    c = lambda name: s.column(s.SIM_STATE, name)
    if c("state") not in table.column_names:
        return [None] * n, [None] * n
    column = table.column(c("state")).combine_chunks()
    valid = column.is_valid().to_numpy(zero_copy_only=False)
    lengths = pc.list_value_length(column).fill_null(0).to_numpy(zero_copy_only=False)
    width = int(lengths[valid].max()) if valid.any() else 0
    flat = _fixed(column, width, np.float64)
    seeds = table.column(c("decoder_seed")).combine_chunks() if c("decoder_seed") in table.column_names else None
    seed_values = seeds.to_pylist() if seeds is not None else [None] * n
    ok = valid & (lengths == width) & (width > 0)
    states = [flat[i].copy() if ok[i] else None for i in range(n)]
    decoder = [int(v[0]) if ok[i] and v and v[0] >= 0 else None for i, v in enumerate(seed_values)]
    return states, decoder


def _no_proposals(length: int) -> dict[str, np.ndarray]:
    f = np.zeros(0, np.float64)
    return {"tokens": np.zeros((0, length), np.int64), "actions": np.zeros((0, length), np.float32), "cut": np.zeros(0, np.int64),
            "logp_new": f, "logp_old": f.copy(), "logq_fwd": f.copy(), "logq_rev": f.copy(), "accept_prob": f.copy(),
            "accepted": np.zeros(0, np.bool_)}  # fmt: skip


def _read_proposals(store: Any, length: int, paths: set[str], timelines: set[str]) -> dict[int, dict[str, np.ndarray]]:
    """Chunk index -> that chunk's System-2 iterations in ``mcmc_iter`` order (``[N, L]``, ``[N]`` arrays)."""
    table = _query(store, s.MCMC_ITER, [s.PROPOSAL], paths, timelines)
    p = lambda name: s.column(s.PROPOSAL, name)
    if table is None or p("cut") not in table.column_names:
        return {}
    table = table.filter(pc.is_valid(table.column(p("cut"))))
    n = table.num_rows
    if not n:
        return {}
    chunk = table.column(s.CHUNK).to_numpy()
    cols = {"tokens": _fixed(table.column(p("tokens")), length, np.int64),
            "actions": _fixed(table.column(p("actions")), length, np.float32),
            "cut": _fixed(table.column(p("cut")), 1, np.int64)[:, 0],
            "accepted": _fixed(table.column(p("accepted")), 1, np.float64)[:, 0] > 0.5}  # fmt: skip
    for name in ("logp_new", "logp_old", "logq_fwd", "logq_rev", "accept_prob"):
        cols[name] = _fixed(table.column(p(name)), 1, np.float64)[:, 0]
    order = np.argsort(chunk, kind="stable")  # rows come in mcmc_iter order: chunk-major already
    chunk = chunk[order]
    keys, starts = np.unique(chunk, return_index=True)
    ends = np.append(starts[1:], n)
    return {int(k): {name: v[order[a:b]] for name, v in cols.items()} for k, a, b in zip(keys, starts, ends, strict=True)}


def _subgoal_changes(store: Any, paths: set[str]) -> list[tuple[int, int, str]]:
    """(step, subgoal index, name) of every subgoal change in ``/log/events``, by step. Read from the raw
    chunks: a dataframe keeps one row per index value, and a subgoal change shares its step with a chunk log."""
    if s.EVENTS not in paths:
        return []
    out: list[tuple[int, int, str]] = []
    for chunk in store.stream().filter(content=s.EVENTS).to_chunks():
        batch = chunk.to_record_batch()
        if s.STEP not in batch.schema.names or s.component(s.EVENTS, "text") not in batch.schema.names:
            continue
        steps = batch.column(s.STEP).to_pylist()
        for step, texts in zip(steps, batch.column(s.component(s.EVENTS, "text")).to_pylist(), strict=True):
            for text in texts or []:
                m = _SUBGOAL_EVENT.match(text)
                if m and step is not None:
                    out.append((int(m.group(1)), int(m.group(2)), m.group(3)))
    out.sort(key=lambda c: c[0])
    return out


def _config_changes(store: Any, started: EpisodeStarted, paths: set[str]) -> list[ConfigChanged]:
    """The ``ConfigChanged`` events of ``/caps/config``, by chunk; each one's ``previous`` is the settings
    before it (the first one's: the recording's starting config)."""
    if s.CONFIG not in paths:
        return []
    rows: list[tuple[int, int, dict[str, Any]]] = []
    for chunk in store.stream().filter(content=s.CONFIG).to_chunks():
        batch = chunk.to_record_batch()
        if s.CHUNK not in batch.schema.names or s.component(s.CONFIG, "text") not in batch.schema.names:
            continue
        for step, index, texts in zip(batch.column(s.STEP).to_pylist(), batch.column(s.CHUNK).to_pylist(),
                                      batch.column(s.component(s.CONFIG, "text")).to_pylist(), strict=True):  # fmt: skip
            for text in texts or []:
                rows.append((int(index), int(step), json.loads(text)))
    rows.sort(key=lambda r: r[0])
    out, previous = [], started.config
    for index, step, doc in rows:
        out.append(ConfigChanged(episode=started.episode, step=step, chunk=index, method=doc["method"], config=doc["config"], previous=previous))
        previous = doc["config"]
    return out


# -- arrow -> numpy ---------------------------------------------------------------------------------------


def _col(table: pa.Table, name: str) -> pa.ChunkedArray | None:
    return table.column(name) if name in table.column_names else None


def _width(column: pa.ChunkedArray) -> int:
    """Length of the first non-null list in ``column`` (0 when every row is null)."""
    lengths = pc.list_value_length(column).drop_null()
    return int(lengths[0].as_py()) if len(lengths) else 0


def _fixed(
    column: pa.ChunkedArray | None,
    width: int | None,
    dtype: Any,
    rows: int | None = None,
    *,
    depth: int = 1,
    fill: float = np.nan,
) -> np.ndarray:
    """``[rows, width]`` array of a list column whose rows hold ``width`` values (``depth`` 2: one
    fixed-size item, e.g. a ``[3]`` point, per row). Null or wrong-length rows get ``fill`` (0 for ints);
    ``width=None`` takes the first row's length; a missing column is all ``fill``."""
    if column is None:
        return np.full((rows or 0, width or 0), fill if np.dtype(dtype).kind == "f" else 0, dtype)
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    n = len(arr)
    lengths = pc.list_value_length(arr).fill_null(0).to_numpy(zero_copy_only=False)
    values = arr.flatten()
    for _ in range(depth - 1):
        values = values.flatten()
    flat = values.to_numpy(zero_copy_only=False)
    per_item = 1
    if depth == 2:
        per_item = int(arr.type.value_type.list_size)
    if width is None:
        width = int(lengths[lengths > 0][0]) * per_item if (lengths > 0).any() else 0
    items = width // per_item
    if (lengths == items).all():
        return flat.reshape(n, width).astype(dtype, copy=False)
    out = np.full((n, width), fill if np.dtype(dtype).kind == "f" else 0, dtype)
    ok = lengths == items
    starts = (np.cumsum(lengths) - lengths) * per_item
    idx = starts[ok, None] + np.arange(width)
    out[ok] = flat[idx]
    return out


def _strips(column: pa.ChunkedArray | None, rows: int) -> list[np.ndarray]:
    """Per row, its line strips as ``[S, P, 3]`` float32 (``[0, 0, 3]`` when cleared or missing)."""
    empty = np.zeros((0, 0, 3), np.float32)
    if column is None:
        return [empty] * rows
    arr = column.combine_chunks()
    per_row = pc.list_value_length(arr).fill_null(0).to_numpy(zero_copy_only=False)
    strips = arr.flatten()  # list<fixed_size_list<f32, 3>> per strip
    points = pc.list_value_length(strips).fill_null(0).to_numpy(zero_copy_only=False)
    xyz = strips.flatten().flatten().to_numpy(zero_copy_only=False).reshape(-1, 3)
    out: list[np.ndarray] = []
    strip0 = point0 = 0
    for count in per_row:
        lens = points[strip0 : strip0 + count]
        total = int(lens.sum())
        if count and (lens == lens[0]).all():
            out.append(xyz[point0 : point0 + total].reshape(count, int(lens[0]), 3))
        elif count:  # ragged strips: pad to the longest with the last point
            longest = int(lens.max())
            rows_ = []
            p = point0
            for m in lens:
                seg = xyz[p : p + m]
                rows_.append(np.concatenate([seg, np.repeat(seg[-1:], longest - m, axis=0)]) if m else np.zeros((longest, 3), np.float32))
                p += m
            out.append(np.stack(rows_))
        else:
            out.append(empty)
        strip0 += count
        point0 += total
    return out


def _first_line(exc: BaseException) -> str:
    """The first line of a rerun error, without its "Failed to read RRD file at PATH: " prefix."""
    lines = str(exc).strip().splitlines()
    text = lines[0] if lines else type(exc).__name__
    return re.sub(r"^Failed to read RRD file at .*?: ", "", text)
