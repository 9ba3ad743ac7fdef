"""Record episodes of a policy under CAPS: one Rerun ``.rrd`` per episode plus a results table.

A run directory holds ``episode_0000.rrd``, ``episode_0001.rrd``, ... (application id ``capsviz``, one
recording id each, the run id in their properties) and ``results.json`` (and ``results.parquet``), in the
spirit of lerobot-eval's ``eval_info.json``: per-episode rows and aggregates such as ``pc_success``.

By default the recording is built and written in a child process (``capsviz.sinks.ProcessSink``), beside
the control loop, whose process only hands it the events; ``recorder="loop"`` keeps it in the loop. Either
way the ghost paths are rolled out, and the results table is kept, where the recording is made
(``capsviz.sinks.GhostPaths``, ``ResultsTable``), from the MuJoCo state the loop attaches to each decision.

Crash safety (``docs/reliability.md``): the loop's process journals every batch of events in the run
directory before the recording process reads it (``capsviz.sinks.ProcessSink``), so a ``kill -9`` of
either process, or of both, loses at most the last 0.1 s of events; ``progress.log`` says what the loop
did (each episode's start and end, and its step every 0.1 s). Episodes run one at a time, so each file is
complete (footer written) when its episode ends; the open file is flushed at least once a second;
SIGINT/SIGTERM finalise it and the run reports the signal; ``results.json`` gets an episode's row as soon
as its file is complete, and not before. A recording process that sees the loop's process gone finishes
what it was handed (listing each episode it completes) and finalises the open file as interrupted; if
the recording process dies or stalls, the loop's process finishes what it had handed over. Journals left
by a ``kill -9`` of both are read by ``capsviz inspect``.
"""

from __future__ import annotations

import errno
import math
import os
import signal
import sys
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

from capsviz.runtime.events import Event
from capsviz.sinks.run_dir import RESULTS_JSON, RecordingRun, ResultsFile, RunRecorder

if TYPE_CHECKING:
    from capsviz.caps import CapsConfig


class RecordingFailed(RuntimeError):
    """The run stopped because its recordings could not be made; the message is one line. What was
    complete by then is on disk and listed in ``results.json``."""

    def __init__(self, message: str, *, storage: bool, signum: int | None) -> None:
        super().__init__(message)
        self.storage = storage
        """The file system was the cause (full, read-only): the user's fix."""
        self.signum = signum
        """The signal that was stopping the run meanwhile, if any."""


_STORAGE_ERRNOS = (errno.ENOSPC, errno.EROFS, errno.EACCES, errno.EDQUOT, errno.EPERM)


def stall_seconds_from_env() -> float | None:
    """``CAPSVIZ_RECORDER_STALL_SECONDS``: how long a silent recording process is waited for (tests of a
    stopped one set it low); None when unset.

    Raises:
        ValueError: it is set to anything but a finite number of seconds > 0.
    """
    value = os.environ.get("CAPSVIZ_RECORDER_STALL_SECONDS")
    if not value:
        return None
    try:
        seconds = float(value)
    except ValueError:
        seconds = math.nan
    if not math.isfinite(seconds) or seconds <= 0:
        raise ValueError(f"CAPSVIZ_RECORDER_STALL_SECONDS={value!r} is not a number of seconds > 0; unset it or give one such as 60")
    return seconds


def record(
    task: str,
    policy: Any,  # TokenPolicy
    config: CapsConfig,
    seeds: list[int],
    out: Path,
    *,
    method: str = "custom",
    policy_name: str = "",
    cameras: bool = False,
    lookahead: bool = True,
    ghost_horizon: int | None = None,
    progress: bool = True,
    on_event: Callable[[Event], None] | None = None,
    recorder: str = "process",
    scene: str | Path | None = None,
    resume: bool = False,
) -> tuple[dict[str, Any], int | None]:
    """Record one episode per seed into the prepared run directory ``out``; its lock (``prepare_run_dir``)
    is released when the run ends.

    ``resume``: ``out`` holds this run, stopped (``prepare_run_dir(out, resume=True)``; the caller checked
    that it is the same run, ``capsviz.apps.resume.different``): its complete episodes are kept, its whole
    journals made into files, and the other episodes run (``capsviz.apps.resume.recover``); the table's
    ``info["resumed"]`` counts each kind.

    ``recorder``: "process" builds and writes the recordings in a child process (``ProcessSink``), "loop"
    in this process, inside the control loop. The child is spawned, so a script that calls ``record``
    must keep its entry point under ``if __name__ == "__main__":``.

    ``scene``: an MJCF file to run the task in instead of its bundled scene (it must keep the task's named
    parts; each recording's ``scene`` property names it). None: the bundled scene.

    Returns:
        (the results table written to ``results.json``, the number of the signal that stopped the run or
        None when every episode finished).

    Raises:
        RecordingFailed: the recordings could not be made (a full or read-only disk, a recording process
            that died or stopped answering); what was complete is on disk and listed.
    """
    from capsviz.sinks.run_dir import release_run_dir

    try:
        return _record(task, policy, config, seeds, out, method=method, policy_name=policy_name, cameras=cameras, lookahead=lookahead,
                       ghost_horizon=ghost_horizon, progress=progress, on_event=on_event, recorder=recorder, scene=scene,
                       resume=resume)  # fmt: skip
    finally:
        release_run_dir(out)


def _record(
    task: str,
    policy: Any,
    config: CapsConfig,
    seeds: list[int],
    out: Path,
    *,
    method: str,
    policy_name: str,
    cameras: bool,
    lookahead: bool,
    ghost_horizon: int | None,
    progress: bool,
    on_event: Callable[[Event], None] | None,
    recorder: str,
    scene: str | Path | None,
    resume: bool,
) -> tuple[dict[str, Any], int | None]:
    from tqdm import tqdm

    import capsviz
    from capsviz.envs import scene_file
    from capsviz.runtime import run_episodes
    from capsviz.sinks import SCHEMA_VERSION
    from capsviz.sinks.provenance import git_commit, new_run_id

    if resume:
        from capsviz.apps.resume import read_run_info

        run_id = read_run_info(out)["run_id"]  # the run goes on: its recordings name one run
    else:
        run_id = new_run_id()
    info = {
        "task": task, "scene": str(scene_file(task, scene)),
        "method": method, "config": asdict(config), "policy": policy_name, "seeds": list(seeds),
        "run_id": run_id, "schema_version": SCHEMA_VERSION, "package_version": capsviz.__version__,
        "git_commit": git_commit(), "cameras": cameras, "lookahead": lookahead, "ghost_horizon": ghost_horizon, "recorder": recorder, "interrupted": None,
    }  # fmt: skip
    todo = list(enumerate(seeds))
    successes = [0]
    if resume:
        from capsviz.apps.resume import recover

        try:
            recovered = recover(RunRecorder(out, run_id, cameras, ghosts=lookahead, ghost_horizon=ghost_horizon, results=info))
        except OSError as exc:
            raise RecordingFailed(f"cannot resume the run in {out}: {exc.strerror or exc}", storage=True, signum=None) from None
        info["resumed"] = {"kept": len(recovered.kept), "from_journals": len(recovered.rebuilt), "run_again": len(seeds) - len(recovered.complete)}
        todo = [(i, seed) for i, seed in todo if i not in recovered.complete]
        table = ResultsFile.read(out)
        ResultsFile.from_rows(out, info, table.rows).write()  # the table says what the resume found
        successes[0] = sum(bool(r["success"]) for r in table.rows)

    def on_finalised(episode: int, success: bool) -> None:
        successes[0] += success
        bar.update(1)
        bar.set_postfix(success=f"{successes[0]}/{bar.n}")

    from capsviz.sinks import SinkProcessError

    try:
        run = RecordingRun(RunRecorder(out, run_id, cameras, ghosts=lookahead, ghost_horizon=ghost_horizon, results=info), recorder,
                           on_finalised=on_finalised, on_event=on_event, stall_seconds=stall_seconds_from_env())  # fmt: skip
    except SinkProcessError as exc:
        raise RecordingFailed(str(exc), storage=exc.storage, signum=None) from None
    bar = tqdm(total=len(seeds), initial=len(seeds) - len(todo), desc=f"record {task} {method}", unit="ep", file=sys.stderr, disable=not progress)

    stopped: list[int] = []

    def on_signal(signum: int, frame: object) -> None:
        stopped.append(signum)
        raise KeyboardInterrupt

    def noted(signum: int, frame: object) -> None:  # during clean-up: it runs to its end, and the run reports the signal
        stopped.append(signum)

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        return _run_and_close(run, bar, out, stopped, noted, lambda: run_episodes(
            task, policy, config, [seed for _, seed in todo], sinks=run.sinks, method=method, policy_name=policy_name,
            batch_size=1, cameras=cameras, scene=scene, indices=[i for i, _ in todo]))  # fmt: skip
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _run_and_close(run: RecordingRun, bar: Any, out: Path, stopped: list[int], noted: Callable[[int, object], None],
                   episodes: Callable[[], object]) -> tuple[dict[str, Any], int | None]:  # fmt: skip
    """Run ``episodes``, finalise the open file and the table whatever stopped them; returns (the table, the
    signal that arrived, if one did: at any point of the run, its clean-up included, it is the run's exit)."""
    failure: BaseException | None = None
    try:
        try:
            episodes()
            reason = "run ended"
        except KeyboardInterrupt:
            if not stopped:  # a KeyboardInterrupt of its own (a debugger, a test)
                stopped.append(int(signal.SIGINT))
            reason = f"interrupted by {signal.Signals(stopped[0]).name}"
        except BaseException as exc:  # the open file is finalised with the reason
            failure, reason = exc, f"run failed: {type(exc).__name__}: {exc}"
        # Finalise the open file, then the table; a signal during clean-up is noted, not raised.
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, noted)
        try:
            run.close(reason)  # before the bar closes: the last episodes are counted as they complete
        except BaseException as exc:
            failure = failure or exc
    finally:
        bar.close()
    signum = stopped[0] if stopped else None
    results = ResultsFile.read(out)
    results = ResultsFile.from_rows(out, results.info, sorted(results.rows, key=lambda r: r["episode_ix"]))  # a resumed run's too
    if signum is not None:
        results.info["interrupted"] = signal.Signals(signum).name
    elif failure is not None:
        results.info["interrupted"] = f"failed: {type(failure).__name__}"
    try:
        results.write(parquet=True)
    except OSError as exc:
        failure = failure or exc
    if failure is not None:
        from capsviz.sinks import SinkProcessError

        storage = getattr(failure, "storage", False) or (isinstance(failure, OSError) and failure.errno in _STORAGE_ERRNOS)
        if not isinstance(failure, (SinkProcessError, OSError)) or (isinstance(failure, OSError) and not storage):
            raise failure
        n = len(results.rows)
        text = str(failure) if isinstance(failure, SinkProcessError) else f"{failure.strerror}: {failure.filename or out}"
        stop = f"interrupted ({signal.Signals(signum).name}); " if signum is not None else ""
        raise RecordingFailed(f"{stop}{text}; {n} complete episode(s) listed in {out / RESULTS_JSON}", storage=storage,
                              signum=signum) from None  # fmt: skip
    return results.table(), signum
