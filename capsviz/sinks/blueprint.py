"""The default layout of a capsviz recording, built next to the paths it shows (``schema``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import rerun as rr
import rerun.blueprint as rrb
import rerun_bindings

from capsviz.sim import GHOST_HORIZON
from capsviz.trace import schema as s


def build_blueprint(*, cameras: bool = False) -> rrb.Blueprint:
    """3-D world with ghost paths | entropy and gate over time, System 2 panel | text log, instruction, camera.

    Args:
        cameras: add the camera image view (only recordings made with cameras have ``/camera/top``).
    """
    world = rrb.Spatial3DView(name=f"World (ghosts: green accepted, red rejected, blue executed, grey greedy; each the "
                                   f"chunk, then its last action held to {GHOST_HORIZON} steps)",
                              origin=s.WORLD, contents=[f"{s.WORLD}/**"])  # fmt: skip
    signals = rrb.Vertical(
        rrb.TimeSeriesView(name="Entropy per token (nats) vs gate and gamma", origin="/caps", contents=[f"{s.ENTROPY}/**", s.ENTROPY, s.GATE_VALUE, s.GAMMA]),  # fmt: skip
        rrb.TimeSeriesView(name="Gate decision (0 = System 1, 1 = System 2)", origin=s.GATE_SYSTEM),
        rrb.TimeSeriesView(name="Task progress", origin="/task", contents=[s.PROGRESS, s.SUBGOAL_DISTANCE, s.SUCCESS]),
        name="Decisions",
    )
    system2 = rrb.Vertical(
        rrb.TimeSeriesView(name="System 2: acceptance probability, log-probs", origin="/caps/system2", contents=[s.ACCEPT_PROB, s.LOGP, s.ACCEPTED]),  # fmt: skip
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


class DefaultBlueprint:
    """A blueprint to embed in many recordings, all from one blueprint stream.

    ``RecordingStream.save`` and ``set_sinks`` with ``default_blueprint=`` build a new blueprint stream on
    every call, and rerun 0.41 never frees one: each keeps two threads, each waking 5 times a second. With
    one recording per episode, a long run piled them up in its recording process. This class logs the
    blueprint into a fresh in-memory storage of one stream for each recording, through the same SDK
    internals that ``rerun.sinks`` uses (rerun-sdk is pinned to 0.41.0).

    The blueprint's Arrow arrays are made once and each recording replays them: building the blueprint again
    per episode costs the recording process several times more (``capsviz bench recording`` times a run).

    Args:
        blueprint: e.g. ``build_blueprint()``.
        application_id: the application id of the recordings it is embedded in.
    """

    def __init__(self, blueprint: rrb.Blueprint, application_id: str) -> None:
        self.blueprint = blueprint
        native = rerun_bindings.new_blueprint(application_id=application_id, make_default=False,
                                              make_thread_default=False, default_enabled=True)  # fmt: skip
        self._stream = rr.RecordingStream._from_native(native)
        capture = _CapturedLogs()
        blueprint._log_to_stream(capture)
        self._logs = capture.logs

    def save(self, rec: rr.RecordingStream, path: str | Path) -> None:
        """``rec.save(path, default_blueprint=self.blueprint)``: stream ``rec`` to an .rrd file."""
        rerun_bindings.save(path=str(path), default_blueprint=self._storage(), recording=rec.to_native())

    def set_sinks(self, rec: rr.RecordingStream, *sinks: Any) -> None:
        """``rec.set_sinks(*sinks, default_blueprint=self.blueprint)`` (``rr.FileSink``, ``rr.GrpcSink``)."""
        if len(set(sinks)) != len(sinks):
            raise ValueError(f"duplicate sinks: {sinks}")
        rerun_bindings.set_sinks([*sinks], default_blueprint=self._storage(), recording=rec.to_native())

    def _storage(self) -> Any:
        """The blueprint, logged into a new in-memory sink of the stream (the storage holds only that)."""
        memory = self._stream.memory_recording()
        self._stream.set_time("blueprint", sequence=0)
        native = self._stream.to_native()
        for path, components, static in self._logs:
            rerun_bindings.log_arrow_msg(path, components=components, static_=static, recording=native)
        return memory.storage


class _CapturedLogs:
    """Stands in for the blueprint stream while a blueprint logs itself (``Blueprint._log_to_stream``
    calls only ``log``): keeps each call's entity path, Arrow arrays and static flag, as ``rr.log`` would
    hand them to the bindings."""

    def __init__(self) -> None:
        self.logs: list[tuple[str, dict[Any, Any], bool]] = []

    def log(self, entity_path: str, entity: Any, *extra: Any, static: bool = False) -> None:
        batches: list[Any] = []
        for part in (entity, *extra):
            as_batches = getattr(part, "as_component_batches", None)
            batches.extend(as_batches() if as_batches is not None else part)
        components: dict[Any, Any] = {}
        for batch in batches:
            array = batch.as_arrow_array()
            if array is not None:
                components.setdefault(batch.component_descriptor(), array)
        self.logs.append((entity_path, components, static))


def build_comparison_blueprint(prefixes: tuple[str, str], names: tuple[str, str]) -> rrb.Blueprint:
    """Two runs side by side in one recording (``capsviz.sinks.merge``): a world view per run (each under its
    entity prefix) above one time-series view that overlays both runs' entropy, gate value and gate
    decision on the shared ``step`` timeline.

    Args:
        prefixes: the two runs' entity prefixes, e.g. ``("/a", "/b")``.
        names: what the views call each run (file names).
    """
    worlds = [rrb.Spatial3DView(name=f"{name}: world", origin=f"{prefix}{s.WORLD}", contents=[f"{prefix}{s.WORLD}/**"])
              for prefix, name in zip(prefixes, names)]  # fmt: skip
    overlaid = [path for prefix in prefixes for path in (f"{prefix}{s.ENTROPY}/**", f"{prefix}{s.ENTROPY}",
                                                          f"{prefix}{s.GATE_VALUE}", f"{prefix}{s.GATE_SYSTEM}")]  # fmt: skip
    signals = rrb.TimeSeriesView(name=f"Entropy and gate: {names[0]} vs {names[1]}", origin="/", contents=overlaid)
    logs = [rrb.TextLogView(name=f"{name}: events", origin=f"{prefix}/log") for prefix, name in zip(prefixes, names)]
    return rrb.Blueprint(
        rrb.Vertical(rrb.Horizontal(*worlds), signals, rrb.Horizontal(*logs), row_shares=[3, 2, 1]),
        rrb.TimePanel(timeline=s.STEP),
        collapse_panels=False,
    )
