"""``ExplainPanel``: an episode's explanation (``capsviz explain``'s JSON document) as a GUI panel, with a
marker in the scene where the pivotal chunk was decided.

The panel shows the success probability at every valued chunk with its 95 % interval (a plot and a table),
and for the pivotal window its regret, the executed chunk's value, log-probability and rank, the gate against
gamma, whether System 2 fired, and what System 2 forced there would have changed.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import viser
import viser.uplot

from capsviz import palette
from capsviz.trace import EpisodeTrace

PIVOTAL_RGB = palette.PIVOTAL
NO_EXPLANATION = "*no explanation for this episode: run `capsviz explain REC --out DIR` (or `capsviz inspect REC --explain`)*"


def _f(x: Any, digits: int = 2) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def _signed(x: Any) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:+.2f}"


def _p(estimate: dict[str, Any] | None) -> str:
    """``0.31 [0.17, 0.49]`` from an ``Estimate.as_dict``."""
    if not estimate or estimate.get("p") is None:
        return "-"
    if estimate.get("trials") == 1:  # an interval of one roll-out carries no information
        return f"{_f(estimate['p'])} (1 roll-out)"
    return f"{_f(estimate['p'])} [{_f(estimate.get('low'))}, {_f(estimate.get('high'))}]"


def pivotal_row(doc: dict[str, Any]) -> dict[str, Any] | None:
    """The chunk entry of ``doc`` that is its pivotal window (None without one)."""
    pivotal = doc.get("pivotal")
    if not pivotal:
        return None
    return next((c for c in doc.get("chunks", []) if c.get("chunk") == pivotal.get("chunk")), None)


def pivotal_markdown(doc: dict[str, Any]) -> str:
    """The pivotal window's figures, one per line."""
    c = pivotal_row(doc)
    if c is None:
        return "**pivotal window: none**: at no valued chunk did a chunk sampled from the policy do better, on average, than the executed chunk"
    executed, forced = c["executed"]["value"].get("p"), c["system2_forced"].get("p")
    change = "-" if executed is None or forced is None else f"{forced - executed:+.2f}"
    return "  \n".join([
        f"**pivotal window: chunk {c['chunk']}** (step {c['step']})",
        f"expected regret **{_signed(c.get('expected_regret'))}**: a chunk sampled there {_p(c.get('expected') or {})} against the "
        f"executed chunk's {_p(c['executed']['value'])}",
        f"best of {doc.get('samples', '')} alternatives ({c['best']['label']}) {_p(c['best']['value'])}: regret {_f(c['regret'])}",
        f"executed chunk: log-prob {_f(c['executed']['logp'])}, rank {c['executed']['rank']} of {c['executed']['candidates']}",
        "greedy: no System 2" if doc.get("method") == "greedy" else
        f"gate {_f(c['gate_value'], 3)} vs gamma {_f(c['gamma'], 3)}: System 2 **{'fired' if c['gate_fired'] else 'did not fire'}**",
        f"System 2 forced there ({doc.get('system2_method', '')}): success {_p(c['system2_forced'])}, {change} against executed",
        f"own success from here {_p(c['own'])}",
    ])  # fmt: skip


def chunks_markdown(doc: dict[str, Any]) -> str:
    """One table row per valued chunk; the pivotal one in bold."""
    pivot = (doc.get("pivotal") or {}).get("chunk")
    rows = [f"{doc.get('task', '')} seed {doc.get('seed', '')}, {doc.get('method', '')}: {len(doc.get('chunks', []))} of "
            f"{doc.get('total_chunks') or len(doc.get('chunks', []))} chunks valued, S = {doc.get('samples', '')}", "",
            "| chunk | step | own success [95% CI] | executed | best | regret | log p (rank) | gate / gamma | S2 |",
            "|---:|---:|:---|---:|---:|---:|---:|---:|:---:|"]  # fmt: skip
    for c in doc.get("chunks", []):
        b = "**" if c["chunk"] == pivot else ""
        rows.append(f"| {b}{c['chunk']}{b} | {c['step']} | {_p(c['own'])} | {_f(c['executed']['value'].get('p'))} | "
                    f"{_f(c['best']['value'].get('p'))} | {b}{_f(c['regret'])}{b} | {_f(c['executed']['logp'])} "
                    f"({c['executed']['rank']}/{c['executed']['candidates']}) | {_f(c['gate_value'], 3)} / {_f(c['gamma'], 3)} | "
                    f"{'yes' if c['gate_fired'] else 'no'} |")  # fmt: skip
    return "\n".join(rows)


def success_plot_data(doc: dict[str, Any]) -> tuple[np.ndarray, ...]:
    """uPlot columns: step, own success, its low and high 95 % bounds, at each valued chunk (NaN as 0 trials)."""
    chunks = doc.get("chunks", [])
    value = lambda c, k: np.nan if c["own"].get(k) is None else float(c["own"][k])  # noqa: E731
    steps = np.array([float(c["step"]) for c in chunks], np.float64)
    return (steps, *(np.array([value(c, k) for c in chunks], np.float64) for k in ("p", "low", "high")))


class ExplainPanel:
    """A GUI folder ``Why it failed (explain)`` and the pivotal marker under ``root`` in the scene."""

    def __init__(self, server: viser.ViserServer, *, root: str) -> None:
        self.server = server
        self.doc: dict[str, Any] | None = None
        g = server.gui
        with g.add_folder("Why it failed (explain)", order=-5):
            self.pivotal = g.add_markdown(NO_EXPLANATION)
            self.jump = g.add_button("Jump to pivotal window", disabled=True)
            self.plot = g.add_uplot(
                data=(np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2)),
                series=(
                    viser.uplot.Series(label="step"),
                    viser.uplot.Series(label="own success", stroke=palette.css(palette.OWN_SUCCESS_PLOT), width=2),
                    viser.uplot.Series(label="95% low", stroke=palette.css(palette.OWN_INTERVAL_PLOT), width=1, dash=[4, 4]),
                    viser.uplot.Series(label="95% high", stroke=palette.css(palette.OWN_INTERVAL_PLOT), width=1, dash=[4, 4]),
                ),
                scales={"x": viser.uplot.Scale(time=False, auto=True), "y": viser.uplot.Scale(range=(0.0, 1.0))},
                legend=viser.uplot.Legend(show=True),
                title="success probability at the valued chunks",
                aspect=1.6,
                visible=False,
            )
            self.table = g.add_markdown("")
        self._marker = server.scene.add_icosphere(f"{root}/pivotal", radius=0.02, color=PIVOTAL_RGB, visible=False)
        self._label = server.scene.add_label(f"{root}/pivotal/label", "pivotal window", visible=False)

    @property
    def marker_visible(self) -> bool:
        return bool(self._marker.visible)

    @property
    def marker_position(self) -> np.ndarray:
        return np.asarray(self._marker.position)

    def show(self, doc: dict[str, Any] | None, trace: EpisodeTrace, *, offset: np.ndarray) -> None:
        """Show ``doc`` (None: no explanation) for ``trace``; the marker at the end effector where the pivotal
        chunk was decided, plus ``offset`` ``[3]`` (the view's path offset)."""
        self.doc = doc
        with self.server.atomic():
            if doc is None:
                self.pivotal.content, self.table.content = NO_EXPLANATION, ""
                self.plot.visible = self._marker.visible = self._label.visible = False
                self.jump.disabled = True
                return
            self.pivotal.content = pivotal_markdown(doc)
            self.table.content = chunks_markdown(doc)
            if len(doc.get("chunks", [])) >= 1:
                self.plot.data = success_plot_data(doc)
                self.plot.visible = True
            row = pivotal_row(doc)
            if row is None or not trace.steps:
                self._marker.visible = self._label.visible = False
                self.jump.disabled = True
                return
            step = min(max(int(row["step"]) - 1, 0), trace.n_steps - 1)  # where the decision was taken
            self._marker.position = tuple(np.asarray(trace.steps[step].ee_pos, np.float32) + offset.astype(np.float32))
            self._label.text = f"pivotal window: chunk {row['chunk']} (regret {_f(row['regret'])})"
            self._marker.visible = self._label.visible = True
            self.jump.disabled = False

    @property
    def pivotal_step(self) -> int | None:
        row = None if self.doc is None else pivotal_row(self.doc)
        return None if row is None else int(row["step"])
