"""``EpisodeTrace``: every trace event of one episode, indexed by step and chunk.

The viewers are written against this, not against the live loop: the live app fills it from the loop's
events (``TraceCollector`` is a sink), the inspector fills it from a saved ``.rrd``
(``capsviz.trace.rrd``), and the same view code serves both.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field

from capsviz.caps import CapsConfig
from capsviz.runtime.events import (
    ChunkDecided,
    ConfigChanged,
    EpisodeEnded,
    EpisodeStarted,
    Event,
    StepTaken,
)


@dataclass
class EpisodeTrace:
    """One episode: its start, every chunk decision and control step in order, and its end (None while it
    runs, or when a recording was cut short)."""

    started: EpisodeStarted
    chunks: list[ChunkDecided] = field(default_factory=list)
    steps: list[StepTaken] = field(default_factory=list)
    ended: EpisodeEnded | None = None
    subgoals: dict[int, str] = field(default_factory=dict)
    """Subgoal index -> name, as seen in the steps."""
    source: str = ""
    """Where the trace came from: ``live`` or the path of the ``.rrd`` it was read from."""
    warnings: list[str] = field(default_factory=list)
    """Anything the reader had to recover from (a missing footer, say)."""
    config_changes: list[ConfigChanged] = field(default_factory=list)
    """Settings changed mid-episode (live), in chunk order; the starting ones are ``started.config``."""
    recording_id: str = ""
    """Rerun recording id of the file it was read from ("" when live)."""
    schema_version: int = 0
    """Recording schema version of the file it was read from (0 when live)."""
    parent_recording_id: str = ""
    """A branch recording (``capsviz branch``): its parent episode's recording id ("" otherwise)."""
    branch_chunk: int = -1
    """A branch recording: the chunk it departs from its parent at (-1 otherwise)."""
    branch_step: int = -1
    """A branch recording: that chunk's first step (-1 otherwise)."""
    branch_label: str = ""
    """A branch recording: what it executed at ``branch_chunk`` (``greedy``, ``proposal I``, a method, ...)."""

    def add(self, event: Event) -> None:
        """Append one event of this episode (chunks and steps must arrive in order)."""
        if isinstance(event, ChunkDecided):
            if self.chunks and event.chunk != self.chunks[-1].chunk + 1:
                raise ValueError(f"chunk {event.chunk} after chunk {self.chunks[-1].chunk}: events out of order")
            self.chunks.append(event)
        elif isinstance(event, StepTaken):
            if self.steps and event.step != self.steps[-1].step + 1:
                raise ValueError(f"step {event.step} after step {self.steps[-1].step}: events out of order")
            self.steps.append(event)
            if event.subgoal_index is not None:  # None: the env has no subgoals
                self.subgoals.setdefault(event.subgoal_index, event.subgoal or "")
        elif isinstance(event, EpisodeEnded):
            self.ended = event
        elif isinstance(event, ConfigChanged):
            self.config_changes.append(event)

    @property
    def n_steps(self) -> int:
        return len(self.steps)

    @property
    def has_progress(self) -> bool:
        """The steps carry the task's progress signal (an environment capsviz did not write may have none)."""
        return bool(self.steps) and self.steps[0].progress is not None

    @property
    def finished(self) -> bool:
        return self.ended is not None

    @property
    def success(self) -> bool | None:
        """The outcome, or None while unknown."""
        return None if self.ended is None else self.ended.success

    def chunk_index_at(self, step: int) -> int:
        """Index into ``chunks`` of the chunk that executes control step ``step`` (-1 before the first)."""
        starts = [c.step for c in self.chunks]
        return bisect.bisect_right(starts, step) - 1

    def chunk_at(self, step: int) -> ChunkDecided | None:
        i = self.chunk_index_at(step)
        return self.chunks[i] if i >= 0 else None

    def gated_chunks(self) -> list[int]:
        """Indices into ``chunks`` where System 2 ran."""
        return [i for i, c in enumerate(self.chunks) if c.gate_fired]


class TraceCollector:
    """A control-loop sink that keeps an ``EpisodeTrace`` per episode index (``traces[episode]``)."""

    def __init__(self, source: str = "live") -> None:
        self.source = source
        self.traces: dict[int, EpisodeTrace] = {}

    def __call__(self, event: Event) -> None:
        if isinstance(event, EpisodeStarted):
            self.traces[event.episode] = EpisodeTrace(event, source=self.source)
        elif event.episode in self.traces:
            self.traces[event.episode].add(event)


def config_from_dict(fields: dict) -> CapsConfig:
    """The ``CapsConfig`` a recording stored as a plain dict (JSON turned its tuples into lists)."""
    known = {k: v for k, v in fields.items() if k in CapsConfig.__dataclass_fields__}
    if "proposal_temperature" in known and known["proposal_temperature"] is None:  # recordings before the names: 1/alpha
        known["proposal_temperature"] = "1/alpha"
    if known.get("cut_probs") is not None:
        known["cut_probs"] = tuple(known["cut_probs"])
    return CapsConfig(**known)
