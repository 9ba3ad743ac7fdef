"""The README's workflow as a user runs it, and the determinism contract across processes.

Every command here is the installed console script in a fresh process with the default environment (no
``OMP_NUM_THREADS``, nothing the CLI does not set itself). A recording stores the settings its decisions
were made with (torch threads, device, dtype, decision batch, versions: ``capsviz.runtime.determinism``);
``replay`` decides again with them by default, so a recording made with any ``--threads`` is reproduced bit
for bit by a plain ``replay --verify``, and an override is said in one line. (Every bundled task's recording
replays bit for bit in-process too: ``tests/test_replay.py``.)
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.timeout(1200)  # each command may take minutes on a loaded machine (the 300 s default ran out at load 8)

CAPSVIZ = Path(sys.executable).parent / "capsviz"
USER_ENV = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "PYTHONPATH")}
"""The environment a user's shell has: none of the thread settings a harness might add."""


def capsviz(*args: object, cwd: Path) -> subprocess.CompletedProcess[str]:
    """``capsviz ARGS`` as a user types it, in ``cwd``; fails the test on a timeout, never on a slow machine."""
    return subprocess.run([str(CAPSVIZ), *map(str, args)], cwd=cwd, env=USER_ENV, capture_output=True, text=True, timeout=1200)


def ok(done: subprocess.CompletedProcess[str]) -> subprocess.CompletedProcess[str]:
    assert done.returncode == 0, f"{done.args}: exit {done.returncode}\n{done.stdout[-2000:]}\n{done.stderr[-3000:]}"
    return done


@pytest.fixture(scope="module", autouse=True)
def console_script() -> None:
    if not CAPSVIZ.exists():
        pytest.skip(f"no capsviz console script beside {sys.executable} (install the package: make test does)")


def test_the_readme_workflow_runs_end_to_end_in_fresh_processes(tmp_path: Path) -> None:
    ok(capsviz("record", "--task", "fork", "--episodes", "1", "--method", "greedy", "--out", "run", "--quiet", cwd=tmp_path))
    results = json.loads((tmp_path / "run" / "results.json").read_text())
    assert [e["success"] for e in results["per_episode"]] == [False], "seed 0 of fork fails greedily (a drift to explain)"

    summary = ok(capsviz("inspect", "run", "--summary", cwd=tmp_path)).stdout
    assert summary.startswith("1 episode(s) of fork (greedy): success 0/1") and "run/episode_0000.rrd" in summary, summary

    replay = ok(capsviz("replay", "run/episode_0000.rrd", "--verify", cwd=tmp_path))
    assert "reproduced bit for bit" in replay.stdout and "decisions decided again" in replay.stdout, replay.stdout
    assert replay.stderr.strip() == "", f"replay with the recording's own settings says nothing on stderr: {replay.stderr}"

    ok(capsviz("branch", "run/episode_0000.rrd", "--chunk", "1", "--greedy", "--samples", "2", "--out", "branches", cwd=tmp_path))
    assert len(list((tmp_path / "branches").glob("*.rrd"))) == 2

    ok(capsviz("explain", "run", "--samples", "2", "--out", "explain", cwd=tmp_path))
    assert [d.name for d in (tmp_path / "explain").glob("explain_*.json")] == ["explain_0000.json"]

    reviewed = ok(capsviz("inspect", "run", "--explanations", "explain", "--summary", cwd=tmp_path)).stdout
    # exit 0: the explanation matched its recording (one that matches none is refused with exit 2)
    assert reviewed.startswith("1 episode(s) of fork (greedy)") and " pivotal)" in reviewed, reviewed


@pytest.mark.slow
@pytest.mark.slow
def test_a_recording_is_decided_again_with_its_own_thread_count_and_an_override_is_said_in_one_line(tmp_path: Path) -> None:
    ok(capsviz("record", "--task", "fork", "--episodes", "1", "--method", "caps_always", "--n-mcmc", "4", "--threads", "2",
               "--out", "run", "--quiet", "--no-lookahead", cwd=tmp_path))  # fmt: skip
    # a default replay decides with the recorded 2 threads: bit for bit, nothing said
    replay = ok(capsviz("replay", "run/episode_0000.rrd", "--verify", cwd=tmp_path))
    assert "reproduced bit for bit" in replay.stdout and "within" not in replay.stdout, replay.stdout
    assert replay.stderr.strip() == "", replay.stderr
    # at 1 thread the floats round differently: one line says so, the tokens are still compared exactly
    replay = ok(capsviz("replay", "run/episode_0000.rrd", "--verify", "--threads", "1", cwd=tmp_path))
    assert replay.stderr.strip().splitlines() == [replay.stderr.strip()], replay.stderr
    assert "deciding at 1 torch thread(s), the recording at 2" in replay.stderr
    assert "reproduced" in replay.stdout and "floats within" in replay.stdout, replay.stdout
