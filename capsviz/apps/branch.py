"""``branch``: run the branches of one chunk of a recording and write them as child recordings of it."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Any

from capsviz.replay.branch import Branch, branch_key, greedy_chunk, proposal_chunk, run_branches
from capsviz.replay.recorded import Recorded


def branch(
    rec: Recorded,
    policy: Any,  # TokenPolicy
    *,
    chunk: int,
    out: Path,
    samples: int = 1,
    method: str | None = None,
    proposal: int | None = None,
    greedy: bool = False,
    policy_name: str = "",
) -> str:
    """Run ``samples`` branches of ``rec`` at ``chunk`` into the new directory ``out``; a one-line summary.

    The alternative: ``method`` decides chunk ``chunk`` and every later one; ``proposal`` / ``greedy``
    execute that recorded proposal / the greedy chunk there, then the recorded method; none of them: the
    recorded method decides the chunk again with fresh seeds.
    """
    import capsviz
    from capsviz.sinks.run_dir import RunRecorder, prepare_run_dir, release_run_dir
    from capsviz.caps import preset
    from capsviz.sinks import SCHEMA_VERSION
    from capsviz.sinks.provenance import git_commit, new_run_id

    recorded_method, config = rec.config_at(chunk)
    c = rec.chunks[chunk]
    first, label, then = None, f"{recorded_method} (fresh seeds)", recorded_method
    if method is not None:
        config = preset(method, alpha=config.alpha, n_mcmc=config.n_mcmc, gamma=config.gamma)
        label = then = method
    elif proposal is not None:
        first, label = proposal_chunk(c, proposal), f"proposal {proposal}"
    elif greedy:
        first, label = greedy_chunk(c), "greedy"
    branches = [Branch(chunk, first, branch_key(rec.seed, chunk, i, label), label) for i in range(samples)]
    run_id = new_run_id()
    parent = {"parent_recording_id": rec.trace.recording_id, "parent_file": str(rec.path.resolve()), "branch_chunk": chunk,
              "branch_step": c.step, "branch": label}  # fmt: skip
    info = {"task": rec.task, "scene": str(rec.scene), "method": then, "config": asdict(config), "policy": policy_name,
            "seeds": [rec.seed] * samples, "run_id": run_id, "schema_version": SCHEMA_VERSION,
            "package_version": capsviz.__version__, "git_commit": git_commit(), **parent,
            "parent_success": None if rec.trace.ended is None else rec.trace.ended.success}  # fmt: skip
    sink = RunRecorder(prepare_run_dir(out, False), run_id, results=info, properties=parent)()
    try:
        try:
            ended = run_branches(rec, policy, config, branches, method=then, sinks=[sink], policy_name=policy_name)
        finally:
            sink.close("branch run ended")
        sink.results.write(parquet=True)
    finally:
        release_run_dir(out)
    wins = sum(bool(e.success) for e in ended)  # an env without a success signal (None) has none
    recorded = "unknown" if rec.trace.ended is None else ("success" if rec.trace.ended.success else "failure")
    return f"{out}: {samples} branch(es) of {rec.path.name} at chunk {chunk} (step {c.step}) executing {label}, then {then}: {wins}/{samples} succeeded (the recorded episode: {recorded})"
