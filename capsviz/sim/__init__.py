"""MuJoCo plumbing shared by the environments and the viewers.

- ``load_mjcf`` / ``SceneError`` / ``scene_path``: load a scene file, with one clear error on failure;
  ``save_compiled`` writes a model that has no readable scene file as a compiled ``.mjb``.
- ``Lookahead`` / ``lookahead`` / ``LookaheadResult`` / ``Physics``: roll K candidate action chunks out
  from the current state in scratch ``MjData``, leaving the live data untouched; ``integration_state``
  takes a state to roll out from later, or in another process; ``model_hash`` fingerprints a compiled scene;
  ``GHOST_HORIZON`` / ``hold_last_action``: how far past its chunk a ghost path is rolled out.
"""

from __future__ import annotations

import os

# Headless rendering needs a GL backend chosen before mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

from capsviz.sim.lookahead import (  # noqa: E402
    GHOST_HORIZON,
    Lookahead,
    LookaheadResult,
    Physics,
    ee_point,
    hold_last_action,
    integration_state,
    lookahead,
    model_hash,
)
from capsviz.sim.mjcf import SCENES_DIR, SceneError, load_mjcf, save_compiled, scene_path  # noqa: E402

__all__ = [
    "GHOST_HORIZON",
    "SCENES_DIR",
    "Lookahead",
    "LookaheadResult",
    "Physics",
    "SceneError",
    "ee_point",
    "hold_last_action",
    "integration_state",
    "load_mjcf",
    "lookahead",
    "model_hash",
    "save_compiled",
    "scene_path",
]
