"""The colours of every view (the Rerun recordings, the viser view, ``capsviz inspect``'s figures): one
meaning, one colour per view. Each is an RGB triple; ``css`` writes it as ``#rrggbb`` for the views that
take colour strings (viser's plots, matplotlib)."""

from __future__ import annotations

RGB = tuple[int, int, int]

ACCEPTED: RGB = (60, 200, 90)
"""A System-2 proposal MH accepted."""
REJECTED: RGB = (230, 60, 60)
"""A System-2 proposal MH rejected."""
EXECUTED: RGB = (40, 120, 255)
"""The executed chunk and the end effector."""
GREEDY: RGB = (170, 170, 170)
"""The greedy (System-1) chunk where CAPS changed it."""
HIGHLIGHT: RGB = (255, 200, 0)
"""The proposal selected in a view."""
SUCCESS: RGB = (60, 200, 90)
FAILURE: RGB = (255, 40, 40)
TRAIL: RGB = (20, 60, 160)
"""The end-effector trail so far (viser)."""
PIVOTAL: RGB = (255, 0, 200)
"""The pivotal chunk's marker (magenta: no path, proposal or outcome colour uses it)."""
BRANCH_START: RGB = (255, 255, 255)
"""The point a branch path starts from (viser)."""
OUTCOME: dict[str, RGB] = {
    "success": (30, 190, 80),
    "timeout": (245, 158, 11),
    "wall_contact": (235, 30, 30),
    "block_dropped": (200, 30, 200),
    "misaligned": (250, 110, 20),
    "toppled": (130, 60, 220),
    "wrong_block": (140, 80, 30),
    "wrong_bin": (240, 90, 160),
    "missed_grasp": (20, 190, 210),
    "unknown": (120, 120, 120),
}
"""Branch path colour per end reason code (``capsviz.envs.endings.EndCode``'s values; viser)."""

GAMMA_SERIES: RGB = (255, 170, 0)
"""The gamma line of the Rerun recording's gate plot."""
GATE_VALUE_SERIES: RGB = (150, 60, 210)
"""The gate value line of the Rerun recording's gate plot."""

ENTROPY_PLOT: RGB = (59, 130, 246)
"""viser's gate plot: mean token entropy."""
GATE_VALUE_PLOT: RGB = (139, 92, 246)
GAMMA_PLOT: RGB = (245, 158, 11)
GREEDY_PLOT: RGB = (17, 24, 39)
"""viser's actions plot: the greedy chunk (dashed)."""
DIMENSION_PLOT: tuple[RGB, ...] = ((37, 99, 235), (220, 38, 38), (5, 150, 105), (217, 119, 6))
"""viser's actions plot: the selected proposal's line per action dimension (the greedy one dashed)."""
OWN_SUCCESS_PLOT: RGB = (37, 99, 235)
"""viser's explain panel: the success probability at each probed chunk."""
OWN_INTERVAL_PLOT: RGB = (147, 197, 253)
"""viser's explain panel: its 95 % interval."""

FIGURE_DRIFT: dict[str, RGB] = {"stall": (240, 160, 48), "regress": (224, 64, 64), "failure": (128, 0, 0), "pivotal": (96, 48, 192)}
"""``capsviz inspect``'s episode figure (white background): the drift events' spans."""
FIGURE_END: dict[bool, RGB] = {True: (32, 128, 64), False: (192, 0, 0)}
"""The episode figure's end-reason line: success, any other reason."""
FIGURE_ENTROPY: RGB = (48, 96, 192)
FIGURE_GATE_VALUE: RGB = (144, 64, 192)
FIGURE_GAMMA: RGB = (255, 153, 0)
FIGURE_KEPT: RGB = (64, 160, 96)
"""A chunk where System 2 ran and kept the greedy chunk."""
FIGURE_CHANGED: RGB = (208, 32, 32)
"""A chunk where System 2 changed the chunk."""
FIGURE_PROGRESS: RGB = (32, 128, 64)
FIGURE_DISTANCE: RGB = (128, 96, 32)
FIGURE_OUTCOME: dict[bool | None, RGB] = {True: (64, 160, 96), False: (208, 64, 64), None: (153, 153, 153)}
"""The run figure's histogram: success, failure, no outcome."""

EXPLAIN_OWN: RGB = (31, 119, 180)
"""``capsviz explain``'s figure (white background; matplotlib's tab: colours): own sampling and its interval."""
EXPLAIN_METHOD: RGB = (255, 127, 14)
"""The recorded method's success, and gamma."""
EXPLAIN_EXECUTED: RGB = (0, 0, 0)
EXPLAIN_BEST: RGB = (44, 160, 44)
EXPLAIN_GATE_VALUE: RGB = (148, 103, 189)
EXPLAIN_PIVOTAL: RGB = (214, 39, 40)
"""The pivotal chunk, and the chunks where System 2 ran."""

STUDY_BAR: RGB = (31, 119, 180)
"""``capsviz study``'s figures (white background): a method's success bar."""
STUDY_GREEDY: RGB = (153, 153, 153)
"""Greedy's success bar."""
STUDY_GREEDY_BAND: RGB = (217, 217, 217)
"""Greedy's 95 % interval behind a sweep."""
STUDY_SECOND_AXIS: RGB = (214, 39, 40)
"""A sweep's second axis: MH acceptance or cost against greedy."""


def rgba(rgb: RGB, alpha: int = 255) -> tuple[int, int, int, int]:
    """``rgb`` with an alpha channel (0-255)."""
    return (*rgb, alpha)


def css(rgb: RGB) -> str:
    """``rgb`` as ``#rrggbb``."""
    return "#{:02x}{:02x}{:02x}".format(*rgb)
