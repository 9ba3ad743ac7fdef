"""Record episodes of a policy under CAPS: one Rerun ``.rrd`` per episode plus a results table.

A run directory holds ``episode_0000.rrd``, ``episode_0001.rrd``, ... (application id ``capsviz``, one
recording id each, the run id in their properties) and ``results.json`` (and ``results.parquet``), in the
spirit of lerobot-eval's ``eval_info.json``: per-episode rows and aggregates such as ``pc_success``.

By default the recording is built and written in a child process (``capsviz.sinks.ProcessSink``), beside
the control loop, whose process only hands it the events; ``recorder="loop"`` keeps it in the loop. Either
way the ghost paths are rolled out, and the results table is kept, where the recording is made
(``capsviz.sinks.GhostPaths``, ``ResultsTable``), from the MuJoCo state the loop attaches to each decision.

Crash safety: episodes run one at a time, so each file is complete (footer written) when its episode ends;
the open file is flushed at least once a second; SIGINT/SIGTERM finalise it and the run reports the signal;
``results.json`` gets an episode's row as soon as its file is complete, and not before, so after a
``kill -9`` every episode it lists has a complete file. A recording process that sees the loop's process
gone finishes what it was handed (listing each episode it completes) and finalises the open file as
interrupted.
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import uuid
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from capsviz.runtime.events import ChunkDecided, EpisodeEnded, EpisodeStarted, Event

if TYPE_CHECKING:  # the recording process unpickles ``RunRecorder`` from here: it must not import torch
    from capsviz.caps import CapsConfig

RESULTS_JSON = "results.json"
RESULTS_PARQUET = "results.parquet"
EPISODE_GLOB = "episode_*.rrd"


def episode_file(index: int) -> str:
    """File name of episode ``index`` in a run directory."""
    return f"episode_{index:04d}.rrd"


def recording_id(run_id: str, episode: int) -> str:
    """The Rerun recording id of episode ``episode`` of run ``run_id`` (distinct per run and episode)."""
    return str(uuid.uuid5(uuid.NAMESPACE_URL, f"capsviz/{run_id}/episode/{episode}"))


@dataclass(frozen=True)
class RunRecorder:
    """Makes the ``RerunSink`` of a run: one ``.rrd`` per episode in ``out``, the blueprint embedded; with
    ``ghosts``, behind a ``GhostPaths`` stage that rolls out the ghost paths from the MuJoCo states the
    loop attaches (``sim_states``), so that the roll-outs run where the recording is made. Picklable, so
    that it can be made in the recording process."""

    out: Path
    run_id: str
    cameras: bool = False
    ghosts: bool = False
    results: dict[str, Any] | None = None
    """The ``info`` of the run's results table: with it, the recorder also keeps ``results.json`` (a
    ``ResultsTable`` stage behind the ``RerunSink``), so the table is written where the files are made."""

    def __call__(self) -> Any:  # RerunSink, behind its stages
        import rerun as rr

        from capsviz.sinks import APPLICATION_ID, DefaultBlueprint, GhostPaths, RerunSink, build_blueprint

        blueprint = DefaultBlueprint(build_blueprint(cameras=self.cameras), APPLICATION_ID)

        def open_recording(e: EpisodeStarted) -> rr.RecordingStream:
            rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id(self.run_id, e.episode))
            blueprint.save(rec, self.out / episode_file(e.episode))
            return rec

        sink: Any = RerunSink(open_recording, run_id=self.run_id, flush_seconds=1.0, background_flush=True)
        if self.results is not None:
            sink = ResultsTable(sink, ResultsFile(self.out, dict(self.results)))
        return GhostPaths(sink) if self.ghosts else sink


class RunExistsError(FileExistsError):
    """The run directory exists and is not empty (pass ``overwrite=True`` to replace its recordings)."""


def prepare_run_dir(out: Path, overwrite: bool) -> Path:
    """Create ``out``; refuse a non-empty one unless ``overwrite``, which removes only what a run writes."""
    if out.exists() and not out.is_dir():
        raise RunExistsError(f"{out} exists and is not a directory")
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise RunExistsError(f"run directory {out} is not empty; pass --overwrite to replace its recordings")
        for path in [*out.glob(EPISODE_GLOB), out / RESULTS_JSON, out / RESULTS_PARQUET]:
            path.unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    return out


def _nan_to_none(x: float) -> float | None:
    return None if isinstance(x, float) and math.isnan(x) else x


def episode_row(end: EpisodeEnded, latencies: list[float], file: str, recording_id: str) -> dict[str, Any]:
    """One ``per_episode`` row of the results table."""
    lat = np.asarray(latencies or [math.nan])
    return {
        "episode_ix": end.episode,
        "seed": end.seed,
        "success": bool(end.success),
        "steps": end.steps,
        "chunks": end.chunks,
        "gated_chunks": end.gated_chunks,
        "trigger_rate": end.trigger_rate,
        "proposals": end.proposals,
        "accepted": end.accepted,
        "acceptance": _nan_to_none(end.acceptance),
        "changed_chunks": end.changed_chunks,
        "decision_ms": end.decision_ms,
        "latency_ms_mean": _nan_to_none(float(np.mean(lat))),
        "latency_ms_p50": _nan_to_none(float(np.median(lat))),
        "latency_ms_max": _nan_to_none(float(np.max(lat))),
        "wall_seconds": end.wall_seconds,
        "end_reason": end.reason.code.value,
        "end_step": end.reason.step,
        "end_text": end.reason.text,
        "end_position": None if end.reason.position is None else list(end.reason.position),
        "file": file,
        "recording_id": recording_id,
    }


def aggregate(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Aggregates over the finished episodes (lerobot-eval names where it has one: ``pc_success``)."""
    n = len(rows)
    chunks = sum(r["chunks"] for r in rows)
    proposals = sum(r["proposals"] for r in rows)
    return {
        "n_episodes": n,
        "pc_success": 100.0 * sum(r["success"] for r in rows) / n if n else None,
        "avg_steps": sum(r["steps"] for r in rows) / n if n else None,
        "trigger_rate": sum(r["gated_chunks"] for r in rows) / chunks if chunks else None,
        "acceptance": sum(r["accepted"] for r in rows) / proposals if proposals else None,
        "changed_chunk_rate": sum(r["changed_chunks"] for r in rows) / chunks if chunks else None,
        "decision_ms_per_chunk": sum(r["decision_ms"] for r in rows) / chunks if chunks else None,
        "eval_s": sum(r["wall_seconds"] for r in rows),
        "eval_ep_s": sum(r["wall_seconds"] for r in rows) / n if n else None,
    }


class ResultsFile:
    """``results.json`` of a run directory (and ``results.parquet`` on request), rewritten atomically (a
    crash leaves the previous complete table) whenever a row is added.

    Each row is serialised once, when it is added: serialising the whole table at every rewrite cost 6 ms
    at 400 rows and 19 ms at 1,000, per episode, in the control loop's process. The file is the same as
    ``json.dumps(table, indent=2)``.
    """

    def __init__(self, out: Path, info: dict[str, Any]) -> None:
        self.out = out
        self.info = info
        """Written anew at every rewrite (``record`` sets its "interrupted" entry at the end)."""
        self.rows: list[dict[str, Any]] = []
        self._texts: list[str] = []  # each row's part of the file

    @classmethod
    def read(cls, out: Path) -> ResultsFile:
        """The table in ``out``'s ``results.json``, to go on writing it."""
        table = json.loads((out / RESULTS_JSON).read_text())
        results = cls(out, table["info"])
        for row in table["per_episode"]:
            results.rows.append(row)
            results._texts.append(_row_text(row))
        return results

    def add(self, row: dict[str, Any]) -> None:
        """Append one episode's row and rewrite the file."""
        self.rows.append(row)
        self._texts.append(_row_text(row))
        self.write()

    def table(self) -> dict[str, Any]:
        return {"info": self.info, "aggregated": aggregate(self.rows), "per_episode": self.rows}

    def write(self, *, parquet: bool = False) -> None:
        head = json.dumps({"info": self.info, "aggregated": aggregate(self.rows)}, indent=2)
        rows = "[\n" + ",\n".join(self._texts) + "\n  ]" if self._texts else "[]"
        tmp = self.out / f".{RESULTS_JSON}.tmp"
        tmp.write_text(f'{head[:-2]},\n  "per_episode": {rows}\n}}')
        os.replace(tmp, self.out / RESULTS_JSON)
        if parquet and self.rows:
            import pyarrow as pa
            import pyarrow.parquet as pq

            pq.write_table(pa.Table.from_pylist(self.rows), self.out / RESULTS_PARQUET)


class ResultsTable:
    """A sink stage: passes every event on to ``sink`` (the run's ``RerunSink``), and once the sink has
    handled an episode's ``EpisodeEnded`` (its file is complete), adds the episode's row to ``results``.

    In ``capsviz record`` it runs in the recording process, beside the files it lists: the control loop's
    process only learns that an episode is finalised."""

    def __init__(self, sink: Callable[[Event], None], results: ResultsFile) -> None:
        self.sink, self.results = sink, results
        self._latency: dict[int, list[float]] = {}  # per episode: each chunk's decision time, ms

    def __call__(self, event: Event) -> None:
        self.sink(event)
        if isinstance(event, ChunkDecided):
            self._latency.setdefault(event.episode, []).append(event.system1_ms + event.system2_ms)
        elif isinstance(event, EpisodeEnded):
            run_id = self.results.info["run_id"]
            self.results.add(episode_row(event, self._latency.pop(event.episode, []), episode_file(event.episode),
                                         recording_id(run_id, event.episode)))  # fmt: skip

    def close(self, reason: str = "interrupted") -> None:
        if hasattr(self.sink, "close"):
            self.sink.close(reason)


def _row_text(row: dict[str, Any]) -> str:
    """A row as ``json.dumps(table, indent=2)`` writes it inside the table."""
    return "\n".join("    " + line for line in json.dumps(row, indent=2).splitlines())


class RecordingRun:
    """What ``record`` attaches to the control loop (``sinks``): the run's recorder, in a child process
    (``ProcessSink``) or in this one, which writes the files and the results table.

    Args:
        make_sink: the run's ``RunRecorder`` (with ``results``).
        recorder: "process" runs it in a child process, "loop" in this process.
        on_finalised: called with (episode, success) once the episode's file is complete and listed.
        on_event: called with every event, after the recorder.
    """

    def __init__(
        self,
        make_sink: RunRecorder,
        recorder: str = "process",
        *,
        on_finalised: Callable[[int, bool], None] | None = None,
        on_event: Callable[[Event], None] | None = None,
    ) -> None:
        from capsviz.sinks import ProcessSink

        if recorder not in ("process", "loop"):
            raise ValueError(f"recorder must be 'process' or 'loop' (got {recorder!r})")
        if make_sink.results is None:
            raise ValueError("RecordingRun needs a RunRecorder with results (the info of the run's results table)")
        self.out, self.recorder, self._on_finalised, self._on_event = make_sink.out, recorder, on_finalised, on_event
        self._success: dict[int, bool] = {}  # of the episodes whose file may still be being finalised
        ResultsFile(make_sink.out, dict(make_sink.results)).write()  # the empty table, before the recorder starts
        self.sink = ProcessSink(make_sink, on_finalised=self._finalised) if recorder == "process" else make_sink()
        self.sinks: list[Callable[[Event], None]] = [self.sink, self._on_end]

    def close(self, reason: str) -> ResultsFile:
        """Finalise the open recordings (``reason`` logged in them), wait for them; returns the table."""
        self.sink.close(reason)
        return ResultsFile.read(self.out)

    def _finalised(self, episode: int) -> None:
        success = self._success.pop(episode)
        if self._on_finalised is not None:
            self._on_finalised(episode, success)

    def _on_end(self, event: Event) -> None:
        if self._on_event is not None:
            self._on_event(event)
        if isinstance(event, EpisodeEnded):
            self._success[event.episode] = event.success
            if self.recorder == "loop":  # the recorder, called before this, has finalised the file already
                self._finalised(event.episode)


def record(
    task: str,
    policy: Any,  # CapsTokenPolicy
    config: CapsConfig,
    seeds: list[int],
    out: Path,
    *,
    method: str = "custom",
    policy_name: str = "",
    cameras: bool = False,
    lookahead: bool = True,
    progress: bool = True,
    on_event: Callable[[Event], None] | None = None,
    recorder: str = "process",
    scene: str | Path | None = None,
) -> tuple[dict[str, Any], int | None]:
    """Record one episode per seed into the prepared run directory ``out``.

    ``recorder``: "process" builds and writes the recordings in a child process (``ProcessSink``), "loop"
    in this process, inside the control loop. The child is spawned, so a script that calls ``record``
    must keep its entry point under ``if __name__ == "__main__":``.

    ``scene``: an MJCF file to run the task in instead of its bundled scene (it must keep the task's named
    parts; each recording's ``scene`` property names it). None: the bundled scene.

    Returns:
        (the results table written to ``results.json``, the number of the signal that stopped the run or
        None when every episode finished).
    """
    from tqdm import tqdm

    import capsviz
    from capsviz.envs import env_class
    from capsviz.runtime import run_episodes
    from capsviz.sinks import SCHEMA_VERSION
    from capsviz.sinks.provenance import git_commit, new_run_id

    run_id = new_run_id()
    info = {
        "task": task, "scene": str(env_class(task).scene_file_for(scene)),
        "method": method, "config": asdict(config), "policy": policy_name, "seeds": list(seeds),
        "run_id": run_id, "schema_version": SCHEMA_VERSION, "package_version": capsviz.__version__,
        "git_commit": git_commit(), "cameras": cameras, "lookahead": lookahead, "recorder": recorder, "interrupted": None,
    }  # fmt: skip
    successes = [0]

    def on_finalised(episode: int, success: bool) -> None:
        successes[0] += success
        bar.update(1)
        bar.set_postfix(success=f"{successes[0]}/{bar.n}")

    run = RecordingRun(RunRecorder(out, run_id, cameras, ghosts=lookahead, results=info), recorder,
                       on_finalised=on_finalised, on_event=on_event)  # fmt: skip
    bar = tqdm(total=len(seeds), desc=f"record {task} {method}", unit="ep", file=sys.stderr, disable=not progress)

    stopped: list[int] = []

    def on_signal(signum: int, frame: object) -> None:
        stopped.append(signum)
        raise KeyboardInterrupt

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        run_episodes(task, policy, config, seeds, sinks=run.sinks, method=method, policy_name=policy_name,
                     batch_size=1, sim_states=lookahead, cameras=cameras, scene=scene)  # fmt: skip
    except KeyboardInterrupt:
        signum = stopped[0] if stopped else int(signal.SIGINT)
        # Finalise the open file, then the table; further signals during clean-up are ignored.
        for sig in previous:
            signal.signal(sig, signal.SIG_IGN)
        results = run.close(f"interrupted by {signal.Signals(signum).name}")
        results.info["interrupted"] = signal.Signals(signum).name
        results.write(parquet=True)
        return results.table(), signum
    except BaseException as exc:  # the open file is finalised with the reason; the error goes on up
        run.close(f"run failed: {type(exc).__name__}: {exc}")
        raise
    else:
        results = run.close("run ended")  # before the bar closes: the last episodes are counted as they complete
    finally:
        bar.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    results.write(parquet=True)
    return results.table(), None
