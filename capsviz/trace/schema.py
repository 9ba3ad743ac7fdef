"""The recording contract: entity paths, timelines, the schema version, and ``ENTITIES``, the table of what
each entity holds (archetype, fields, rows). The sink writes by it, the reader (``capsviz.trace.rrd``) finds
its columns with ``column``, the blueprint lays the paths out, and ``docs/recording-schema.md`` is checked
against it (``tests/test_schema_contract.py``)."""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass

SCHEMA_VERSION = 3
"""Bumped whenever a path, timeline, archetype or unit below changes meaning. Stored in the
``capsviz`` recording property as ``schema_version``."""

EPISODE_GLOB = "episode_*.rrd"
"""Episode files of a run directory (``capsviz record`` and ``capsviz live`` both name them ``episode_file``)."""
JOURNAL_SUFFIX = ".journal"
JOURNAL_GLOB = f"episode_*{JOURNAL_SUFFIX}"
"""Hand-over journals ``capsviz record`` leaves in a run directory while an episode's file is not complete
(``capsviz.sinks.process`` writes them, ``capsviz.trace.journal`` reads them)."""


def episode_file(index: int) -> str:
    """File name of episode ``index`` in a run directory."""
    return f"episode_{index:04d}.rrd"


APPLICATION_ID = "capsviz"
"""Every capsviz recording shares this application id; each episode is its own recording id."""
COMPARE_APPLICATION_ID = "capsviz-compare"
"""The comparison of ``inspect --merge-out``. Its own application id: the viewer applies blueprints per
application id, and the episode blueprint must not replace the side-by-side one (or the reverse)."""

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


# -- the table --------------------------------------------------------------------------------------------

BODY = f"{BODIES}/<body>"
"""Pattern of a moving body's path (``body_paths``); ``GEOM`` of one of its geoms' meshes."""
GEOM = f"{BODY}/<geom>"


@dataclass(frozen=True)
class Entity:
    """One archetype at one path of a recording."""

    path: str
    """The entity path, or a pattern of them (``BODY``, ``GEOM``)."""
    archetype: str
    """Rerun's archetype name (``Scalars``), or capsviz's own dynamic archetype (``Chunk``)."""
    fields: dict[str, str]
    """Component -> what it holds: a numpy dtype for a dynamic archetype's field (``int64[]``: a list per
    row), else a word (rerun's own component)."""
    rows: str
    """Which rows carry it: ``static``, ``step``, ``chunk``, ``proposal``, ``chain-world`` (comma-separated)."""
    optional: bool = False
    """Written only in some runs (cameras, live changes, a placed end reason, lookahead)."""


_SCALAR = {"scalars": "float64"}
_LINES = {"strips": "[T, 3]", "colors": "rgba", "radii": "ui points"}
_SERIES = {"colors": "rgba", "names": "text", "widths": "ui points"}

ENTITIES: tuple[Entity, ...] = (
    Entity(WORLD, "ViewCoordinates", {"xyz": "RIGHT_HAND_Z_UP"}, "static"),
    Entity(GEOM, "Mesh3D", {"vertex_positions": "m", "vertex_normals": "unit", "triangle_indices": "index", "albedo_factor": "rgba"}, "static"),
    Entity(GEOM, "Transform3D", {"translation": "m", "quaternion": "xyzw"}, "static"),
    Entity(BODY, "Transform3D", {"translation": "m", "quaternion": "xyzw"}, "step, chain-world"),
    Entity(EE, "Points3D", {"positions": "m", "colors": "rgba", "radii": "m"}, "step, chain-world"),
    Entity(GHOST_PROPOSALS, "LineStrips3D", _LINES, "chunk", optional=True),
    Entity(GHOST_CHAIN, "LineStrips3D", _LINES, "proposal", optional=True),
    Entity(GHOST_EXECUTED, "LineStrips3D", _LINES, "chunk", optional=True),
    Entity(GHOST_GREEDY, "LineStrips3D", _LINES, "chunk", optional=True),
    Entity(END_REASON, "Points3D", {"positions": "m", "labels": "code", "colors": "rgba", "radii": "m"}, "chunk", optional=True),
    Entity(ENTROPY, "Scalars", _SCALAR, "step"),
    Entity(GATE_VALUE, "Scalars", _SCALAR, "step"),
    Entity(GATE_VALUE, "SeriesLines", _SERIES, "static"),
    Entity(GAMMA, "Scalars", _SCALAR, "step"),
    Entity(GAMMA, "SeriesLines", _SERIES, "static"),
    Entity(GATE_SYSTEM, "Scalars", _SCALAR, "step"),
    Entity(GATE_SYSTEM, "SeriesLines", {"names": "text"}, "static"),
    Entity(
        CHUNK_DECISION,
        "Chunk",
        {
            "tokens": "int64[]",
            "greedy_tokens": "int64[]",
            "actions": "float32[]",
            "greedy_actions": "float32[]",
            "entropy": "float64[]",
            "gate_value": "float64",
            "gamma": "float64",
            "gate_fired": "bool",
            "changed": "bool",
            "n_proposals": "int64",
        },
        "chunk",
    ),  # fmt: skip
    Entity(LATENCY, "Scalars", _SCALAR, "chunk"),
    Entity(CONFIG, "TextDocument", {"text": "json", "media_type": "text"}, "chunk", optional=True),
    Entity(
        PROPOSAL,
        "Proposal",
        {
            "tokens": "int64[]",
            "actions": "float32[]",
            "iteration": "int64",
            "cut": "int64",
            "logp_new": "float64",
            "logp_old": "float64",
            "logq_fwd": "float64",
            "logq_rev": "float64",
            "accept_prob": "float64",
            "accepted": "bool",
        },
        "proposal",
        optional=True,
    ),  # fmt: skip
    Entity(ACCEPT_PROB, "Scalars", _SCALAR, "proposal", optional=True),
    Entity(LOGP, "Scalars", _SCALAR, "proposal", optional=True),
    Entity(ACCEPTED, "Scalars", _SCALAR, "proposal", optional=True),
    Entity(EVENTS, "TextLog", {"text": "text", "level": "text"}, "chunk"),
    Entity(SIM_STATE, "SimState", {"state": "float64[]", "episode_seed": "int64", "decoder_seed": "int64"}, "chunk"),
    Entity(INSTRUCTION, "TextDocument", {"text": "markdown", "media_type": "text"}, "static"),
    Entity(ACTION, "Scalars", _SCALAR, "step"),
    Entity(STATE, "Scalars", _SCALAR, "step"),
    Entity(CAMERA, "EncodedImage", {"blob": "jpeg", "media_type": "text"}, "step", optional=True),
    Entity(PROGRESS, "Scalars", _SCALAR, "step"),
    Entity(SUBGOAL_DISTANCE, "Scalars", _SCALAR, "step"),
    Entity(SUBGOAL_INDEX, "Scalars", _SCALAR, "step"),
    Entity(SUCCESS, "Scalars", _SCALAR, "chunk"),
)


def pattern(path: str) -> str:
    """The table's path for a recorded one: a body's and a geom's paths become ``BODY`` and ``GEOM``."""
    if path.startswith(BODIES + "/"):
        return GEOM if path.count("/") > BODIES.count("/") + 1 else BODY
    return path


def entity(path: str, archetype: str) -> Entity:
    """The table's entry for ``archetype`` at ``path`` (a recorded path or a pattern); KeyError if undeclared."""
    key = (pattern(path), archetype)
    for e in ENTITIES:
        if (e.path, e.archetype) == key:
            return e
    raise KeyError(f"{archetype} at {path} is not in the recording contract (capsviz.trace.schema.ENTITIES)")


@functools.cache
def column(path: str, field: str, archetype: str | None = None) -> str:
    """The dataframe column a reader finds ``field`` of ``path`` under: ``<path>:<archetype>:<field>``.

    ``archetype`` is needed only where two archetypes at the path have the field. Raises KeyError for a
    field the contract does not declare, so a reader cannot drift from the writer silently."""
    candidates = [e for e in ENTITIES if e.path == pattern(path) and field in e.fields and archetype in (None, e.archetype)]
    if len(candidates) != 1:
        raise KeyError(f"{field!r} of {path} is {'ambiguous' if candidates else 'not'} in the recording contract")
    return f"{path}:{candidates[0].archetype}:{field}"


def component(path: str, field: str) -> str:
    """``<archetype>:<field>``: the column's name within a query of ``path`` alone."""
    return column(path, field).removeprefix(f"{path}:")
