"""``run_branches``: from the restored state at a chunk of a recording, execute an alternative to the recorded
decision there and continue closed-loop to the end, many branches stepped together as evaluation does.

A branch is restored by executing the recorded chunks before its chunk (``Recorded.script``) in its own
environment, reset with the recorded seed: the physics is deterministic, so it reaches the recorded state
(``capsviz replay --verify`` checks exactly that). Each branch draws its decoder seeds from its own key
(``branch_key``), so branches of one chunk differ wherever the method samples.
"""

from __future__ import annotations

import copy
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
    policy,  # TokenPolicy
    config: CapsConfig,
    branches: Sequence[Branch],
    *,
    method: str = "custom",
    sinks: Sequence[Sink] = (),
    policy_name: str = "",
    batch_size: int = 256,
    pool: list | None = None,
) -> list[EpisodeEnded]:
    """Run every branch to its episode's end under ``config`` (after its first decision); their summaries,
    in branch order (``EpisodeEnded.episode`` is the branch's index).

    ``pool``: environments of the recording's task and scene to reuse across calls (grown as needed)."""
    from capsviz.envs import make_env

    results: list[EpisodeEnded] = []
    for start in range(0, len(branches), batch_size):
        part = branches[start : start + batch_size]
        scripts = [rec.script(b.chunk) | ({b.chunk: b.first} if b.first is not None else {}) for b in part]
        envs = None
        if pool is not None:
            pool += [make_env(rec.task, scene=rec.scene) for _ in range(len(part) - len(pool))]
            envs = pool[: len(part)]
        loop = ControlLoop(rec.task, policy, config, [rec.seed] * len(part), first_index=start, sinks=sinks, method=method,
                           policy_name=policy_name, scene=rec.scene, scripts=scripts, decoder_keys=[b.key for b in part],
                           envs=envs)  # fmt: skip
        if not sinks:  # nobody records the prefix: restore each chunk once and copy it
            _restore_by_copy(loop, rec, [b.chunk for b in part])
        while not loop.done:
            loop.step()
        results += sorted(loop.results, key=lambda e: e.episode)
    return results


_OWN_ATTRIBUTES = frozenset({"model", "data", "physics", "_renderer", "observation_space", "action_space"})
"""What each environment keeps of its own when a restored one is copied into it (the rest is the task's
bookkeeping: step count, route, stage, instruction, random generator)."""


def _restore_by_copy(loop: ControlLoop, rec: Recorded, chunks: list[int]) -> None:
    """Bring every environment of ``loop`` (all freshly reset with the recorded seed) to the start of its
    branch chunk, as executing the recorded chunks before it would: one environment per chunk executes them
    and is checked against the recorded state, the others copy it (MuJoCo data and the task's bookkeeping).

    Raises:
        ReplayError: the restored state is not the recorded one (the scene or the physics changed).
    """
    import mujoco

    from capsviz.replay.recorded import ReplayError
    from capsviz.sim import integration_state

    groups: dict[int, list[int]] = {}
    for i, chunk in enumerate(chunks):
        groups.setdefault(chunk, []).append(i)
    for chunk, members in groups.items():
        if chunk == 0:
            continue
        leader, env = members[0], loop.envs[members[0]]
        stats = loop.stats[leader]
        for c in rec.chunks[:chunk]:
            for action in c.actions:
                loop.obs[leader], *_ = env.step(action)
                stats["steps"] += 1
            stats["chunks"] += 1
            stats["gated"] += bool(c.gate_fired)
            stats["proposals"] += len(c.cut)
            stats["accepted"] += int(c.accepted.sum())
            stats["changed"] += c.changed
        recorded_state = rec.chunks[chunk].sim_state
        if recorded_state is None or not np.array_equal(integration_state(env.model, env.data), recorded_state):
            raise ReplayError(f"{rec.path}: restoring chunk {chunk} did not reach the recorded MuJoCo state; check the "
                              f"recording with `capsviz replay {rec.path} --verify`")  # fmt: skip
        bookkeeping = {k: v for k, v in vars(env).items() if k not in _OWN_ATTRIBUTES}
        for i in members[1:]:
            other = loop.envs[i]
            mujoco.mj_copyData(other.data, other.model, env.data)
            for k, v in bookkeeping.items():
                setattr(other, k, copy.deepcopy(v))
            loop.obs[i] = copy.deepcopy(loop.obs[leader])
            loop.stats[i] = stats.copy()
