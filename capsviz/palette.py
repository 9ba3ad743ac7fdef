"""The colours of every view (the Rerun recordings and the viser view): one meaning, one colour."""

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


def rgba(rgb: RGB, alpha: int = 255) -> tuple[int, int, int, int]:
    """``rgb`` with an alpha channel (0-255)."""
    return (*rgb, alpha)
