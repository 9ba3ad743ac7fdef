"""The Ray backend of ``capsviz record`` and ``capsviz eval``: episodes run on Ray actors, on one machine or a cluster.

Each worker is a Ray actor that loads the policy once (as the command does) and runs jobs: a few episodes
of contiguous seeds, batched in one ``ControlLoop`` as the local backend batches them, so its decisions
are the local backend's (a chunk's seed derives from its episode's seed, not from the batch). A recording
job writes every episode through ``RerunSink`` into the run directory (``capsviz.apps.episode_store``:
keyed, atomic files and rows) and yields each episode once its file and row are complete; an eval job
yields each episode's summary. The driver hands out jobs, draws one progress bar from what the workers
yield, replaces a worker that died (its job's unfinished episodes are run again, by the new worker or
another) and assembles the results table from the rows, in seed order.

Faults: a dead worker loses nothing but its running episodes' ``.partial`` files, which are never listed;
a killed driver leaves complete episodes that the same command (or ``--resume``) skips; SIGINT / SIGTERM
stop the workers (``ray.kill``) and write the table of what is complete. The run directory must be on
storage every node reaches, at the same path, and capsviz must be installed on every node. An eval with an
output directory resumes the same way from the rows its driver writes (``capsviz.apps.eval_store``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import threading
import sys
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from capsviz.apps.episode_store import (
    EpisodeKey,
    assemble_results,
    complete_row,
    complete_rows,
    episode_keys,
    open_run_dir,
    partial_path,
    read_manifest,
    run_id_of,
    write_atomic,
)
from capsviz.runtime.events import ChunkDecided, EpisodeEnded, EpisodeStarted, Event

JOB_EPISODES = 8
"""Most episodes in one job: a worker's batch, and what a worker's death costs at most."""
RESTARTS_PER_WORKER = 3
"""Workers that die are replaced up to this many times each (a worker that cannot start fails fast)."""


@dataclass(frozen=True)
class Backend:
    """Where the episodes run (``--backend ray`` and its options)."""

    address: str | None = None
    """``auto``, a head node's address, or None: start a local Ray instance."""
    workers: int = 2
    gpus_per_worker: float = 0.0
    device: str = "cpu"
    """The workers' policy device (the driver keeps its own copy on the CPU)."""
    local_cpus: int | None = None
    """CPUs of a local Ray instance (None: one per worker)."""


@dataclass(frozen=True)
class Job:
    """Episodes of contiguous seeds for one worker, in one batch."""

    label: str
    """The method's label (eval) or the run's method (record)."""
    config: Any  # CapsConfig
    seeds: tuple[int, ...]
    first_index: int
    task: str
    policy_name: str
    scene: str | None
    out: str | None = None
    """The run directory to record into; None: only the episodes' summaries are wanted (eval)."""
    run_id: str = ""
    lookahead: bool = False
    cameras: bool = False
    warmup: tuple[int, ...] = ()
    """Untimed seeds a worker runs once per label before its first timed job of it (eval's warm-up)."""

    def keys(self) -> list[EpisodeKey]:
        return [EpisodeKey(self.run_id, self.task, self.label, s, self.first_index + i) for i, s in enumerate(self.seeds)]

    def without(self, done: set[int]) -> list[Job]:
        """The jobs (contiguous spans) of this job's episodes whose index is not in ``done``."""
        spans: list[list[int]] = []
        for i, seed in enumerate(self.seeds):
            if self.first_index + i in done:
                continue
            if spans and spans[-1][-1] == i - 1:
                spans[-1].append(i)
            else:
                spans.append([i])
        return [replace(self, seeds=tuple(self.seeds[i] for i in span), first_index=self.first_index + span[0]) for span in spans]


@dataclass(frozen=True)
class EpisodeDone:
    """What a worker yields for each episode it finished (for a recording: file and row complete)."""

    index: int
    ended: EpisodeEnded
    first_chunk_fired: bool | None
    row: dict[str, Any] | None = None
    seconds: float = 0.0
    """Wall seconds of its job since the job's previous episode ended (or the job began): a job's episodes'
    seconds add up to the job's timed time."""


@dataclass(frozen=True)
class JobDone:
    seconds: float
    """Wall seconds of the job's timed episodes (its warm-up excluded)."""


class EpisodeFiles:
    """The sink stage of a recording job: one ``RerunSink`` recording per episode into ``NAME.TOKEN.partial``;
    when the episode ends, its file is checked for Rerun's footer and renamed to its key's name, and then its
    results row (``episode_row``, with the file's size) is written atomically."""

    def __init__(self, job: Job, *, flush_seconds: float = 1.0) -> None:
        from capsviz.sinks import APPLICATION_ID, DefaultBlueprint, RerunSink, build_blueprint

        import rerun as rr

        self.out, self.keys = Path(job.out or "."), {k.index: k for k in job.keys()}
        self.partials: dict[int, Path] = {}
        self.rows: dict[int, dict[str, Any]] = {}
        self._latency: dict[int, list[float]] = {}
        blueprint = DefaultBlueprint(build_blueprint(cameras=job.cameras), APPLICATION_ID)

        def open_recording(e: EpisodeStarted) -> rr.RecordingStream:
            key = self.keys[e.episode]
            rec = rr.RecordingStream(APPLICATION_ID, recording_id=key.recording_id)
            self.partials[e.episode] = partial_path(self.out / key.file)
            blueprint.save(rec, self.partials[e.episode])
            return rec

        self.sink = RerunSink(open_recording, run_id=job.run_id, flush_seconds=flush_seconds, background_flush=True)

    def __call__(self, event: Event) -> None:
        self.sink(event)
        if isinstance(event, ChunkDecided):
            self._latency.setdefault(event.episode, []).append(event.system1_ms + event.system2_ms)
        elif isinstance(event, EpisodeEnded):
            self._complete(event)

    def _complete(self, end: EpisodeEnded) -> None:
        from capsviz.sinks.run_dir import episode_row
        from capsviz.trace.rrd import has_footer

        key, partial = self.keys[end.episode], self.partials.pop(end.episode)
        if not has_footer(partial):
            raise OSError(f"{partial} was not written completely (no Rerun footer)")
        final = self.out / key.file
        os.replace(partial, final)
        row = episode_row(end, self._latency.pop(end.episode, []), key.file, key.recording_id)
        row.update(task=key.task, method=key.method, file_bytes=final.stat().st_size)
        write_atomic(self.out / key.row_file, json.dumps(row, indent=2))
        self.rows[end.episode] = row

    def close(self, reason: str) -> None:
        self.sink.close(reason)


class EpisodeWorker:
    """A Ray actor's body: holds the loaded policy and runs ``Job``s (``run`` streams their episodes)."""

    def __init__(self, load_args: dict[str, Any], device: str) -> None:
        import torch

        from capsviz.commands._options import load_run

        torch.set_num_threads(max(1, int(os.environ.get("OMP_NUM_THREADS", "1") or 1)))
        if device == "cuda" and not torch.cuda.is_available():
            raise RuntimeError(f"worker on {os.uname().nodename}: --device cuda, but no CUDA device is visible to it")
        _, self.policy = load_run(argparse.Namespace(**{**load_args, "device": device}))
        self._warm: set[str] = set()

    def pid(self) -> int:
        return os.getpid()

    def run(self, job: Job) -> Iterator[EpisodeDone | JobDone]:
        from capsviz.runtime import run_episodes
        from capsviz.runtime.loop import ControlLoop

        if job.warmup and job.label not in self._warm:
            run_episodes(job.task, self.policy, job.config, list(job.warmup), method=job.label, scene=job.scene)
            self._warm.add(job.label)
        first: dict[int, bool] = {}

        def first_chunk(event: Event) -> None:
            if isinstance(event, ChunkDecided) and event.chunk == 0:
                first[event.episode] = bool(event.gate_fired)

        sinks: list[Callable[[Event], None]] = [first_chunk]
        files = None
        if job.out is not None:
            from capsviz.sinks import GhostPaths

            files = EpisodeFiles(job)
            sinks.insert(0, GhostPaths(files) if job.lookahead else files)
        began = last = time.perf_counter()
        loop = ControlLoop(job.task, self.policy, job.config, job.seeds, first_index=job.first_index, sinks=sinks,
                           method=job.label, policy_name=job.policy_name, cameras=job.cameras, scene=job.scene)  # fmt: skip
        try:
            while not loop.done:
                for end in loop.step():
                    now = time.perf_counter()
                    yield EpisodeDone(end.episode, end, first.get(end.episode), files.rows.get(end.episode) if files else None, now - last)
                    last = now
            seconds = time.perf_counter() - began
        finally:
            if files is not None:
                files.close("worker stopped")
            loop.close()
        yield JobDone(seconds)


class WorkerFailed(RuntimeError):
    """A worker raised (not died): the message is one line naming it."""


@dataclass
class Pool:
    """The run's workers, one job each at a time; a worker that dies is replaced and its job's unfinished
    episodes go back to the queue."""

    backend: Backend
    load_args: dict[str, Any]
    actors: list[Any] = field(default_factory=list)
    restarts: int = 0

    def start(self) -> None:
        self.actors = [self._new() for _ in range(self.backend.workers)]

    def _new(self) -> Any:
        import ray

        actor = ray.remote(EpisodeWorker).options(num_cpus=1, num_gpus=self.backend.gpus_per_worker, max_restarts=0,
                                                  max_concurrency=1)  # fmt: skip
        return actor.remote(self.load_args, self.backend.device)

    def run(self, jobs: list[Job], on_episode: Callable[[Job, EpisodeDone], None], *,
            is_done: Callable[[Job, int], bool] | None = None, on_restart: Callable[[], None] | None = None) -> dict[str, float]:  # fmt: skip
        """Run ``jobs`` to the end; returns each label's timed seconds. ``is_done(job, index)``: whether an
        episode of a dead worker's job is complete after all (checked before it is run again)."""
        import ray
        from ray.exceptions import RayActorError, RayError, RayTaskError

        pending, idle = deque(jobs), list(range(len(self.actors)))
        running: dict[Any, tuple[int, Job, set[int]]] = {}
        seconds: dict[str, float] = {}
        while pending or running:
            while idle and pending:
                slot, job = idle.pop(0), pending.popleft()
                running[self.actors[slot].run.options(num_returns="streaming").remote(job)] = (slot, job, set())
            ready, _ = ray.wait(list(running), num_returns=1, timeout=1.0)
            for gen in ready:
                slot, job, done = running[gen]
                try:
                    item = ray.get(next(gen))
                except StopIteration:
                    del running[gen]
                    idle.append(slot)
                    continue
                except RayActorError as exc:  # the worker died (or cannot be reached): a new one takes its place
                    self._replace(slot, exc)
                    del running[gen]
                    idle.append(slot)
                    done |= {i for i in range(job.first_index, job.first_index + len(job.seeds)) if is_done and is_done(job, i)}
                    pending.extendleft(reversed(job.without(done)))
                    if on_restart:
                        on_restart()
                    continue
                except RayTaskError as exc:
                    cause = exc.cause if isinstance(exc.cause, BaseException) else exc
                    raise WorkerFailed(f"a worker failed: {type(cause).__name__}: {' '.join(str(cause).split())[:300]}") from None
                except RayError as exc:  # e.g. no node can hold a worker (--gpus-per-worker beyond the cluster's GPUs)
                    raise WorkerFailed(f"Ray: {type(exc).__name__}: {' '.join(str(exc).split())[:300]}") from None
                if isinstance(item, EpisodeDone):
                    done.add(item.index)
                    on_episode(job, item)
                else:
                    seconds[job.label] = seconds.get(job.label, 0.0) + item.seconds
        return seconds

    def _replace(self, slot: int, exc: BaseException) -> None:
        import ray

        self.restarts += 1
        try:  # one that is only unreachable must not go on holding its CPU (or GPU) beside its replacement
            ray.kill(self.actors[slot], no_restart=True)
        except Exception:  # already gone
            pass
        if self.restarts > RESTARTS_PER_WORKER * len(self.actors):
            raise WorkerFailed(f"workers died {self.restarts} times (last: {' '.join(str(exc).split())[:200]}); stopping the run")
        self.actors[slot] = self._new()

    def stop(self) -> None:
        import ray

        for actor in self.actors:
            try:
                ray.kill(actor, no_restart=True)
            except Exception:  # already gone
                pass


PROBE_ENV = {"RAY_gcs_server_port_wait_time_s": "1", "RAY_gcs_rpc_server_connect_timeout_s": "2", "RAY_py_gcs_connect_timeout_s": "4"}
"""The probe's connection budget: one attempt, short timeouts (Ray's own defaults retry for minutes)."""
PROBE_SECONDS = 60.0
"""The probe's wall-clock limit, whatever Ray does."""
_PROBE = """
import logging, sys
import ray
try:
    ray.init(address=sys.argv[1], include_dashboard=False, log_to_driver=False, logging_level=logging.ERROR)
except Exception as exc:
    print(" ".join(f"{type(exc).__name__}: {exc}".split())[:300])
    sys.exit(1)
ray.shutdown()
"""


def probe(address: str) -> str | None:
    """Whether a driver can join the Ray cluster at ``address``: None if it can, else Ray's reason in one line.

    Joined in a child process with a short connection budget (``PROBE_ENV``) and its stderr discarded: Ray
    logs every failed attempt from C++ straight to the process's stderr (``logging_level`` and
    ``RAY_BACKEND_LOG_LEVEL`` do not reach those lines), and the timeouts it is given there would stay
    with this process's connection for the whole run."""
    import subprocess

    try:
        done = subprocess.run([sys.executable, "-c", _PROBE, address], capture_output=True, text=True, timeout=PROBE_SECONDS,
                              env=os.environ | PROBE_ENV)  # fmt: skip
    except subprocess.TimeoutExpired:
        return f"no answer within {PROBE_SECONDS:.0f} s"
    if done.returncode == 0:
        return None
    lines = done.stdout.strip().splitlines()
    return lines[-1] if lines else f"the probe ended with exit {done.returncode}"


def connect(backend: Backend) -> None:
    """Join the Ray cluster at ``backend.address``, or start a local instance (no dashboard)."""
    import logging

    import ray

    if ray.is_initialized():
        return
    kwargs: dict[str, Any] = dict(include_dashboard=False, log_to_driver=False, logging_level=logging.ERROR,
                                  configure_logging=True)  # fmt: skip
    if backend.address is None:
        kwargs.update(num_cpus=backend.local_cpus or backend.workers)
    ours = signal.getsignal(signal.SIGTERM)
    ray.init(address=backend.address, **kwargs)
    if threading.current_thread() is threading.main_thread():  # ray.init makes SIGTERM a bare sys.exit: keep ours
        signal.signal(signal.SIGTERM, ours)


class _Bar:
    """The run's one progress bar: episodes done / total, successes, failures, worker restarts."""

    def __init__(self, total: int, done: int, successes: int, desc: str, enabled: bool) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=total, initial=done, desc=desc, unit="ep", file=sys.stderr, disable=not enabled)
        self.successes, self.failures, self.restarts = successes, done - successes, 0
        self._show()

    def episode(self, success: bool) -> None:
        self.successes += success
        self.failures += not success
        self.bar.update(1)
        self._show()

    def restart(self) -> None:
        self.restarts += 1
        self._show()

    def _show(self) -> None:
        extra = {"restarts": self.restarts} if self.restarts else {}
        self.bar.set_postfix(success=self.successes, failed=self.failures, **extra)

    def close(self) -> None:
        self.bar.close()


def _on_signals() -> tuple[list[int], dict[int, Any]]:
    stopped: list[int] = []

    def on_signal(signum: int, frame: object) -> None:
        stopped.append(signum)
        raise KeyboardInterrupt

    return stopped, {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}


def record_manifest(task: str, method: str, config: Any, *, policy_name: str, scene: str, seeds: list[int],
                    lookahead: bool, cameras: bool) -> dict[str, Any]:  # fmt: skip
    """The manifest of a distributed recording (what its episodes' keys and a resume are checked against)."""
    manifest = {"task": task, "method": method, "config": json.loads(json.dumps(asdict(config), default=str)),
                "policy": policy_name, "scene": scene, "first_seed": seeds[0], "episodes": len(seeds),
                "lookahead": lookahead, "cameras": cameras}  # fmt: skip
    return {**manifest, "run_id": run_id_of(manifest)}


def record_distributed(
    manifest: dict[str, Any],
    config: Any,  # CapsConfig
    out: Path,
    backend: Backend,
    *,
    load_args: dict[str, Any],
    scene: str | None,
    resuming: bool,
    progress: bool = True,
) -> tuple[dict[str, Any], int | None, int]:
    """Record the run ``manifest`` describes into ``out`` (opened by ``open_run_dir``) on Ray workers.

    Returns (the results table, the signal that stopped the run or None, how many episodes were already
    complete and skipped)."""
    import capsviz
    from capsviz.sinks import SCHEMA_VERSION
    from capsviz.sinks.provenance import git_commit

    keys = episode_keys(manifest)
    rows = complete_rows(out, keys) if resuming else {}
    info = {**manifest, "schema_version": SCHEMA_VERSION, "package_version": capsviz.__version__,
            "git_commit": git_commit(), "recorder": "ray", "backend": {"address": backend.address, "workers": backend.workers,
            "gpus_per_worker": backend.gpus_per_worker, "device": backend.device}, "seeds": [k.seed for k in keys],
            "interrupted": None}  # fmt: skip
    todo = Job(manifest["method"], config, tuple(k.seed for k in keys), 0, manifest["task"], manifest["policy"], scene,
               out=str(out), run_id=manifest["run_id"], lookahead=manifest["lookahead"], cameras=manifest["cameras"])  # fmt: skip
    spans = todo.without(set(rows))
    size = max(1, min(JOB_EPISODES, math.ceil((len(keys) - len(rows)) / backend.workers)))
    jobs = [replace(s, seeds=s.seeds[i : i + size], first_index=s.first_index + i) for s in spans for i in range(0, len(s.seeds), size)]
    skipped = len(rows)
    bar = _Bar(len(keys), skipped, sum(bool(r["success"]) for r in rows.values()), f"record {manifest['task']} {manifest['method']} (ray)", progress)
    stopped, previous = _on_signals()
    pool = Pool(backend, load_args)
    failure: BaseException | None = None
    try:
        if jobs:
            connect(backend)
            pool.start()

            def on_episode(job: Job, done: EpisodeDone) -> None:
                bar.episode(bool(done.ended.success))

            def is_done(job: Job, index: int) -> bool:
                return complete_row(out, EpisodeKey(manifest["run_id"], job.task, job.label, job.seeds[index - job.first_index], index)) is not None

            pool.run(jobs, on_episode, is_done=is_done, on_restart=bar.restart)
    except KeyboardInterrupt:
        pass
    except BaseException as exc:
        failure = exc
    finally:
        for sig in previous:  # a signal while the workers stop is the run's exit too, not a second interrupt
            signal.signal(sig, lambda signum, frame: stopped.append(signum))
        pool.stop()
        bar.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    signum = stopped[0] if stopped else None
    rows = complete_rows(out, keys)
    if signum is not None:
        info["interrupted"] = signal.Signals(signum).name
    elif failure is not None or len(rows) < len(keys):
        info["interrupted"] = f"failed: {type(failure).__name__}" if failure else "incomplete"
    info["worker_restarts"] = pool.restarts
    table = assemble_results(out, info, rows)
    if failure is not None:
        raise failure
    return table.table(), signum, skipped


class NothingToResume(ValueError):
    """``eval --resume`` where ``--output-dir`` holds no rows of this run."""


class EvalInterrupted(Exception):
    """SIGINT or SIGTERM stopped a distributed evaluation; the rows of its finished episodes are kept."""

    def __init__(self, signum: int, kept: int, total: int, output_dir: Path | None) -> None:
        self.signum, self.kept, self.total, self.output_dir = signum, kept, total, output_dir
        where = f"their rows are in {output_dir}, and the same command continues from them" if output_dir else "no --output-dir kept them"
        super().__init__(f"interrupted by {signal.Signals(signum).name} after {kept} of {total} episode(s); {where}")


def evaluate_configs_distributed(backend: Backend, load_args: dict[str, Any], *, output_dir: Path | None = None, resume: bool = False,
                                 identity: dict[str, Any] | None = None) -> Callable[..., Any]:  # fmt: skip
    """An ``evaluate_configs`` (same arguments and result) that runs the episodes on Ray workers: the same
    seeds in the same blocks, each worker warming each method up once; a dead worker's unfinished episodes
    are run again. ``policy`` (the driver's copy) is not used: each worker loads its own.

    With ``output_dir``, every episode's row is written there as it arrives (``capsviz.apps.eval_store``,
    the run keyed by ``identity`` (policy, env, scene), the task, configurations and seeds), and the episodes
    whose rows are complete are not run again: the same command resumes a killed run (``resume``: and
    raises ``NothingToResume`` where there is no run to resume). The timed seconds are the episodes' shares
    of their jobs' seconds, so a resumed run's times count every episode once."""

    def run_configs(task: str, policy: Any, configs: dict[str, Any], episodes: int, *, seed: int = 0, batch_size: int = 64,
                    progress: bool = True, scene: str | Path | None = None, desc: str | None = None) -> Any:  # fmt: skip
        from capsviz.apps.evaluate import CALIBRATION_SEED_OFFSET, MIN_BLOCK, MIN_ROUNDS, WARMUP_EPISODES, method_results

        names = list(configs)
        seeds = list(range(seed, seed + episodes))
        warmup = tuple(CALIBRATION_SEED_OFFSET - 1 - s for s in range(WARMUP_EPISODES))
        block_size = min(batch_size, JOB_EPISODES, max(MIN_BLOCK, math.ceil(episodes / MIN_ROUNDS)))
        jobs = []
        for block, start in enumerate(range(0, episodes, block_size)):
            for name in names[block % len(names) :] + names[: block % len(names)]:
                jobs.append(Job(name, configs[name], tuple(seeds[start : start + block_size]), start, task, "",
                                None if scene is None else str(scene), warmup=warmup))  # fmt: skip
        per_method: dict[str, dict[int, EpisodeEnded]] = {name: {} for name in names}
        fired: dict[str, dict[int, bool]] = {name: {} for name in names}
        seconds: dict[str, float] = dict.fromkeys(names, 0.0)
        store = None
        if output_dir is not None:
            from capsviz.apps.eval_store import EvalRow, EvalStore

            manifest = {**(identity or {}), "task": task, "scene": None if scene is None else str(scene), "first_seed": seed,
                        "episodes": episodes, "configs": {n: json.loads(json.dumps(asdict(c), default=str)) for n, c in configs.items()}}  # fmt: skip
            store = EvalStore(output_dir, manifest)
            if resume and not store.exists():
                raise NothingToResume(f"--resume: {output_dir} holds no rows of this evaluation to resume; drop --resume to start it")
            store.open()

        def keep(name: str, end: EpisodeEnded, first_fired: bool | None, share: float) -> None:
            per_method[name][end.seed] = end
            if first_fired is not None:
                fired[name][end.seed] = first_fired
            seconds[name] += share

        try:
            if store is not None:
                for job in list(jobs):
                    for i, s in enumerate(job.seeds):
                        if (row := store.read(job.label, job.first_index + i, s)) is not None:
                            keep(job.label, row.end, row.first_chunk_fired, row.seconds)
                jobs = [j for job in jobs for j in job.without({e.episode for e in per_method[job.label].values()})]
            skipped = sum(len(v) for v in per_method.values())
            if store is not None and skipped:
                print(f"capsviz eval: resuming {store.root}: {skipped} of {episodes * len(names)} episode(s) already complete, skipped",
                      file=sys.stderr)  # fmt: skip
            successes = sum(bool(e.success) for v in per_method.values() for e in v.values())
            bar = _Bar(episodes * len(names), skipped, successes, desc or f"eval {task} (ray)", progress)
            stopped, previous = _on_signals()
            pool = Pool(backend, load_args)

            def on_episode(job: Job, done: EpisodeDone) -> None:
                if store is not None:  # the row first: what the bar counts is on disk
                    store.write(job.label, EvalRow(done.ended, done.first_chunk_fired, done.seconds))
                keep(job.label, done.ended, done.first_chunk_fired, done.seconds)
                bar.episode(bool(done.ended.success))

            try:
                if jobs:
                    connect(backend)
                    pool.start()
                    pool.run(jobs, on_episode, on_restart=bar.restart)
            except KeyboardInterrupt:
                if not stopped:
                    raise
                done = sum(len(v) for v in per_method.values())
                raise EvalInterrupted(stopped[0], done, episodes * len(names), output_dir) from None
            finally:
                pool.stop()
                bar.close()
                for sig, handler in previous.items():
                    signal.signal(sig, handler)
        finally:
            if store is not None:
                store.close()
        runs = {name: [per_method[name][s] for s in sorted(per_method[name])] for name in names}
        firsts = {name: list(fired[name].values()) for name in names}
        return method_results(configs, runs, firsts, seconds, episodes), runs

    return run_configs


def load_args_of(args: argparse.Namespace) -> dict[str, Any]:
    """The command's options a worker needs to load the policy as the command did (``load_run``)."""
    return {k: v for k, v in vars(args).items() if k != "run" and not callable(v)}


def record_command(args: argparse.Namespace, backend: Backend, config: Any) -> int:
    """``capsviz record --backend ray``: checks, then ``record_distributed``; returns the exit code."""
    from capsviz.sinks.run_dir import RunDirError
    from capsviz.commands._options import OptionError, check_cameras, check_output_dir, load_run, with_default_gamma
    from capsviz.envs import scene_file

    check_output_dir(args.out, "--out")
    if args.cameras:
        check_cameras()
    try:
        from capsviz.sinks.run_dir import RunLock

        if args.out.is_dir():
            RunLock.check_free(args.out)
        existing = None if args.overwrite or not args.out.is_dir() else read_manifest(args.out)
    except RunDirError as exc:
        raise OptionError(str(exc)) from None
    scene, policy = load_run(args)
    if (
        existing is not None and args.gamma is None and existing.get("config", {}).get("gamma") is not None and existing.get("method") == args.method
    ):  # resuming: the run's calibrated gamma, not a new calibration
        config = replace(config, gamma=float(existing["config"]["gamma"]))
    else:
        config = with_default_gamma("record", args, policy, config, scene)
    seeds = list(range(args.seed, args.seed + args.episodes))
    manifest = record_manifest(args.task, args.method, config, policy_name=str(args.policy or args.task),
                               scene=str(scene_file(args.task, scene)), seeds=seeds,
                               lookahead=not args.no_lookahead, cameras=args.cameras)  # fmt: skip
    keys = episode_keys(manifest)
    finished = (
        existing is not None and existing.get("run_id") == manifest["run_id"] and existing.get("episodes") == len(keys) and len(complete_rows(args.out, keys)) == len(keys)
    )  # a complete run: nothing to run, no cluster needed
    if not finished:
        try:  # before anything is written: a bad --address leaves nothing behind
            connect(backend)
        except Exception as exc:  # no cluster at --address, a bad address
            where = f"--address {backend.address}" if backend.address else "--backend ray"
            raise OptionError(f"{where}: cannot start or join a Ray cluster ({' '.join(str(exc).split())[:200]})") from None
    try:
        lock, resuming = open_run_dir(args.out, manifest, overwrite=args.overwrite, resume=args.resume)
    except RunDirError as exc:
        raise OptionError(str(exc)) from None
    try:
        results, signum, skipped = record_distributed(manifest, config, args.out, backend, load_args=load_args_of(args),
                                                      scene=None if scene is None else str(scene), resuming=resuming,
                                                      progress=not args.quiet)  # fmt: skip
    except WorkerFailed as exc:
        print(f"capsviz record: error: {exc}; complete episodes are listed in {args.out / 'results.json'} and the same "
              "command resumes the run", file=sys.stderr)  # fmt: skip
        return 1
    finally:
        lock.release()
    agg = results["aggregated"]
    resumed = f" ({skipped} already complete, skipped)" if resuming else ""
    done = f"{agg['n_episodes']} of {manifest['episodes']} episode(s){resumed}, success {agg['pc_success'] or 0:.1f}%"
    if signum is not None:
        print(f"capsviz record: interrupted ({results['info']['interrupted']}); {done}; recordings in {args.out}; "
              "the same command resumes the run", file=sys.stderr)  # fmt: skip
        return 128 + signum
    if agg["n_episodes"] < manifest["episodes"]:
        print(f"capsviz record: error: {done}; the same command runs the rest", file=sys.stderr)
        return 1
    print(f"{args.out}: {done}")
    return 0
