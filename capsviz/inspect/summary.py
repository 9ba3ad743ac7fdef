"""Per-episode and per-run summaries of recorded CAPS episodes: what the gate did, what System 2 accepted,
and where the episode drifted; worst episodes first; as a JSON document or printed text."""

from __future__ import annotations

import collections
import itertools
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from capsviz.envs.endings import EndCode, EndReason, unknown_reason
from capsviz.inspect.drift import DriftEvent, DriftThresholds, find_drift_events
from capsviz.inspect.sidecar import read_explanation
from capsviz.trace.episode import EpisodeTrace

REPORT_VERSION = 1
"""Version of the ``--json`` report layout."""


@dataclass(frozen=True)
class EpisodeSummary:
    """One episode, counted from its trace (the counts equal the run's ``results.json`` row)."""

    source: str
    """The ``.rrd`` it was read from (or ``live``)."""
    episode: int
    seed: int
    task: str
    method: str
    success: bool | None
    """None when the recording has no outcome (interrupted or cut short)."""
    steps: int
    chunks: int
    gated_chunks: int
    """Chunks where System 2 ran."""
    proposals: int
    accepted: int
    changed_chunks: int
    """Chunks whose executed tokens differ from the greedy ones."""
    mode_switches: int
    """Times consecutive chunks switch between System 1 and System 2."""
    final_progress: float | None
    """None when the recording has no progress signal (an env capsviz did not write may have none)."""
    max_progress: float | None
    drift_events: tuple[DriftEvent, ...]
    warnings: tuple[str, ...] = ()
    end_reason: EndReason = field(default_factory=unknown_reason)
    """Why the episode ended (``unknown`` for a recording without one, or without an outcome)."""
    chunk_tokens: tuple[int, int, float] | None = None
    """Variable-length chunks (a recording with a ``stop_token``): the fewest, the most and the mean tokens of
    the executed chunks, stop token included. None for fixed-length chunks."""

    @property
    def trigger_rate(self) -> float:
        """Gated chunks / chunks (0 without chunks)."""
        return self.gated_chunks / self.chunks if self.chunks else 0.0

    @property
    def acceptance(self) -> float | None:
        """Accepted / proposals (None without proposals)."""
        return self.accepted / self.proposals if self.proposals else None

    @property
    def no_success_signal(self) -> bool:
        """The episode ended, but its environment reports no success (one capsviz did not write)."""
        return self.success is None and self.end_reason.code != EndCode.UNKNOWN

    @property
    def outcome(self) -> str:
        return "ended" if self.no_success_signal else {True: "success", False: "failure", None: "unknown"}[self.success]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: every field, the rates, and the drift events as dicts."""
        d = asdict(self)
        d["drift_events"] = [_event_dict(e) for e in self.drift_events]
        d["warnings"] = list(self.warnings)
        r = self.end_reason
        d["end_reason"] = {"code": r.code.value, "text": r.text, "step": r.step, "position": None if r.position is None
                           else list(r.position), "subject": r.subject, "ended_episode": r.ended_episode}  # fmt: skip
        d |= {"trigger_rate": self.trigger_rate, "acceptance": self.acceptance, "outcome": self.outcome}
        return d


@dataclass(frozen=True)
class RunSummary:
    """Aggregates over many episodes (pooled rates, like ``results.json``'s ``aggregated``)."""

    episodes: tuple[EpisodeSummary, ...]
    thresholds: DriftThresholds = field(default_factory=DriftThresholds)

    @property
    def n_episodes(self) -> int:
        return len(self.episodes)

    @property
    def n_known(self) -> int:
        """Episodes with an outcome."""
        return sum(e.success is not None for e in self.episodes)

    @property
    def n_success(self) -> int:
        return sum(e.success is True for e in self.episodes)

    @property
    def success_rate(self) -> float | None:
        """Successes / episodes with an outcome."""
        return self.n_success / self.n_known if self.n_known else None

    @property
    def mean_trigger_rate(self) -> float | None:
        """Mean over episodes of each episode's trigger rate."""
        rates = [e.trigger_rate for e in self.episodes if e.chunks]
        return float(np.mean(rates)) if rates else None

    @property
    def trigger_rate(self) -> float | None:
        """Gated chunks / chunks over the whole run."""
        chunks = sum(e.chunks for e in self.episodes)
        return sum(e.gated_chunks for e in self.episodes) / chunks if chunks else None

    @property
    def acceptance(self) -> float | None:
        """Accepted / proposals over the whole run."""
        proposals = sum(e.proposals for e in self.episodes)
        return sum(e.accepted for e in self.episodes) / proposals if proposals else None

    @property
    def total_drift_events(self) -> int:
        return sum(len(e.drift_events) for e in self.episodes)

    def worst(self) -> list[EpisodeSummary]:
        """Episodes worst first: failures, then unknown outcomes, then successes; within each, more drift
        events first, then lower final progress."""
        rank = {False: 0, None: 1, True: 2}
        return sorted(self.episodes, key=lambda e: (rank[e.success], -len(e.drift_events), e.final_progress or 0.0))

    def aggregates(self) -> dict[str, Any]:
        return {
            "n_episodes": self.n_episodes,
            "n_success": self.n_success,
            "n_unknown": self.n_episodes - self.n_known,
            "success_rate": self.success_rate,
            "mean_trigger_rate": self.mean_trigger_rate,
            "trigger_rate": self.trigger_rate,
            "acceptance": self.acceptance,
            "mode_switches": sum(e.mode_switches for e in self.episodes),
            "changed_chunks": sum(e.changed_chunks for e in self.episodes),
            "total_drift_events": self.total_drift_events,
            "drift_events_by_kind": {k: sum(ev.kind == k for e in self.episodes for ev in e.drift_events) for k in ("stall", "regress", "failure", "pivotal")},
            "end_reasons": dict(sorted(collections.Counter(e.end_reason.code.value for e in self.episodes).items())),
        }  # fmt: skip


def mode_switches(trace: EpisodeTrace) -> int:
    """Times consecutive chunks switch between System 1 (gate closed) and System 2 (gate fired)."""
    fired = [c.gate_fired for c in trace.chunks]
    return sum(a != b for a, b in itertools.pairwise(fired))


def summarize(trace: EpisodeTrace, thresholds: DriftThresholds | None = None, *,
              explanations: Mapping[str, Path] | None = None) -> EpisodeSummary:  # fmt: skip
    """The ``EpisodeSummary`` of one trace (drift events by ``find_drift_events`` with ``thresholds``, and
    with its explanation when there is one, from ``explanations`` or beside its recording:
    ``capsviz.inspect.sidecar``)."""
    chunks = trace.chunks
    progress = [float(st.progress) for st in trace.steps if st.progress is not None] if trace.has_progress else []
    gated = sum(bool(c.gate_fired) for c in chunks)
    proposals = sum(len(c.cut) for c in chunks)
    accepted = sum(int(np.sum(c.accepted)) for c in chunks)
    changed = sum(c.changed for c in chunks)
    warnings = list(trace.warnings)
    if trace.steps and not trace.has_progress:
        warnings.append(f"{trace.source}: no task progress signal recorded (the environment supplies none): "
                        "progress and drift events are left out")  # fmt: skip
    end = trace.ended
    if end is not None:
        counted = {"steps": trace.n_steps, "chunks": len(chunks), "gated_chunks": gated, "proposals": proposals,
                   "accepted": accepted, "changed_chunks": changed}  # fmt: skip
        off = [f"{k} {v} (outcome says {getattr(end, k)})" for k, v in counted.items() if v != getattr(end, k)]
        if off:
            warnings.append(f"{trace.source}: the trace disagrees with its recorded outcome: {', '.join(off)}")
    try:
        explanation = read_explanation(trace, index=explanations)
    except ValueError as exc:
        explanation = None
        warnings.append(str(exc))
    s = trace.started
    return EpisodeSummary(
        trace.source, s.episode, s.seed, s.task, s.method, trace.success, trace.n_steps, len(chunks), gated, proposals,
        accepted, changed, mode_switches(trace), float(progress[-1]) if progress else None,
        float(max(progress)) if progress else None, tuple(find_drift_events(trace, thresholds, explanation=explanation)), tuple(warnings),
        end.reason if end is not None else unknown_reason("the recording has no outcome"), _chunk_tokens(trace),
    )  # fmt: skip


def _chunk_tokens(trace: EpisodeTrace) -> tuple[int, int, float] | None:
    """(fewest, most, mean) tokens of the executed chunks when the recording has a stop token."""
    from capsviz.caps.stopping import chunk_lengths

    stop = trace.started.stop_token
    if stop is None or not trace.chunks:
        return None
    import torch

    lengths = chunk_lengths(torch.as_tensor(np.stack([c.tokens for c in trace.chunks])), stop).tolist()
    return min(lengths), max(lengths), sum(lengths) / len(lengths)


def summarize_run(traces: list[EpisodeTrace], thresholds: DriftThresholds | None = None, *,
                  explanations: Mapping[str, Path] | None = None) -> RunSummary:  # fmt: skip
    """The ``RunSummary`` of many traces (any mix of tasks and methods); ``explanations``: an
    ``explanation_index`` to look each one's explanation up in first."""
    th = thresholds or DriftThresholds()
    return RunSummary(tuple(summarize(t, th, explanations=explanations) for t in traces), th)


# -- reports ----------------------------------------------------------------------------------------------


def report_dict(run: RunSummary, comparison: dict[str, Any] | None = None) -> dict[str, Any]:
    """The ``--json`` document: version, thresholds, aggregates, episodes in file order, worst first (as
    indices into ``episodes``), and the comparison when two recordings were compared."""
    order = {id(e): i for i, e in enumerate(run.episodes)}
    doc: dict[str, Any] = {
        "report_version": REPORT_VERSION,
        "thresholds": asdict(run.thresholds),
        "aggregated": run.aggregates(),
        "episodes": [e.to_dict() for e in run.episodes],
        "worst_first": [order[id(e)] for e in run.worst()],
    }
    if comparison is not None:
        doc["compare"] = comparison
    return _json_safe(doc)


def format_report(run: RunSummary, worst: int = 5) -> str:
    """The printed summary: aggregates, one row per episode, then the ``worst`` worst episodes with their
    drift events and any warnings."""
    agg = run.aggregates()
    tasks = sorted({e.task for e in run.episodes})
    methods = sorted({e.method for e in run.episodes})
    no_signal = sum(e.no_success_signal for e in run.episodes)
    head = (f"{run.n_episodes} episode(s) of {', '.join(tasks) or '-'} ({', '.join(methods) or '-'}): success "
            f"{run.n_success}/{run.n_known} ({_pct(run.success_rate)})"
            + (f", {agg['n_unknown'] - no_signal} without outcome" if agg["n_unknown"] > no_signal else "")
            + (f", {no_signal} from an env that reports no success" if no_signal else "")
            + f"; trigger rate {_pct(run.trigger_rate)} (mean per episode {_pct(run.mean_trigger_rate)}), "
            f"acceptance {_pct(run.acceptance)}; {run.total_drift_events} drift event(s) "
            f"({agg['drift_events_by_kind']['stall']} stall, {agg['drift_events_by_kind']['regress']} regress, "
            f"{agg['drift_events_by_kind']['failure']} failure, {agg['drift_events_by_kind']['pivotal']} pivotal)")  # fmt: skip
    cols = f"  {'ep':>4} {'seed':>5} {'outcome':<8} {'ended':<18} {'steps':>5} {'chunks':>6} {'gated':>5} {'trigger':>7} " \
           f"{'accept':>7} {'switch':>6} {'changed':>7} {'drift':>5} {'progress':>8}  file"  # fmt: skip
    ended = ", ".join(f"{code} {n}" for code, n in agg["end_reasons"].items())
    lines = [head, f"end reasons: {ended or '-'}", "", cols]
    for e in run.episodes:
        lines.append(f"  {e.episode:>4} {e.seed:>5} {e.outcome:<8} {e.end_reason.short():<18} {e.steps:>5} {e.chunks:>6} {e.gated_chunks:>5} "
                     f"{_pct(e.trigger_rate):>7} {_pct(e.acceptance):>7} {e.mode_switches:>6} {e.changed_chunks:>7} "
                     f"{len(e.drift_events):>5} {_progress(e.final_progress):>8}  {e.source}")  # fmt: skip
    variable = [(e.episode, tokens) for e in run.episodes if (tokens := e.chunk_tokens) is not None]
    if variable:
        lines += ["", "variable-length chunks (tokens per executed chunk, stop token included):"]
        lines += [f"  episode {episode}: {tokens[2]:.1f} on average, {tokens[0]} to {tokens[1]}" for episode, tokens in variable]
    shown = [e for e in run.worst() if e.success is not True or e.drift_events][:worst]
    if shown:
        lines += ["", "worst episodes first:"]
    for e in shown:
        lines.append(f"  episode {e.episode} (seed {e.seed}, {e.source}): {e.outcome} after {e.steps} steps, "
                     f"final progress {_progress(e.final_progress)}, {len(e.drift_events)} drift event(s)")  # fmt: skip
        lines.append(f"    ended: {e.end_reason.code.value}: {e.end_reason.text}")
        lines += [f"    - {ev.describe()}" for ev in e.drift_events]
    warnings = [w for e in run.episodes for w in e.warnings]
    if warnings:
        lines += ["", "warnings:"] + [f"  {w}" for w in warnings]
    return "\n".join(lines)


def _event_dict(e: DriftEvent) -> dict[str, Any]:
    d = asdict(e)
    d["steps"] = e.steps
    d["high_entropy_chunks"] = list(e.high_entropy_chunks)
    d["chunks_before"] = [asdict(n) for n in e.chunks_before]
    return d


def _progress(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f}"


def _pct(x: float | None) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f}%"


def _json_safe(x: Any) -> Any:
    """NaN/inf -> None, numpy scalars -> Python, tuples -> lists (strict JSON)."""
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x
