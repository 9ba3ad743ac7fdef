"""The default layout of a capsviz recording, built next to the paths it shows (``schema``)."""

from __future__ import annotations

import rerun.blueprint as rrb

from capsviz.sinks import schema as s


def build_blueprint(*, cameras: bool = False) -> rrb.Blueprint:
    """3-D world with ghost paths | entropy and gate over time, System 2 panel | text log, instruction, camera.

    Args:
        cameras: add the camera image view (only recordings made with cameras have ``/camera/top``).
    """
    world = rrb.Spatial3DView(name="World (ghosts: green accepted, red rejected, blue executed, grey greedy)",
                              origin=s.WORLD, contents=[f"{s.WORLD}/**"])  # fmt: skip
    signals = rrb.Vertical(
        rrb.TimeSeriesView(name="Entropy per token (nats) vs gate and gamma", origin="/caps",
                           contents=[f"{s.ENTROPY}/**", s.ENTROPY, s.GATE_VALUE, s.GAMMA]),  # fmt: skip
        rrb.TimeSeriesView(name="Gate decision (0 = System 1, 1 = System 2)", origin=s.GATE_SYSTEM),
        rrb.TimeSeriesView(name="Task progress", origin="/task", contents=[s.PROGRESS, s.SUBGOAL_DISTANCE, s.SUCCESS]),
        name="Decisions",
    )
    system2 = rrb.Vertical(
        rrb.TimeSeriesView(name="System 2: acceptance probability, log-probs",
                           origin="/caps/system2", contents=[s.ACCEPT_PROB, s.LOGP, s.ACCEPTED]),  # fmt: skip
        rrb.DataframeView(name="System 2 proposals", origin=s.PROPOSAL),
        name="System 2",
    )
    side = [rrb.TextLogView(name="Events", origin="/log"), rrb.TextDocumentView(name="Instruction", origin=s.INSTRUCTION)]
    if cameras:
        side.append(rrb.Spatial2DView(name="Camera", origin=s.CAMERA))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(world, rrb.Horizontal(*side), row_shares=[3, 1]),
            rrb.Tabs(signals, system2, name="Signals"),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline=s.STEP),
        collapse_panels=False,
    )
