"""An ``Explanation`` as a summary table, a JSON document, a PNG plot and a sidecar Rerun recording.

The sidecar has the episode's application and recording id, so opened next to the episode in the Rerun
viewer its ``/explain/...`` entities join the episode's own, on the same ``step`` and ``chunk`` timelines
(``docs/recording-schema.md``, "Explain sidecar").
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from capsviz import palette
from capsviz.explain.analysis import ChunkValue, Explanation
from capsviz.explain.estimate import Estimate

# Sidecar entity paths.
EXPLAIN = "/explain"
OWN = "/explain/success/own"
METHOD = "/explain/success/method"
EXECUTED = "/explain/value/executed"
BEST = "/explain/value/best"
SYSTEM2 = "/explain/value/system2"
REGRET = "/explain/regret"
PIVOTAL = "/explain/pivotal"
SUMMARY = "/explain/summary"


def _f(x: float | None, digits: int = 2) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


TABLE_LEGEND = (
    "own: success from this chunk on under the policy's own sampling (S branches; 95% Wilson interval); method: "
    "the recorded method decided again here; executed: the recorded chunk, then the recorded method (1 roll-out "
    "when the method is deterministic); expected: a chunk sampled from the policy here, then the recorded method "
    "(pooled over S); exp.regret: expected minus executed (ranks the pivotal window); best alternative / best "
    "regret: the best of the alternatives tried (grows with S: one lucky roll-out gives 1); S2 forced: System 2 "
    "forced open here; logp / rank: the executed chunk's log-probability and rank among the candidates; gate / "
    "gamma / S2: the recorded gate, its threshold and whether System 2 ran"
)


def summary_table(x: Explanation) -> str:
    """One line per valued chunk, the pivotal window marked ``<<``, a closing line naming it and the legend."""
    outcome = "unknown" if x.success is None else ("success" if x.success else "failure")
    greedy = x.method == "greedy"
    lines = [f"{x.source}: {x.task} seed {x.seed}, {x.method}, {outcome} after {x.steps} steps; "
             f"{x.samples} samples per chunk, own success at all {x.total_chunks} chunks, {len(x.chunks)} valued (the largest drops), "
             f"{x.branches} branches, {x.seconds:.1f} s",
             f"{'chunk':>5} {'step':>4} {'own [95% CI]':>17} {'method':>6} {'executed':>8} {'expected':>8} {'exp.regret':>10} "
             f"{'best alternative':>26} {'best regret':>11} {'S2 forced':>9} {'logp':>7} {'rank':>7} {'gate':>6} {'gamma':>6} {'S2':>3}"]  # fmt: skip
    for i, c in enumerate(x.chunks):
        low, high = c.own.interval
        best = c.best
        mark = (" <<" if i == x.pivotal else "") + (" (located)" if i == x.located else "")
        gate = f"{'greedy: no System 2':>21}" if greedy else f"{_f(c.gate_value, 3):>6} {_f(c.gamma, 3):>6} {'yes' if c.gate_fired else 'no':>3}"
        lines.append(f"{c.chunk:>5} {c.step:>4} {_f(c.own.p):>5} [{_f(low)}, {_f(high)}] {_f(c.method.p):>6} "
                     f"{_f(c.executed.value.p):>8} {_f(c.expected.p):>8} {_signed(c.expected_regret):>10} {best.label[:19]:>19} "
                     f"{_f(best.value.p):>6} {_f(c.regret):>11} {_f(c.system2.p):>9} {_f(c.executed.logp):>7} "
                     f"{f'{c.executed_rank}/{c.candidates}':>7} {gate}{mark}")  # fmt: skip
    lines.append(pivotal_sentence(x))
    lines.append(f"columns: {TABLE_LEGEND}")
    return "\n".join(lines)


def _signed(x: float) -> str:
    return "-" if math.isnan(x) else f"{x:+.2f}"


def _rollouts(value: Estimate) -> str:
    """A value with what it rests on: its interval, or "1 roll-out" where an interval would carry no information."""
    if value.trials == 1:
        return f"{_f(value.p)} (1 roll-out)"
    low, high = value.interval
    return f"{_f(value.p)} [{_f(low)}, {_f(high)}] ({value.trials} roll-outs)"


def pivotal_sentence(x: Explanation) -> str:
    """The pivotal window in one sentence."""
    c = x.pivotal_chunk
    if c is None:
        return "pivotal window: none (at no valued chunk did a chunk sampled from the policy do better, on average, than the executed chunk)"
    gate = ("greedy: no System 2" if x.method == "greedy"
            else f"gate {_f(c.gate_value, 3)} vs gamma {_f(c.gamma, 3)}: System 2 {'fired' if c.gate_fired else 'did not fire'}")  # fmt: skip
    return (f"pivotal window: chunk {c.chunk} (step {c.step}): executed chunk success {_rollouts(c.executed.value)}, a chunk "
            f"sampled there {_rollouts(c.expected)}: expected regret {_signed(c.expected_regret)}; best alternative "
            f"({c.best.label}) {_rollouts(c.best.value)}, best-of-{x.samples} regret {_f(c.regret)}; executed log-prob "
            f"{_f(c.executed.logp)} (rank {c.executed_rank} of {c.candidates}); {gate}; System 2 forced there "
            f"({x.system2_method}): success {_f(c.system2.p)} against {_f(c.executed.value.p)}")  # fmt: skip


def _chunk_dict(c: ChunkValue) -> dict[str, Any]:
    return {
        "chunk": c.chunk, "step": c.step, "gate_value": c.gate_value, "gamma": c.gamma, "gate_fired": c.gate_fired,
        "own": c.own.as_dict(), "method": c.method.as_dict(),
        "executed": {"value": c.executed.value.as_dict(), "logp": c.executed.logp, "rank": c.executed_rank,
                     "candidates": c.candidates},
        "alternatives": [{"label": o.label, "value": o.value.as_dict(), "logp": o.logp} for o in c.options],
        "best": {"label": c.best.label, "value": c.best.value.as_dict()},
        "regret": c.regret, "expected": c.expected.as_dict(), "expected_regret": c.expected_regret,
        "system2_forced": c.system2.as_dict(),
    }  # fmt: skip


def as_json(x: Explanation) -> dict[str, Any]:
    """The explanation as plain JSON types (NaN as None)."""
    pivotal = x.pivotal_chunk
    doc = {
        "source": x.source, "recording_id": x.recording_id, "task": x.task, "seed": x.seed, "method": x.method,
        "success": x.success, "steps": x.steps, "samples": x.samples, "repeats": x.repeats,
        "deterministic": x.deterministic, "system2_method": x.system2_method, "branches": x.branches,
        "seconds": x.seconds, "total_chunks": x.total_chunks,
        "located": None if x.located is None else x.chunks[x.located].chunk,
        "pivotal": None if pivotal is None else {"chunk": pivotal.chunk, "step": pivotal.step, "regret": pivotal.regret,
                                                 "expected_regret": pivotal.expected_regret, "sentence": pivotal_sentence(x)},
        "chunks": [_chunk_dict(c) for c in x.chunks],
        "profile": [{"chunk": k, "step": step, "own": own.as_dict()} for k, step, own in x.profile],
    }  # fmt: skip
    return _clean(doc)


def _clean(value: Any) -> Any:
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_clean(v) for v in value]
    return value


def plot(x: Explanation, path: Path) -> Path:
    """PNG: success probability against step at the probed chunks (own sampling with its 95 % band, the recorded method, the
    executed chunk, the best alternative), the gate value against gamma below, the pivotal chunk marked."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    import numpy as np

    steps = np.array([c.step for c in x.chunks])
    profile = x.profile or [(c.chunk, c.step, c.own) for c in x.chunks]
    profile_steps = np.array([step for _, step, _ in profile])
    own = np.array([o.p for _, _, o in profile])
    band = np.array([o.interval for _, _, o in profile]).reshape(-1, 2)
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(9, 6), sharex=True, height_ratios=[2, 1])
    # values at chunk starts: points joined by lines, not steps held until the next chunk
    top.fill_between(profile_steps, band[:, 0], band[:, 1], alpha=0.2, color=palette.css(palette.EXPLAIN_OWN))
    top.plot(profile_steps, own, ".-", color=palette.css(palette.EXPLAIN_OWN), label="own sampling (95% CI)")
    top.plot(steps, [c.method.p for c in x.chunks], ".--", color=palette.css(palette.EXPLAIN_METHOD), label=f"recorded method ({x.method})")
    top.plot(steps, [c.executed.value.p for c in x.chunks], "o", color=palette.css(palette.EXPLAIN_EXECUTED), label="executed chunk")
    top.plot(steps, [c.best.value.p for c in x.chunks], "^", color=palette.css(palette.EXPLAIN_BEST), label="best alternative")
    top.set_ylim(-0.05, 1.05)
    top.set_ylabel("success probability")
    bottom.step(steps, [c.gate_value for c in x.chunks], where="post", color=palette.css(palette.EXPLAIN_GATE_VALUE), label="gate value")
    bottom.step(steps, [c.gamma for c in x.chunks], where="post", color=palette.css(palette.EXPLAIN_METHOD), linestyle="--", label="gamma")
    fired = [c.step for c in x.chunks if c.gate_fired]
    if fired:
        bottom.plot(fired, [c.gate_value for c in x.chunks if c.gate_fired], "s", color=palette.css(palette.EXPLAIN_PIVOTAL), label="System 2 ran")
    bottom.set_xlabel("step")
    bottom.set_ylabel("gate")
    if x.pivotal_chunk is not None:
        for ax in (top, bottom):
            ax.axvline(x.pivotal_chunk.step, color=palette.css(palette.EXPLAIN_PIVOTAL), alpha=0.6)
        top.annotate(f"pivotal: chunk {x.pivotal_chunk.chunk}", (x.pivotal_chunk.step, 1.0), color=palette.css(palette.EXPLAIN_PIVOTAL))
    top.legend(loc="upper right", fontsize=8)
    bottom.legend(loc="upper right", fontsize=8)
    top.set_title(f"{x.task} seed {x.seed} ({x.method}): explain, {x.samples} samples per chunk, {len(x.chunks)} of {x.total_chunks} chunks valued")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_sidecar(x: Explanation, path: Path) -> Path:
    """The ``/explain/...`` entities as a recording with the episode's application and recording id."""
    import numpy as np
    import rerun as rr

    from capsviz.trace import schema as s

    rec = rr.RecordingStream(s.APPLICATION_ID, recording_id=x.recording_id or None)
    rec.save(str(path))
    steps = np.array([c.step for c in x.chunks], np.int64)
    chunks = np.array([c.chunk for c in x.chunks], np.int64)
    times = [rr.TimeColumn(s.STEP, sequence=steps), rr.TimeColumn(s.CHUNK, sequence=chunks)]
    series = {OWN: [c.own.p for c in x.chunks], METHOD: [c.method.p for c in x.chunks],
              EXECUTED: [c.executed.value.p for c in x.chunks], BEST: [c.best.value.p for c in x.chunks],
              SYSTEM2: [c.system2.p for c in x.chunks], REGRET: [c.regret for c in x.chunks]}  # fmt: skip
    for entity, values in series.items():
        rec.send_columns(entity, indexes=times, columns=rr.Scalars.columns(scalars=np.asarray(values, np.float64)))
    for entity, low_high in ((f"{OWN}/low", 0), (f"{OWN}/high", 1)):
        bound = np.asarray([c.own.interval[low_high] for c in x.chunks], np.float64)
        rec.send_columns(entity, indexes=times, columns=rr.Scalars.columns(scalars=bound))
    rec.log(SUMMARY, rr.TextDocument(summary_table(x)), static=True)
    if x.pivotal_chunk is not None:
        c = x.pivotal_chunk
        rec.set_time(s.STEP, sequence=c.step)
        rec.set_time(s.CHUNK, sequence=c.chunk)
        rec.log(PIVOTAL, rr.TextLog(pivotal_sentence(x), level="WARN"))
    rec.flush()
    rec.disconnect()
    return path
