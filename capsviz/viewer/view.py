"""``TraceView``: one episode trace drawn in viser at a chosen control step, with the proposal review.

It reads only an ``EpisodeTrace`` (never the live loop), so the live app and the recording inspector use
the same code: ``set_trace`` then ``show(step)``. At the step it draws the bodies' poses, the end-effector
trail so far, the executed chunk's predicted path (blue), the greedy chunk's (grey, when CAPS changed it)
and, at a gated chunk, every System-2 proposal as a ghost path (green accepted, red rejected; the brighter,
the higher its log-prob). The proposal panel lists the chain; selecting an iteration highlights its ghost
(yellow), shows its actions against the greedy chunk, and plays its lookahead roll-out as a ghost
end effector.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np
import viser
import viser.uplot

from capsviz.runtime.events import ChunkDecided
from capsviz.sinks.scene import scene_model
from capsviz.trace import EpisodeTrace
from capsviz.viewer.scene import MjcfScene

ACCEPTED_RGB = np.array([60, 200, 90])
REJECTED_RGB = np.array([230, 60, 60])
EXECUTED_RGB = (40, 120, 255)
GREEDY_RGB = (150, 150, 150)
HIGHLIGHT_RGB = (255, 200, 0)
TRAIL_RGB = (20, 60, 160)
END_RGB = {True: (60, 200, 90), False: (255, 40, 40)}
"""The end-reason marker: success, any other reason."""
GHOST_THICKNESS = 0.006
"""World-space line thickness of ghost paths, metres (the highlighted one is 2.5 times thicker)."""
NONE = "none"
"""Proposal dropdown entry when nothing is selected."""


def path_segments(path: np.ndarray, start: np.ndarray | None) -> np.ndarray:
    """``[A, 3]`` points (optionally preceded by ``start [3]``) -> ``[A-1 (or A), 2, 3]`` line segments."""
    points = path if start is None else np.concatenate([start[None], path])
    return np.stack([points[:-1], points[1:]], axis=1).astype(np.float32)


def logp_weights(logp: np.ndarray) -> np.ndarray:
    """``[N]`` log-probs -> ``[N]`` weights in [0.25, 1], 1 for the most likely proposal (softmax-normalised)."""
    if len(logp) == 0:
        return np.zeros(0)
    w = np.exp(logp - logp.max())
    return 0.25 + 0.75 * w


def proposal_label(c: ChunkDecided, k: int) -> str:
    return (f"iter {k}: cut {int(c.cut[k])}, log p {c.logp_new[k]:.2f}, "
            f"p_acc {c.accept_prob[k]:.2f}, {'accepted' if c.accepted[k] else 'rejected'}")  # fmt: skip


class TraceView:
    """Draws an ``EpisodeTrace`` in ``server`` (scene under ``root``; GUI in a folder named ``title``).

    Args:
        server: the viser server.
        root: scene-tree prefix (two views side by side use two roots and offsets).
        offset: ``[3]`` world translation of this view's scene, metres.
        title: GUI folder title.
    """

    def __init__(self, server: viser.ViserServer, *, root: str = "/trace", offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 title: str = "Decision") -> None:  # fmt: skip
        self.server, self.root = server, root
        self.offset = np.asarray(offset, np.float32)
        self.trace: EpisodeTrace | None = None
        self.step = -1
        """Control step shown (-1: the episode's start)."""
        self.selected: int | None = None
        """Selected System-2 iteration of the chunk shown (None: none)."""
        self._scene: MjcfScene | None = None
        self._scene_file = ""
        self._chunk_shown: int | None = None
        self._plot_len = -1
        self._rollout_stop = threading.Event()
        self.on_change: list[Callable[[], None]] = []
        """Called after every ``show`` (the apps refresh their own panels)."""
        s = server.scene
        self._trail = s.add_line_segments(f"{root}/trail", np.zeros((1, 2, 3)), TRAIL_RGB, thickness=0.003, visible=False)
        self._executed = s.add_line_segments(f"{root}/executed", np.zeros((1, 2, 3)), EXECUTED_RGB, thickness=GHOST_THICKNESS,
                                             visible=False)  # fmt: skip
        self._greedy = s.add_line_segments(f"{root}/greedy", np.zeros((1, 2, 3)), GREEDY_RGB, thickness=GHOST_THICKNESS,
                                           visible=False)  # fmt: skip
        self._ghosts = s.add_line_segments(f"{root}/proposals", np.zeros((1, 2, 3)), (0, 0, 0), thickness=GHOST_THICKNESS,
                                           visible=False)  # fmt: skip
        self._highlight = s.add_line_segments(f"{root}/highlight", np.zeros((1, 2, 3)), HIGHLIGHT_RGB,
                                              thickness=2.5 * GHOST_THICKNESS, visible=False)  # fmt: skip
        self._ee = s.add_icosphere(f"{root}/ee", radius=0.012, color=EXECUTED_RGB, visible=False)
        self._ghost_ee = s.add_icosphere(f"{root}/ghost_ee", radius=0.014, color=HIGHLIGHT_RGB, visible=False)
        self._end = s.add_icosphere(f"{root}/end_reason", radius=0.016, color=END_RGB[False], visible=False)

        g = server.gui
        with g.add_folder(title):
            self.status = g.add_markdown("*no episode yet*")
            self.plot = g.add_uplot(
                data=(np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2)),
                series=(
                    viser.uplot.Series(label="step"),
                    viser.uplot.Series(label="mean entropy (nats)", stroke="#3b82f6", width=2),
                    viser.uplot.Series(label="gate value", stroke="#8b5cf6", width=2),
                    viser.uplot.Series(label="gamma", stroke="#f59e0b", width=2, dash=[6, 4]),
                ),
                scales={"x": viser.uplot.Scale(time=False, auto=True)},
                legend=viser.uplot.Legend(show=True),
                title="entropy and gate against step",
                aspect=1.6,
            )
        with g.add_folder("System-2 proposals"):
            self.proposal_table = g.add_markdown("*no gated chunk at this step*")
            self.proposal_select = g.add_dropdown("Proposal", options=(NONE,), initial_value=NONE)
            self.prev_iter = g.add_button("Previous iteration", icon=viser.Icon.ARROW_LEFT)
            self.next_iter = g.add_button("Next iteration", icon=viser.Icon.ARROW_RIGHT)
            self.play_rollout = g.add_button("Play roll-out", icon=viser.Icon.PLAYER_PLAY)
            self.actions_plot = g.add_uplot(
                data=(np.zeros(2), np.zeros(2), np.zeros(2)),
                series=(
                    viser.uplot.Series(label="action value index"),
                    viser.uplot.Series(label="greedy", stroke="#9ca3af", width=2),
                    viser.uplot.Series(label="selected proposal", stroke="#eab308", width=2),
                ),
                scales={"x": viser.uplot.Scale(time=False, auto=True), "y": viser.uplot.Scale(range=(-1.0, 1.0))},
                legend=viser.uplot.Legend(show=True),
                title="actions: selected proposal vs greedy",
                aspect=1.6,
                visible=False,
            )

        @self.proposal_select.on_update
        def _(_event: viser.GuiEvent) -> None:
            value = self.proposal_select.value
            self.select(None if value == NONE else int(value.split(":")[0].removeprefix("iter ")))

        @self.prev_iter.on_click
        def _(_event: viser.GuiEvent) -> None:
            self._step_iteration(-1)

        @self.next_iter.on_click
        def _(_event: viser.GuiEvent) -> None:
            self._step_iteration(+1)

        @self.play_rollout.on_click
        def _(_event: viser.GuiEvent) -> None:
            self.start_rollout()

    # -- what is shown ------------------------------------------------------------------------------

    @property
    def chunk(self) -> ChunkDecided | None:
        """The chunk executing at the shown step."""
        if self.trace is None:
            return None
        return self.trace.chunk_at(max(self.step, 0))

    def set_trace(self, trace: EpisodeTrace) -> None:
        """Show ``trace`` from now on (loads its scene when it differs from the one shown)."""
        self.trace = trace
        self._chunk_shown = None
        self._plot_len = -1
        self.selected = None
        if trace.started.scene != self._scene_file:
            model = scene_model(trace.started.scene)
            self._scene = MjcfScene(self.server, model, f"{self.root}/scene", tuple(self.offset))
            self._scene_file = trace.started.scene
            if not self.offset.any():  # the first view frames the camera on its scene
                center = np.asarray(model.stat.center, np.float64)
                extent = float(model.stat.extent)
                cam = self.server.initial_camera
                cam.look_at = tuple(center)
                cam.position = tuple(center + extent * np.array([0.0, -0.55, 0.6]))
                cam.up = (0.0, 0.0, 1.0)

    def show(self, step: int) -> None:
        """Draw the trace at control step ``step`` (clamped to the steps there are; -1 = before the first)."""
        trace = self.trace
        if trace is None:
            return
        self.step = min(max(step, -1), trace.n_steps - 1)
        with self.server.atomic():
            self._draw_world()
            chunk_index = trace.chunk_index_at(max(self.step, 0))
            if chunk_index != self._chunk_shown:
                self._chunk_shown = chunk_index
                self.selected = None
                self._draw_chunk()
            self._draw_plot()
            self.status.content = self.status_markdown()
        for callback in self.on_change:
            callback()

    def _draw_world(self) -> None:
        trace = self.trace
        assert trace is not None
        if self.step >= 0 and self._scene is not None:
            st = trace.steps[self.step]
            self._scene.set_pose(st.body_pos, st.body_quat)
            self._ee.position = tuple(st.ee_pos + self.offset)
            self._ee.visible = True
            if self.step >= 1:
                trail = np.stack([s.ee_pos for s in trace.steps[: self.step + 1]]) + self.offset
                self._trail.points = path_segments(trail, None)
                self._trail.visible = True
            else:
                self._trail.visible = False
        else:
            self._ee.visible = self._trail.visible = False
        self._draw_end_reason()

    def _draw_end_reason(self) -> None:
        """The end reason's place, from its step on (where it has one)."""
        ended = self.trace.ended if self.trace is not None else None
        reason = ended.reason if ended is not None else None
        if reason is None or reason.position is None or reason.step < 0 or self.step < reason.step:
            self._end.visible = False
            return
        self._end.color = END_RGB[ended.success]
        self._end.position = tuple(np.asarray(reason.position, np.float32) + self.offset)
        self._end.visible = True

    def _decision_ee(self, c: ChunkDecided) -> np.ndarray | None:
        """End-effector position when ``c`` was decided (the paths start there)."""
        trace = self.trace
        assert trace is not None
        return trace.steps[c.step - 1].ee_pos + self.offset if 0 < c.step <= trace.n_steps else None

    def _draw_chunk(self) -> None:
        c = self.chunk
        self._highlight.visible = self._ghost_ee.visible = False
        self.actions_plot.visible = False
        if c is None:
            self._executed.visible = self._greedy.visible = self._ghosts.visible = False
            self.proposal_table.content = "*no chunk decided yet*"
            self.proposal_select.options = (NONE,)
            return
        start = self._decision_ee(c)
        if c.executed_path is not None:
            self._executed.points = path_segments(c.executed_path + self.offset, start)
            self._executed.visible = True
        else:
            self._executed.visible = False
        if c.changed and c.greedy_path is not None:
            self._greedy.points = path_segments(c.greedy_path + self.offset, start)
            self._greedy.visible = True
        else:
            self._greedy.visible = False
        n = len(c.cut)
        if n and c.ghost_paths is not None and len(c.ghost_paths) == n:
            weights = logp_weights(c.logp_new)
            segs, colors = [], []
            for k in range(n):
                seg = path_segments(c.ghost_paths[k] + self.offset, start)
                base = ACCEPTED_RGB if c.accepted[k] else REJECTED_RGB
                rgb = (base * weights[k] + 255 * (1 - weights[k]) * 0.35).clip(0, 255).astype(np.uint8)
                segs.append(seg)
                colors.append(np.broadcast_to(rgb, seg.shape).copy())
            self._ghosts.points = np.concatenate(segs)
            self._ghosts.colors = np.concatenate(colors)
            self._ghosts.visible = True
        else:
            self._ghosts.visible = False
        if n:
            self.proposal_table.content = self.proposal_markdown(c)
            options = (NONE, *(proposal_label(c, k) for k in range(n)))
            self.proposal_select.options = options
            self.proposal_select.value = NONE
        else:
            why = "System 1 (gate below gamma)" if not c.gate_fired else "System 2 ran no iterations"
            self.proposal_table.content = f"chunk {c.chunk}: {why}; no proposals"
            self.proposal_select.options = (NONE,)

    def _draw_plot(self) -> None:
        trace = self.trace
        assert trace is not None
        n = trace.n_steps
        if n == self._plot_len:
            return
        self._plot_len = n
        if n < 2:
            return
        steps = np.arange(n, dtype=np.float64)
        entropy, gate, gamma = np.zeros(n), np.zeros(n), np.zeros(n)
        for c in trace.chunks:
            a = max(len(c.actions), 1)
            per_step = c.entropy.reshape(a, -1).mean(axis=1) if c.entropy.size % a == 0 else np.full(a, c.entropy.mean())
            lo, hi = c.step, min(c.step + a, n)
            if lo >= n:
                break
            entropy[lo:hi] = per_step[: hi - lo]
            gate[lo:hi] = c.gate_value
            gamma[lo:hi] = c.gamma if np.isfinite(c.gamma) else 0.0
        self.plot.data = (steps, entropy, gate, gamma)

    # -- proposal review ----------------------------------------------------------------------------

    def select(self, k: int | None) -> None:
        """Select System-2 iteration ``k`` of the shown chunk (None clears): highlight its ghost and plot its actions."""
        c = self.chunk
        n = 0 if c is None else len(c.cut)
        if k is not None and not 0 <= k < n:
            raise ValueError(f"iteration {k} out of range: the chunk shown has {n} proposals")
        self.selected = k
        self._rollout_stop.set()
        with self.server.atomic():
            self._ghost_ee.visible = False
            if k is None or c is None:
                self._highlight.visible = False
                self.actions_plot.visible = False
            else:
                if c.ghost_paths is not None and len(c.ghost_paths) == n:
                    self._highlight.points = path_segments(c.ghost_paths[k] + self.offset, self._decision_ee(c))
                    self._highlight.visible = True
                greedy = c.greedy_actions.reshape(-1).astype(np.float64)
                proposal = c.proposal_actions[k].reshape(-1).astype(np.float64)
                self.actions_plot.data = (np.arange(len(greedy), dtype=np.float64), greedy, proposal)
                self.actions_plot.visible = True
            label = NONE if k is None or c is None else proposal_label(c, k)
            if self.proposal_select.value != label:
                self.proposal_select.value = label
            self.status.content = self.status_markdown()

    @property
    def highlighted_path(self) -> np.ndarray | None:
        """``[A, 3]`` ghost path drawn highlighted (None when nothing is)."""
        c = self.chunk
        if self.selected is None or c is None or c.ghost_paths is None:
            return None
        return c.ghost_paths[self.selected]

    def _step_iteration(self, delta: int) -> None:
        c = self.chunk
        n = 0 if c is None else len(c.cut)
        if not n:
            return
        k = (-1 if delta > 0 else n) if self.selected is None else self.selected
        self.select(min(max(k + delta, 0), n - 1))

    def start_rollout(self, seconds_per_action: float = 0.15) -> None:
        """Move a ghost end effector along the selected proposal's predicted path (in a background thread)."""
        path = self.highlighted_path
        if path is None:
            return
        self._rollout_stop.set()
        stop = self._rollout_stop = threading.Event()

        def play() -> None:
            self._ghost_ee.visible = True
            for point in path:
                if stop.is_set():
                    return
                self._ghost_ee.position = tuple(point + self.offset)
                time.sleep(seconds_per_action)

        threading.Thread(target=play, name="capsviz-rollout", daemon=True).start()

    # -- text ---------------------------------------------------------------------------------------

    def proposal_markdown(self, c: ChunkDecided) -> str:
        rows = [(f"**chunk {c.chunk}** (step {c.step}): gate {c.gate_value:.3f} vs gamma {c.gamma:.3f}; "
                f"{int(c.accepted.sum())}/{len(c.cut)} accepted; {'changed' if c.changed else 'kept'} the greedy chunk"),
                "", "| iter | cut | log p new | log p old | p accept | accepted |", "|---:|---:|---:|---:|---:|:---:|"]  # fmt: skip
        for k in range(len(c.cut)):
            rows.append(f"| {k} | {int(c.cut[k])} | {c.logp_new[k]:.2f} | {c.logp_old[k]:.2f} | {c.accept_prob[k]:.2f} | "
                        f"{'yes' if c.accepted[k] else 'no'} |")  # fmt: skip
        return "\n".join(rows)

    def status_markdown(self) -> str:
        trace = self.trace
        if trace is None:
            return "*no episode yet*"
        st = trace.started
        chunks = [c for c in trace.chunks if c.step <= max(self.step, 0)] if self.step >= 0 else []
        gated = sum(c.gate_fired for c in chunks)
        proposals = sum(len(c.cut) for c in chunks)
        accepted = sum(int(c.accepted.sum()) for c in chunks)
        last = chunks[-1] if chunks else None
        lines = [
            f"**{st.task}** · {st.method} · seed {st.seed}",
            f"*{st.instruction}*",
            f"step **{self.step + 1}** / {trace.n_steps}" + ("" if trace.finished else " (running)"),
            f"trigger rate {gated}/{len(chunks)}" + (f" ({gated / len(chunks):.0%})" if chunks else ""),
            f"acceptance {accepted}/{proposals}" + (f" ({accepted / proposals:.0%})" if proposals else ""),
        ]
        if last is not None:
            system = "System 2" if last.gate_fired else "System 1"
            lines.append(f"last decision: chunk {last.chunk}, {system}, gate {last.gate_value:.3f}"
                         + (", changed" if last.changed else ""))  # fmt: skip
        if self.step >= 0:
            s = trace.steps[self.step]
            lines.append(f"subgoal {s.subgoal_index}: {s.subgoal} ({s.subgoal_distance:.3f} m to go), progress {s.progress:.0%}")
        if trace.ended is not None:
            r = trace.ended.reason
            here = " ← **this step**" if r.step == self.step else (" (later)" if r.step > self.step else "")
            lines.append(f"outcome: **{'success' if trace.ended.success else 'failure'}**: "
                         f"{r.code.value}" + (f" at step {r.step}" if r.step >= 0 else "") + here)  # fmt: skip
            lines.append(f"*{r.text}*")
        return "  \n".join(lines)
