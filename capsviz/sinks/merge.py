"""Two recordings in one: each run's entities under a prefix, with a side-by-side blueprint.

Rerun has no per-recording blueprint and no timelines synchronised across recordings (rerun-io/rerun
issues 10834, 9766, 8287), so comparing two runs in one viewer means one recording: ``merge_recordings``
copies every chunk of run A under ``/a`` and of run B under ``/b`` (Rerun's ``Chunk.with_entity_path``),
keeps both runs' properties as one ``compare`` property, and embeds ``build_comparison_blueprint``. Both
runs then share the ``step`` timeline: scrubbing it moves both.
"""

from __future__ import annotations

import json
import os
import uuid
from pathlib import Path
from typing import Any

PREFIXES = ("/a", "/b")
PROPERTIES_PREFIX = "/__properties"


def merge_recordings(a: Path, b: Path, out: Path) -> dict[str, Any]:
    """Write ``out``: ``a`` under ``/a`` and ``b`` under ``/b``, with the side-by-side blueprint; written to a
    ``.partial`` beside ``out`` and renamed once complete. Returns what the ``compare`` property holds.

    Raises:
        OSError: ``out`` could not be written completely (nothing is left at ``out``).
    """
    import rerun as rr
    from rerun.chunk import LazyChunkStream

    from capsviz.trace import schema as s
    from capsviz.sinks.blueprint import DefaultBlueprint, build_comparison_blueprint
    from capsviz.trace.rrd import has_footer, open_recording

    names = (a.name, b.name) if a.name != b.name else (str(a), str(b))
    stores = [open_recording(a), open_recording(b)]  # checked capsviz recordings (a file cut short: what it holds)
    sources = {}
    for prefix, path, name, opened in zip(PREFIXES, (a, b), names, stores):
        table = opened.store.reader(index=None, contents=[f"{PROPERTIES_PREFIX}/**"]).to_arrow_table()
        props = table.to_pylist()[0] if table.num_rows else {}
        fields = {k: (props.get(f"property:{s.PROPERTY}:{k}") or [None])[0] for k in ("run_id", "episode", "seed", "task", "method")}
        sources[prefix.strip("/")] = {"file": str(path), "name": name, "recording_id": opened.recording_id, **fields}
    recording_id = str(uuid.uuid5(uuid.NAMESPACE_URL, f"capsviz/compare/{a.resolve()}/{b.resolve()}"))
    rec = rr.RecordingStream(s.COMPARE_APPLICATION_ID, recording_id=recording_id)
    tmp = out.with_name(f"{out.name}.{uuid.uuid4().hex[:12]}.partial")
    try:
        DefaultBlueprint(build_comparison_blueprint(PREFIXES, names), s.COMPARE_APPLICATION_ID).save(rec, tmp)
        streams = [_prefixed(opened.store.stream(), prefix) for prefix, opened in zip(PREFIXES, stores)]
        rr.send_chunks(LazyChunkStream.merge(*streams), recording=rec)
        for prefix, name in zip(PREFIXES, names):  # tell the overlaid series apart (later static data wins)
            rr.log(f"{prefix}{s.GATE_VALUE}", rr.SeriesLines(names=[f"{name}: gate value"], widths=[2.0]), static=True, recording=rec)
            rr.log(f"{prefix}{s.GATE_SYSTEM}", rr.SeriesLines(names=[f"{name}: system (0 = S1, 1 = S2)"]), static=True, recording=rec)
        rec.send_property("compare", rr.AnyValues(sources=json.dumps(sources), prefixes=list(PREFIXES)))
        rec.send_recording_name(f"compare · {names[0]} vs {names[1]}")
        rec.flush()
        rec.disconnect()
        del rec
        if not has_footer(tmp):
            raise OSError(f"{out} was not written completely")
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return sources


def _prefixed(stream: Any, prefix: str) -> Any:
    """``stream`` without its properties (the merged recording has its own), every entity under ``prefix``."""

    def move(chunk: Any) -> list[Any]:
        path = chunk.entity_path
        if path.startswith(PROPERTIES_PREFIX) or path.startswith("/__"):
            return []
        return [chunk.with_entity_path(prefix + (path if path.startswith("/") else "/" + path))]

    return stream.flat_map(move)
