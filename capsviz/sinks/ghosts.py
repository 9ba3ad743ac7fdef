"""``GhostPaths``: a sink stage that computes the ghost paths of each decision where the sink runs.

The control loop can attach the MuJoCo state of every decision to its ``ChunkDecided``
(``ChunkDecided.sim_state``, always there when the loop has sinks) instead of rolling the chunks out itself. This stage, placed
in front of a sink (in ``capsviz record``: in the recording process), rolls the executed, greedy and
proposed chunks out from that state in its own copy of the episode's environment, fills in the
event's paths (the chunk, or ``horizon`` control steps: the chunk, then its last action held) and passes
it on. The paths are the ones the loop's ``Lookahead`` would have computed:
the physics reads only the state, which ``mj_setState`` restores exactly.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np

from capsviz.runtime.events import ChunkDecided, EpisodeEnded, EpisodeStarted, Event
from capsviz.sim import Lookahead


class GhostPaths:
    """Wraps ``sink``: a ``ChunkDecided`` that carries ``sim_state`` but no paths reaches it with
    ``executed_path``, ``greedy_path`` and ``ghost_paths`` filled in (``sim_state`` kept: the recording
    stores it); other events pass as they are.

    Args:
        sink: the next sink (e.g. a ``RerunSink``); ``close`` is passed on to it.
        horizon: control steps each path covers (the chunk, then its last action held, as the live view's
            ``GHOST_HORIZON``); None or one no longer than the chunk: the chunk alone, which costs the
            recording process several times less (``capsviz bench lookahead``).
    """

    def __init__(self, sink: Callable[[Event], None], horizon: int | None = None) -> None:
        self.sink = sink
        self.horizon = horizon
        self._episodes: dict[int, tuple[str, str]] = {}  # episode -> (task, scene file)
        self._lookers: dict[tuple[str, str], Lookahead | None] = {}

    def __call__(self, event: Event) -> None:
        if isinstance(event, EpisodeStarted):
            self._episodes[event.episode] = (event.task, event.scene)
        elif isinstance(event, ChunkDecided) and event.sim_state is not None and event.executed_path is None:
            looker = self._looker(event.episode)
            if looker is not None:
                event = self._with_paths(event, looker)
        elif isinstance(event, EpisodeEnded):
            self._episodes.pop(event.episode, None)
        self.sink(event)

    def close(self, reason: str = "interrupted") -> None:
        if hasattr(self.sink, "close"):
            self.sink.close(reason)

    def _with_paths(self, e: ChunkDecided, looker: Lookahead) -> ChunkDecided:
        chunks = np.concatenate([e.actions[None], e.greedy_actions[None], e.proposal_actions])  # [2 + N, A, D]
        paths = looker(e.sim_state, chunks, horizon=self.horizon).ee_path  # [2 + N, T, 3]
        return replace(e, executed_path=paths[0], greedy_path=paths[1], ghost_paths=paths[2:])

    def _looker(self, episode: int) -> Lookahead | None:
        """The episode's roll-out; None for an environment whose stepping capsviz does not know (no ``physics``)."""
        key = self._episodes.get(episode)
        if key is None:
            raise ValueError(f"GhostPaths got a decision of episode {episode} before its EpisodeStarted")
        if key not in self._lookers:
            from capsviz.envs import make_env

            env = make_env(key[0], scene=key[1])
            self._lookers[key] = Lookahead(env) if env.physics is not None else None
        return self._lookers[key]
