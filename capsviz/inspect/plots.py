"""PNG plots of recorded episodes (matplotlib, Agg backend: no display needed).

- ``plot_episode``: token entropy per step (mean over the step's ``D`` tokens) and the chunk's gate value
  against step, the gamma line, System-2 chunks marked, drift events shaded, the end reason's step marked;
  below it, progress and the subgoal distance.
- ``plot_trigger_histogram``: the trigger rate of every episode of a run.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from capsviz import palette
from capsviz.envs.endings import EndCode
from capsviz.inspect.drift import DriftEvent
from capsviz.inspect.summary import EpisodeSummary
from capsviz.trace.episode import EpisodeTrace

DRIFT_COLORS = {kind: palette.css(rgb) for kind, rgb in palette.FIGURE_DRIFT.items()}
"""Shading of drift events by kind."""
END_COLORS = {success: palette.css(rgb) for success, rgb in palette.FIGURE_END.items()}
"""The end reason's step line: success, any other reason."""
DPI = 110


def _pyplot():  # -> module matplotlib.pyplot
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def step_entropy(trace: EpisodeTrace) -> tuple[np.ndarray, np.ndarray]:
    """``([T] steps, [T] entropy)``: the mean entropy (nats) of the greedy-chunk tokens that decode each
    step's action (the chunk's mean when its entropy is not ``[A * D]``); NaN before the first chunk."""
    steps = np.asarray([st.step for st in trace.steps], np.int64)
    out = np.full(len(steps), np.nan)
    for i, c in enumerate(trace.chunks):
        end = trace.chunks[i + 1].step if i + 1 < len(trace.chunks) else (int(steps[-1]) + 1 if len(steps) else c.step)
        a, d = c.actions.shape
        per_action = c.entropy.reshape(a, d).mean(axis=1) if c.entropy.size == a * d else np.full(a, np.mean(c.entropy))
        for step in range(c.step, min(end, len(out))):
            out[step] = per_action[min(step - c.step, a - 1)]
    return steps, out


def plot_episode(trace: EpisodeTrace, events: Sequence[DriftEvent], path: Path) -> Path:
    """Write the episode plot of ``trace`` to ``path`` (PNG); returns ``path``."""
    plt = _pyplot()
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(10, 6), sharex=True, gridspec_kw={"height_ratios": [3, 2]})
    steps, entropy = step_entropy(trace)
    top.plot(steps, entropy, color=palette.css(palette.FIGURE_ENTROPY), lw=1.2, label="token entropy (mean per step, nats)")
    if trace.chunks:
        starts = np.asarray([c.step for c in trace.chunks])
        gate = np.asarray([c.gate_value for c in trace.chunks])
        gamma = np.asarray([c.gamma for c in trace.chunks])
        end = int(steps[-1]) + 1 if len(steps) else int(starts[-1]) + 1
        edges = np.append(starts, max(end, int(starts[-1]) + 1))
        top.stairs(gate, edges, baseline=None, color=palette.css(palette.FIGURE_GATE_VALUE), lw=1.2, label="gate value (per chunk)")
        top.stairs(gamma, edges, baseline=None, color=palette.css(palette.FIGURE_GAMMA), lw=1.5, ls="--", label="gamma")
        fired = np.asarray([c.gate_fired for c in trace.chunks], bool)
        changed = np.asarray([c.changed for c in trace.chunks], bool)
        for mask, color, label in ((fired & ~changed, palette.css(palette.FIGURE_KEPT), "System 2 (kept greedy)"),
                                   (fired & changed, palette.css(palette.FIGURE_CHANGED), "System 2 (changed chunk)")):  # fmt: skip
            if mask.any():
                top.scatter(starts[mask], gate[mask], marker="^", color=color, zorder=3, label=label)
    progress = [st.progress for st in trace.steps]
    distance = [st.subgoal_distance for st in trace.steps]
    bottom.plot(steps, progress, color=palette.css(palette.FIGURE_PROGRESS), label="progress")
    bottom.plot(steps, distance, color=palette.css(palette.FIGURE_DISTANCE), lw=1.0, label="subgoal distance (m)")
    reason = trace.ended.reason if trace.ended is not None else None
    for ax in (top, bottom):
        for e in events:
            ax.axvspan(e.step - 0.5, e.end_step + 0.5, color=DRIFT_COLORS[e.kind], alpha=0.25, lw=0,
                       label=f"drift: {e.kind}" if ax is top else None)  # fmt: skip
        if reason is not None and reason.step >= 0:
            ax.axvline(reason.step, color=END_COLORS[reason.code == EndCode.SUCCESS], lw=1.5, ls=":",
                       label=f"end reason: {reason.code.value} (step {reason.step})" if ax is top else None)  # fmt: skip
    _dedupe_legend(top, loc="upper right", fontsize=7)
    bottom.legend(loc="upper left", fontsize=7)
    top.set_ylabel("nats")
    bottom.set_xlabel("step")
    s = trace.started
    outcome = {True: "success", False: "failure", None: "no outcome"}[trace.success]
    if reason is not None and reason.code != EndCode.SUCCESS:
        outcome += f" ({reason.short()})"
    top.set_title(f"{s.task} {s.method} episode {s.episode} seed {s.seed}: {outcome}, {trace.n_steps} steps, "
                  f"{len(trace.gated_chunks())}/{len(trace.chunks)} chunks gated, {len(events)} drift event(s)", fontsize=9)  # fmt: skip
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def plot_trigger_histogram(summaries: Sequence[EpisodeSummary], path: Path) -> Path:
    """Write the histogram of per-episode trigger rates (successes and failures stacked) to ``path``."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    bins = np.linspace(0.0, 1.0, 21)
    groups = [(name, palette.css(palette.FIGURE_OUTCOME[success]), success) for name, success in (("success", True), ("failure", False), ("no outcome", None))]
    data = [[e.trigger_rate for e in summaries if e.success is flag] for _, _, flag in groups]
    ax.hist(data, bins=bins, stacked=True, color=[c for _, c, _ in groups], label=[n for n, _, _ in groups])
    ax.set_xlabel("trigger rate (gated chunks / chunks)")
    ax.set_ylabel("episodes")
    ax.set_title(f"trigger rate over {len(summaries)} episode(s)", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def write_plots(traces: Sequence[EpisodeTrace], summaries: Sequence[EpisodeSummary], out: Path) -> list[Path]:
    """Every plot of a run into ``out``: one ``<file stem>.png`` per trace (``episode_0000.png`` for
    ``episode_0000.rrd``; ``_<n>`` appended when two runs share a name) and ``trigger_rate.png``."""
    written: list[Path] = []
    used: set[str] = set()
    for n, (trace, summary) in enumerate(zip(traces, summaries, strict=True)):
        stem = Path(trace.source).stem if trace.source.endswith(".rrd") else f"episode_{trace.started.episode:04d}"
        if stem in used:
            stem = f"{stem}_{n}"
        used.add(stem)
        written.append(plot_episode(trace, summary.drift_events, out / f"{stem}.png"))
    written.append(plot_trigger_histogram(summaries, out / "trigger_rate.png"))
    return written


def _dedupe_legend(ax, **kwargs) -> None:
    handles, labels = ax.get_legend_handles_labels()
    seen: dict[str, object] = {}
    for h, label in zip(handles, labels, strict=True):
        seen.setdefault(label, h)
    if seen:
        ax.legend(list(seen.values()), list(seen.keys()), **kwargs)
