"""The recording schema: entity paths, timelines and the schema version (the contract in
``docs/recording-schema.md``). The sink logs to these paths and the blueprint lays them out, so both read
them from here."""

from __future__ import annotations

import re

SCHEMA_VERSION = 3
"""Bumped whenever a path, timeline, archetype or unit below changes meaning. Stored in the
``capsviz`` recording property as ``schema_version``."""

APPLICATION_ID = "capsviz"
"""Every capsviz recording shares this application id; each episode is its own recording id."""

PROPERTY = "capsviz"
"""Name of the recording property holding run metadata (``/__properties/capsviz``)."""

# Timelines.
STEP = "step"
"""Control step index (sequence), 0 = the first action of the episode."""
CHUNK = "chunk"
"""Chunk index within the episode (sequence)."""
SIM_TIME = "sim_time"
"""Simulated time at the start of the control step (duration, seconds): ``step * control_dt``."""
MCMC_ITER = "mcmc_iter"
"""System-2 iteration (sequence): ``chunk * n_mcmc + k`` for iteration k of the chain at that chunk, so
each gated chunk owns a contiguous, non-overlapping range and scrubbing walks through its chain."""

# World (3-D).
WORLD = "/world"
BODIES = "/world/bodies"
EE = "/world/ee"
GHOSTS = "/world/ghosts"
GHOST_PROPOSALS = "/world/ghosts/proposals"
GHOST_CHAIN = "/world/ghosts/chain"
GHOST_EXECUTED = "/world/ghosts/executed"
GHOST_GREEDY = "/world/ghosts/greedy"
END_REASON = "/world/end_reason"
"""Points3D labelled with the end reason's code, where and when it happened (a fork wall contact, a released block)."""

# Training-data view (what rerun-lerobot reads).
ACTION = "/action"
STATE = "/observation/state"
INSTRUCTION = "/task/instruction"
CAMERA = "/camera/top"

# Task signals.
PROGRESS = "/task/progress"
SUBGOAL_DISTANCE = "/task/subgoal_distance"
SUBGOAL_INDEX = "/task/subgoal_index"
SUCCESS = "/task/success"
EVENTS = "/log/events"

# CAPS decisions.
ENTROPY = "/caps/entropy"
GATE_VALUE = "/caps/gate/value"
GAMMA = "/caps/gate/gamma"
GATE_SYSTEM = "/caps/gate/system"
CHUNK_DECISION = "/caps/chunk"
PROPOSAL = "/caps/system2/proposal"
ACCEPT_PROB = "/caps/system2/accept_prob"
LOGP = "/caps/system2/logp"
ACCEPTED = "/caps/system2/accepted"
LATENCY = "/caps/latency_ms"
CONFIG = "/caps/config"
"""TextDocument (JSON ``{"method", "config"}``): the decoding settings from that chunk on, wherever they changed
mid-episode (the starting ones are in the ``capsviz`` property)."""

# Restoring the episode (schema 3).
SIM_STATE = "/sim/state"
"""``SimState`` (dynamic archetype) on chunk rows: ``state`` ``[S]`` float64 MuJoCo integration state before
the chunk's first action, ``episode_seed`` and ``decoder_seed`` int64 (the ``model_hash`` property names the
compiled scene these states belong to)."""

_UNSAFE = re.compile(r"[^A-Za-z0-9_\-]")


def part(name: str, fallback: str) -> str:
    """One entity-path part from a MuJoCo name: unsafe characters become ``_``; empty names use ``fallback``."""
    cleaned = _UNSAFE.sub("_", name)
    return cleaned or fallback


def body_paths(names: tuple[str, ...] | list[str]) -> list[str]:
    """Entity path of every MuJoCo body (in body id order); a clash after cleaning gets the body id appended."""
    paths: list[str] = []
    seen: set[str] = set()
    for index, name in enumerate(names):
        path = f"{BODIES}/{part(name, f'body_{index}')}"
        if path in seen:
            path = f"{path}_{index}"
        seen.add(path)
        paths.append(path)
    return paths
