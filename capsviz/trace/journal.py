"""The hand-over journal (``episode_NNNN.journal``, written by ``capsviz.sinks.process``): its frames, and
an episode read back from it.

A journal is a sequence of frames: the payload's length (little-endian u64), then the pickled
``PackedEvents`` of one batch of events (``capsviz.trace.batches``).

``capsviz record`` journals every batch of events in the run directory before its recording process reads
it, and the recording process deletes an episode's journal once the episode's ``.rrd`` is complete. A
journal left behind means the recording process was killed before it finished that episode (a
``kill -9`` of the whole run, say); it still holds every event the loop had handed over, so the episode
comes back from it whole, without the ghost paths (they are rolled out by the recording process).
"""

from __future__ import annotations

import io
import pickle
import struct
from pathlib import Path
from typing import Any

from capsviz.runtime.events import EpisodeStarted, Event
from capsviz.trace.batches import pack_events, unpack_events
from capsviz.trace.episode import EpisodeTrace
from capsviz.trace.rrd import RecordingError

_FRAME = struct.Struct("<Q")
"""Each journal frame: payload length (little-endian u64), then the pickled ``PackedEvents``."""
_MOVED = {"capsviz.sinks.batches": "capsviz.trace.batches"}
"""Modules renamed since a journal could have been written (a journal left by a killed run of an older capsviz)."""


class _Unpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        return super().find_class(_MOVED.get(module, module), name)


def journal_frame(events: list[Event]) -> bytes:
    """One journal frame holding ``events`` (appended to the episode's journal as one write)."""
    data = pickle.dumps(pack_events(events), protocol=pickle.HIGHEST_PROTOCOL)
    return _FRAME.pack(len(data)) + data


def read_journal(path: Path, offset: int = 0, size: int | None = None) -> tuple[list[Event], int]:
    """The events of the complete frames of ``path`` from byte ``offset`` (at most ``size`` bytes), and
    the offset after the last complete frame (a frame cut by a crash is left out)."""
    events: list[Event] = []
    with path.open("rb") as f:
        f.seek(offset)
        data = f.read() if size is None else f.read(size)
    at = 0
    while at + _FRAME.size <= len(data):
        (length,) = _FRAME.unpack_from(data, at)
        end = at + _FRAME.size + length
        if end > len(data):
            break
        events += unpack_events(_Unpickler(io.BytesIO(data[at + _FRAME.size : end])).load())
        at = end
    return events, offset + at


def read_journal_trace(path: str | Path) -> EpisodeTrace:
    """The ``EpisodeTrace`` of the events in one journal (``trace.warnings`` says where it came from).

    Raises:
        RecordingError: the file cannot be read, or holds no episode start.
    """
    path = Path(path)
    try:
        events, end = read_journal(path)
    except (OSError, ValueError, EOFError, ImportError, AttributeError, TypeError) as exc:  # unpickling a damaged frame
        raise RecordingError(f"{path}: unreadable hand-over journal ({type(exc).__name__}: {exc})") from None
    if not events or not isinstance(events[0], EpisodeStarted):
        raise RecordingError(f"{path}: the hand-over journal holds no episode start; nothing to recover")
    trace = EpisodeTrace(events[0], source=str(path))
    for event in events[1:]:
        trace.add(event)
    cut = path.stat().st_size - end
    outcome = "its outcome included" if trace.ended is not None else "no outcome (it was running)"
    trace.warnings.append(f"{path}: episode {trace.started.episode}'s recording was never finalised (the recording "
                          f"process was killed); recovered from its hand-over journal: {trace.n_steps} steps, "
                          f"{len(trace.chunks)} chunks, {outcome}, no ghost paths"
                          f"{f'; a cut last frame of {cut} bytes left out' if cut else ''}")  # fmt: skip
    return trace
