"""Browse saved recordings in the viser view: scrub steps, jump between gated chunks and drift events, and
review the System-2 proposals of any gated chunk. Two recordings are shown side by side, driven by one
slider, with a jump to the step where their executed actions first diverge. Branch recordings
(``capsviz branch``) opened with their parent are drawn in the parent's scene from the branch point,
coloured by outcome; an episode's explanation (``capsviz explain``) is a panel with a marker in the scene
at its pivotal chunk.

The view code is the live app's ``TraceView``; here it is fed ``EpisodeTrace``s read from ``.rrd`` files
(``capsviz.trace.rrd``) instead of the running loop.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import viser

from capsviz.inspect.compare import Divergence
from capsviz.trace import EpisodeTrace
from capsviz.viewer import TraceView
from capsviz.viewer.branches import BranchOverlay, branch_legend, children_of
from capsviz.viewer.explain_panel import ExplainPanel

SIDE_BY_SIDE_GAP = 1.25
"""Second scene's x offset in compare mode, in units of the first scene's extent."""


def episode_label(i: int, trace: EpisodeTrace) -> str:
    st = trace.started
    outcome = "running/cut short" if trace.ended is None else ("success" if trace.ended.success else trace.ended.reason.short())
    return f"{i}: {st.task} {st.method} seed {st.seed} ({outcome}, {trace.n_steps} steps)"


def neighbour(points: Sequence[int], current: int, direction: int) -> int | None:
    """The nearest element of sorted ``points`` strictly after (``direction`` > 0) or before ``current``."""
    if direction > 0:
        later = [p for p in points if p > current]
        return later[0] if later else None
    earlier = [p for p in points if p < current]
    return earlier[-1] if earlier else None


@dataclass
class ReviewApp:
    """The review server; ``show(step)`` is what the slider calls."""

    server: viser.ViserServer
    traces: list[EpisodeTrace]
    views: list[TraceView]
    url: str
    drift_steps: list[list[int]]
    """Per trace, the steps where drift events start."""
    divergence: int | None = None
    """Compare mode: first step where the two recordings' executed actions differ (or one has ended)."""
    pivotal: list[str] = field(default_factory=list)
    """Per trace, its pivotal window in one line ("" when it has no explanation; ``capsviz explain``)."""
    explanations: list[dict[str, Any] | None] = field(default_factory=list)
    """Per trace, its explanation (``capsviz explain``'s JSON document) or None."""
    overlays: list[BranchOverlay] = field(default_factory=list)
    """Per view, the branch paths of the trace it shows."""
    panel: ExplainPanel | None = None
    """The explanation of the (first) trace shown."""
    current: int = 0
    """Index of the trace shown (in single mode)."""
    step: int = 0
    """Step on the slider (each view clamps it to its own length)."""
    gui: dict[str, Any] = field(default_factory=dict)
    stopped: threading.Event = field(default_factory=threading.Event)

    @property
    def compare(self) -> bool:
        return len(self.views) == 2

    def shown(self) -> list[EpisodeTrace]:
        return self.traces[:2] if self.compare else [self.traces[self.current]]

    def show(self, step: int) -> None:
        """Every view at control step ``step``; the slider follows."""
        longest = max(t.n_steps for t in self.shown())
        step = self.step = min(max(step, 0), max(longest - 1, 0))
        for view, trace in zip(self.views, self.shown()):
            view.show(min(step, trace.n_steps - 1))
        slider = self.gui.get("slider")
        if slider is not None and int(slider.value) != step:
            slider.value = step
        self.gui["where"].content = self.where_markdown()

    def select_episode(self, index: int) -> None:
        self.current = index
        trace = self.traces[index]
        self.views[0].set_trace(trace)
        self.refresh_overlays()
        slider = self.gui["slider"]
        slider.max = max(trace.n_steps - 1, 1)
        self.show(0)

    def refresh_overlays(self) -> None:
        """Each view's branch paths and the explanation panel, for the traces now shown."""
        for view, overlay, trace in zip(self.views, self.overlays, self.shown()):
            overlay.show(children_of(trace, self.traces), offset=view.path_offset)
        if "branches" in self.gui:
            self.gui["branches"].content = (
                "  \n".join(filter(None, (branch_legend(o.children) for o in self.overlays)))
                or "*no branch recordings of this episode opened (`capsviz branch REC --chunk K --out DIR`, then open REC and DIR together)*"
            )
        if self.panel is not None:
            first = self.shown()[0]
            doc = self.explanations[self.traces.index(first)] if self.explanations else None
            self.panel.show(doc, first, offset=self.views[0].path_offset)

    def gated_steps(self) -> list[int]:
        trace = self.shown()[0]
        return sorted({c.step for c in trace.chunks if c.gate_fired})

    def jump(self, points: Sequence[int], direction: int) -> None:
        target = neighbour(points, self.step, direction)
        if target is not None:
            self.show(target)

    def where_markdown(self) -> str:
        trace = self.shown()[0]
        drift = self.drift_steps[self.traces.index(trace)] if self.drift_steps else []
        lines = [(f"step **{self.step}** of {trace.n_steps - 1}; gated chunks start at "
                 f"{', '.join(map(str, self.gated_steps()[:20])) or 'none'}")]  # fmt: skip
        lines.append(f"drift events at steps {', '.join(map(str, drift[:20])) or 'none'}")
        if trace.ended is not None and trace.ended.reason.step >= 0:
            lines.append(f"ended: {trace.ended.reason.code.value} at step {trace.ended.reason.step}")
        if self.pivotal and self.pivotal[self.traces.index(trace)]:
            lines.append(f"**{self.pivotal[self.traces.index(trace)]}**")
        if self.compare:
            lines.append("executed actions first diverge at step " + (str(self.divergence) if self.divergence is not None
                                                                        else "none (identical over the common steps)"))  # fmt: skip
        return "  \n".join(lines)

    def serve_forever(self) -> None:
        try:
            while not self.stopped.wait(0.5):
                pass
        finally:
            self.server.stop()

    def stop(self) -> None:
        self.stopped.set()


def serve_traces(
    traces: Sequence[EpisodeTrace],
    *,
    host: str = "127.0.0.1",
    port: int = 8080,
    drift: Sequence[Sequence[Any]] | None = None,
    compare: Divergence | None = None,
    explanations: Sequence[dict[str, Any] | None] | None = None,
    print_fn: Callable[[str], None] = print,
    block: bool = True,
) -> ReviewApp:
    """Serve ``traces`` in the viser view; blocks until Ctrl-C when ``block``.

    Args:
        drift: per trace, its drift events (anything with a ``step`` attribute, or plain step numbers); a
            ``pivotal`` event (``find_drift_events`` given an explanation) is also named in the panel.
        compare: the first two traces' ``capsviz.inspect.compare`` result: show them side by side (one
            slider) with a jump to where they diverge, instead of one trace at a time.
        explanations: per trace, its explanation (``capsviz explain``'s JSON) or None: the explain panel.

    Branch recordings among ``traces`` are drawn in their parent's scene; the first episode shown is the
    first one that has branches among ``traces`` (else the first).
    """
    if not traces:
        raise ValueError("no recordings to show")
    if compare is not None and len(traces) < 2:
        raise ValueError("compare mode needs two recordings")
    server = viser.ViserServer(host=host, port=port, verbose=False)
    loopback = host in ("127.0.0.1", "localhost", "::1")
    url = f"http://{'127.0.0.1' if loopback else host}:{server.get_port()}"
    drift_steps = [sorted(int(getattr(e, "step", e)) for e in events) for events in drift] if drift else [[] for _ in traces]
    traces = list(traces)
    if compare is not None:
        first = traces[0]
        from capsviz.sinks.scene import scene_model

        gap = SIDE_BY_SIDE_GAP * float(scene_model(first.started.scene).stat.extent)
        views = [TraceView(server, root="/a", title=f"A: {traces[0].started.method} seed {traces[0].started.seed}"),
                 TraceView(server, root="/b", offset=(gap, 0.0, 0.0),
                           title=f"B: {traces[1].started.method} seed {traces[1].started.seed}")]  # fmt: skip
    else:
        views = [TraceView(server)]
    pivotal = [next((e.describe() for e in events if getattr(e, "kind", "") == "pivotal"), "") for events in drift] if drift else []
    app = ReviewApp(server, traces, views, url, drift_steps, compare.step if compare is not None else None, pivotal,
                    list(explanations) if explanations is not None else [None] * len(traces))  # fmt: skip
    app.overlays = [BranchOverlay(server, root=view.root) for view in views]
    if compare is None:
        app.current = next((i for i, t in enumerate(traces) if children_of(t, traces)), 0)
    g = server.gui
    longest = max(t.n_steps for t in app.shown())
    with g.add_folder("Recording", order=-10):
        if compare is None and len(traces) > 1:
            labels = tuple(episode_label(i, t) for i, t in enumerate(traces))
            episode = g.add_dropdown("Episode", options=labels, initial_value=labels[app.current])

            @episode.on_update
            def _(_: viser.GuiEvent) -> None:
                app.select_episode(labels.index(episode.value))

        app.gui["slider"] = slider = g.add_slider("Step", min=0, max=max(longest - 1, 1), step=1, initial_value=0)
        prev_step, next_step = g.add_button("Previous step"), g.add_button("Next step")
        prev_gated, next_gated = g.add_button("Previous gated chunk"), g.add_button("Next gated chunk")
        prev_drift, next_drift = g.add_button("Previous drift event"), g.add_button("Next drift event")
        if compare is not None:
            diverge = g.add_button("Jump to first divergence")

            @diverge.on_click
            def _(_: viser.GuiEvent) -> None:
                if app.divergence is not None:
                    app.show(app.divergence)

        app.gui["where"] = g.add_markdown("")
    with g.add_folder("Branches", order=-6):
        show_branches = g.add_checkbox("Show branch paths", initial_value=True)
        app.gui["branches"] = g.add_markdown("")

    @show_branches.on_update
    def _(_: viser.GuiEvent) -> None:
        for overlay in app.overlays:
            overlay.set_enabled(bool(show_branches.value))

    app.panel = panel = ExplainPanel(server, root=views[0].root)

    @panel.jump.on_click
    def _(_: viser.GuiEvent) -> None:
        if panel.pivotal_step is not None:
            app.show(panel.pivotal_step)

    @slider.on_update
    def _(_: viser.GuiEvent) -> None:
        if int(slider.value) != app.step:
            app.show(int(slider.value))

    prev_step.on_click(lambda _: app.show(max(app.step - 1, 0)))
    next_step.on_click(lambda _: app.show(app.step + 1))
    prev_gated.on_click(lambda _: app.jump(app.gated_steps(), -1))
    next_gated.on_click(lambda _: app.jump(app.gated_steps(), +1))
    current_drift = lambda: app.drift_steps[app.traces.index(app.shown()[0])]
    prev_drift.on_click(lambda _: app.jump(current_drift(), -1))
    next_drift.on_click(lambda _: app.jump(current_drift(), +1))

    for view, trace in zip(views, app.shown()):
        view.set_trace(trace)
    app.refresh_overlays()
    app.show(0)
    print_fn(f"viser view: {url}")
    if not loopback:
        print_fn(f"warning: the view listens on {host} and has no authentication")
    if block:
        try:
            app.serve_forever()
        except KeyboardInterrupt:
            pass
    return app
