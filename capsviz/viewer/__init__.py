"""The viser web view: the MuJoCo scene, ghost paths and the System-2 proposal review, drawn from an
``EpisodeTrace`` (live or recorded). Imports viser; the algorithm and the loop never import this."""

from capsviz.viewer.scene import MjcfScene
from capsviz.viewer.view import TraceView

__all__ = ["MjcfScene", "TraceView"]
