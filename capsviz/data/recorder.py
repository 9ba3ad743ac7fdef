"""Record successful scripted-expert episodes into a LeRobot v3 dataset.

Each frame holds the observation before the action, the action, and the episode's instruction as
the LeRobot ``task`` string. Failed expert episodes are discarded (and counted); recording goes on
until ``episodes`` successful ones are saved.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np

from capsviz.envs import CapsEnv, make_env

IMAGE_KEY = "observation.images.top"
PERTURBED_KEY = "action_perturbed"
"""``[1]`` float32, 1.0 where the executed action was a perturbation burst step rather than the recorded
(clean) expert action: the recorded actions after it in the episode did not follow from the recorded one."""
EXPERTS = ("scripted", "reactive")


class DatasetExistsError(FileExistsError):
    """The output directory exists and is not empty (pass ``overwrite=True`` to replace it)."""


def dataset_features(env: CapsEnv, images: bool = False, perturbed: bool = False) -> dict[str, dict[str, Any]]:
    """LeRobot feature spec for ``env``: ``observation.state`` ``[state_dim]``, ``action`` ``[action_dim]``
    (both float32), with ``images`` ``observation.images.top`` ``[H, W, 3]`` uint8, and with ``perturbed``
    ``action_perturbed`` ``[1]`` float32."""
    features: dict[str, dict[str, Any]] = {
        "observation.state": {"dtype": "float32", "shape": (env.state_dim,), "names": list(env.STATE_NAMES)},
        "action": {"dtype": "float32", "shape": (env.action_dim,), "names": list(env.ACTION_NAMES)},
    }
    if images:
        height, width = env.image_size
        features[IMAGE_KEY] = {"dtype": "image", "shape": (height, width, 3), "names": ["height", "width", "channels"]}
    if perturbed:
        features[PERTURBED_KEY] = {"dtype": "float32", "shape": (1,), "names": ["perturbed"]}
    return features


def record_demos(
    task: str,
    episodes: int,
    out: str | Path,
    seed: int = 0,
    noise: float = 0.05,
    images: bool = False,
    progress: bool = True,
    overwrite: bool = False,
    max_attempts: int | None = None,
    expert: str = "scripted",
    perturb: float = 0.0,
) -> Path:
    """Record ``episodes`` successful expert episodes of ``task`` into a LeRobot dataset at ``out``.

    Attempt ``i`` resets the environment and the expert with seed ``seed + i``; failed attempts are
    skipped. The dataset's ``repo_id`` is ``local/<task>`` and its fps is ``1 / control_dt``.

    Args:
        noise: std of the Gaussian noise on the expert's actions (action units, actions in [-1, 1]).
        images: also store the ``top`` camera as ``observation.images.top`` (PNG frames, no video).
        progress: show a tqdm bar and print a one-line summary to stderr.
        overwrite: replace ``out`` if it exists and is not empty.
        max_attempts: give up after this many attempts (default ``2 * episodes + 20``).
        expert: ``"scripted"`` (the task's own ``env.expert``, recording the executed, noisy actions) or, for
            the tabletop tasks, ``"reactive"`` (``ReactivePickPlaceExpert``: executes noisy and perturbed
            actions, records its clean ones, and marks perturbed steps in ``action_perturbed``).
        perturb: per-step probability of a perturbation burst (``"reactive"`` only).

    Returns:
        ``out`` as a resolved ``Path``.

    Raises:
        UnknownTaskError: ``task`` is not a registered task.
        DatasetExistsError: ``out`` is not empty and ``overwrite`` is False.
        RuntimeError: the expert failed too often to reach ``episodes`` successes.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset  # heavy: import only when recording
    from tqdm import tqdm

    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if expert not in EXPERTS:
        raise ValueError(f"expert must be one of {EXPERTS}, got {expert!r}")
    env = make_env(task, render_camera=images)
    reactive = expert == "reactive"
    if reactive:
        from capsviz.envs.tabletop import ReactivePickPlaceExpert, TabletopEnv

        if not isinstance(env, TabletopEnv):
            env.close()
            raise ValueError(f"the reactive expert drives the tabletop tasks only, not {task!r}")
    root = _prepare_root(Path(out).expanduser().resolve(), overwrite)
    dataset = LeRobotDataset.create(
        repo_id=f"local/{task}",
        fps=round(1.0 / env.control_dt),
        features=dataset_features(env, images, perturbed=reactive),
        root=root,
        robot_type="sim",
        use_videos=False,
    )
    demonstrator = ReactivePickPlaceExpert(env, noise=noise, perturb=perturb) if reactive else env.expert(noise=noise)
    max_attempts = max_attempts if max_attempts is not None else 2 * episodes + 20
    saved = failed = frames = 0
    bar = tqdm(total=episodes, desc=f"demos {task}", unit="ep", disable=not progress)
    try:
        for attempt in range(max_attempts):
            if saved == episodes:
                break
            episode = _run_episode(env, demonstrator, seed + attempt, images, reactive)
            if episode is None:
                failed += 1
                bar.set_postfix(failed=failed)
                continue
            for frame in episode:
                dataset.add_frame(frame)
            dataset.save_episode()
            saved += 1
            frames += len(episode)
            bar.update(1)
    finally:
        bar.close()
        dataset.finalize()
        env.close()
    if progress:
        print(f"{task}: {saved} episodes, {frames} frames in {root} ({failed} failed expert episodes skipped)", file=sys.stderr)
    if saved < episodes:
        raise RuntimeError(f"{task}: only {saved}/{episodes} successful expert episodes in {max_attempts} attempts")
    return root


def _prepare_root(root: Path, overwrite: bool) -> Path:
    """Make sure ``root`` does not exist (LeRobot creates it), removing it only when allowed."""
    if root.exists():
        if root.is_dir() and not any(root.iterdir()):
            root.rmdir()
        elif overwrite:
            shutil.rmtree(root) if root.is_dir() else root.unlink()
        else:
            raise DatasetExistsError(f"{root} exists and is not empty; pass --overwrite to replace it")
    root.parent.mkdir(parents=True, exist_ok=True)
    return root


def _run_episode(env: CapsEnv, expert: Any, seed: int, images: bool, reactive: bool = False) -> list[dict[str, Any]] | None:
    """One expert episode as LeRobot frames, or None if the expert failed. ``reactive``: record the expert's
    clean ``label`` and whether the executed action was a perturbation."""
    obs, _ = env.reset(seed=seed)
    expert.reset(seed)
    frames: list[dict[str, Any]] = []
    while True:
        action = expert.act(obs)
        frame: dict[str, Any] = {"observation.state": obs["state"], "action": action, "task": env.instruction}
        if reactive:
            frame["action"] = expert.label.copy()
            frame[PERTURBED_KEY] = np.array([float(expert.deviated)], dtype=np.float32)
        if images:
            frame[IMAGE_KEY] = obs["image"]
        frames.append(frame)
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            return frames if info["success"] else None
