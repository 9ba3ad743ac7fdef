"""Drift events: where an episode's progress signal stalls or goes backward, and what CAPS did just before.

The signal is the task's own: ``StepTaken.progress`` (fraction of the episode done) and, within a
subgoal, ``StepTaken.subgoal_distance`` (metres still to cover). Progress clips distances beyond each
subgoal's reference, so the detector works on an unclipped **advance** in metres,

    advance = SUBGOAL_ADVANCE_M * subgoal_index - subgoal_distance,

where a new subgoal outranks any distance in the bundled workspaces (all under 1 m), with progress as a
backstop for tasks whose distance means little.

- **regress**: the advance falls ``REGRESS_DISTANCE_M`` below its best since the last regress (or the
  subgoal index falls), or progress falls ``REGRESS_PROGRESS`` below its best. The event runs from the
  step after the best to the worst step before the signal comes back ``REGRESS_RECOVERY_M``.
- **stall**: at least ``STALL_WINDOW`` steps outside any regress during which the episode neither
  advances (``STALL_MIN_APPROACH_M`` closer, ``STALL_MIN_PROGRESS`` more progress, or a new subgoal) nor
  regresses from where the run began.
- **failure**: the step where the task detected the failure the episode ended with (its end reason, e.g.
  the puck touching a wall), with its sentence as ``cause``. A failure that ends the episode at once (fork)
  leaves the progress signal no time to stall or regress, so without it such an episode shows no event.
- **pivotal**: given an explanation of the episode (``capsviz explain``'s JSON), the first step of its
  pivotal window, the decision that lost the most success probability, with its regret, the gate against
  gamma and whether System 2 fired there as ``cause``. Progress rarely moves where the decision is made
  (fork's route choice), so this is the one event placed by value rather than by the progress signal.

The defaults were set on the bundled tasks' scripted experts (40 seeds each, action noise 0.1, every
episode a success): their longest such run is 15 steps and their worst setback 4.5 cm / 0.05 progress,
so a successful demonstration yields no event, while a policy that freezes, dithers or backs away does.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np

from capsviz.envs.endings import EndCode
from capsviz.trace.episode import EpisodeTrace

DriftKind = Literal["stall", "regress", "failure", "pivotal"]

SUBGOAL_ADVANCE_M = 1.0
"""Metres of advance a new subgoal is worth (more than any subgoal distance in the bundled tasks)."""
STALL_WINDOW = 16
"""Steps without advance that make a stall: 0.8 s at 20 Hz, four 4-action chunks (experts pause <= 15)."""
STALL_MIN_APPROACH_M = 0.01
"""Metres closer to the subgoal that count as advancing (5 % of fork's 2 cm top step, a third of tabletop's 3 cm)."""
STALL_MIN_PROGRESS = 0.01
"""Progress gain that counts as advancing (1 % of the episode)."""
REGRESS_DISTANCE_M = 0.06
"""Metres of advance lost from the best that make a regress (experts lose at most 4.5 cm to noise and gusts)."""
REGRESS_PROGRESS = 0.10
"""Progress lost from the best that makes a regress (experts lose at most 0.05)."""
REGRESS_RECOVERY_M = 0.03
"""Metres the advance must come back from its worst for a regress to end there (hysteresis)."""
TROUGH_TOLERANCE_M = 0.001
"""Steps within this many metres of the worst count as the worst (the event ends at the first of them)."""
LOOKBACK_STEPS = 8
"""The chunks 'just before' an event: those starting up to this many steps before it (two 4-action chunks),
plus the chunk executing its first step."""
HIGH_ENTROPY_NATS = 1.0
"""Mean token entropy (nats) above which a chunk counts as high-entropy, when the recording's gate is not
``mean_entropy`` (then its own gamma is the threshold). 1 nat is the presets' default gamma."""


@dataclass(frozen=True)
class DriftThresholds:
    """The detector's constants (module defaults); pass another to ``find_drift_events`` to tune it."""

    stall_window: int = STALL_WINDOW
    stall_min_approach_m: float = STALL_MIN_APPROACH_M
    stall_min_progress: float = STALL_MIN_PROGRESS
    regress_distance_m: float = REGRESS_DISTANCE_M
    regress_progress: float = REGRESS_PROGRESS
    regress_recovery_m: float = REGRESS_RECOVERY_M
    lookback_steps: int = LOOKBACK_STEPS


@dataclass(frozen=True)
class ChunkNote:
    """One chunk decision near a drift event."""

    chunk: int
    """Chunk index (``ChunkDecided.chunk``)."""
    step: int
    """Its first step."""
    gate_value: float
    mean_entropy: float
    """Mean token entropy (nats) of its greedy chunk."""
    high_entropy: bool
    gate_fired: bool
    changed: bool


@dataclass(frozen=True)
class DriftEvent:
    """A stretch of steps where the episode stalled or went backward."""

    kind: DriftKind
    step: int
    """First step of the event (for a regress: the first step after the best)."""
    end_step: int
    """Last step of the event, inclusive (for a regress: the worst step)."""
    subgoal: str
    """Subgoal at ``step``."""
    subgoal_index: int
    progress_start: float
    """Progress at ``step - 1`` for a regress (the best), at ``step`` for a stall."""
    progress_end: float
    """Progress at ``end_step``."""
    distance_start: float
    """Subgoal distance (m) at the same step as ``progress_start``."""
    distance_end: float
    setback_m: float
    """Metres of advance lost from start to end (a subgoal lost counts ``SUBGOAL_ADVANCE_M``); ~0 for a stall."""
    chunks_before: tuple[ChunkNote, ...]
    """The chunks just before the event (see ``LOOKBACK_STEPS``), in order."""
    system2_fired: bool
    """System 2 ran on at least one of ``chunks_before``."""
    changed: bool
    """... and changed the executed chunk on at least one of them."""
    cause: str = ""
    """For a failure: the end reason's sentence (``EndReason.text``); for a pivotal event: its regret, gate
    and System 2; "" otherwise."""

    @property
    def steps(self) -> int:
        """Length of the event in steps."""
        return self.end_step - self.step + 1

    @property
    def high_entropy_chunks(self) -> tuple[int, ...]:
        """Chunk indices among ``chunks_before`` whose greedy chunk was high-entropy."""
        return tuple(n.chunk for n in self.chunks_before if n.high_entropy)

    def describe(self) -> str:
        """One line, e.g. ``regress steps 8-16 (subgoal 0 'pass barrier'): progress 0.255 -> 0.176, 7.9 cm back``."""
        if self.kind == "pivotal":
            return (f"pivotal window at step {self.step} (subgoal {self.subgoal_index} {self.subgoal!r}, progress "
                    f"{self.progress_end:.3f}): {self.cause}")  # fmt: skip
        if self.kind == "failure":
            return (f"failure at step {self.step} (subgoal {self.subgoal_index} {self.subgoal!r}, progress "
                    f"{self.progress_end:.3f}): {self.cause}; chunks before: {self._chunks_text() or 'none'}; {self._system2_text()}")  # fmt: skip
        what = f"{self.setback_m * 100:.1f} cm back" if self.kind == "regress" else f"{self.steps} steps without advance"
        return (f"{self.kind} steps {self.step}-{self.end_step} (subgoal {self.subgoal_index} {self.subgoal!r}): progress "
                f"{self.progress_start:.3f} -> {self.progress_end:.3f}, {what}; chunks before: {self._chunks_text() or 'none'}; "
                f"{self._system2_text()}")  # fmt: skip

    def _chunks_text(self) -> str:
        return ", ".join(f"{n.chunk} (gate {n.gate_value:.2f}{', high' if n.high_entropy else ''}"
                         f"{', S2' if n.gate_fired else ''}{', changed' if n.changed else ''})" for n in self.chunks_before)  # fmt: skip

    def _system2_text(self) -> str:
        if not self.system2_fired:
            return "System 2 did not fire"
        return "System 2 fired and changed the chunk" if self.changed else "System 2 fired, kept the greedy chunk"


def advance_signal(trace: EpisodeTrace) -> tuple[np.ndarray, np.ndarray]:
    """``([T] advance in metres, [T] progress)`` of the episode's steps (see the module docstring)."""
    index = np.asarray([st.subgoal_index for st in trace.steps], np.float64)
    distance = np.nan_to_num(np.asarray([st.subgoal_distance for st in trace.steps], np.float64), nan=0.0)
    progress = np.nan_to_num(np.asarray([st.progress for st in trace.steps], np.float64), nan=0.0)
    return SUBGOAL_ADVANCE_M * index - distance, progress


def find_drift_events(trace: EpisodeTrace, thresholds: DriftThresholds | None = None, *,
                      explanation: Mapping[str, Any] | None = None) -> list[DriftEvent]:  # fmt: skip
    """Every stall, regress and failure of ``trace``, and with ``explanation`` (``capsviz explain``'s JSON
    for this episode) its pivotal window, by first step (see the module docstring for the rules)."""
    th = thresholds or DriftThresholds()
    if not trace.has_progress:  # no steps, or an env without a progress signal: nothing to drift from
        return []
    advance, progress = advance_signal(trace)
    regress = _regress_spans(advance, progress, th)
    stalls = _stall_spans(advance, progress, regress, th)
    spans: list[tuple[DriftKind, int, int]] = sorted([("regress", a, b) for a, b in regress] + [("stall", a, b) for a, b in stalls], key=lambda e: e[1])
    events = [_event(trace, kind, a, b, advance, progress, th) for kind, a, b in spans]
    reason = trace.ended.reason if trace.ended is not None else None
    if reason is not None and reason.failure and reason.code != EndCode.TIMEOUT and 0 <= reason.step < len(trace.steps):
        failure = _event(trace, "failure", reason.step, reason.step, advance, progress, th)
        events = sorted([*events, replace(failure, cause=reason.text)], key=lambda e: (e.step, e.kind == "failure"))
    pivotal = pivotal_event(trace, explanation, th) if explanation is not None else None
    if pivotal is not None:
        events = sorted([*events, pivotal], key=lambda e: (e.step, e.kind != "pivotal"))
    return events


def pivotal_event(trace: EpisodeTrace, explanation: Mapping[str, Any], thresholds: DriftThresholds | None = None) -> DriftEvent | None:
    """The drift event at ``explanation``'s pivotal window; None when it names none, or names another
    recording or a step this trace does not have (the explanation is of another episode)."""
    th = thresholds or DriftThresholds()
    pivot = explanation.get("pivotal")
    rid = explanation.get("recording_id")
    if not pivot or not trace.steps or (rid and trace.recording_id and rid != trace.recording_id):
        return None
    positions = [i for i, st in enumerate(trace.steps) if st.step == pivot["step"]]
    if not positions:
        return None
    chunk = next((c for c in explanation.get("chunks", ()) if c.get("chunk") == pivot["chunk"]), None)
    regret, expected = pivot.get("regret"), pivot.get("expected_regret")
    text = f"chunk {pivot['chunk']}" + (f", expected regret {expected:+.2f}" if expected is not None else "")
    text += f", regret {regret:.2f}" if regret is not None else ""
    if chunk is not None:
        best = chunk.get("best") or {}
        executed = ((chunk.get("executed") or {}).get("value") or {}).get("p")
        if executed is not None and best.get("value", {}).get("p") is not None:
            text += f" (executed chunk {executed:.2f} against {best.get('label')} {best['value']['p']:.2f})"
        if explanation.get("method") == "greedy":  # no gate was applied: nothing to compare with gamma
            text += "; greedy: no System 2"
        else:
            fired = "fired" if chunk.get("gate_fired") else "did not fire"
            text += f"; gate {chunk['gate_value']:.3f} vs gamma {chunk['gamma']:.3f}: System 2 {fired}"
    advance, progress = advance_signal(trace)
    return replace(_event(trace, "pivotal", positions[0], positions[0], advance, progress, th), cause=text)


def _regress_spans(adv: np.ndarray, prog: np.ndarray, th: DriftThresholds) -> list[tuple[int, int]]:
    """(first, last) step of every regress: a drawdown from the running best, ended at its trough."""
    spans: list[tuple[int, int]] = []
    t = len(adv)
    peak_a, peak_a_step, peak_p, peak_p_step = adv[0], 0, prog[0], 0
    i = 1
    while i < t:
        if adv[i] >= peak_a - TROUGH_TOLERANCE_M:
            peak_a, peak_a_step = max(peak_a, adv[i]), i
        if prog[i] >= peak_p:
            peak_p, peak_p_step = prog[i], i
        by_advance = peak_a - adv[i] >= th.regress_distance_m
        if not (by_advance or peak_p - prog[i] >= th.regress_progress):
            i += 1
            continue
        signal, recovery = (adv, th.regress_recovery_m) if by_advance else (prog, th.regress_progress / 2)
        start = (peak_a_step if by_advance else peak_p_step) + 1
        trough, trough_step = signal[i], i
        j = i + 1
        while j < t and signal[j] < trough + recovery:
            if signal[j] < trough - (TROUGH_TOLERANCE_M if by_advance else 1e-4):
                trough, trough_step = signal[j], j
            j += 1
        spans.append((start, trough_step))
        # A new baseline from the trough: the next regress must fall from a best reached after it.
        i = trough_step + 1
        peak_a, peak_a_step, peak_p, peak_p_step = adv[trough_step], trough_step, prog[trough_step], trough_step
    return spans


def _stall_spans(adv: np.ndarray, prog: np.ndarray, regress: list[tuple[int, int]], th: DriftThresholds) -> list[tuple[int, int]]:
    """(first, last) step of every run of >= ``stall_window`` steps, outside regresses, with no advance
    and no regress from the run's first step."""
    t = len(adv)
    blocked = np.zeros(t, bool)
    for a, b in regress:
        blocked[a : b + 1] = True
    spans: list[tuple[int, int]] = []
    a = 0
    while a < t:
        if blocked[a]:
            a += 1
            continue
        b = a
        while b + 1 < t and not blocked[b + 1]:
            gain_a, gain_p = adv[b + 1] - adv[a], prog[b + 1] - prog[a]
            if gain_a >= th.stall_min_approach_m or gain_p >= th.stall_min_progress:
                break
            if -gain_a >= th.regress_distance_m or -gain_p >= th.regress_progress:
                break
            b += 1
        if b - a + 1 >= th.stall_window:
            spans.append((a, b))
            a = b + 1
        else:
            a += 1
    return spans


def _or(value: float | int | None, absent: float | int) -> float | int:
    """``value``, or ``absent`` where the environment gives no such signal."""
    return absent if value is None else value


def _event(trace: EpisodeTrace, kind: DriftKind, a: int, b: int, adv: np.ndarray, prog: np.ndarray,
           th: DriftThresholds) -> DriftEvent:  # fmt: skip
    first = max(a - 1, 0) if kind == "regress" else a
    notes = _chunks_before(trace, a, th.lookback_steps)
    start = trace.steps[a]
    return DriftEvent(
        kind, trace.steps[a].step, trace.steps[b].step, start.subgoal or "", int(_or(start.subgoal_index, -1)), float(prog[first]),
        float(prog[b]), _or(trace.steps[first].subgoal_distance, math.nan), _or(trace.steps[b].subgoal_distance, math.nan),
        float(max(adv[first] - adv[b], 0.0)), notes, any(n.gate_fired for n in notes),
        any(n.gate_fired and n.changed for n in notes),
    )  # fmt: skip


def _chunks_before(trace: EpisodeTrace, step_pos: int, lookback: int) -> tuple[ChunkNote, ...]:
    if not trace.chunks:
        return ()
    step = trace.steps[step_pos].step
    current = trace.chunk_index_at(step)
    config = trace.started.config
    notes = []
    for i, c in enumerate(trace.chunks):
        if not (step - lookback <= c.step <= step or i == current):
            continue
        mean = float(np.mean(c.entropy)) if len(c.entropy) else float("nan")
        threshold = c.gamma if config.get("gate") == "mean_entropy" else HIGH_ENTROPY_NATS
        notes.append(ChunkNote(c.chunk, c.step, float(c.gate_value), mean, bool(mean > threshold), bool(c.gate_fired), c.changed))
    return tuple(notes)
