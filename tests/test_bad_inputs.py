"""Every bad input gets one clear line: exit code 2 (``CapsInputError`` in the API), exactly one line on stderr,
no traceback, and nothing deleted or half-written.

The cases are a table. Most run in-process (``capsviz.cli.main`` with an argv; argparse's own errors end in
``SystemExit(2)``), which is what the console script runs; a handful run as real subprocesses, for what only a
process shows (the exit status, an environment variable read at import, a port held by another process).
Each case runs in a work directory holding an earlier run (a recording and its results table) and other
files; after the case the directory must be byte-identical: nothing deleted, nothing left half-written.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import socket
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import torch

from capsviz.caps import CapsConfig, CapsInputError, TabularTokenModel, calibrate_gamma, decode_chunk
from capsviz.cli import main
from capsviz.policy.checkpoints import bundled_checkpoint
from capsviz.sim import scene_path

CAPSVIZ = [sys.executable, "-m", "capsviz"]
BIG = str(10**12)
INT64_MAX = str(2**63 - 1)


@pytest.fixture(scope="module")
def assets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Bad inputs made once: checkpoints with NaN weights or without a task, scenes with a bad timestep."""
    from safetensors.torch import load_file, save_file

    root = tmp_path_factory.mktemp("bad-assets")
    nan_ckpt = root / "nan-checkpoint"
    shutil.copytree(bundled_checkpoint("fork"), nan_ckpt)
    weights = load_file(nan_ckpt / "model.safetensors")
    name = next(k for k, v in weights.items() if v.is_floating_point())
    weights[name] = weights[name].clone()
    weights[name].view(-1)[0] = math.nan
    save_file(weights, nan_ckpt / "model.safetensors")
    taskless = root / "taskless-checkpoint"
    shutil.copytree(bundled_checkpoint("fork"), taskless)
    config = json.loads((taskless / "config.json").read_text())
    config["task"] = ""
    (taskless / "config.json").write_text(json.dumps(config))
    recorded = root / "recorded"  # a real earlier run: one greedy episode
    assert main(["record", "--task", "fork", "--episodes", "1", "--out", str(recorded), "--method", "greedy",
                 "--recorder", "loop", "--no-lookahead", "--quiet"]) == 0  # fmt: skip
    custom = root / "my_fork.xml"  # a recording made in a custom scene that was deleted since
    custom.write_text(scene_path("fork").read_text())
    orphan = root / "orphan"
    assert main(["record", "--task", "fork", "--episodes", "1", "--out", str(orphan), "--method", "greedy", "--scene",
                 str(custom), "--recorder", "loop", "--no-lookahead", "--quiet"]) == 0  # fmt: skip
    custom.unlink()
    paths = {"nan_ckpt": nan_ckpt, "taskless_ckpt": taskless, "recorded": recorded, "orphan": orphan}
    bundled = scene_path("fork").read_text()
    assert 'timestep="0.005"' in bundled
    for label, value in (("nan", "nan"), ("zero", "0")):
        scene = root / f"fork_timestep_{label}.xml"
        scene.write_text(bundled.replace('timestep="0.005"', f'timestep="{value}"'))
        paths[f"scene_{label}"] = scene
    return paths


@pytest.fixture
def work(tmp_path: Path, assets: dict[str, Path]) -> Iterator[dict[str, Path]]:
    """A work directory with an earlier run in it (``run/``: a recording and its results), a plain file, an
    empty folder and an immutable one (``chattr +i``, where the file system has it); the paths the cases
    refer to by name."""
    run = tmp_path / "run"
    shutil.copytree(assets["recorded"], run)
    assert (run / "episode_0000.rrd").is_file() and (run / "results.json").is_file()
    (tmp_path / "file.txt").write_text("not a directory\n")
    shutil.copy(run / "episode_0000.rrd", tmp_path / "copy.json")  # a recording under another name
    (tmp_path / "folder").mkdir()
    odd_run = tmp_path / "odd-run"  # an earlier run whose results.json is a directory
    shutil.copytree(assets["recorded"], odd_run, ignore=shutil.ignore_patterns("results.json"))
    (odd_run / "results.json").mkdir()
    (tmp_path / "loop.xml").symlink_to("loop.xml")  # a scene path that is a symlink loop
    immutable = tmp_path / "immutable"
    immutable.mkdir()
    locked = shutil.which("chattr") is not None and subprocess.run(["chattr", "+i", str(immutable)], capture_output=True).returncode == 0
    yield {**assets, "tmp": tmp_path, "run": run, "odd_run": odd_run, "file": tmp_path / "file.txt", "folder": tmp_path / "folder",
           "new": tmp_path / "new", "loop": tmp_path / "loop.xml", "readonly": Path("/proc/capsviz-out"),
           "immutable": immutable if locked else Path("/proc/capsviz-immutable")}  # fmt: skip
    if locked:
        subprocess.run(["chattr", "-i", str(immutable)], check=True)


def snapshot(root: Path) -> dict[str, bytes | None]:
    """Every path under ``root`` with its bytes (None for a folder)."""
    return {str(p.relative_to(root)): (p.read_bytes() if p.is_file() else None) for p in sorted(root.rglob("*"))}


# (id, argv): {name} is replaced by a path of the `work` fixture.
CLI_CASES: list[tuple[str, list[str]]] = [
    # eval: every numeric option, the output files, the names
    ("eval-episodes-0", ["eval", "--task", "fork", "--episodes", "0"]),
    ("eval-episodes-negative", ["eval", "--task", "fork", "--episodes", "-5"]),
    ("eval-episodes-huge", ["eval", "--task", "fork", "--episodes", BIG]),
    ("eval-episodes-not-int", ["eval", "--task", "fork", "--episodes", "abc"]),
    ("eval-seed-negative", ["eval", "--task", "fork", "--seed", "-3"]),
    ("eval-seed-overflows", ["eval", "--task", "fork", "--seed", INT64_MAX, "--episodes", "2"]),
    ("eval-trigger-rate-2", ["eval", "--task", "fork", "--trigger-rate", "2"]),
    ("eval-trigger-rate-nan", ["eval", "--task", "fork", "--trigger-rate", "nan"]),
    ("eval-trigger-rate-0", ["eval", "--task", "fork", "--trigger-rate", "0"]),
    ("eval-alpha-nan", ["eval", "--task", "fork", "--alpha", "nan"]),
    ("eval-alpha-huge", ["eval", "--task", "fork", "--alpha", "1e308"]),
    ("eval-alpha-below-1", ["eval", "--task", "fork", "--alpha", "0.5"]),
    ("eval-proposal-temp-word", ["eval", "--task", "fork", "--proposal-temp", "hot"]),
    ("record-proposal-temp-zero", ["record", "--task", "fork", "--episodes", "1", "--out", "{new}", "--proposal-temp", "0"]),
    ("eval-gamma-nan", ["eval", "--task", "fork", "--gamma", "nan"]),
    ("eval-gamma-inf", ["eval", "--task", "fork", "--gamma", "inf"]),
    ("eval-n-mcmc-negative", ["eval", "--task", "fork", "--n-mcmc", "-1"]),
    ("eval-n-mcmc-huge", ["eval", "--task", "fork", "--n-mcmc", "100000000"]),
    ("eval-json-directory", ["eval", "--task", "fork", "--episodes", "1", "--json", "{folder}"]),
    ("eval-json-unwritable", ["eval", "--task", "fork", "--episodes", "1", "--json", "/proc/capsviz.json"]),
    ("eval-json-in-immutable", ["eval", "--task", "fork", "--episodes", "1", "--json", "{immutable}/eval.json"]),
    ("eval-json-device", ["eval", "--task", "fork", "--episodes", "1", "--json", "/dev/full"]),
    ("eval-json-onto-a-runs-results", ["eval", "--task", "fork", "--episodes", "1", "--json", "{run}/results.json"]),
    ("record-ghost-horizon-huge", ["record", "--task", "fork", "--episodes", "1", "--out", "{new}", "--ghost-horizon", "1000000000"]),
    ("inspect-viser-port-65536", ["inspect", "{run}", "--viser-port", "65536"]),
    ("inspect-json-onto-a-recording", ["inspect", "{run}", "--json", "{run}/episode_0000.rrd"]),
    ("inspect-json-onto-a-renamed-recording", ["inspect", "{run}", "--json", "{tmp}/copy.json"]),
    ("record-out-empty", ["record", "--task", "fork", "--episodes", "1", "--out", "", "--overwrite"]),
    ("explain-out-empty", ["explain", "{run}/episode_0000.rrd", "--out", ""]),
    ("eval-output-dir-is-file", ["eval", "--task", "fork", "--episodes", "1", "--output-dir", "{file}"]),
    ("eval-unknown-task", ["eval", "--task", "nosuch"]),
    ("eval-unknown-method", ["eval", "--task", "fork", "--methods", "beam"]),
    ("eval-unknown-gate", ["eval", "--task", "fork", "--gate", "entropy"]),
    ("eval-nan-checkpoint", ["eval", "--task", "fork", "--episodes", "1", "--policy", "{nan_ckpt}"]),
    ("eval-taskless-checkpoint", ["eval", "--task", "fork", "--episodes", "1", "--policy", "{taskless_ckpt}"]),
    ("eval-missing-checkpoint", ["eval", "--task", "fork", "--episodes", "1", "--policy", "{new}"]),
    ("eval-scene-timestep-nan", ["eval", "--task", "fork", "--episodes", "1", "--scene", "{scene_nan}"]),
    ("eval-scene-timestep-0", ["eval", "--task", "fork", "--episodes", "1", "--scene", "{scene_zero}"]),
    ("eval-scene-missing", ["eval", "--task", "fork", "--episodes", "1", "--scene", "{new}"]),
    # record: the same run options, and its run directory (an earlier run is in {run})
    ("record-episodes-0", ["record", "--task", "fork", "--episodes", "0", "--out", "{new}"]),
    ("record-episodes-huge", ["record", "--task", "fork", "--episodes", BIG, "--out", "{new}"]),
    ("record-seed-negative", ["record", "--task", "fork", "--episodes", "1", "--out", "{new}", "--seed", "-1"]),
    ("record-threads-0", ["record", "--task", "fork", "--episodes", "1", "--out", "{new}", "--threads", "0"]),
    ("record-ghost-horizon-no-lookahead", ["record", "--task", "fork", "--episodes", "1", "--out", "{new}", "--ghost-horizon", "16", "--no-lookahead"]),
    ("record-ghost-horizon-0", ["record", "--task", "fork", "--episodes", "1", "--out", "{new}", "--ghost-horizon", "0"]),
    ("record-ghost-horizon-with-ray", ["record", "--task", "fork", "--episodes", "1", "--out", "{new}", "--ghost-horizon", "16", "--backend", "ray"]),
    ("record-seed-overflows", ["record", "--task", "fork", "--episodes", "2", "--out", "{new}", "--seed", INT64_MAX]),
    ("record-seed-negative-overwrite", ["record", "--task", "fork", "--episodes", "1", "--out", "{run}", "--overwrite", "--seed", "-1"]),
    ("record-resume-and-overwrite", ["record", "--task", "fork", "--episodes", "1", "--out", "{run}", "--resume", "--overwrite"]),
    ("record-resume-nothing-there", ["record", "--task", "fork", "--episodes", "1", "--out", "{folder}", "--resume"]),
    ("record-resume-another-run", ["record", "--task", "fork", "--episodes", "2", "--out", "{run}", "--resume", "--method", "greedy"]),
    ("record-resume-results-json-is-a-directory", ["record", "--task", "fork", "--episodes", "1", "--out", "{odd_run}", "--resume"]),
    ("record-resume-a-file", ["record", "--task", "fork", "--episodes", "1", "--out", "{file}", "--resume"]),
    ("record-alpha-nan-overwrite", ["record", "--task", "fork", "--episodes", "1", "--out", "{run}", "--overwrite", "--alpha", "nan"]),
    ("record-alpha-huge", ["record", "--task", "fork", "--episodes", "1", "--out", "{new}", "--alpha", "1e308"]),
    ("record-gamma-nan", ["record", "--task", "fork", "--episodes", "1", "--out", "{new}", "--gamma", "nan"]),
    ("record-n-mcmc-negative", ["record", "--task", "fork", "--episodes", "1", "--out", "{new}", "--n-mcmc", "-1"]),
    ("record-n-mcmc-huge", ["record", "--task", "fork", "--episodes", "1", "--out", "{new}", "--n-mcmc", "100000000"]),
    ("record-trigger-rate-2", ["record", "--task", "fork", "--episodes", "1", "--out", "{new}", "--trigger-rate", "2"]),
    ("record-unknown-method", ["record", "--task", "fork", "--episodes", "1", "--out", "{new}", "--method", "beam"]),
    ("record-unknown-gate", ["record", "--task", "fork", "--episodes", "1", "--out", "{new}", "--gate", "entropy"]),
    ("record-out-not-empty", ["record", "--task", "fork", "--episodes", "1", "--out", "{run}"]),
    ("record-overwrite-results-json-is-a-directory", ["record", "--task", "fork", "--episodes", "1", "--out", "{odd_run}", "--overwrite", "--gamma", "1.0"]),
    ("record-out-is-file", ["record", "--task", "fork", "--episodes", "1", "--out", "{file}"]),
    ("record-out-read-only", ["record", "--task", "fork", "--episodes", "1", "--out", "{readonly}"]),
    ("record-out-immutable", ["record", "--task", "fork", "--episodes", "1", "--out", "{immutable}"]),
    ("record-out-inside-immutable", ["record", "--task", "fork", "--episodes", "1", "--out", "{immutable}/run"]),
    (
        "record-device-cuda-without-cuda" if not torch.cuda.is_available() else "record-device-bogus",
        ["record", "--task", "fork", "--episodes", "1", "--out", "{new}", "--device", "cuda" if not torch.cuda.is_available() else "tpu"],
    ),
    ("record-nan-checkpoint-overwrite", ["record", "--task", "fork", "--episodes", "1", "--out", "{run}", "--overwrite", "--policy", "{nan_ckpt}"]),
    ("record-taskless-checkpoint", ["record", "--task", "fork", "--episodes", "1", "--out", "{new}", "--policy", "{taskless_ckpt}"]),
    ("record-other-task-checkpoint", ["record", "--task", "fork", "--episodes", "1", "--out", "{new}", "--policy", str(bundled_checkpoint("stack"))]),
    ("record-scene-timestep-nan-overwrite", ["record", "--task", "fork", "--episodes", "1", "--out", "{run}", "--overwrite", "--scene", "{scene_nan}"]),
    ("record-scene-timestep-0", ["record", "--task", "fork", "--episodes", "1", "--out", "{new}", "--scene", "{scene_zero}"]),
    ("record-episodes-missing", ["record", "--task", "fork", "--out", "{new}"]),
    # live: the run options and its servers
    ("live-episodes-0", ["live", "--episodes", "0"]),
    ("live-seed-negative", ["live", "--seed", "-1"]),
    ("live-alpha-nan", ["live", "--alpha", "nan"]),
    ("live-gamma-nan", ["live", "--gamma", "nan"]),
    ("live-n-mcmc-negative", ["live", "--n-mcmc", "-1"]),
    ("live-trigger-rate-nan", ["live", "--trigger-rate", "nan"]),
    ("live-unknown-method", ["live", "--method", "beam"]),
    ("live-web-port-out-of-range", ["live", "--web-port", "70000"]),
    ("live-viser-port-0", ["live", "--viser-port", "0"]),
    ("live-same-ports", ["live", "--web-port", "{free_port}", "--grpc-port", "{free_port}"]),
    ("live-web-port-busy", ["live", "--web-port", "{busy_port}", "--grpc-port", "{free_port}"]),
    ("live-grpc-port-busy", ["live", "--grpc-port", "{busy_port}", "--web-port", "{free_port}"]),
    ("live-host-not-an-address", ["live", "--host", "example.invalid"]),
    ("live-record-dir-read-only", ["live", "--record-dir", "{readonly}", "--headless"]),
    ("live-connect-and-headless", ["live", "--connect", "--headless"]),
    ("live-connect-nobody-listens", ["live", "--connect", "rerun+http://127.0.0.1:{free_port}/proxy"]),
    ("live-connect-not-a-url", ["live", "--connect", "http://127.0.0.1:bad/proxy"]),
    ("live-nan-checkpoint", ["live", "--headless", "--policy", "{nan_ckpt}", "--record-dir", "{new}"]),
    ("live-save-existing-file", ["live", "--headless", "--save", "{run}/episode_0000.rrd"]),
    ("live-save-not-rrd", ["live", "--headless", "--save", "{file}"]),
    ("live-save-a-directory", ["live", "--headless", "--save", "{folder}"]),
    ("live-save-read-only", ["live", "--headless", "--save", "{readonly}/live.rrd"]),
    ("live-save-immutable", ["live", "--headless", "--save", "{immutable}/live.rrd", "--overwrite"]),
    # inspect
    ("inspect-missing-path", ["inspect", "{new}", "--summary"]),
    ("inspect-worst-negative", ["inspect", "{run}", "--summary", "--worst", "-1"]),
    ("inspect-not-a-recording", ["inspect", "{file}", "--summary"]),
    ("inspect-connect-nobody-listens", ["inspect", "{run}", "--connect", "rerun+http://127.0.0.1:{free_port}/proxy"]),
    ("inspect-connect-not-a-url", ["inspect", "{run}", "--connect", "localhost:9876"]),
    ("inspect-review-of-a-deleted-scene", ["inspect", "{orphan}/episode_0000.rrd"]),
    ("inspect-host-not-an-address", ["inspect", "{run}", "--host", "example.invalid"]),
    ("inspect-explanations-missing", ["inspect", "{run}", "--summary", "--explanations", "{new}"]),
    ("inspect-explanations-is-file", ["inspect", "{run}", "--summary", "--explanations", "{file}"]),
    ("inspect-explanations-empty", ["inspect", "{run}", "--summary", "--explanations", "{folder}"]),
    ("inspect-rerun-port-busy", ["inspect", "{run}", "--rerun", "--web-port", "{busy_port}", "--grpc-port", "{free_port}"]),
    # pivotal
    ("pivotal-decisions-0", ["pivotal", "--decisions", "0"]),
    ("pivotal-eps-2", ["pivotal", "--eps", "2"]),
    ("pivotal-eps-nan", ["pivotal", "--eps", "nan"]),
    ("pivotal-futures-1", ["pivotal", "--futures", "1"]),
    ("pivotal-futures-huge", ["pivotal", "--futures", BIG]),
    ("pivotal-n-mcmc-negative", ["pivotal", "--n-mcmc", "-1"]),
    ("pivotal-alpha-nan", ["pivotal", "--alphas", "nan"]),
    ("pivotal-memory", ["pivotal", "--decisions", "1000000", "--n-mcmc", "10000"]),
    ("pivotal-seed-negative", ["pivotal", "--seed", "-1"]),
    # replay, branch (recordings are only read)
    ("replay-missing-recording", ["replay", "{new}", "--verify"]),
    ("replay-not-a-recording", ["replay", "{file}", "--verify"]),
    ("replay-without-verify", ["replay", "{run}/episode_0000.rrd"]),
    ("branch-samples-0", ["branch", "{run}/episode_0000.rrd", "--chunk", "0", "--out", "{new}", "--samples", "0"]),
    ("branch-out-not-empty", ["branch", "{run}/episode_0000.rrd", "--chunk", "0", "--out", "{run}"]),
    ("branch-not-a-recording", ["branch", "{file}", "--chunk", "0", "--out", "{new}"]),
    ("branch-chunk-out-of-range", ["branch", "{run}/episode_0000.rrd", "--chunk", "100000", "--out", "{new}"]),
    ("branch-samples-huge", ["branch", "{run}/episode_0000.rrd", "--chunk", "0", "--out", "{new}", "--samples", BIG]),
    ("explain-samples-0", ["explain", "{run}", "--samples", "0"]),
    ("explain-samples-huge", ["explain", "{run}", "--samples", BIG]),
    ("explain-out-is-file", ["explain", "{run}", "--out", "{file}"]),
    ("explain-out-read-only", ["explain", "{run}", "--out", "{readonly}"]),
    ("branch-out-read-only", ["branch", "{run}/episode_0000.rrd", "--chunk", "0", "--out", "{readonly}"]),
    ("record-scene-symlink-loop", ["record", "--task", "fork", "--episodes", "1", "--out", "{new}", "--scene", "{loop}"]),
    ("live-scene-symlink-loop", ["live", "--headless", "--scene", "{loop}", "--viser-port", "{free_port}"]),
    ("explain-out-immutable", ["explain", "{run}", "--out", "{immutable}/explained"]),
    ("explain-missing-recording", ["explain", "{new}"]),
    ("explain-not-a-recording", ["explain", "{file}"]),
    # train, demos, bench, the top level
    ("train-steps-0", ["train", "--dataset", "{folder}", "--out", "{new}", "--steps", "0"]),
    ("train-lr-nan", ["train", "--dataset", "{folder}", "--out", "{new}", "--lr", "nan"]),
    ("train-threads-0", ["train", "--dataset", "{folder}", "--out", "{new}", "--threads", "0"]),
    ("train-dataset-missing", ["train", "--dataset", "{new}", "--out", "{tmp}/ckpt"]),
    ("train-out-not-empty", ["train", "--dataset", "{folder}", "--out", "{run}"]),
    ("demos-episodes-0", ["demos", "--task", "fork", "--episodes", "0", "--out", "{new}"]),
    ("demos-noise-nan", ["demos", "--task", "fork", "--episodes", "1", "--out", "{new}", "--noise", "nan"]),
    ("demos-unknown-task", ["demos", "--task", "nosuch", "--episodes", "1", "--out", "{new}"]),
    ("demos-out-is-file", ["demos", "--task", "fork", "--episodes", "1", "--out", "{file}"]),
    ("bench-unknown", ["bench", "nosuch"]),
    ("bench-explain-samples-0", ["bench", "explain", "--fork-samples", "0"]),
    ("unknown-command", ["nosuch"]),
    ("unknown-option", ["record", "--task", "fork", "--episodes", "1", "--out", "{new}", "--bogus"]),
    # --env / --policy: a user's factories (tests/byo_factories.py) that fail, return the wrong type, or lack MuJoCo
    ("record-env-factory-raises", ["record", "--env", "byo_factories:raising_env", "--policy", "byo_factories:pendulum_policy", "--episodes", "1", "--out", "{new}"]),
    ("record-env-not-an-env", ["record", "--env", "byo_factories:not_an_env", "--policy", "byo_factories:pendulum_policy", "--episodes", "1", "--out", "{new}"]),
    ("record-env-without-mujoco", ["record", "--env", "byo_factories:cartpole", "--policy", "byo_factories:pendulum_policy", "--episodes", "1", "--out", "{new}"]),
    ("record-env-registered-without-mujoco", ["record", "--env", "CartPole-v1", "--policy", "byo_factories:pendulum_policy", "--episodes", "1", "--out", "{new}"]),
    ("record-env-unknown-id", ["record", "--env", "NoSuchRobot-v9", "--policy", "byo_factories:pendulum_policy", "--episodes", "1", "--out", "{new}"]),
    ("record-env-no-module", ["record", "--env", "no_such_module:make_env", "--policy", "byo_factories:pendulum_policy", "--episodes", "1", "--out", "{new}"]),
    ("record-env-no-attribute", ["record", "--env", "byo_factories:no_such_factory", "--policy", "byo_factories:pendulum_policy", "--episodes", "1", "--out", "{new}"]),
    ("record-env-without-policy", ["record", "--env", "InvertedPendulum-v5", "--episodes", "1", "--out", "{new}"]),
    ("record-env-with-checkpoint", ["record", "--env", "InvertedPendulum-v5", "--policy", "fork", "--episodes", "1", "--out", "{new}"]),
    ("record-env-and-scene", ["record", "--env", "InvertedPendulum-v5", "--policy", "byo_factories:pendulum_policy", "--scene", "{scene_nan}", "--episodes", "1", "--out", "{new}"]),
    ("record-env-and-task", ["record", "--task", "fork", "--env", "InvertedPendulum-v5", "--policy", "byo_factories:pendulum_policy", "--episodes", "1", "--out", "{new}"]),
    ("record-no-task-no-env", ["record", "--episodes", "1", "--out", "{new}"]),
    ("record-policy-factory-raises", ["record", "--env", "InvertedPendulum-v5", "--policy", "byo_factories:raising_policy", "--episodes", "1", "--out", "{new}"]),
    ("record-policy-not-a-token-model", ["record", "--env", "InvertedPendulum-v5", "--policy", "byo_factories:not_a_policy", "--episodes", "1", "--out", "{new}"]),
    ("record-policy-odd-chunk", ["record", "--env", "Reacher-v5", "--policy", "byo_factories:odd_chunk_policy", "--episodes", "1", "--out", "{new}"]),
    ("record-policy-factory-over-run", ["record", "--env", "byo_factories:raising_env", "--policy", "byo_factories:pendulum_policy", "--episodes", "1", "--out", "{run}", "--overwrite"]),
    ("eval-env-not-an-env", ["eval", "--env", "byo_factories:not_an_env", "--policy", "byo_factories:pendulum_policy", "--episodes", "2"]),
    ("eval-policy-not-a-token-model", ["eval", "--env", "InvertedPendulum-v5", "--policy", "byo_factories:not_a_policy", "--episodes", "2"]),
    ("live-env-without-mujoco", ["live", "--env", "byo_factories:cartpole", "--policy", "byo_factories:pendulum_policy", "--headless", "--no-record"]),
    ("live-policy-factory-raises", ["live", "--env", "InvertedPendulum-v5", "--policy", "byo_factories:raising_policy", "--headless", "--no-record"]),
]

SUBPROCESS_CASES: list[tuple[str, list[str], dict[str, str]]] = [
    ("eval-episodes-negative", ["eval", "--task", "fork", "--episodes", "-5"], {}),
    ("record-seed-negative-overwrite", ["record", "--task", "fork", "--episodes", "1", "--out", "{run}", "--overwrite", "--seed", "-1"], {}),
    ("record-cameras-bogus-gl", ["record", "--task", "fork", "--episodes", "1", "--out", "{new}", "--cameras"], {"MUJOCO_GL": "bogus"}),
    ("record-cameras-gl-off", ["record", "--task", "fork", "--episodes", "1", "--out", "{new}", "--cameras"], {"MUJOCO_GL": "off"}),
    ("record-scene-timestep-nan", ["record", "--task", "fork", "--episodes", "1", "--out", "{new}", "--scene", "{scene_nan}"], {}),
    ("live-grpc-port-busy", ["live", "--grpc-port", "{busy_port}", "--web-port", "{free_port}"], {}),
    ("record-stall-seconds-word-overwrite", ["record", "--task", "fork", "--episodes", "1", "--out", "{run}", "--overwrite", "--method", "greedy"], {"CAPSVIZ_RECORDER_STALL_SECONDS": "abc"}),
    ("record-stall-seconds-negative", ["record", "--task", "fork", "--episodes", "1", "--out", "{new}", "--method", "greedy"], {"CAPSVIZ_RECORDER_STALL_SECONDS": "-1"}),
]


@pytest.fixture
def ports() -> Iterator[dict[str, str]]:
    """A port another socket listens on (busy) and one nobody does (free)."""
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    probe = socket.socket()
    probe.bind(("127.0.0.1", 0))
    free = probe.getsockname()[1]
    probe.close()
    yield {"busy_port": str(busy.getsockname()[1]), "free_port": str(free)}
    busy.close()


def fill(argv: list[str], names: dict[str, object]) -> list[str]:
    return [arg.format(**{k: str(v) for k, v in names.items()}) for arg in argv]


def assert_one_clean_line(stderr: str, case: str) -> None:
    lines = stderr.splitlines()
    assert len(lines) == 1, f"{case}: expected one line on stderr, got {len(lines)}:\n{stderr}"
    assert "Traceback" not in stderr and lines[0].startswith("capsviz"), f"{case}: {stderr}"


@pytest.mark.parametrize(("case", "argv"), CLI_CASES, ids=[c for c, _ in CLI_CASES])
def test_a_bad_command_line_gets_one_line_exit_2_and_changes_nothing(
    case: str, argv: list[str], work: dict[str, Path], ports: dict[str, str], capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:  # fmt: skip
    monkeypatch.chdir(work["tmp"])  # live records under ./recordings by default: it must not even create that
    before = snapshot(work["tmp"])
    try:
        code = main(fill(argv, work | ports))
    except SystemExit as exc:  # argparse's own errors
        code = exc.code
    captured = capsys.readouterr()
    assert code == 2, f"{case}: exit code {code}\n{captured.err}"
    assert_one_clean_line(captured.err, case)
    assert snapshot(work["tmp"]) == before, f"{case}: the work directory changed"


@pytest.mark.slow
@pytest.mark.parametrize(("case", "argv", "env"), SUBPROCESS_CASES, ids=[c for c, _, _ in SUBPROCESS_CASES])
def test_a_bad_command_line_fails_the_same_in_a_real_process(case: str, argv: list[str], env: dict[str, str], work: dict[str, Path], ports: dict[str, str]) -> None:
    before = snapshot(work["tmp"])
    proc = subprocess.run([*CAPSVIZ, *fill(argv, work | ports)], cwd=work["tmp"], env=os.environ | env,
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert proc.returncode == 2, f"{case}: exit code {proc.returncode}\n{proc.stderr}"
    assert_one_clean_line(proc.stderr, case)
    assert snapshot(work["tmp"]) == before, f"{case}: the work directory changed"


class _Misbehaving:
    """A TokenModel that breaks its contract in one way (``kind``)."""

    def __init__(self, kind: str) -> None:
        self.kind, self.vocab_size, self.chunk_len = kind, 4, 3

    def next_logits(self, context: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        rows = context.shape[0]
        if self.kind == "extra-row":
            return torch.zeros(rows + 1, self.vocab_size)
        if self.kind == "meta":
            return torch.zeros(rows, self.vocab_size, device="meta")
        return torch.full((rows, self.vocab_size), math.nan)  # "nan"


def _tabular() -> TabularTokenModel:
    return TabularTokenModel.pivotal_window(0.4, 0.6, 4)


API_CASES: list[tuple[str, Callable[[], object], str]] = [
    ("logits-with-B+1-rows", lambda: decode_chunk(_Misbehaving("extra-row"), torch.zeros(3), CapsConfig()), r"shape \(4, 4\).*\[3, 4\]"),
    ("logits-with-B+1-rows-always-on", lambda: decode_chunk(_Misbehaving("extra-row"), torch.zeros(3), CapsConfig(gate="always")), r"\[3, 4\]"),
    ("logits-on-meta", lambda: decode_chunk(_Misbehaving("meta"), torch.zeros(2), CapsConfig()), "meta device"),
    ("nan-logits", lambda: decode_chunk(_Misbehaving("nan"), torch.zeros(2), CapsConfig()), "NaN or inf logits"),
    ("nan-logits-always-on", lambda: decode_chunk(_Misbehaving("nan"), torch.zeros(2), CapsConfig(gate="always")), "NaN or inf logits"),
    ("empty-batch-caps-always", lambda: decode_chunk(_tabular(), torch.zeros(0), CapsConfig(gate="always")), "empty batch"),
    ("empty-batch-greedy", lambda: decode_chunk(_tabular(), torch.zeros(0), CapsConfig(method="greedy")), "empty batch"),
    ("0-d-context", lambda: decode_chunk(_tabular(), torch.tensor(0.0), CapsConfig()), "leading batch dimension"),
    ("trace-beyond-memory", lambda: decode_chunk(_tabular(), torch.zeros(4000), CapsConfig(gate="always", n_mcmc=10**8)), "GB"),
    ("config-bools-and-strings", lambda: CapsConfig(alpha=True, gamma=True, use_prefix_cache="no"), "alpha"),  # type: ignore[arg-type]
    ("config-use-prefix-cache-string", lambda: CapsConfig(use_prefix_cache="no"), "use_prefix_cache"),  # type: ignore[arg-type]
    ("config-gamma-bool", lambda: CapsConfig(gamma=True), "gamma"),
    ("config-gamma-nan", lambda: CapsConfig(gamma=math.nan), "gamma"),
    ("config-alpha-huge", lambda: CapsConfig(alpha=1e308), "alpha"),
    ("config-n-mcmc-bool", lambda: CapsConfig(n_mcmc=True), "n_mcmc"),
    ("config-n-mcmc-string", lambda: CapsConfig(n_mcmc="5"), "n_mcmc"),  # type: ignore[arg-type]
    ("config-cut-probs-string", lambda: CapsConfig(cut_probs="ab"), "cut_probs"),  # type: ignore[arg-type]
    ("config-cut-probs-number", lambda: CapsConfig(cut_probs=1.0), "cut_probs"),  # type: ignore[arg-type]
    ("config-gate-rate-bool", lambda: CapsConfig(gate_rate=True), "gate_rate"),
    ("calibrate-gamma-string", lambda: calibrate_gamma("abc", 0.25), "gate_values"),  # type: ignore[arg-type]
    ("calibrate-gamma-strings", lambda: calibrate_gamma(["a", "b"], 0.25), "gate_values"),  # type: ignore[list-item]
    ("calibrate-gamma-rate-bool", lambda: calibrate_gamma([0.1, 0.2], True), "target_rate"),
    ("calibrate-gamma-nan", lambda: calibrate_gamma([0.1, math.nan], 0.25), "finite"),
]


@pytest.mark.parametrize(("case", "call", "message"), API_CASES, ids=[c for c, _, _ in API_CASES])
def test_a_bad_api_input_raises_caps_input_error_with_one_line(case: str, call: Callable[[], object], message: str) -> None:
    with pytest.raises(CapsInputError, match=message) as info:
        call()
    assert "\n" not in str(info.value), f"{case}: {info.value}"


def test_the_table_covers_every_command_and_the_api() -> None:
    """Every command of this table's time has cases (the counts are in docs/reliability.md)."""
    commands = {argv[0] for _, argv in CLI_CASES}
    assert {"eval", "record", "live", "inspect", "pivotal", "train", "demos", "bench", "replay", "branch", "explain"} <= commands
    assert len(CLI_CASES) + len(SUBPROCESS_CASES) + len(API_CASES) >= 100
