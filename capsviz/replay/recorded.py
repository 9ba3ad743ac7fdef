"""``load_recorded``: a capsviz recording checked for replay: it has a MuJoCo state at every chunk, and its
scene still compiles to the model it was recorded in.

A task keeps bookkeeping outside MuJoCo (its step count, fork's route, sequential's stage), so an episode is
restored at a chunk by resetting the environment with the recorded seed and executing the recorded chunks
before it (``ControlLoop(scripts=...)``); every recorded state on the way is checked bit for bit
(``capsviz.replay.verify``), so the restored state is the recorded one.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from capsviz.caps import CapsConfig
from capsviz.runtime.events import ChunkDecided
from capsviz.trace.episode import EpisodeTrace, config_from_dict


class ReplayError(ValueError):
    """A recording that cannot be replayed; the message is one line naming the file, the problem and the fix."""


@dataclass(frozen=True)
class Recorded:
    """A recording that can be restored at any of its chunks."""

    path: Path
    trace: EpisodeTrace
    scene: Path
    """The MJCF file it ran in (its hash checked against the recording's ``model_hash``)."""

    @property
    def task(self) -> str:
        return self.trace.started.task

    @property
    def seed(self) -> int:
        return self.trace.started.seed

    @property
    def chunks(self) -> list[ChunkDecided]:
        return self.trace.chunks

    def config_at(self, chunk: int) -> tuple[str, CapsConfig]:
        """(method name, ``CapsConfig``) in force at ``chunk`` (the starting ones, or the last change before it)."""
        method, config = self.trace.started.method, self.trace.started.config
        for change in self.trace.config_changes:
            if change.chunk <= chunk:
                method, config = change.method, change.config
        return method, config_from_dict(config)

    def script(self, upto: int) -> dict[int, ChunkDecided]:
        """The recorded decisions of chunks ``0 .. upto - 1``, as ``ControlLoop(scripts=...)`` takes them."""
        return {c.chunk: c for c in self.chunks[:upto]}


def load_recorded(path: str | Path) -> Recorded:
    """Open ``path`` for replay.

    Raises:
        ReplayError: not a readable capsviz recording, a schema 2 recording (no states), no chunk recorded,
            a scene file that is gone, or one that no longer compiles to the recorded model.
    """
    from capsviz.envs import make_env
    from capsviz.sim import SceneError, model_hash
    from capsviz.trace.rrd import RecordingError, read_episode

    path = Path(path)
    try:
        trace = read_episode(path)
    except RecordingError as exc:
        raise ReplayError(str(exc)) from None
    fix = f"record it again with this capsviz (`capsviz record --task {trace.started.task or 'TASK'} ...`)"
    if trace.schema_version < 3 or not trace.started.model_hash:
        raise ReplayError(f"{path}: schema version {trace.schema_version} recording: it holds no MuJoCo states to restore; {fix}")
    if not trace.chunks or not trace.steps:
        raise ReplayError(f"{path}: no chunk was recorded (the episode was cut short before its first step); {fix}")
    missing = [c.chunk for c in trace.chunks if c.sim_state is None]
    if missing:
        raise ReplayError(f"{path}: chunk {missing[0]} has no recorded MuJoCo state (a damaged recording); {fix}")
    scene = Path(trace.started.scene)
    if not scene.is_file():
        raise ReplayError(f"{path}: its scene {scene} no longer exists; restore that file (the recording needs the scene it ran in)")
    try:
        env = make_env(trace.started.task, scene=scene)
    except (SceneError, KeyError, ValueError) as exc:
        raise ReplayError(f"{path}: its scene {scene} does not load for task {trace.started.task!r} ({exc})") from None
    found = model_hash(env.model)
    env.close()
    if found != trace.started.model_hash:
        raise ReplayError(f"{path}: its scene {scene} has changed since the recording (model hash {found[:12]}, recorded "
                          f"{trace.started.model_hash[:12]}); restore the scene file as it was, or record the episode again")  # fmt: skip
    return Recorded(path, trace, scene)
