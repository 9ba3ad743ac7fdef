"""Scale-out: recording throughput of the local backend against Ray with 1 and 2 workers, and resume time.

Run: ``capsviz bench scale [--task fork] [--method greedy] [--episodes 16] [--resume-episodes 1000]``.

1. The same seeds recorded four ways, side by side in one run: the local backend (``record``, recorder in
   the loop's process, one episode at a time as ``capsviz record`` runs them), the Ray backend's jobs run
   by an ``EpisodeWorker`` in this process without Ray (batches of up to 8), and the Ray backend with 1 and
   2 workers (``Pool`` of ``EpisodeWorker`` actors, the jobs ``record --backend ray`` makes). All use one
   torch thread, as a one-CPU Ray worker does. The workers' start (import, policy load) is timed apart and
   left out of episodes/s. From it: the Ray backend's per-episode overhead (1 worker against the same jobs
   without Ray), the driver's CPU per episode, and a projection of
   episodes/s for W workers: min(W x one worker's rate, the driver's limit, the cores), with what limits it.
2. Resume: a synthetic run directory of ``--resume-episodes`` keyed episodes of which 90% are complete (one
   real recording copied under every complete key, with its row) is checked the way a resume checks it
   (``complete_rows``: a row read, a ``stat`` and a 12-byte read per episode), against reading every file
   in full.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from capsviz.apps.distributed import Job
    from capsviz.sinks.run_dir import RunLock


def _local(task: str, method: str, seeds: list[int], out: Path) -> float:
    from capsviz.apps.record import record
    from capsviz.sinks.run_dir import prepare_run_dir
    from capsviz.caps import preset
    from capsviz.policy.checkpoints import load_policy

    policy = load_policy(task, task=task)
    config = preset(method)
    from capsviz.runtime import run_episodes

    run_episodes(task, policy, config, [10_000], method=method)  # warm the policy and the envs, untimed
    prepare_run_dir(out, overwrite=False)
    began = time.perf_counter()
    record(task, policy, config, seeds, out, method=method, lookahead=False, progress=False, recorder="loop")
    return time.perf_counter() - began


def _jobs(task: str, method: str, seeds: list[int], out: Path, workers: int) -> tuple[list[Job], list[Job], dict[str, Any], RunLock]:
    """The jobs ``record --backend ray`` makes for ``seeds`` (and one untimed warm-up job per worker), the
    run's manifest, and the held lock of the prepared run directory ``out``."""
    from capsviz.apps.distributed import JOB_EPISODES, Job, record_manifest
    from capsviz.apps.episode_store import open_run_dir
    from capsviz.caps import preset
    from capsviz.envs import env_class

    config = preset(method)
    manifest = record_manifest(task, method, config, policy_name=task, scene=str(env_class(task).scene_file_for(None)),
                               seeds=seeds, lookahead=False, cameras=False)  # fmt: skip
    lock, _ = open_run_dir(out, manifest, overwrite=False, resume=False)
    size = max(1, min(JOB_EPISODES, -(-len(seeds) // workers)))
    whole = Job(method, config, tuple(seeds), 0, task, task, None, out=str(out), run_id=manifest["run_id"])
    jobs = [replace(whole, seeds=whole.seeds[i : i + size], first_index=i) for i in range(0, len(seeds), size)]
    warm = [replace(whole, seeds=(10_000 + i,), first_index=len(seeds) + i, out=None) for i in range(workers)]
    return jobs, warm, manifest, lock


def _in_process(task: str, method: str, seeds: list[int], out: Path) -> float:
    """The Ray backend's jobs for one worker, run by an ``EpisodeWorker`` in this process (no Ray)."""
    from capsviz.apps.distributed import EpisodeWorker

    jobs, warm, _, lock = _jobs(task, method, seeds, out, 1)
    worker = EpisodeWorker({"task": task, "policy": None, "scene": None}, "cpu")
    for job in warm:
        list(worker.run(job))
    began = time.perf_counter()
    for job in jobs:
        list(worker.run(job))
    seconds = time.perf_counter() - began
    lock.release()
    return seconds


def _ray(task: str, method: str, seeds: list[int], out: Path, workers: int) -> tuple[float, float, float]:
    """(seconds for the episodes, seconds the workers took to start, driver CPU seconds during the episodes)."""
    import ray

    from capsviz.apps.distributed import Backend, Pool, connect

    jobs, warm, _, lock = _jobs(task, method, seeds, out, workers)
    backend = Backend(workers=workers, local_cpus=max(workers, os.cpu_count() or 1))
    connect(backend)
    pool = Pool(backend, {"task": task, "policy": None, "scene": None})
    began = time.perf_counter()
    pool.start()
    ray.get([a.pid.remote() for a in pool.actors])  # every worker has loaded its policy
    started = time.perf_counter() - began
    pool.run(warm, lambda job, done: None)  # first decisions allocate: untimed, on every worker
    cpu, began = time.process_time(), time.perf_counter()
    done: list[int] = []
    pool.run(jobs, lambda job, d: done.append(d.index))
    seconds, cpu = time.perf_counter() - began, time.process_time() - cpu
    pool.stop()
    lock.release()
    if sorted(done) != list(range(len(seeds))):
        raise RuntimeError(f"the Ray run finished {len(done)} of {len(seeds)} episodes")
    return seconds, started, cpu


def _resume(total: int, complete: int, sample: Path, work: Path) -> tuple[float, float, int, int]:
    """(seconds ``complete_rows`` takes, seconds reading every file in full takes, complete episodes found)."""
    from capsviz.apps.distributed import record_manifest
    from capsviz.apps.episode_store import MANIFEST, complete_rows, episode_keys
    from capsviz.caps import preset

    manifest = record_manifest("fork", "greedy", preset("greedy"), policy_name="fork", scene="fork.xml",
                               seeds=list(range(total)), lookahead=False, cameras=False)  # fmt: skip
    (work / MANIFEST).write_text(json.dumps(manifest))
    keys = episode_keys(manifest)
    size = sample.stat().st_size
    for key in keys[:complete]:
        shutil.copyfile(sample, work / key.file)
        (work / key.row_file).write_text(json.dumps({"seed": key.seed, "recording_id": key.recording_id, "file_bytes": size,
                                                     "success": True}))  # fmt: skip
    began = time.perf_counter()
    found = complete_rows(work, keys)
    checked = time.perf_counter() - began
    began = time.perf_counter()
    for key in keys:
        path = work / key.file
        if path.exists():
            path.read_bytes()
    full = time.perf_counter() - began
    read = sum((work / k.row_file).stat().st_size + 12 for k in keys[:complete])
    return checked, full, len(found), read


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="capsviz bench scale", description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="fork")
    parser.add_argument("--method", default="greedy")
    parser.add_argument("--episodes", type=int, default=16, help="episodes per variant")
    parser.add_argument("--resume-episodes", type=int, default=1000, help="episodes of the synthetic resumed run (90%% complete)")
    parser.add_argument("--skip-ray", action="store_true", help="only the resume figure")
    args = parser.parse_args(argv)
    os.environ.setdefault("RAY_AUTH_MODE", "disabled")
    import torch

    torch.set_num_threads(1)  # as each Ray worker runs (Ray sets OMP_NUM_THREADS=1 for a one-CPU actor): like for like
    seeds = list(range(args.episodes))
    cores = os.cpu_count() or 1
    with tempfile.TemporaryDirectory(prefix="capsviz-bench-scale-") as tmp:
        work = Path(tmp)
        print(f"scale: {args.task} {args.method}, {args.episodes} episodes per variant, recorded (.rrd + row); "
              f"{cores} cores, load average {os.getloadavg()[0]:.1f}")  # fmt: skip
        local = _local(args.task, args.method, seeds, work / "local")
        rows: list[tuple[str, float, float | None, float | None]] = [("local backend (record: 1 episode at a time)", local, None, None)]
        if not args.skip_ray:
            rows.append(("Ray's jobs in this process, no Ray", _in_process(args.task, args.method, seeds, work / "inproc"), None, None))
            for workers in (1, 2):
                seconds, started, cpu = _ray(args.task, args.method, seeds, work / f"ray{workers}", workers)
                rows.append((f"ray, {workers} worker(s)", seconds, started, cpu))
        print(f"  {'backend':<40} {'episodes/s':>10} {'s/episode':>10} {'vs local':>9} {'worker start':>13}")
        for name, seconds, took, _ in rows:
            start = "-" if took is None else f"{took:.1f} s"
            print(f"  {name:<40} {args.episodes / seconds:10.2f} {seconds / args.episodes:10.3f} {local / seconds:8.2f}x {start:>13}")
        if not args.skip_ray:
            base, one, cpu1 = rows[1][1], rows[2][1], rows[2][3]
            per_episode_overhead = (one - base) / args.episodes
            driver = cpu1 / args.episodes
            rate1 = args.episodes / one
            driver_limit = 1.0 / driver if driver > 0 else float("inf")
            print(f"  Ray overhead per episode (1 worker vs the same jobs in this process): {1e3 * per_episode_overhead:+.1f} ms; driver CPU per "
                  f"episode: {1e3 * driver:.1f} ms (limit {driver_limit:.0f} episodes/s)")  # fmt: skip
            print(f"  file bytes per episode: {sum(p.stat().st_size for p in (work / 'ray1').glob('episode_*.rrd')) / args.episodes / 1e3:.0f} kB")
            for w in (1, 2, 4, 8, 16, 64):
                limits = {"workers": w * rate1, "driver CPU": driver_limit, f"{cores} cores here": cores * rate1}
                what = min(limits, key=limits.__getitem__)
                print(f"  projected, {w:>3} workers: {limits[what]:8.1f} episodes/s (limited by {what}; on a cluster with a "
                      f"core per worker: {min(w * rate1, driver_limit):.1f})")  # fmt: skip
        sample = next((work / "local").glob("episode_*.rrd"))
        resume = work / "resume"
        resume.mkdir()
        n = args.resume_episodes
        checked, full, found, read = _resume(n, n * 9 // 10, sample, resume)
        total = sample.stat().st_size * (n * 9 // 10)
        print(f"  resume of {n} episodes, {n * 9 // 10} complete ({sample.stat().st_size / 1e3:.0f} kB each): checked in "
              f"{1e3 * checked:.0f} ms ({found} found complete; a row, a stat and 12 bytes each: {read / 1e3:.0f} kB read), "
              f"against {1e3 * full:.0f} ms to read every file in full ({total / 1e6:.0f} MB; page cache warm here, "
              f"so this side is a lower bound)")  # fmt: skip
    return 0
