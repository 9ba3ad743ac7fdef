"""The explanation of a recorded episode: ``explain_<stem>.json`` beside ``episode_<stem>.rrd``, as
``capsviz explain REC --out <its directory>`` (or ``capsviz inspect REC --explain``) writes it, or in another
directory (``capsviz explain REC --out DIR``, then ``capsviz inspect REC --explanations DIR``), where it is
matched to its recording by the recording id it names."""

from __future__ import annotations

import json
from pathlib import Path
from collections.abc import Mapping
from typing import Any

from capsviz.trace.episode import EpisodeTrace


def explanation_path(recording: str | Path) -> Path:
    """Where the explanation of ``recording`` (an ``.rrd`` path) lies: beside it, ``explain_<stem>.json``."""
    path = Path(recording)
    return path.with_name(f"explain_{path.stem.removeprefix('episode_')}.json")


def explanation_index(directory: Path) -> dict[str, Path]:
    """Recording id -> ``explain_*.json`` file, for every explanation in ``directory`` (not recursive).

    Raises:
        ValueError: ``directory`` is not a directory, holds no ``explain_*.json``, or one of them is not an
            explanation (or names no recording id).
    """
    if not directory.is_dir():
        raise ValueError(f"--explanations {directory}: {'not a directory' if directory.exists() else 'no such directory'}; "
                         "pass the directory given to capsviz explain --out")  # fmt: skip
    index: dict[str, Path] = {}
    for path in sorted(directory.glob("explain_*.json")):
        doc = _load(path)
        if not doc.get("recording_id"):
            raise ValueError(f"{path}: the explanation names no recording id; write it again with capsviz explain")
        index[str(doc["recording_id"])] = path
    if not index:
        raise ValueError(f"--explanations {directory}: holds no explain_*.json; write them with capsviz explain REC --out {directory}")
    return index


def read_explanation(trace: EpisodeTrace, *, index: Mapping[str, Path] | None = None) -> dict[str, Any] | None:
    """The explanation of ``trace``'s recording: from ``index`` (``explanation_index``) by its recording id,
    else the one beside it; None when there is none (a live trace, no file, or one made for another
    recording: its recording id differs).

    Raises:
        ValueError: the file is there but is not an explanation (not JSON, or no ``pivotal`` field).
    """
    if index is not None and trace.recording_id in index:
        return _load(index[trace.recording_id])
    if not trace.source.endswith(".rrd"):
        return None
    path = explanation_path(trace.source)
    if not path.is_file():
        return None
    doc = _load(path)
    if doc.get("recording_id") and trace.recording_id and doc["recording_id"] != trace.recording_id:
        return None
    return doc


def _load(path: Path) -> dict[str, Any]:
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not an explanation ({exc}); delete it or write it again with capsviz explain") from exc
    if not isinstance(doc, dict) or "pivotal" not in doc:
        raise ValueError(f"{path}: not an explanation (no 'pivotal' field); delete it or write it again with capsviz explain")
    return doc
