"""Traces of finished or running episodes, the one input of every view (live or recorded)."""

from capsviz.trace.episode import EpisodeTrace, TraceCollector

__all__ = ["EpisodeTrace", "TraceCollector"]
