"""Analysis of recorded CAPS episodes, no server: per-episode and run summaries, drift events, comparison
of two recordings, PNG plots. ``capsviz inspect`` (``capsviz.commands.inspect``) is its command line.

Everything takes ``capsviz.trace.EpisodeTrace`` objects, so it works the same on traces read from ``.rrd``
files (``capsviz.trace.rrd.read_run``) and on traces collected live (``capsviz.trace.TraceCollector``).
Plots import matplotlib on first use (``capsviz.inspect.plots``).
"""

from capsviz.inspect.compare import Decision, Divergence, compare
from capsviz.inspect.drift import (
    ChunkNote,
    DriftEvent,
    DriftThresholds,
    find_drift_events,
)
from capsviz.inspect.summary import (
    EpisodeSummary,
    RunSummary,
    format_report,
    report_dict,
    summarize,
    summarize_run,
)

__all__ = [
    "ChunkNote",
    "Decision",
    "Divergence",
    "DriftEvent",
    "DriftThresholds",
    "EpisodeSummary",
    "RunSummary",
    "compare",
    "find_drift_events",
    "format_report",
    "report_dict",
    "summarize",
    "summarize_run",
]
