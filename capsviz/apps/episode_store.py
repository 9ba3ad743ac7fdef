"""A run directory of keyed episodes: what a distributed run (``capsviz.apps.distributed``) writes and resumes.

Every episode is keyed by (run, task, method, seed). The key gives its file name (``episode_NNNN.rrd``, NNNN
the seed's place in the run's seeds, as the local backend names it) and its Rerun recording id (a UUID5 of
the key), and the run id is itself a UUID5 of what decides the episodes (task, method, configuration,
policy, scene, seeds' start), so the same command gives the same files, on any worker and at any retry.

Each file is written as ``NAME.TOKEN.partial`` and renamed to ``NAME`` once Rerun's footer is on it; then
the episode's results row is written the same way (``episode_NNNN.row.json``, with the file's size). An
episode is complete when its row is there, names its key, and its ``.rrd`` has the row's size and ends with
the footer: checking costs a ``stat`` and a 12-byte read per episode, never a full read. A worker that dies
leaves at most a ``.partial``, which is never listed and is redone; writes are idempotent (a redo of a key
writes the same decisions), so a late write of a worker whose driver died cannot corrupt a complete episode.

``run.json`` (the manifest) says which run a directory holds; ``.capsviz-driver.lock`` is held (``lockf``)
by the one driver writing in it, so a second driver is refused, and the lock goes with the driver's process
when it is killed. The directory must be on storage every worker can reach (the same path on every node).
"""

from __future__ import annotations

import json
import os
import uuid
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from capsviz.sinks.run_dir import LOCK, RESULTS_JSON, ResultsFile, RunDirError, RunExistsError, RunLock, episode_file, make_writable, run_files

MANIFEST = "run.json"
ROW_GLOB = "episode_*.row.json"
PARTIAL_GLOB = "*.partial"
KEY_FIELDS = ("task", "method", "config", "policy", "scene", "first_seed", "lookahead", "cameras")
"""What decides a run's episodes: the run id is made of these, and a resume must match them."""


def run_id_of(manifest: dict[str, Any]) -> str:
    """The deterministic run id of a run: a UUID5 of its ``KEY_FIELDS``."""
    key = json.dumps({k: manifest.get(k) for k in KEY_FIELDS}, sort_keys=True, default=str)
    return str(uuid.uuid5(uuid.NAMESPACE_URL, f"capsviz/run/{key}"))


@dataclass(frozen=True)
class EpisodeKey:
    """One episode of a run: (run, task, method, seed), and its place in the run's seeds."""

    run_id: str
    task: str
    method: str
    seed: int
    index: int
    """The seed's place in the run's seeds: the file is ``episode_{index:04d}.rrd``, as locally."""

    @property
    def file(self) -> str:
        return episode_file(self.index)

    @property
    def row_file(self) -> str:
        return f"episode_{self.index:04d}.row.json"

    @property
    def recording_id(self) -> str:
        return str(uuid.uuid5(uuid.NAMESPACE_URL, f"capsviz/{self.run_id}/{self.task}/{self.method}/seed/{self.seed}"))


def episode_keys(manifest: dict[str, Any]) -> list[EpisodeKey]:
    """The keys of every episode of the run ``manifest`` describes, in seed order."""
    first = int(manifest["first_seed"])
    return [EpisodeKey(manifest["run_id"], manifest["task"], manifest["method"], first + i, i) for i in range(int(manifest["episodes"]))]


def partial_path(final: Path) -> Path:
    """A fresh temporary name beside ``final`` (unique per attempt: a late writer never shares it)."""
    return final.with_name(f"{final.name}.{uuid.uuid4().hex[:12]}.partial")


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` whole or not at all (a ``.partial`` renamed over it)."""
    tmp = partial_path(path)
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def complete_row(out: Path, key: EpisodeKey) -> dict[str, Any] | None:
    """The results row of ``key`` if the episode is complete and verified (row names the key, the file has
    the row's size and ends with Rerun's footer), else None. Reads the row and the file's last 12 bytes."""
    from capsviz.trace.rrd import has_footer

    try:
        row = json.loads((out / key.row_file).read_text())
        rrd = out / key.file
        ok = (row.get("recording_id") == key.recording_id and row.get("seed") == key.seed
              and rrd.stat().st_size == row.get("file_bytes") and has_footer(rrd))  # fmt: skip
    except (OSError, ValueError, AttributeError):
        return None
    return row if ok else None


def complete_rows(out: Path, keys: Iterable[EpisodeKey]) -> dict[int, dict[str, Any]]:
    """``complete_row`` of every key that is complete, by its index."""
    rows = {}
    for key in keys:
        row = complete_row(out, key)
        if row is not None:
            rows[key.index] = row
    return rows


def assemble_results(out: Path, info: dict[str, Any], rows: dict[int, dict[str, Any]], *, parquet: bool = True) -> ResultsFile:
    """Write ``results.json`` (and ``results.parquet``) from the episodes' rows, in seed order."""
    table = ResultsFile.from_rows(out, info, [rows[i] for i in sorted(rows, key=lambda i: rows[i]["seed"])])
    table.write(parquet=parquet)
    return table


def store_files(out: Path) -> list[Path]:
    """What a distributed run writes in ``out`` beyond what a local run does (``--overwrite`` removes it)."""
    extra = [*sorted(out.glob(ROW_GLOB)), *sorted(out.glob(PARTIAL_GLOB)), *sorted(out.glob(".*.partial"))]
    manifest = out / MANIFEST
    return [*extra, *([manifest] if manifest.exists() or manifest.is_symlink() else [])]


def read_manifest(out: Path) -> dict[str, Any] | None:
    """``out``'s manifest, or None where there is none; raises ``RunDirError`` for one that cannot be read."""
    path = out / MANIFEST
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise RunDirError(f"cannot read {path} ({exc}); move the run directory away or pass --overwrite") from None


def open_run_dir(out: Path, manifest: dict[str, Any], *, overwrite: bool, resume: bool) -> tuple[RunLock, bool]:
    """Take ``out`` for the run ``manifest`` describes: a new run, a resumed one, or (``overwrite``) a
    replaced one. Everything is checked before anything is written or removed. Returns the held lock and
    whether the run resumes.

    Raises:
        RunBusyError: another driver holds the directory.
        RunExistsError: ``out`` holds something else (another run, a local run, other files) and not ``overwrite``.
        RunDirError: ``out`` cannot be created, written or cleared; ``resume`` without a run to resume.
    """
    if out.exists() and not out.is_dir():
        raise RunExistsError(f"{out} exists and is not a directory")
    if out.is_dir():
        RunLock.check_free(out)
    existing = read_manifest(out) if out.is_dir() and not overwrite else None
    resuming = False
    if existing is not None:
        different = [k for k in (*KEY_FIELDS, "episodes") if existing.get(k) != manifest.get(k)]
        if different:
            raise RunExistsError(f"run directory {out} holds another run (its {', '.join(different)} differ); "
                                 "use another --out, or --overwrite to replace it")  # fmt: skip
        resuming = True
    elif resume:
        raise RunDirError(f"--resume: {out} holds no run to resume ({MANIFEST} is missing); drop --resume to start one")
    elif out.is_dir() and [p for p in out.iterdir() if p.name != LOCK] and not overwrite:
        raise RunExistsError(f"run directory {out} is not empty; pass --overwrite to replace its recordings")
    make_writable(out)
    lock = RunLock(out)
    lock.acquire()
    try:
        if overwrite:
            old = [*run_files(out), *store_files(out)]
            if bad := [p for p in old if p.is_dir() and not p.is_symlink()]:
                raise RunDirError(f"{bad[0]} is a directory; --overwrite replaces only files: move it away")
            for path in old:
                path.unlink()
        if not resuming:
            write_atomic(out / MANIFEST, json.dumps(manifest, indent=2, default=str))
        (out / RESULTS_JSON).exists() or assemble_results(out, dict(manifest), {}, parquet=False)
    except OSError as exc:
        lock.release()
        raise RunDirError(f"cannot prepare run directory {out}: {exc.strerror or exc}") from None
    except BaseException:
        lock.release()
        raise
    return lock, resuming
