"""``BranchOverlay``: the branch recordings of an episode (``capsviz branch``) drawn in its scene, each
end-effector path from the branch point on, coloured by how the branch ended.

It reads only ``EpisodeTrace``s: the parent's and its children's (``EpisodeTrace.parent_recording_id``).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence

import numpy as np
import viser

from capsviz import palette
from capsviz.envs.endings import EndCode
from capsviz.trace import EpisodeTrace

OUTCOME_RGB = palette.OUTCOME
"""Branch path colour per end reason (a branch cut short, with no outcome, is drawn as ``unknown``)."""
BRANCH_PX = 3.0
"""Screen-space width of a branch path, pixels."""
POINT_RGB = palette.BRANCH_START


def outcome_of(trace: EpisodeTrace) -> str:
    """The end reason code of ``trace`` (``success`` for a success; ``unknown`` without an outcome)."""
    if trace.ended is None:
        return EndCode.UNKNOWN.value
    return EndCode.SUCCESS.value if trace.ended.success else trace.ended.reason.code.value


def children_of(parent: EpisodeTrace, traces: Sequence[EpisodeTrace]) -> list[EpisodeTrace]:
    """The branch recordings among ``traces`` whose parent is ``parent`` (by recording id)."""
    if not parent.recording_id:
        return []
    return [t for t in traces if t.parent_recording_id == parent.recording_id and t is not parent]


def branch_path(child: EpisodeTrace) -> np.ndarray:
    """``[P, 3]`` end-effector positions of ``child`` from its branch point on: the position the branch
    departs from (the end of the step before ``branch_step``), then every step after it."""
    first = max(child.branch_step, 0)
    start = max(first - 1, 0)
    return np.stack([s.ee_pos for s in child.steps[start:]]) if child.steps[start:] else np.zeros((0, 3))


def branch_legend(children: Sequence[EpisodeTrace]) -> str:
    """Markdown: the branches by outcome, with their colours, and where they depart."""
    if not children:
        return ""
    counts = Counter(outcome_of(c) for c in children)
    points = sorted({(c.branch_chunk, c.branch_step) for c in children})
    where = ", ".join(f"chunk {k} (step {s})" for k, s in points)
    labels = ", ".join(sorted({c.branch_label for c in children if c.branch_label}))
    rows = [f"**{len(children)} branch(es)** from {where}" + (f", executing {labels}" if labels else ""), ""]
    for code, n in counts.most_common():
        r, g, b = OUTCOME_RGB.get(code, OUTCOME_RGB[EndCode.UNKNOWN.value])
        rows.append(f"- <span style='color: rgb({r},{g},{b})'>■</span> {code}: {n}")
    return "\n".join(rows)


class BranchOverlay:
    """The branch paths of one parent at a time, as one line-segment node (per-segment colours) and a
    point at each branch point, under ``root``."""

    def __init__(self, server: viser.ViserServer, *, root: str) -> None:
        self.server = server
        self._lines = server.scene.add_line_segments(f"{root}/branches", np.zeros((1, 2, 3)), (0, 0, 0), thickness=BRANCH_PX,
                                                     thickness_units="screen", visible=False)  # fmt: skip
        self._points = server.scene.add_point_cloud(f"{root}/branch_points", np.zeros((1, 3), np.float32),
                                                    np.zeros((1, 3), np.uint8), point_size=0.014, point_shape="circle",
                                                    visible=False)  # fmt: skip
        self.children: list[EpisodeTrace] = []
        """The branches drawn (empty: none)."""
        self.enabled = True

    def show(self, children: Sequence[EpisodeTrace], *, offset: np.ndarray) -> None:
        """Draw ``children``'s paths (``offset`` ``[3]`` added to every point: the view's path offset)."""
        self.children = list(children)
        segs, colours, starts = [], [], []
        for child in self.children:
            path = branch_path(child)
            if len(path) < 2:
                continue
            seg = np.stack([path[:-1], path[1:]], axis=1).astype(np.float32) + offset.astype(np.float32)
            rgb = np.array(OUTCOME_RGB.get(outcome_of(child), OUTCOME_RGB[EndCode.UNKNOWN.value]), np.uint8)
            segs.append(seg)
            colours.append(np.broadcast_to(rgb, seg.shape).copy())
            starts.append(seg[0, 0])
        with self.server.atomic():
            if segs:
                self._lines.points = np.concatenate(segs)
                self._lines.colors = np.concatenate(colours)
                self._points.points = np.stack(starts).astype(np.float32)
                self._points.colors = np.tile(np.array(POINT_RGB, np.uint8), (len(starts), 1))
            self._lines.visible = self._points.visible = bool(segs) and self.enabled

    def set_enabled(self, enabled: bool) -> None:
        self.enabled = enabled
        self._lines.visible = self._points.visible = enabled and bool(self.children)

    @property
    def visible(self) -> bool:
        return bool(self._lines.visible)
