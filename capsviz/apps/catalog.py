"""A catalog of runs: run directories served through Rerun's own catalog server (``rr.server.Server``).

Each run directory is a dataset and each episode file a segment (its recording id is the segment id). The
segment table carries every recording property as a ``property:*`` column (task, method, seed, success,
end reason, trigger rate: ``capsviz`` and ``outcome``). For each episode the catalog adds deep links
(``segment_url`` with a time range on the ``step`` timeline) to its drift and pivotal events, found by
``capsviz.inspect``, and flags a file that is incomplete (no footer: the server registers it anyway) and
any ``.partial`` file a worker left (not registered: it is not an ``.rrd``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import unquote, urlsplit

LINK_BEFORE, LINK_AFTER = 10, 5
"""Steps a deep link's time range starts before an event and ends after it."""
COLUMNS = ("task", "method", "seed", "success", "end_reason", "trigger_rate")
"""The properties ``capsviz inspect --serve`` prints per segment (all are columns of the segment table)."""
_PROPERTY = {"task": "capsviz:task", "method": "capsviz:method", "seed": "capsviz:seed", "success": "outcome:success",
             "end_reason": "outcome:end_reason", "trigger_rate": "outcome:trigger_rate"}  # fmt: skip


@dataclass(frozen=True)
class EventLink:
    kind: str
    step: int
    end_step: int
    url: str


@dataclass(frozen=True)
class Segment:
    """One episode of the catalog: its segment id and file, the properties in ``COLUMNS``, and its links."""

    dataset: str
    segment_id: str
    file: str
    properties: dict[str, Any]
    complete: bool
    """The file ends with Rerun's footer (else it was cut short; the server still serves what it holds)."""
    url: str
    events: list[EventLink] = field(default_factory=list)


@dataclass
class Catalog:
    server: Any  # rr.server.Server
    url: str
    datasets: dict[str, str]
    """Dataset name -> run directory."""
    segments: list[Segment]
    partial_files: list[str]
    """``.partial`` files in the directories (a worker's unfinished episode): not served."""
    columns: list[str]
    """Every column of the segment tables."""

    def to_dict(self) -> dict[str, Any]:
        return {"url": self.url, "datasets": self.datasets, "columns": self.columns, "partial_files": self.partial_files,
                "segments": [asdict(s) for s in self.segments]}  # fmt: skip

    def close(self) -> None:
        self.server.shutdown()


def dataset_names(dirs: list[Path]) -> dict[str, str]:
    """A distinct dataset name per run directory (its name; its path where names repeat)."""
    names: dict[str, str] = {}
    for d in dirs:
        name = d.resolve().name or "run"
        if name in names:
            name = str(d.resolve()).strip("/").replace("/", "_")
        names[name] = str(d.resolve())
    return names


def serve_catalog(dirs: list[Path], *, host: str = "127.0.0.1", port: int | None = None) -> Catalog:
    """Start the catalog server on ``dirs`` and describe what it serves.

    Raises:
        capsviz.trace.rrd.RecordingError: a file of a directory cannot be read as a capsviz recording.
    """
    import rerun as rr

    from capsviz.inspect import summarize
    from capsviz.trace.rrd import has_footer, recover_run

    datasets = dataset_names(dirs)
    server = rr.server.Server(host=host, port=port, datasets=datasets)
    try:
        client = server.client()
        segments, columns = [], set()
        for name, directory in datasets.items():
            traces, _ = recover_run(Path(directory))
            events = {str(Path(t.source).resolve()): summarize(t).drift_events for t in traces}
            dataset = client.get_dataset(name)
            table = dataset.segment_table().to_arrow_table()
            columns |= set(table.column_names)
            for row in table.to_pylist():
                file = unquote(urlsplit(row["rerun_storage_urls"][0]).path)
                seg = row["rerun_segment_id"]
                props = {k: _first(row.get(f"property:{p}")) for k, p in _PROPERTY.items()}
                if props["trigger_rate"] is None and _first(row.get("property:outcome:chunks")):  # older recordings
                    props["trigger_rate"] = _first(row["property:outcome:gated_chunks"]) / _first(row["property:outcome:chunks"])
                links = [EventLink(str(e.kind), e.step, e.end_step,
                                   dataset.segment_url(seg, "step", max(0, e.step - LINK_BEFORE), e.end_step + LINK_AFTER))
                         for e in events.get(str(Path(file).resolve()), ())]  # fmt: skip
                segments.append(Segment(name, seg, file, props, has_footer(file), dataset.segment_url(seg), links))
        segments.sort(key=lambda s: (s.dataset, s.file))
        partial = sorted(str(p) for d in datasets.values() for p in Path(d).glob("*.partial"))
    except BaseException:
        server.shutdown()
        raise
    return Catalog(server, server.url(), datasets, segments, partial, sorted(columns))


def _first(value: Any) -> Any:
    if isinstance(value, list):
        return value[0] if value else None
    return value


def format_catalog(catalog: Catalog) -> str:
    """The catalog as text: the server's URL, one line per segment (``COLUMNS``, complete or not), its deep links."""
    lines = [f"catalog: {catalog.url} ({len(catalog.segments)} segment(s) in {len(catalog.datasets)} dataset(s); "
             f"open it with: rerun {catalog.url})"]  # fmt: skip
    for s in catalog.segments:
        p = s.properties
        rate = "-" if p["trigger_rate"] is None else f"{p['trigger_rate']:.1%}"
        flag = "" if s.complete else "  INCOMPLETE (no footer: cut short)"
        lines.append(f"{s.dataset}/{Path(s.file).name}  {s.segment_id}  {p['task']} {p['method']} seed {p['seed']}  "
                     f"success {p['success']}  {p['end_reason']}  trigger {rate}{flag}")  # fmt: skip
        lines += [f"    {e.kind} at step {e.step}-{e.end_step}: {e.url}" for e in s.events]
    lines += [f"partial (not served, a worker's unfinished episode): {f}" for f in catalog.partial_files]
    return "\n".join(lines)
