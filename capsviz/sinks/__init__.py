"""Sinks of the control loop's trace events. ``rerun_sink.RerunSink`` writes Rerun recordings whose layout
is ``blueprint.build_blueprint`` and whose contract is ``schema`` (``docs/recording-schema.md``);
``process.ProcessSink`` runs any sink in a child process, beside the control loop, and ``ghosts.GhostPaths``
computes the ghost paths in front of a sink, from the MuJoCo states the loop attaches.

Only this package (and the apps) import rerun.
"""

from __future__ import annotations

from capsviz.sinks.blueprint import DefaultBlueprint, build_blueprint
from capsviz.sinks.ghosts import GhostPaths
from capsviz.sinks.process import ProcessSink, SinkProcessError
from capsviz.sinks.rerun_sink import RerunSink
from capsviz.trace.schema import APPLICATION_ID, SCHEMA_VERSION

__all__ = ["APPLICATION_ID", "SCHEMA_VERSION", "DefaultBlueprint", "GhostPaths", "ProcessSink", "RerunSink", "SinkProcessError", "build_blueprint"]
