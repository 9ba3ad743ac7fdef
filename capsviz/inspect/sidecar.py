"""The explanation of a recorded episode kept next to it: ``explain_<stem>.json`` beside ``episode_<stem>.rrd``,
as ``capsviz explain REC --out <its directory>`` (or ``capsviz inspect REC --explain``) writes it."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from capsviz.trace.episode import EpisodeTrace


def explanation_path(recording: str | Path) -> Path:
    """Where the explanation of ``recording`` (an ``.rrd`` path) lies: beside it, ``explain_<stem>.json``."""
    path = Path(recording)
    return path.with_name(f"explain_{path.stem.removeprefix('episode_')}.json")


def read_explanation(trace: EpisodeTrace) -> dict[str, Any] | None:
    """The explanation beside ``trace``'s recording, or None when there is none (a live trace, no file, or
    one made for another recording: its recording id differs).

    Raises:
        ValueError: the file is there but is not an explanation (not JSON, or no ``pivotal`` field).
    """
    if not trace.source.endswith(".rrd"):
        return None
    path = explanation_path(trace.source)
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not an explanation ({exc}); delete it or write it again with capsviz explain") from exc
    if not isinstance(doc, dict) or "pivotal" not in doc:
        raise ValueError(f"{path}: not an explanation (no 'pivotal' field); delete it or write it again with capsviz explain")
    if doc.get("recording_id") and trace.recording_id and doc["recording_id"] != trace.recording_id:
        return None
    return doc
