"""Read an episode back from its hand-over journal (``episode_NNNN.journal``, ``capsviz.sinks.process``).

``capsviz record`` journals every batch of events in the run directory before its recording process reads
it, and the recording process deletes an episode's journal once the episode's ``.rrd`` is complete. A
journal left behind means the recording process was killed before it finished that episode (a
``kill -9`` of the whole run, say); it still holds every event the loop had handed over, so the episode
comes back from it whole, without the ghost paths (they are rolled out by the recording process).
"""

from __future__ import annotations

from pathlib import Path

from capsviz.runtime.events import EpisodeStarted
from capsviz.trace.episode import EpisodeTrace
from capsviz.trace.rrd import RecordingError


def read_journal_trace(path: str | Path) -> EpisodeTrace:
    """The ``EpisodeTrace`` of the events in one journal (``trace.warnings`` says where it came from).

    Raises:
        RecordingError: the file cannot be read, or holds no episode start.
    """
    from capsviz.sinks.process import read_journal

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
