"""The CAPS control loop and its typed trace events (no viewer imports)."""

from capsviz.runtime.events import ChunkDecided, EpisodeEnded, EpisodeStarted, Event, StepTaken
from capsviz.runtime.loop import ControlLoop, Sink, chunk_seed, run_episodes

__all__ = ["ChunkDecided", "ControlLoop", "EpisodeEnded", "EpisodeStarted", "Event", "Sink", "StepTaken", "chunk_seed", "run_episodes"]
