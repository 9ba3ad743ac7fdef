"""Cost of reading a capsviz ``.rrd`` back for the inspector: index a long recording, then scrub it.

Run: ``capsviz bench inspect [--steps 10000] [--task sequential] [--n-mcmc 5] [--scrubs 200]``. Writes one
synthetic episode of ``--steps`` control steps with the real ``RerunSink`` (every chunk gated, ``N``
proposals each, ghost paths on), then prints, side by side from one run: the file size, the time of
``read_episode`` (the whole file into an ``EpisodeTrace``: every step, chunk and proposal), and the
median / p95 time of a *scrub*: what a viewer needs at one step (its ``StepTaken``, the chunk executing
it and that chunk's proposals and ghosts) from the indexed trace, over ``--scrubs`` random steps, and the
same answer from three filtered store queries instead, for comparison. Targets: index <= 2 s,
scrub <= 50 ms.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
import uuid
from collections.abc import Iterator
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

INDEX_TARGET_S = 2.0
"""Index time target for a 10,000-step recording with all its proposals, seconds."""
SCRUB_TARGET_MS = 50.0
"""Median scrub time target, milliseconds."""


def synthetic_events(task: str, steps: int, n_mcmc: int = 5, actions_per_chunk: int = 4, seed: int = 0) -> Iterator[Any]:
    """The trace events of one synthetic episode of ``task``: ``steps`` control steps, a chunk every
    ``actions_per_chunk`` steps, each gated with ``n_mcmc`` proposals and ghost paths.

    Shapes and metadata are the task's (its scene, bodies, action and state widths); the values are
    random but well formed (actions in [-1, 1], unit quaternions, progress in [0, 1]).
    """
    from capsviz.caps import preset
    from capsviz.envs import make_env
    from capsviz.runtime.events import (
        ChunkDecided,
        EpisodeEnded,
        EpisodeStarted,
        StepTaken,
    )

    env = make_env(task)
    names = tuple(env.model.body(b).name for b in range(env.model.nbody))
    nbody, d, s = env.model.nbody, env.action_dim, env.state_dim
    a, n = actions_per_chunk, n_mcmc
    config = asdict(preset("caps_always", n_mcmc=n))
    rng = np.random.default_rng(seed)
    yield EpisodeStarted(episode=0, seed=seed, task=task, instruction=env.instruction, method="caps_always", config=config, policy="synthetic", scene=str(env.scene_file),
                         control_dt=env.control_dt, body_names=names)  # fmt: skip
    subgoals = getattr(env, "subgoals", ("reach",))
    chunks = (steps + a - 1) // a
    for c in range(chunks):
        greedy = rng.integers(0, 33, a * d)
        tokens = greedy.copy()
        tokens[-1] = (tokens[-1] + c % 2) % 33
        proposals = rng.integers(0, 33, (n, a * d))
        path = lambda k: rng.normal(0.0, 0.1, (k, a, 3)).astype(np.float32)
        yield ChunkDecided(
            episode=0, step=c * a, chunk=c, tokens=tokens, greedy_tokens=greedy, actions=(tokens.reshape(a, d) / 16.0 - 1).astype(np.float32),
            greedy_actions=(greedy.reshape(a, d) / 16.0 - 1).astype(np.float32), entropy=rng.uniform(0, 3, a * d), gate_value=float(rng.uniform(0, 3)),
            gate_fired=True, gamma=1.0, proposals=proposals, proposal_actions=(proposals.reshape(n, a, d) / 16.0 - 1).astype(np.float32), cut=rng.integers(0, a * d, n),
            logp_new=rng.normal(-6, 1, n), logp_old=rng.normal(-6, 1, n), logq_fwd=rng.normal(-6, 1, n), logq_rev=rng.normal(-6, 1, n), accept_prob=rng.uniform(0, 1, n),
            accepted=rng.random(n) < 0.7, system1_ms=5.0, system2_ms=10.0, ghost_paths=path(n), executed_path=path(1)[0], greedy_path=path(1)[0],
        )  # fmt: skip
        for i in range(c * a, min(c * a + a, steps)):
            quat = rng.normal(size=(nbody, 4))
            k = min(i * len(subgoals) // steps, len(subgoals) - 1)
            yield StepTaken(
                episode=0, step=i, sim_time=(i + 1) * env.control_dt, action=rng.uniform(-1, 1, d).astype(np.float32),
                state=rng.normal(size=s).astype(np.float32), ee_pos=rng.normal(size=3), body_pos=rng.normal(size=(nbody, 3)),
                body_quat=quat / np.linalg.norm(quat, axis=1, keepdims=True), subgoal=subgoals[k], subgoal_index=k, subgoal_distance=float(rng.uniform(0, 0.3)), progress=i / steps,
            )  # fmt: skip
    yield EpisodeEnded(
        episode=0, seed=seed, success=False, steps=steps, chunks=chunks, gated_chunks=chunks, proposals=chunks * n, accepted=0, changed_chunks=chunks // 2, decision_ms=0.0, wall_seconds=0.0
    )
    env.close()


def write_synthetic_recording(path: Path, task: str = "sequential", steps: int = 10_000, n_mcmc: int = 5) -> Path:
    """Write one synthetic episode (``synthetic_events``) to ``path`` with the real ``RerunSink``."""
    import rerun as rr

    from capsviz.sinks import APPLICATION_ID, DefaultBlueprint, RerunSink, build_blueprint

    blueprint = DefaultBlueprint(build_blueprint(), APPLICATION_ID)

    def open_recording(e: Any) -> rr.RecordingStream:
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=str(uuid.uuid4()))
        blueprint.save(rec, path)
        return rec

    sink = RerunSink(open_recording)
    for event in synthetic_events(task, steps, n_mcmc):
        sink(event)
    sink.close("bench ended")
    return path


def scrub(trace: Any, step: int) -> tuple[Any, Any, int]:
    """What a viewer shows at ``step``: the ``StepTaken``, the chunk executing it, its proposal count."""
    taken = trace.steps[step]
    chunk = trace.chunk_at(step)
    n = 0 if chunk is None else len(chunk.proposals)
    if chunk is not None and chunk.ghost_paths is not None:
        n = min(n, len(chunk.ghost_paths))
    return taken, chunk, n


def scrub_by_query(store: Any, step: int) -> tuple[Any, Any, Any]:
    """The same answer without an index: three filtered store queries (the step row, its chunk row, the
    chunk's proposal rows), for comparison with ``scrub`` on the indexed trace."""
    from datafusion import col, lit

    from capsviz.trace import schema as s

    bodies = [str(p) for p in store.schema().entity_paths() if str(p).startswith(s.BODIES + "/") and str(p).count("/") == 3]
    row = store.reader(index=s.STEP, contents=[s.ACTION, s.STATE, s.EE, s.PROGRESS, *bodies]) \
        .filter(col(s.STEP) == lit(step)).to_arrow_table()  # fmt: skip
    chunk = int(row.column(s.CHUNK)[0].as_py())
    decision = store.reader(index=s.CHUNK, contents=[s.CHUNK_DECISION, s.GHOST_PROPOSALS]) \
        .filter(col(s.CHUNK) == lit(chunk)).to_arrow_table()  # fmt: skip
    proposals = store.reader(index=s.MCMC_ITER, contents=[s.PROPOSAL]).filter(col(s.CHUNK) == lit(chunk)).to_arrow_table()
    return row, decision, proposals


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="capsviz bench inspect", description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10_000, help="control steps of the synthetic episode")
    parser.add_argument("--task", default="sequential", help="task whose scene and shapes to use (default sequential)")
    parser.add_argument("--n-mcmc", type=int, default=5, help="proposals per chunk (every chunk is gated)")
    parser.add_argument("--scrubs", type=int, default=200, help="random steps to scrub")
    parser.add_argument("--repeats", type=int, default=3, help="index the file this many times (median)")
    args = parser.parse_args(argv)
    from capsviz.trace.rrd import open_recording, read_episode

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "episode_0000.rrd"
        start = time.perf_counter()
        write_synthetic_recording(path, args.task, args.steps, args.n_mcmc)
        write_s = time.perf_counter() - start
        size = path.stat().st_size
        index_s: list[float] = []
        trace = None
        for _ in range(args.repeats):
            start = time.perf_counter()
            trace = read_episode(path)
            index_s.append(time.perf_counter() - start)
        store = open_recording(path).store
        rng = np.random.default_rng(1)
        query_ms = []
        for step in rng.integers(0, args.steps, max(args.scrubs // 10, 5)):
            start = time.perf_counter()
            scrub_by_query(store, int(step))
            query_ms.append(1e3 * (time.perf_counter() - start))
    assert trace is not None
    rng = np.random.default_rng(0)
    scrub_ms = []
    for step in rng.integers(0, trace.n_steps, args.scrubs):
        start = time.perf_counter()
        scrub(trace, int(step))
        scrub_ms.append(1e3 * (time.perf_counter() - start))
    proposals = sum(len(c.proposals) for c in trace.chunks)
    index, scrub_med = statistics.median(index_s), statistics.median(scrub_ms)
    p95 = float(np.percentile(scrub_ms, 95))
    print(f"inspect bench: task {args.task}, {trace.n_steps} steps, {len(trace.chunks)} chunks, {proposals} proposals "
          f"(N = {args.n_mcmc}, ghosts on); file {size / 1e6:.1f} MB written in {write_s:.1f} s")  # fmt: skip
    print(f"  {'measure':<44} {'value':>10} {'target':>10}")
    print(f"  {'index (read_episode, median of ' + str(args.repeats) + ')':<44} {index:9.3f}s {INDEX_TARGET_S:9.1f}s "
          f"{'ok' if index <= INDEX_TARGET_S else 'SLOW'}")  # fmt: skip
    print(f"  {'index, first read in the process (cold)':<44} {index_s[0]:9.3f}s")
    print(f"  {'scrub (step + chunk + proposals), median':<44} {scrub_med:8.3f}ms {SCRUB_TARGET_MS:8.0f}ms "
          f"{'ok' if scrub_med <= SCRUB_TARGET_MS else 'SLOW'}")  # fmt: skip
    print(f"  {'scrub p95 over ' + str(args.scrubs) + ' random steps':<44} {p95:8.3f}ms")
    print(f"  {'scrub by store query instead (no index), median':<44} {statistics.median(query_ms):8.1f}ms")
    view_ms = _scrub_in_view(trace, rng.integers(0, trace.n_steps, max(args.scrubs // 4, 10)))
    view_p95 = float(np.percentile(view_ms, 95))
    print(f"  {'scrub drawn in the viser view (TraceView.show), median':<44} {statistics.median(view_ms):8.1f}ms "
          f"{SCRUB_TARGET_MS:8.0f}ms {'ok' if view_p95 <= SCRUB_TARGET_MS else 'SLOW'} (p95 {view_p95:.1f} ms)")  # fmt: skip
    return 0


def _scrub_in_view(trace: Any, steps: np.ndarray) -> list[float]:
    """Milliseconds of server-side work per scrub in the real viser view: ``TraceView.show`` plus flush
    (scene poses, trail, ghosts and proposal panel of the chunk there)."""
    import socket

    import viser

    from capsviz.viewer import TraceView

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    try:
        view = TraceView(server)
        view.set_trace(trace)
        view.show(0)  # the first show also draws the whole-episode plot
        out = []
        for step in steps:
            start = time.perf_counter()
            view.show(int(step))
            server.flush()
            out.append(1e3 * (time.perf_counter() - start))
        return out
    finally:
        server.stop()


if __name__ == "__main__":
    raise SystemExit(main())
