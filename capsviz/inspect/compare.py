"""Compare two recordings of the same episode (e.g. greedy vs CAPS on one seed): align them on ``step`` and
find the first step where the executed actions differ, and the decision that made each one."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from capsviz.runtime.events import ChunkDecided
from capsviz.trace.episode import EpisodeTrace

ACTION_ATOL = 1e-6
"""Executed actions closer than this (per dimension, in [-1, 1] units) count as equal."""


@dataclass(frozen=True)
class Decision:
    """One side's chunk decision at the divergence."""

    chunk: int
    step: int
    """First step of the chunk."""
    gate_value: float
    gamma: float
    gate_fired: bool
    changed: bool
    """Its executed tokens differ from the greedy ones."""
    proposals: int
    accepted: int
    tokens: tuple[int, ...]
    greedy_tokens: tuple[int, ...]

    @staticmethod
    def of(c: ChunkDecided) -> Decision:
        return Decision(c.chunk, c.step, float(c.gate_value), float(c.gamma), bool(c.gate_fired), c.changed, len(c.cut),
                        int(np.sum(c.accepted)), tuple(int(t) for t in c.tokens), tuple(int(t) for t in c.greedy_tokens))  # fmt: skip

    def describe(self) -> str:
        system = "System 2" if self.gate_fired else "System 1"
        s2 = f", {self.accepted}/{self.proposals} accepted, {'changed' if self.changed else 'kept'} the greedy chunk" if self.gate_fired else ""
        return f"chunk {self.chunk} (from step {self.step}): {system}, gate {self.gate_value:.3f} vs gamma {self.gamma:.3f}{s2}"


@dataclass(frozen=True)
class Divergence:
    """Where two recordings part ways (``step`` None: identical over every common step and of equal length)."""

    source_a: str
    source_b: str
    label_a: str
    """``method seed S`` of each side."""
    label_b: str
    steps_a: int
    steps_b: int
    step: int | None
    """First step whose executed actions differ, or the first step only one of them has (one ended)."""
    reason: str
    """``action`` (the actions differ), ``length`` (one episode ended first), or ``identical``."""
    action_a: tuple[float, ...] | None
    action_b: tuple[float, ...] | None
    decision_a: Decision | None
    """The chunk executing ``step`` on each side."""
    decision_b: Decision | None
    first_token_chunk: int | None
    """First chunk index whose executed tokens differ: the decision that diverged. The simulation is
    deterministic, so ``step`` lies within that chunk (unless the episode ended before the differing action)."""
    same_seed: bool
    same_task: bool

    def describe(self) -> str:
        """A few lines for the terminal."""
        head = f"compare {self.label_a} ({self.source_a}, {self.steps_a} steps) vs {self.label_b} ({self.source_b}, {self.steps_b} steps)"
        lines = [head]
        if not self.same_task or not self.same_seed:
            lines.append("  note: different " + ("task" if not self.same_task else "seeds") + "; the episodes start from different scenes")
        if self.step is None:
            lines.append(f"  identical: the executed actions agree on all {self.steps_a} steps")
            return "\n".join(lines)
        if self.reason == "length":
            shorter = self.label_a if self.steps_a < self.steps_b else self.label_b
            lines.append(f"  identical actions on the {self.step} common steps; {shorter} ended first (step {self.step} exists only in the other)")
        else:
            lines.append(f"  first divergence at step {self.step}: action {_fmt(self.action_a)} vs {_fmt(self.action_b)}")
        if self.first_token_chunk is not None:
            lines.append(f"  first chunk whose executed tokens differ: {self.first_token_chunk}")
        for label, d in ((self.label_a, self.decision_a), (self.label_b, self.decision_b)):
            if d is not None:
                lines.append(f"  {label}: {d.describe()}")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        from dataclasses import asdict

        return asdict(self)


def compare(a: EpisodeTrace, b: EpisodeTrace, atol: float = ACTION_ATOL) -> Divergence:
    """Align ``a`` and ``b`` on ``step`` and find their first divergence (see ``Divergence``)."""
    n = min(a.n_steps, b.n_steps)
    acts_a = np.asarray([st.action for st in a.steps[:n]], np.float64).reshape(n, -1)
    acts_b = np.asarray([st.action for st in b.steps[:n]], np.float64).reshape(n, -1)
    if acts_a.shape != acts_b.shape:
        raise ValueError(f"cannot compare {a.source} and {b.source}: action widths differ ({acts_a.shape[1]} vs {acts_b.shape[1]})")
    differ = np.flatnonzero(np.abs(acts_a - acts_b).max(axis=1, initial=0.0) > atol) if n else np.zeros(0, int)
    if len(differ):
        step, reason = int(differ[0]), "action"
    elif a.n_steps != b.n_steps:
        step, reason = n, "length"
    else:
        step, reason = None, "identical"
    token_chunk = next((i for i, (ca, cb) in enumerate(zip(a.chunks, b.chunks, strict=False))
                        if ca.tokens.shape != cb.tokens.shape or (ca.tokens != cb.tokens).any()), None)  # fmt: skip
    if token_chunk is None and len(a.chunks) != len(b.chunks) and step is not None:
        token_chunk = min(len(a.chunks), len(b.chunks))

    def at(t: EpisodeTrace) -> tuple[tuple[float, ...] | None, Decision | None]:
        if step is None:
            return None, None
        action = tuple(float(v) for v in t.steps[step].action) if step < t.n_steps else None
        chunk = t.chunk_at(step)
        return action, (Decision.of(chunk) if chunk is not None else None)

    (action_a, dec_a), (action_b, dec_b) = at(a), at(b)
    label = lambda t: f"{t.started.method} seed {t.started.seed}"
    return Divergence(a.source, b.source, label(a), label(b), a.n_steps, b.n_steps, step, reason, action_a, action_b, dec_a,
                      dec_b, token_chunk, a.started.seed == b.started.seed, a.started.task == b.started.task)  # fmt: skip


def _fmt(v: tuple[float, ...] | None) -> str:
    return "(ended)" if v is None else "[" + ", ".join(f"{x:+.3f}" for x in v) + "]"
