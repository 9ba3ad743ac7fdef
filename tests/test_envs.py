"""Environments: deterministic, solvable by their experts, with a sensible progress signal."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from capsviz.envs import TASKS, CapsEnv, UnknownTaskError, make_env
from capsviz.envs.sequential import SequentialEnv

EXPERT_SEEDS = range(40)
EXPERT_NOISE = 0.05  # the demo recorder's default


def _rollout(env: CapsEnv, seed: int, actions: np.ndarray) -> np.ndarray:
    """``[steps + 1, state_dim]`` states of replaying ``actions`` from ``reset(seed)``."""
    obs, _ = env.reset(seed=seed)
    states = [obs["state"]]
    for a in actions:
        obs, *_ = env.step(a)
        states.append(obs["state"])
    return np.stack(states)


def _expert_episode(env: CapsEnv, seed: int, noise: float = EXPERT_NOISE) -> tuple[list[dict[str, Any]], Any]:
    obs, info = env.reset(seed=seed)
    expert = env.expert(noise=noise)
    expert.reset(seed)
    infos = [info]
    while True:
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        infos.append(info)
        if terminated or truncated:
            return infos, expert


@pytest.mark.parametrize("task", TASKS)
def test_same_seed_same_trajectory_different_seed_different(task: str) -> None:
    env = make_env(task)
    actions = np.random.default_rng(0).uniform(-1, 1, (25, env.action_dim)).astype(np.float32)
    first, again, other = _rollout(env, 11, actions), _rollout(env, 11, actions), _rollout(env, 12, actions)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first[0], other[0]), "a different seed should start elsewhere"


@pytest.mark.parametrize("task", TASKS)
def test_spaces_and_attributes(task: str) -> None:
    env = make_env(task)
    obs, info = env.reset(seed=0)
    assert set(obs) == {"state"}
    assert obs["state"].dtype == np.float32 and obs["state"].shape == (env.state_dim,)
    assert obs in env.observation_space
    assert env.action_space.shape == (env.action_dim,)
    assert len(env.STATE_NAMES) == env.state_dim and len(env.ACTION_NAMES) == env.action_dim
    assert env.instruction in env.INSTRUCTIONS
    assert 0.0 < env.control_dt <= 0.1 and env.max_steps <= 200  # sort, the long-horizon task, has 180
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(env.action_dim + 1))


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
def test_expert_succeeds_on_at_least_95_percent_of_seeds(task: str) -> None:
    env = make_env(task)
    outcomes = [_expert_episode(env, seed)[0][-1]["success"] for seed in EXPERT_SEEDS]
    rate = float(np.mean(outcomes))
    assert rate >= 0.95, f"{task} expert success {rate:.1%} over {len(outcomes)} seeds"


@pytest.mark.parametrize("task", TASKS)
def test_progress_signal_is_present_and_sensible(task: str) -> None:
    env = make_env(task)
    infos, _ = _expert_episode(env, seed=3)
    for info in infos:
        assert isinstance(info["subgoal"], str) and info["subgoal"]
        assert isinstance(info["subgoal_index"], int)
        assert info["subgoal_distance"] >= 0.0
        assert 0.0 <= info["progress"] <= 1.0
        assert isinstance(info["success"], bool)
    assert infos[-1]["success"] and infos[-1]["progress"] == 1.0
    assert infos[0]["progress"] < 0.5 and infos[0]["subgoal_index"] == 0
    indices = [i["subgoal_index"] for i in infos]
    assert indices[-1] > 0, "an expert episode goes through more than one subgoal"
    # progress trends upwards: the second half of an expert episode is further along than the first
    progress = np.array([i["progress"] for i in infos])
    assert progress[len(progress) // 2 :].mean() > progress[: len(progress) // 2].mean()


def test_unknown_task_lists_the_valid_ones() -> None:
    with pytest.raises(UnknownTaskError, match="valid tasks: fork, sequential, stack, sort"):
        make_env("juggle")


def test_camera_observation_is_an_rgb_image() -> None:
    env = make_env("stack", render_camera=True, image_size=(48, 64))
    obs, _ = env.reset(seed=0)
    assert obs["image"].dtype == np.uint8 and obs["image"].shape == (48, 64, 3)
    assert obs["image"].std() > 1.0, "the image should show something"
    assert obs in env.observation_space
    env.close()


# ---- fork ------------------------------------------------------------------------------------------


def test_fork_expert_takes_both_routes_mostly_the_channel_and_decides_at_once() -> None:
    env = make_env("fork")
    routes, first_actions, successes = [], [], {"channel": [], "around": []}
    for seed in range(100):
        infos, expert = _expert_episode(env, seed)
        routes.append(expert.route)
        assert infos[-1]["route"] == expert.route, "the env sees the route the expert took"
        successes[expert.route].append(infos[-1]["success"])
        expert.reset(seed)
        first_actions.append((expert.route, expert.act(env.reset(seed=seed)[0])))
    share = routes.count("channel") / len(routes)
    assert 0.5 <= share <= 0.7, f"channel share {share:.0%}"
    assert np.mean(successes["channel"]) >= 0.95 and np.mean(successes["around"]) >= 0.95
    # the first action already tells the routes apart: +x into the channel, -x around
    assert all((a[0] > 0) == (route == "channel") for route, a in first_actions)


def test_fork_channel_is_risky_for_an_imprecise_driver_and_around_is_not() -> None:
    env = make_env("fork")
    successes: dict[str, list[bool]] = {"channel": [], "around": []}
    for seed in range(60):
        infos, expert = _expert_episode(env, seed, noise=0.3)
        successes[expert.route].append(infos[-1]["success"])
    assert np.mean(successes["around"]) >= 0.95
    assert np.mean(successes["channel"]) <= 0.8


def test_fork_touching_a_wall_ends_the_episode_as_a_failure() -> None:
    env = make_env("fork")
    env.reset(seed=0)
    for _ in range(env.max_steps):
        _, reward, terminated, truncated, info = env.step(np.array([1.0, 0.0], dtype=np.float32))
        if terminated or truncated:
            break
    assert terminated and info["failure"] and not info["success"] and reward == 0.0


# ---- sequential ------------------------------------------------------------------------------------


def test_sequential_has_24_instructions_naming_two_blocks_each() -> None:
    assert len(set(SequentialEnv.INSTRUCTIONS)) == 24
    assert "put the red block in the left bin, then the blue block in the right bin" in SequentialEnv.INSTRUCTIONS


def test_sequential_state_does_not_leak_the_instruction() -> None:
    env = make_env("sequential")
    one = "put the red block in the left bin, then the blue block in the right bin"
    two = "put the blue block in the left bin, then the red block in the left bin"
    actions = np.random.default_rng(3).uniform(-1, 1, (30, 4)).astype(np.float32)
    for seed in range(20):
        states = []
        for instruction in (one, two):
            obs, _ = env.reset(seed=seed, options={"instruction": instruction})
            trajectory = [obs["state"]]
            for a in actions:
                trajectory.append(env.step(a)[0]["state"])
            states.append(np.stack(trajectory))
        np.testing.assert_array_equal(states[0], states[1], err_msg=f"seed {seed}: the state depends on the instruction")


def test_sequential_after_stage_one_only_the_instruction_says_what_is_next() -> None:
    env = make_env("sequential")
    first_then_blue = "put the red block in the left bin, then the blue block in the right bin"
    obs, info = env.reset(seed=4, options={"instruction": first_then_blue})
    expert = env.expert()
    expert.reset(4)
    while info["subgoal_index"] < 2:
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        assert not (terminated or truncated)
    assert info["subgoal"] == "grasp blue"
    assert env.blocks()[0][0] < -0.13, "red is in the left bin"
    # the stage is nowhere in the state: it is positions and the grip only
    layout = env.state()
    assert layout.shape == (13,)
    np.testing.assert_allclose(layout[4:], env.blocks().reshape(-1), atol=1e-6)


def test_sequential_sometimes_starts_with_the_distractor_in_a_bin() -> None:
    env = make_env("sequential")
    in_bin = 0
    for seed in range(40):
        env.reset(seed=seed)
        in_bin += int((env.blocks()[:, 1] > 0.07).any())
    assert 3 <= in_bin <= 20


# ---- sort --------------------------------------------------------------------------------------------


def test_sort_has_162_three_stage_instructions_naming_every_block_once() -> None:
    from capsviz.envs.sort import SortEnv

    assert len(set(SortEnv.INSTRUCTIONS)) == 162  # 3! block orders x 3^3 bin choices
    one = "put the red block in the left bin, then the green block in the middle bin, then the blue block in the left bin"
    assert one in SortEnv.INSTRUCTIONS
    assert all(sorted(block for block, _ in spec) == [0, 1, 2] for spec in SortEnv.SPECS.values())
    env = make_env("sort")
    env.reset(seed=0, options={"instruction": one})
    assert env.subgoals == ("grasp red", "put red in left bin", "grasp green", "put green in middle bin",
                            "grasp blue", "put blue in left bin")  # fmt: skip


def test_sort_state_does_not_leak_the_instruction_or_the_stage() -> None:
    env = make_env("sort")
    one = "put the red block in the left bin, then the green block in the middle bin, then the blue block in the right bin"
    two = "put the blue block in the right bin, then the red block in the left bin, then the green block in the left bin"
    actions = np.random.default_rng(5).uniform(-1, 1, (30, 4)).astype(np.float32)
    for seed in range(10):
        trajectories = []
        for instruction in (one, two):
            obs, _ = env.reset(seed=seed, options={"instruction": instruction})
            trajectories.append(np.stack([obs["state"], *(env.step(a)[0]["state"] for a in actions)]))
        np.testing.assert_array_equal(trajectories[0], trajectories[1], err_msg=f"seed {seed}: the state depends on the instruction")


def test_sort_expert_walks_all_six_subgoals_in_order_and_succeeds() -> None:
    env = make_env("sort")
    instruction = "put the blue block in the middle bin, then the red block in the middle bin, then the green block in the right bin"
    obs, info = env.reset(seed=7, options={"instruction": instruction})
    expert = env.expert(noise=EXPERT_NOISE)
    expert.reset(7)
    seen = [info["subgoal_index"]]
    while True:
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        seen.append(info["subgoal_index"])
        if terminated or truncated:
            break
    assert info["success"] and env.steps < env.max_steps
    assert seen == sorted(seen) and set(seen) == set(range(6)), "the subgoals advance one by one, never back"
    assert env.ending is not None and env.ending.text.startswith("the blue block is in the middle bin, the red block in the middle bin and the green block in the right bin at step")


def test_sort_sometimes_starts_with_a_block_already_in_a_bin() -> None:
    env = make_env("sort")
    starts_in_bin = 0
    for seed in range(60):
        env.reset(seed=seed)
        starts_in_bin += int((env.blocks()[:, 1] > 0.07).sum() == 1)
    assert 8 <= starts_in_bin <= 32


def test_sort_names_the_block_put_into_the_wrong_bin() -> None:
    from capsviz.envs.endings import EndCode
    from capsviz.envs.sort import BINS, BIN_FLOOR
    from capsviz.envs.tabletop import BLOCK_HALF

    env = make_env("sort")
    instruction = "put the red block in the left bin, then the green block in the middle bin, then the blue block in the right bin"
    seed = next(s for s in range(50) if not (env.reset(seed=s, options={"instruction": instruction}) and (env.blocks()[:, 1] > 0.07).any()))
    env.reset(seed=seed, options={"instruction": instruction})  # a seed that starts with every block on the table
    env._place_block(0, np.array([*BINS["right"], BIN_FLOOR + BLOCK_HALF]))
    reason = env._timeout_reason(env.max_steps - 1)
    assert reason.code == EndCode.WRONG_BIN and reason.subject == "red" and "right bin" in reason.text and "not the left bin" in reason.text


@pytest.mark.slow
@pytest.mark.parametrize("task", ["sequential", "stack", "sort"])
def test_reactive_expert_succeeds_and_recovers_from_perturbations(task: str) -> None:
    from capsviz.envs.tabletop import ReactivePickPlaceExpert

    env = make_env(task)
    for perturb in (0.0, 0.03):
        expert = ReactivePickPlaceExpert(env, noise=EXPERT_NOISE, perturb=perturb)
        outcomes, deviated = [], 0
        for seed in range(20):
            obs, _ = env.reset(seed=seed)
            expert.reset(seed)
            while True:
                action = expert.act(obs)
                deviated += expert.deviated
                assert expert.label.shape == (4,) and float(np.abs(expert.label).max()) <= 1.0
                obs, _, terminated, truncated, info = env.step(action)
                if terminated or truncated:
                    outcomes.append(info["success"])
                    break
        assert np.mean(outcomes) >= 0.9, f"{task} reactive expert (perturb {perturb}) success {np.mean(outcomes):.0%}"
        assert (deviated > 0) == (perturb > 0)


def test_reactive_expert_labels_a_state_it_did_not_plan_for() -> None:
    """Memoryless: dropped anywhere, it heads for the block the instruction names first."""
    from capsviz.envs.tabletop import MAX_STEP, ReactivePickPlaceExpert

    env = make_env("sequential")
    env.reset(seed=4)
    block = env.spec[0][0]
    env.data.mocap_pos[env.physics.mocap] = env.blocks()[block] + np.array([0.0, 0.0, 0.1])
    env.step(np.zeros(4, dtype=np.float32))
    expert = ReactivePickPlaceExpert(env)
    state = env.state()
    action = expert.clean_action(state)
    assert action[3] < 0 and action[2] < 0  # open, going down onto it
    np.testing.assert_allclose(action[:2], np.clip((state[4 + 3 * block : 6 + 3 * block] - state[:2]) / MAX_STEP, -1, 1), atol=1e-5)
