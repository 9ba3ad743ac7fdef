"""Demonstrations: successful expert episodes land in a LeRobot v3 dataset that reads back intact."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np
import pytest

from capsviz.commands import demos as demos_command
from capsviz.data import DatasetExistsError, record_demos
from capsviz.envs import make_env

logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)  # torchcodec falls back to pyav


def _expert_episode(task: str, seed: int, noise: float) -> tuple[str, int, bool, np.ndarray]:
    """(instruction, frames, success, first state) of the expert episode the recorder runs for ``seed``."""
    env = make_env(task)
    obs, _ = env.reset(seed=seed)
    first = obs["state"]
    expert = env.expert(noise=noise)
    expert.reset(seed)
    frames = 0
    while True:
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        frames += 1
        if terminated or truncated:
            return env.instruction, frames, bool(info["success"]), first


def _read(root: Path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("local/x", root=root)


@pytest.mark.slow
def test_recorded_dataset_reads_back_with_frames_shapes_and_instructions(tmp_path: Path) -> None:
    root = record_demos("sequential", 3, tmp_path / "ds", seed=10, noise=0.05, progress=False)
    dataset = _read(root)
    expected = [_expert_episode("sequential", 10 + i, 0.05) for i in range(3)]
    assert all(success for _, _, success, _ in expected), "seeds 10-12 all succeed, so none is skipped"
    assert dataset.num_episodes == 3
    assert len(dataset) == sum(frames for _, frames, _, _ in expected)
    assert dataset.fps == 20
    assert tuple(dataset.features["observation.state"]["shape"]) == (13,)
    assert tuple(dataset.features["action"]["shape"]) == (4,)
    starts = np.cumsum([0] + [frames for _, frames, _, _ in expected[:-1]])
    for (instruction, _, _, first_state), start in zip(expected, starts, strict=True):
        frame = dataset[int(start)]
        assert frame["task"] == instruction
        assert frame["frame_index"].item() == 0
        np.testing.assert_allclose(frame["observation.state"].numpy(), first_state)
        assert frame["action"].shape == (4,)
        assert float(frame["action"].abs().max()) <= 1.0


@pytest.mark.slow
def test_only_successful_episodes_are_kept(tmp_path: Path) -> None:
    # noise 0.4 wrecks most channel runs of the fork expert, so some attempts fail and are skipped
    root = record_demos("fork", 4, tmp_path / "ds", seed=0, noise=0.4, progress=False)
    dataset = _read(root)
    attempts = [_expert_episode("fork", seed, 0.4) for seed in range(30)]
    fourth_success = [i for i, (_, _, success, _) in enumerate(attempts) if success][3]
    used = attempts[: fourth_success + 1]
    assert any(not success for _, _, success, _ in used), "some attempt before the 4th success failed"
    assert dataset.num_episodes == 4
    assert len(dataset) == sum(frames for _, frames, success, _ in used if success)


def test_images_are_stored_behind_the_flag(tmp_path: Path) -> None:
    root = record_demos("stack", 1, tmp_path / "ds", seed=0, images=True, progress=False)
    frame = _read(root)[0]
    assert tuple(frame["observation.images.top"].shape) == (3, 128, 128)


def test_a_non_empty_directory_is_not_overwritten_unless_asked(tmp_path: Path) -> None:
    out = tmp_path / "ds"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(DatasetExistsError):
        record_demos("stack", 1, out, progress=False)
    assert (out / "keep.txt").read_text() == "mine"
    record_demos("stack", 1, out, progress=False, overwrite=True)
    assert not (out / "keep.txt").exists() and _read(out).num_episodes == 1


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="capsviz")
    demos_command.add_parser(parser.add_subparsers(dest="command"))
    return parser.parse_args(argv)


def test_command_rejects_an_unknown_task_listing_the_valid_ones(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = _parse(["demos", "--task", "juggle", "--episodes", "1", "--out", str(tmp_path / "ds")])
    assert args.run(args) == 2
    assert "unknown task 'juggle'; valid tasks: fork, sequential, stack, sort" in capsys.readouterr().err
    assert not (tmp_path / "ds").exists()


def test_command_records_and_refuses_to_overwrite(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["demos", "--task", "fork", "--episodes", "2", "--out", str(tmp_path / "ds"), "--seed", "3"]
    args = _parse(argv)
    assert args.run(args) == 0
    assert _read(tmp_path / "ds").num_episodes == 2
    assert args.run(_parse(argv)) == 2
    assert "--overwrite" in capsys.readouterr().err


@pytest.mark.slow
def test_reactive_demos_record_clean_actions_and_mark_perturbed_steps(tmp_path: Path) -> None:
    import torch

    from capsviz.policy.training import load_demonstrations

    root = record_demos("stack", 4, tmp_path / "ds", seed=0, noise=0.05, progress=False, expert="reactive", perturb=0.1)
    dataset = _read(root)
    assert tuple(dataset.features["action_perturbed"]["shape"]) == (1,)
    flags = dataset.hf_dataset.with_format("torch")[:]["action_perturbed"].reshape(-1)
    assert 0 < float(flags.sum()) < len(flags)
    demos = load_demonstrations(root, 4)
    perturbed = flags.to(torch.bool)
    cut = perturbed[:-3] & (demos.episode[:-3] == demos.episode[3:])  # a perturbed step with 3 more in its episode
    rows = cut.nonzero().squeeze(1)
    assert rows.numel() and bool(demos.pad[rows, 1:].all()) and not bool(demos.pad[rows, 0].any())


def test_the_reactive_expert_is_for_the_tabletop_tasks_only(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="tabletop"):
        record_demos("fork", 1, tmp_path / "ds", progress=False, expert="reactive")
