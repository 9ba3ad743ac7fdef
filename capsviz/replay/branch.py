"""``run_branches``: from the restored state at a chunk of a recording, execute an alternative to the recorded
decision there and continue closed-loop to the end, many branches stepped together as evaluation does.

A branch is restored by executing the recorded chunks before its chunk (``Recorded.script``) in its own
environment, reset with the recorded seed: the physics is deterministic, so it reaches the recorded state
(``capsviz replay --verify`` checks exactly that). Each branch draws its decoder seeds from its own key
(``branch_key``), so branches of one chunk differ wherever the method samples.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from capsviz.caps import CapsConfig
from capsviz.replay.recorded import Recorded
from capsviz.runtime.events import ChunkDecided, EpisodeEnded
from capsviz.runtime.loop import ControlLoop, Sink


@dataclass(frozen=True)
class Branch:
    """One branch of a recording."""

    chunk: int
    """Chunk index it departs at (the recorded chunks before it are executed as recorded)."""
    first: ChunkDecided | None
    """The decision executed at ``chunk`` instead of the recorded one; None: decided there by the run's config."""
    key: int
    """Key of its decoder seeds (``chunk_seed(key, chunk)``); the recording's own key is its episode seed."""
    label: str = ""
    """What the branch executes at ``chunk`` ("greedy", "proposal 3", "caps_always", ...)."""


def branch_key(seed: int, chunk: int, sample: int, salt: str = "") -> int:
    """A decoder key for sample ``sample`` of the branches at ``chunk`` of the episode of ``seed``, never
    the episode's own (``salt`` keeps different kinds of branch apart)."""
    digest = hashlib.sha256(f"capsviz-branch/{seed}/{chunk}/{sample}/{salt}".encode()).digest()
    key = int.from_bytes(digest[:7], "little")
    return key if key != seed else key + 1


def with_chunk(c: ChunkDecided, tokens: np.ndarray, actions: np.ndarray) -> ChunkDecided:
    """The recorded decision ``c`` with another executed chunk (``[L]`` tokens, ``[A, D]`` actions)."""
    return replace(c, tokens=np.asarray(tokens, np.int64), actions=np.asarray(actions, np.float32))


def greedy_chunk(c: ChunkDecided) -> ChunkDecided:
    """``c`` executing System 1's greedy chunk."""
    return with_chunk(c, c.greedy_tokens, c.greedy_actions)


def proposal_chunk(c: ChunkDecided, index: int) -> ChunkDecided:
    """``c`` executing System 2's proposal ``index`` (``0 <= index < len(c.cut)``)."""
    return with_chunk(c, c.proposals[index], c.proposal_actions[index])


def run_branches(
    rec: Recorded,
    policy,  # CapsTokenPolicy
    config: CapsConfig,
    branches: Sequence[Branch],
    *,
    method: str = "custom",
    sinks: Sequence[Sink] = (),
    policy_name: str = "",
    batch_size: int = 256,
) -> list[EpisodeEnded]:
    """Run every branch to its episode's end under ``config`` (after its first decision); their summaries,
    in branch order (``EpisodeEnded.episode`` is the branch's index)."""
    results: list[EpisodeEnded] = []
    for start in range(0, len(branches), batch_size):
        part = branches[start : start + batch_size]
        scripts = [rec.script(b.chunk) | ({b.chunk: b.first} if b.first is not None else {}) for b in part]
        loop = ControlLoop(rec.task, policy, config, [rec.seed] * len(part), first_index=start, sinks=sinks, method=method,
                           policy_name=policy_name, scene=rec.scene, scripts=scripts, decoder_keys=[b.key for b in part])  # fmt: skip
        while not loop.done:
            loop.step()
        results += sorted(loop.results, key=lambda e: e.episode)
    return results
