"""A recorded run converts to a LeRobot v3 dataset with Rerun's ``rerun-lerobot`` (the command documented in
docs/recording-schema.md) and reads back with ``LeRobotDataset``: same episodes, frames, actions, task."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from test_record import read, record_run, table

pytestmark = pytest.mark.slow  # a dataset conversion: `make test` only

CONVERTER = Path(sys.executable).parent / "rerun-lerobot"


@pytest.mark.skipif(not CONVERTER.exists(), reason="rerun-lerobot is not installed (pip install rerun-lerobot)")
def test_run_directory_converts_to_a_lerobot_dataset(tmp_path: Path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from capsviz.trace import schema as s

    run = tmp_path / "run"
    results = record_run(run, [0, 1], n_mcmc=2)
    out = tmp_path / "dataset"
    command = [str(CONVERTER), "--rrd-dir", str(run), "--output", str(out), "--dataset-name", "capsviz_fork",
               "--fps", "20", "--index", "step", "--action", "/action:Scalars:scalars",
               "--state", "/observation/state:Scalars:scalars", "--task", "/task/instruction:TextDocument:text"]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr[-2000:]
    dataset = LeRobotDataset("capsviz_fork", root=out)
    rows = results["per_episode"]
    assert dataset.num_episodes == len(rows)
    assert dataset.num_frames == sum(r["steps"] for r in rows)
    instructions = {str(table(read(run / r["file"]), None, [s.INSTRUCTION])[f"{s.INSTRUCTION}:TextDocument:text"][0][0]) for r in rows}
    recorded = []
    for r in rows:
        df = table(read(run / r["file"]), s.STEP, [s.ACTION])
        recorded.append(np.stack(df.sort_values(s.STEP)[f"{s.ACTION}:Scalars:scalars"].map(np.asarray)).astype(np.float32))
    frames = dataset.hf_dataset.with_format("numpy")
    for ep in range(dataset.num_episodes):
        actions = np.stack(frames.filter(lambda x: x["episode_index"] == ep)["action"])
        assert any(a.shape == actions.shape and np.allclose(a, actions) for a in recorded)
    assert dataset[0]["task"] in instructions
    assert dataset[0]["observation.state"].shape[0] == 5
    shutil.rmtree(out)
