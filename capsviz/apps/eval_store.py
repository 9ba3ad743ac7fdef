"""The resumable episode rows of a distributed ``capsviz eval`` (``--backend ray --output-dir DIR``).

An eval run is keyed by what decides its episodes (task, policy, env, scene, every method's configuration,
first seed, episode count): its rows live in ``DIR/eval_rows/RUN_ID/``, one file per (method, seed),
``METHOD.NNNNN.json`` (NNNNN the seed's place in the run), each written atomically by the driver as the
episode's summary arrives from its worker. A row is complete when it parses and names its run, method and
seed; a killed driver leaves only complete rows (and at most a ``.partial``, never read), so the same
command skips them and runs the rest. Rows are written by the driver, so unlike a recording's run
directory this one needs no storage shared with the workers. ``.capsviz-driver.lock`` in the run's folder
refuses a second driver of the same run.
"""

from __future__ import annotations

import json
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from capsviz.apps.episode_store import MANIFEST, write_atomic
from capsviz.sinks.run_dir import RunLock
from capsviz.envs.endings import EndReason
from capsviz.runtime.events import EpisodeEnded
from capsviz.sinks.run_dir import RunDirError

ROWS_DIR = "eval_rows"


def eval_run_id(manifest: dict[str, Any]) -> str:
    """The deterministic id of the eval run ``manifest`` describes (a UUID5 of all of it)."""
    return str(uuid.uuid5(uuid.NAMESPACE_URL, "capsviz/eval/" + json.dumps(manifest, sort_keys=True, default=str)))


@dataclass(frozen=True)
class EvalRow:
    """One evaluated episode: its summary, whether its first chunk's gate fired, and its share of its job's
    timed seconds (the shares of a job add up to the job's time)."""

    end: EpisodeEnded
    first_chunk_fired: bool | None
    seconds: float


@dataclass
class EvalStore:
    """The rows of one eval run under ``out`` (``open`` takes the run's driver lock)."""

    out: Path
    manifest: dict[str, Any]
    run_id: str = ""
    lock: RunLock | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self.run_id = self.run_id or eval_run_id(self.manifest)

    @property
    def root(self) -> Path:
        return self.out / ROWS_DIR / self.run_id

    def exists(self) -> bool:
        return (self.root / MANIFEST).is_file()

    def open(self) -> None:
        """Create the run's folder and manifest (kept when there) and take its lock; raises ``RunBusyError``
        while another driver holds it, ``RunDirError`` where it cannot be written."""
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            lock = RunLock(self.root)
            lock.acquire()
        except OSError as exc:
            raise RunDirError(f"cannot write the evaluation's rows in {self.root}: {exc.strerror or exc}") from None
        self.lock = lock
        try:
            if not self.exists():
                write_atomic(self.root / MANIFEST, json.dumps({**self.manifest, "run_id": self.run_id}, indent=2, default=str))
        except OSError as exc:
            self.close()
            raise RunDirError(f"cannot write the evaluation's rows in {self.root}: {exc.strerror or exc}") from None

    def close(self) -> None:
        if self.lock is not None:
            self.lock.release()
            self.lock = None

    def path(self, method: str, index: int) -> Path:
        return self.root / f"{method}.{index:05d}.json"

    def write(self, method: str, row: EvalRow) -> None:
        end = row.end
        fields = {k: v for k, v in asdict(end).items() if k != "reason"} | end.reason.to_fields()
        doc = {"run_id": self.run_id, "method": method, "seed": end.seed, "index": end.episode, "ended": fields,
               "first_chunk_fired": row.first_chunk_fired, "seconds": row.seconds}  # fmt: skip
        write_atomic(self.path(method, end.episode), json.dumps(doc, default=str))

    def read(self, method: str, index: int, seed: int) -> EvalRow | None:
        """The complete row of (``method``, ``seed`` at ``index``), or None."""
        try:
            doc = json.loads(self.path(method, index).read_text())
            if (doc["run_id"], doc["method"], doc["seed"], doc["index"]) != (self.run_id, method, seed, index):
                return None
            fields = dict(doc["ended"])
            reason = EndReason.from_fields(fields)
            known = {k: fields[k] for k in EpisodeEnded.__dataclass_fields__ if k in fields and k != "reason"}
            return EvalRow(EpisodeEnded(**known, reason=reason), doc["first_chunk_fired"], float(doc["seconds"]))
        except (OSError, ValueError, KeyError, TypeError):
            return None
