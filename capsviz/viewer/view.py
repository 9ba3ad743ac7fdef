"""``TraceView``: one episode trace drawn in viser at a chosen control step, with the proposal review.

It reads only an ``EpisodeTrace`` (never the live loop), so the live app and the recording inspector use
the same code: ``set_trace`` then ``show(step)``. At the step it draws the bodies' poses, the end-effector
trail so far, the executed chunk's predicted path (blue), the greedy chunk's (grey, when CAPS changed it)
and, at a gated chunk, every System-2 proposal as a ghost path (green accepted, red rejected; the brighter,
the higher its log-prob). Each path is a line over its chunk's actions and dotted past them, where the
lookahead held the chunk's last action up to ``capsviz.sim.GHOST_HORIZON`` control steps (an extrapolation
under the real physics, not the policy's next chunks; the panel says so). The proposal panel lists the
chain; selecting an iteration highlights its ghost (yellow), shows its actions against the greedy chunk,
and plays its lookahead roll-out as a ghost end effector.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import mujoco
import numpy as np
import viser
import viser.uplot

from capsviz import palette
from capsviz.runtime.events import ChunkDecided
from capsviz.sinks.scene import scene_model
from capsviz.trace import EpisodeTrace
from capsviz.trace.episode import config_from_dict
from capsviz.trace.lengths import own_actions, token_lengths
from capsviz.viewer.scene import MjcfScene

ACCEPTED_RGB = np.array(palette.ACCEPTED)
REJECTED_RGB = np.array(palette.REJECTED)
EXECUTED_RGB = palette.EXECUTED
GREEDY_RGB = palette.GREEDY
HIGHLIGHT_RGB = palette.HIGHLIGHT
TRAIL_RGB = palette.TRAIL
DIM_COLORS = tuple(palette.css(rgb) for rgb in palette.DIMENSION_PLOT)
"""Line colour per action dimension in the actions plot (greedy dashed, the selected proposal solid)."""
GHOST_PX = 3.0
"""Screen-space line width of proposal ghost paths, pixels: readable at any camera distance (the executed
path is drawn wider, the highlighted proposal widest)."""
EXECUTED_PX, GREEDY_PX, HIGHLIGHT_PX, TRAIL_PX = 5.0, 4.0, 8.0, 2.0
HORIZON_DOT = 0.0045
"""Diameter (metres) of the dots that draw every path past its chunk (the held last action): dotted, so it
reads apart from the chunk's line as the extrapolation it is."""
LIFT_MARGIN = 0.01
"""Paths float this far (metres) above the tallest movable object, which would hide them otherwise."""
CAMERA_DISTANCE, PANEL_SHIFT = 0.42, 0.12
"""Default camera distance, and how far right of the workspace's centre it aims, in workspace diagonals."""
END_RGB = {True: palette.SUCCESS, False: palette.FAILURE}
"""The end-reason marker: success, any other reason."""
NONE = "none"
"""Proposal dropdown entry when nothing is selected."""


def split_path(path: np.ndarray, actions: int) -> tuple[np.ndarray, np.ndarray | None]:
    """``[T, 3]`` predicted path -> (the chunk's ``[actions, 3]`` points, the held part ``[T - actions + 1, 3]``
    from the chunk's last point on, None when the path stops at the chunk)."""
    if len(path) <= actions or actions < 1:
        return path, None
    return path[:actions], path[actions - 1 :]


def path_segments(path: np.ndarray, start: np.ndarray | None) -> np.ndarray:
    """``[A, 3]`` points (optionally preceded by ``start [3]``) -> ``[A-1 (or A), 2, 3]`` line segments."""
    points = path if start is None else np.concatenate([start[None], path])
    return np.stack([points[:-1], points[1:]], axis=1).astype(np.float32)


def _forward(model: mujoco.MjModel) -> mujoco.MjData:
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return data


def path_lift(model: mujoco.MjModel) -> float:
    """Metres to raise drawn paths by so the body that carries the end effector (the puck, the gripper) does
    not hide them: from the ``ee`` site to the top of that body's geoms, plus ``LIFT_MARGIN`` (0 without a site)."""
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "ee")
    if site < 0:
        return 0.0
    data = _forward(model)
    body = int(model.site_bodyid[site])
    subtree = {body} | {b for b in range(model.nbody) if _has_ancestor(model, b, body)}
    geoms = [g for g in range(model.ngeom) if int(model.geom_bodyid[g]) in subtree]
    if not geoms:
        return 0.0
    top = max(float(data.geom_xpos[g, 2] + model.geom_rbound[g]) for g in geoms)
    return max(0.0, top - float(data.site_xpos[site, 2])) + LIFT_MARGIN


def _has_ancestor(model: mujoco.MjModel, body: int, ancestor: int) -> bool:
    while body > 0:
        body = int(model.body_parentid[body])
        if body == ancestor:
            return True
    return False


def workspace_camera(model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    """(look-at point, camera position) that frame the scene's workspace from the front and above: the box
    around every geom except planes (floors) and geoms larger than a metre, which ``model.stat`` includes."""
    data = _forward(model)
    keep = [g for g in range(model.ngeom) if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_PLANE and model.geom_rbound[g] < 1.0]
    if not keep:
        center, size = np.asarray(model.stat.center, np.float64), float(model.stat.extent)
    else:
        r = model.geom_rbound[keep][:, None]
        lo, hi = (data.geom_xpos[keep] - r).min(axis=0), (data.geom_xpos[keep] + r).max(axis=0)
        center, size = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    direction = np.array([0.0, -0.62, 0.78])  # about 50 degrees above the table, from the front
    # Aim a little right of the workspace: the GUI panel covers the right quarter of the window.
    aim = center + np.array([PANEL_SHIFT * size, 0.0, 0.0])
    return aim, aim + CAMERA_DISTANCE * size * direction


def action_plot_data(greedy: np.ndarray, proposal: np.ndarray, first_step: int) -> tuple[np.ndarray, ...]:
    """uPlot columns for ``[A, D]`` greedy and proposal chunks: control steps ``first_step .. + A - 1``, then
    for each dimension d the proposal line and the greedy line (``1 + 2 D`` arrays of A values)."""
    steps = np.arange(first_step, first_step + len(greedy), dtype=np.float64)
    columns: list[np.ndarray] = [steps]
    for d in range(greedy.shape[1]):
        columns += [proposal[:, d].astype(np.float64), greedy[:, d].astype(np.float64)]
    return tuple(columns)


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
        self.pending_method: str | None = None
        """Method the controls switched to, which applies from the next chunk decision (None: no switch)."""
        self.on_change: list[Callable[[], None]] = []
        """Called after every ``show`` (the apps refresh their own panels)."""
        s = server.scene

        def lines(name: str, color: tuple[int, int, int], px: float) -> viser.LineSegmentsHandle:
            return s.add_line_segments(f"{root}/{name}", np.zeros((1, 2, 3)), color, thickness=px, thickness_units="screen",
                                       visible=False)  # fmt: skip

        self._trail = lines("trail", TRAIL_RGB, TRAIL_PX)
        self._ghosts = lines("proposals", (0, 0, 0), GHOST_PX)
        self._greedy = lines("greedy", GREEDY_RGB, GREEDY_PX)
        self._executed = lines("executed", EXECUTED_RGB, EXECUTED_PX)
        self._highlight = lines("highlight", HIGHLIGHT_RGB, HIGHLIGHT_PX)
        self._horizon = s.add_point_cloud(f"{root}/horizon", np.zeros((1, 3), np.float32), np.zeros((1, 3), np.uint8),
                                          point_size=HORIZON_DOT, point_shape="circle", visible=False)  # fmt: skip
        """Every drawn path past its chunk (the held last action), a dot per control step in its path's colour."""
        self._ends = s.add_point_cloud(f"{root}/proposal_ends", np.zeros((1, 3), np.float32), np.zeros((1, 3), np.uint8),
                                       point_size=0.012, point_shape="circle", visible=False)  # fmt: skip
        """Where each proposal leads: a dot at the end of its path, in its colour."""
        self._ee = s.add_icosphere(f"{root}/ee", radius=0.012, color=EXECUTED_RGB, visible=False)
        self._ghost_ee = s.add_icosphere(f"{root}/ghost_ee", radius=0.016, color=HIGHLIGHT_RGB, visible=False)
        self._lift: np.ndarray = np.zeros(3, np.float32)
        """Added to every drawn path and the ghost end effector (``LIFT_MARGIN`` above the tallest movable object)."""
        self._end = s.add_icosphere(f"{root}/end_reason", radius=0.016, color=END_RGB[False], visible=False)

        g = server.gui
        with g.add_folder(title):
            self.status = g.add_markdown("*no episode yet*")
            self.plot = g.add_uplot(
                data=(np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2)),
                series=(
                    viser.uplot.Series(label="step"),
                    viser.uplot.Series(label="mean entropy (nats)", stroke=palette.css(palette.ENTROPY_PLOT), width=2),
                    viser.uplot.Series(label="gate value", stroke=palette.css(palette.GATE_VALUE_PLOT), width=2),
                    viser.uplot.Series(label="gamma", stroke=palette.css(palette.GAMMA_PLOT), width=2, dash=[6, 4]),
                ),
                scales={"x": viser.uplot.Scale(time=False, auto=True)},
                legend=viser.uplot.Legend(show=True),
                title="entropy and gate against step",
                aspect=1.6,
            )
        with g.add_folder("System-2 proposals") as folder:
            self.path_legend = g.add_markdown("")
            """What the drawn paths cover (the chunk, then the held last action), for the chunk shown."""
            self.proposal_table = g.add_markdown("*no gated chunk at this step*")
            self.proposal_select = g.add_dropdown("Proposal", options=(NONE,), initial_value=NONE)
            self.prev_iter = g.add_button("Previous iteration", icon=viser.Icon.ARROW_LEFT)
            self.next_iter = g.add_button("Next iteration", icon=viser.Icon.ARROW_RIGHT)
            self.play_rollout = g.add_button("Play roll-out", icon=viser.Icon.PLAYER_PLAY)
            self._proposal_folder = folder
            self.actions_plot: viser.GuiUplotHandle | None = None
            """Selected proposal's actions against greedy, one pair of lines per action dimension (made per D)."""
            self._plot_dims = 0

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

    @property
    def variable_length(self) -> bool:
        """The trace's chunks end at a stop token (``EpisodeStarted.stop_token``)."""
        return self.trace is not None and self.trace.started.stop_token is not None

    def token_lengths(self, c: ChunkDecided) -> dict[str, np.ndarray]:
        """Tokens of ``c``'s executed and greedy chunks (``[]`` int64) and of each proposal (``[N]``)."""
        stop = self.trace.started.stop_token if self.trace is not None else None
        return {"executed": token_lengths(c.tokens, stop), "greedy": token_lengths(c.greedy_tokens, stop),
                "proposals": token_lengths(c.proposals, stop)}  # fmt: skip

    def own_actions(self, c: ChunkDecided) -> dict[str, np.ndarray]:
        """How many of ``c``'s actions are its own (drawn as its line), for its executed and greedy chunks
        and each proposal (``capsviz.trace.lengths.own_actions``): all of them for fixed-length chunks."""
        st = self.trace.started if self.trace is not None else None
        stop, per_action = (st.stop_token, st.tokens_per_action) if st is not None else (None, None)
        a = len(c.actions)
        return {"executed": own_actions(c.tokens, stop, per_action, a), "greedy": own_actions(c.greedy_tokens, stop, per_action, a),
                "proposals": own_actions(c.proposals, stop, per_action, a)}  # fmt: skip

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
            self._lift = np.array([0.0, 0.0, path_lift(model)], np.float32)
            if not self.offset.any():  # the first view frames the camera on its scene's workspace
                look_at, position = workspace_camera(model)
                cam = self.server.initial_camera
                cam.look_at = tuple(look_at)
                cam.position = tuple(position)
                cam.up = (0.0, 0.0, 1.0)

    def set_pending_method(self, method: str) -> None:
        """The controls switched to ``method``: say so in the header until a chunk is decided under it."""
        self.pending_method = method
        if self.trace is not None:
            self.status.content = self.status_markdown()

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
                trail = np.stack([s.ee_pos for s in trace.steps[: self.step + 1]]) + self.path_offset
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
        if ended is None or reason is None or reason.position is None or reason.step < 0 or self.step < reason.step:
            self._end.visible = False
            return
        self._end.color = END_RGB[bool(ended.success)]
        self._end.position = tuple(np.asarray(reason.position, np.float32) + self.offset)
        self._end.visible = True

    def _decision_ee(self, c: ChunkDecided) -> np.ndarray | None:
        """End-effector position when ``c`` was decided, as drawn (the paths start there)."""
        trace = self.trace
        assert trace is not None
        return trace.steps[c.step - 1].ee_pos + self.path_offset if 0 < c.step <= trace.n_steps else None

    @property
    def path_offset(self) -> np.ndarray:
        """``[3]`` added to every drawn path: the view's offset plus the lift above the end effector's body."""
        return self.offset + self._lift

    def _draw_chunk(self) -> None:
        c = self.chunk
        self._highlight.visible = self._ghost_ee.visible = False
        self._hide_actions_plot()
        if c is None:
            self._executed.visible = self._greedy.visible = self._ghosts.visible = self._ends.visible = False
            self._horizon.visible = False
            self.path_legend.content = ""
            self.proposal_table.content = "*no chunk decided yet*"
            self.proposal_select.options = (NONE,)
            return
        start = self._decision_ee(c)
        own = self.own_actions(c)
        tails: list[tuple[np.ndarray, np.ndarray]] = []  # (held part [P, 3], rgb [3]) of every path drawn

        def chunk_part(path: np.ndarray, rgb: np.ndarray, actions: int) -> np.ndarray:
            """Segments of ``path`` over its chunk's own ``actions``; its held part goes to ``tails``."""
            path = path + self.path_offset
            if actions < 1:  # a chunk that ends at its first token: all of it is held
                tails.append((path if start is None else np.concatenate([start[None], path]), rgb))
                return np.zeros((0, 2, 3), np.float32)
            head, tail = split_path(path, actions)
            if tail is not None:
                tails.append((tail, rgb))
            return path_segments(head, start)

        def draw(handle: viser.LineSegmentsHandle, segments: np.ndarray) -> None:
            handle.visible = len(segments) > 0
            if len(segments):
                handle.points = segments

        if c.executed_path is not None:
            draw(self._executed, chunk_part(c.executed_path, np.array(EXECUTED_RGB), int(own["executed"])))
        else:
            self._executed.visible = False
        if c.changed and c.greedy_path is not None:
            draw(self._greedy, chunk_part(c.greedy_path, np.array(GREEDY_RGB), int(own["greedy"])))
        else:
            self._greedy.visible = False
        n = len(c.cut)
        if n and c.ghost_paths is not None and len(c.ghost_paths) == n:
            weights = logp_weights(c.logp_new)
            segs, colors, ends = [], [], []
            for k in range(n):
                base = ACCEPTED_RGB if c.accepted[k] else REJECTED_RGB
                rgb = (base * (0.55 + 0.45 * weights[k])).clip(0, 255).astype(np.uint8)  # darker, never washed out
                seg = chunk_part(c.ghost_paths[k], rgb, int(own["proposals"][k]))
                segs.append(seg)
                colors.append(np.broadcast_to(rgb, seg.shape).copy())
                ends.append(rgb)
            draw(self._ghosts, np.concatenate(segs))
            if self._ghosts.visible:
                self._ghosts.colors = np.concatenate(colors)
            self._ends.points = (c.ghost_paths[:, -1] + self.path_offset).astype(np.float32)
            self._ends.colors = np.stack(ends)
            self._ends.visible = True
        else:
            self._ghosts.visible = self._ends.visible = False
        if tails:
            self._horizon.points = np.concatenate([tail[1:] for tail, _ in tails]).astype(np.float32)  # from the chunk's end on
            self._horizon.colors = np.concatenate([np.tile(np.asarray(rgb, np.uint8), (len(tail) - 1, 1)) for tail, rgb in tails])
            self._horizon.visible = True
        else:
            self._horizon.visible = False
        self.path_legend.content = self.path_legend_markdown(c)
        if n:
            self.proposal_table.content = self.proposal_markdown(c)
            options = (NONE, *(proposal_label(c, k) for k in range(n)))
            self.proposal_select.options = options
            self.proposal_select.value = NONE
        else:
            self.proposal_table.content = f"chunk {c.chunk}: {self.no_proposals_reason(c)}; no proposals"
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
                self._hide_actions_plot()
            else:
                if c.ghost_paths is not None and len(c.ghost_paths) == n:
                    self._highlight.points = path_segments(c.ghost_paths[k] + self.path_offset, self._decision_ee(c))
                    self._highlight.visible = True
                plot = self._actions_plot(c.greedy_actions.shape[1])
                plot.data = action_plot_data(c.greedy_actions, c.proposal_actions[k], c.step)
                plot.visible = True
            label = NONE if k is None or c is None else proposal_label(c, k)
            if self.proposal_select.value != label:
                self.proposal_select.value = label
            self.status.content = self.status_markdown()

    def _hide_actions_plot(self) -> None:
        if self.actions_plot is not None:
            self.actions_plot.visible = False

    def _actions_plot(self, dims: int) -> viser.GuiUplotHandle:
        """The actions plot for ``dims`` action dimensions (rebuilt when a task with another D is shown)."""
        if self.actions_plot is not None and self._plot_dims == dims:
            return self.actions_plot
        if self.actions_plot is not None:
            self.actions_plot.remove()
        series = [viser.uplot.Series(label="control step")]
        for d in range(dims):
            color = DIM_COLORS[d % len(DIM_COLORS)]
            # the greedy line dashed and on top: where the two coincide, the selected one shows through its gaps
            series.append(viser.uplot.Series(label=f"selected a[{d}]", stroke=color, width=3))
            series.append(viser.uplot.Series(label=f"greedy a[{d}]", stroke=palette.css(palette.GREEDY_PLOT), width=2, dash=[5, 5]))
        with self._proposal_folder:
            self.actions_plot = self.server.gui.add_uplot(
                data=tuple(np.zeros(2) for _ in series), series=tuple(series),
                scales={"x": viser.uplot.Scale(time=False, auto=True), "y": viser.uplot.Scale(range=(-1.05, 1.05))},
                legend=viser.uplot.Legend(show=True), title="actions: selected proposal (solid) vs greedy (dashed)",
                aspect=1.4, visible=False,
            )  # fmt: skip
        self._plot_dims = dims
        return self.actions_plot

    @property
    def highlighted_path(self) -> np.ndarray | None:
        """``[T, 3]`` ghost path drawn highlighted, its held part included (None when nothing is)."""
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
                self._ghost_ee.position = tuple(point + self.path_offset)
                time.sleep(seconds_per_action)

        threading.Thread(target=play, name="capsviz-rollout", daemon=True).start()

    # -- text ---------------------------------------------------------------------------------------

    def path_legend_markdown(self, c: ChunkDecided) -> str:
        """What the paths drawn for ``c`` cover: its chunk (a line) and the held last action (dots)."""
        a, held = len(c.actions), c.horizon_steps
        if c.executed_path is None and c.ghost_paths is None:
            return "*no predicted paths (recorded without lookahead)*"
        if self.variable_length:
            n, own = int(self.token_lengths(c)["executed"]), int(self.own_actions(c)["executed"])
            return (f"variable-length chunks: the executed chunk is {n} tokens, {own} of its {a} control steps its own; "
                    f"each path's **line** = its own chunk's actions, **dots** = its last action held (to {a + held} "
                    "steps; past the chunk: an extrapolation under the physics, not the policy's next chunks)")  # fmt: skip
        if not held:
            return f"paths: the chunk's {a} control steps"
        return (f"paths: **line** = the chunk's {a} control steps; **dots** = its last action held for {held} more "
                f"(to {a + held} steps): an extrapolation under the physics, not the policy's next chunks")  # fmt: skip

    def proposal_markdown(self, c: ChunkDecided) -> str:
        head = (f"**chunk {c.chunk}** (step {c.step}): gate {c.gate_value:.3f} vs gamma {c.gamma:.3f}; "
                f"{int(c.accepted.sum())}/{len(c.cut)} accepted; {'changed' if c.changed else 'kept'} the greedy chunk; "
                f"{self.proposal_label(c)}")  # fmt: skip
        if not self.variable_length:
            rows = [head, "", "| iter | cut | log p new | log p old | p accept | accepted |", "|---:|---:|---:|---:|---:|:---:|"]
            for k in range(len(c.cut)):
                rows.append(f"| {k} | {int(c.cut[k])} | {c.logp_new[k]:.2f} | {c.logp_old[k]:.2f} | {c.accept_prob[k]:.2f} | "
                            f"{'yes' if c.accepted[k] else 'no'} |")  # fmt: skip
            return "\n".join(rows)
        n, own = self.token_lengths(c), self.own_actions(c)
        head += f"; executed {int(n['executed'])} tokens, greedy {int(n['greedy'])}"
        rows = [head, "", "| iter | cut | tokens | own steps | log p new | log p old | p accept | accepted |",
                "|---:|---:|---:|---:|---:|---:|---:|:---:|"]  # fmt: skip
        for k in range(len(c.cut)):
            rows.append(f"| {k} | {int(c.cut[k])} | {int(n['proposals'][k])} | {int(own['proposals'][k])} | {c.logp_new[k]:.2f} | "
                        f"{c.logp_old[k]:.2f} | {c.accept_prob[k]:.2f} | {'yes' if c.accepted[k] else 'no'} |")  # fmt: skip
        return "\n".join(rows)

    def proposal_label(self, c: ChunkDecided) -> str:
        """The temperature chunk ``c``'s suffixes were resampled at, and which of the paper's readings it is."""
        _, recorded = self.method_at(c)
        config = config_from_dict(recorded)
        reading = {"1/alpha": " (1/alpha: the paper's text)", "alpha": " (alpha: the paper's Algorithm 1)"}.get(str(config.proposal_temperature), "")
        return f"resampled at T {config.temperature:.3g}{reading}"

    def method_at(self, c: ChunkDecided | None) -> tuple[str, dict]:
        """(method, config dict) in force when ``c`` was decided (the episode's start when ``c`` is None)."""
        trace = self.trace
        assert trace is not None
        method, config = trace.started.method, trace.started.config
        for change in trace.config_changes:
            if c is not None and change.chunk <= c.chunk or c is None and change.step <= max(self.step, 0):
                method, config = change.method, change.config
        return method, config

    def no_proposals_reason(self, c: ChunkDecided) -> str:
        """Why chunk ``c`` has no System-2 proposals, in the terms of the settings it was decided under."""
        _, config = self.method_at(c)
        if c.gate_fired:
            return "System 2 ran no iterations (N = 0)"
        if config.get("method") == "greedy":
            return f"System 1: greedy decoding runs no System 2 (gate {c.gate_value:.3f}, gamma {c.gamma:.3f} not used)"
        gate = config.get("gate", "")
        if gate == "never":
            return "System 1: the gate metric is 'never'"
        relation = ">=" if gate == "min_prob" else "<="
        return f"System 1: the gate did not fire (gate {c.gate_value:.3f} {relation} gamma {c.gamma:.3f}, metric {gate})"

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
        method, _ = self.method_at(None)
        lines = [
            f"**{st.task}** · {method} · seed {st.seed}"
            + (f" (started as {st.method})" if method != st.method else "")
            + (f" · **{self.pending_method}** from the next chunk" if self.pending_method not in (None, method) and not trace.finished else ""),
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
            signals = []
            if s.subgoal_index is not None:
                to_go = f" ({s.subgoal_distance:.3f} m to go)" if s.subgoal_distance is not None else ""
                signals.append(f"subgoal {s.subgoal_index}: {s.subgoal}{to_go}")
            if s.progress is not None:
                signals.append(f"progress {s.progress:.0%}")
            lines.append(", ".join(signals) if signals else "*no progress or subgoal signal recorded (the environment supplies none)*")
        if trace.ended is not None:
            r = trace.ended.reason
            here = " ← **this step**" if r.step == self.step else (" (later)" if r.step > self.step else "")
            outcome = {True: "success", False: "failure", None: "ended (no success signal)"}[trace.ended.success]
            lines.append(f"outcome: **{outcome}**: "
                         f"{r.code.value}" + (f" at step {r.step}" if r.step >= 0 else "") + here)  # fmt: skip
            lines.append(f"*{r.text}*")
        return "  \n".join(lines)
