"""The CAPS control loop and its typed trace events (no viewer imports).

The events import only numpy and the end reasons (``capsviz.envs.endings``, plain data, though importing it loads
the envs package: MuJoCo, no torch); the loop (torch, the decoder) is imported on first use, so that a
process that only consumes events (a recording process, an inspector) starts without torch.
"""

from typing import Any

from capsviz.runtime.events import ChunkDecided, ConfigChanged, EpisodeEnded, EpisodeStarted, Event, StepTaken

_LOOP = ("ControlLoop", "Sink", "chunk_seed", "decision_events", "run_episodes")


def __getattr__(name: str) -> Any:
    if name in _LOOP:
        from capsviz.runtime import loop

        return getattr(loop, name)
    raise AttributeError(f"module 'capsviz.runtime' has no attribute {name!r}")


__all__ = ["ChunkDecided", "ConfigChanged", "ControlLoop", "EpisodeEnded", "EpisodeStarted", "Event", "Sink", "StepTaken", "chunk_seed", "decision_events", "run_episodes"]
