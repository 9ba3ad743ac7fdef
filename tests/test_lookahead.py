"""Lookahead: predicts exactly what stepping a chunk for real does, and never touches the live data."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from capsviz.envs import TASKS, CapsEnv, make_env
from capsviz.sim import GHOST_HORIZON, Lookahead, hold_last_action, integration_state, lookahead


def _expert_actions(task: str, seed: int, count: int) -> list[np.ndarray]:
    env = make_env(task)
    obs, _ = env.reset(seed=seed)
    expert = env.expert(noise=0.05)
    expert.reset(seed)
    actions = []
    for _ in range(count):
        actions.append(expert.act(obs))
        obs, _, terminated, truncated, _ = env.step(actions[-1])
        if terminated or truncated:
            break
    return actions


def _snapshot(env: CapsEnv) -> dict[str, np.ndarray]:
    d = env.data
    return {name: np.array(getattr(d, name), copy=True) for name in ("qpos", "qvel", "act", "ctrl", "mocap_pos", "mocap_quat", "eq_active", "userdata", "xfrc_applied", "site_xpos")} | {
        "time": np.array(d.time)
    }


def _window_start(task: str, actions: list[np.ndarray]) -> int:
    """A step shortly before the first grasp (tabletop) or mid-way into the episode (fork)."""
    if make_env(task).has_gripper:
        first_close = next(i for i, a in enumerate(actions) if a[-1] > 0)
        return max(first_close - 3, 0)
    return len(actions) // 2


@pytest.mark.parametrize("task", TASKS)
def test_lookahead_matches_stepping_the_chunk_for_real(task: str) -> None:
    actions = _expert_actions(task, seed=5, count=60)
    start = _window_start(task, actions)
    chunk = np.stack(actions[start : start + 8])
    env = make_env(task)
    obs, _ = env.reset(seed=5)
    for a in actions[:start]:
        env.step(a)
    noise = np.random.default_rng(1).uniform(-1, 1, (3, len(chunk), env.action_dim))
    chunks = np.concatenate([chunk[None], noise])
    result = Lookahead(env)(env.data, chunks, bodies=True)
    assert result.ee_path.shape == (4, len(chunk), 3)
    assert result.body_pos is not None and result.body_pos.shape == (4, len(chunk), env.model.nbody, 3)

    real_ee, real_bodies = [], []
    for a in chunk:
        env.step(a)
        real_ee.append(env.data.site_xpos[env.physics.ee_site].copy())
        real_bodies.append(env.data.xpos.copy())
    np.testing.assert_array_equal(result.ee_path[0], np.stack(real_ee))
    np.testing.assert_array_equal(result.body_pos[0], np.stack(real_bodies))
    np.testing.assert_array_equal(result.final_qpos[0], env.data.qpos)
    assert not np.allclose(result.ee_path[1], result.ee_path[0]), "different chunks should predict different paths"


def _env_at_window(task: str, seed: int, count: int) -> tuple[CapsEnv, list[np.ndarray], int]:
    """An env stepped with the expert's actions up to ``_window_start``; the actions and that step."""
    actions = _expert_actions(task, seed=seed, count=count)
    start = _window_start(task, actions)
    env = make_env(task)
    env.reset(seed=seed)
    for a in actions[:start]:
        env.step(a)
    return env, actions, start


@pytest.mark.parametrize("task", TASKS)
def test_lookahead_leaves_the_live_data_untouched(task: str) -> None:
    env, _, _ = _env_at_window(task, seed=2, count=40)
    before = _snapshot(env)
    # grip-closing, wall-bound chunks: they switch welds on / touch walls in the scratch copy only
    chunks = np.ones((6, 10, env.action_dim))
    chunks[::2, :, :-1] *= -1
    lookahead(env, env.data, chunks)
    after = _snapshot(env)
    for name in before:
        np.testing.assert_array_equal(before[name], after[name], err_msg=f"lookahead changed live data.{name}")


def test_fork_lookahead_sees_the_wall_touch() -> None:
    env = make_env("fork")
    env.reset(seed=0)
    look = Lookahead(env.physics)  # a bare Physics works too
    result = look(env.data, np.tile([1.0, 0.0], (1, 30, 1)))  # straight into the right wall
    assert result.ee_path[0, -1, 0] < 0.40, "the wall stops the puck"
    assert env.data.userdata[0] == 0.0


def test_a_single_chunk_may_omit_the_batch_axis_and_bad_shapes_fail() -> None:
    env = make_env("stack")
    env.reset(seed=0)
    look = Lookahead(env)
    assert look(env.data, np.zeros((5, 4))).ee_path.shape == (1, 5, 3)
    with pytest.raises(ValueError, match="chunks"):
        look(env.data, np.zeros(4))


def test_zero_action_chunk_holds_the_mocap_gripper_still() -> None:
    env = make_env("stack")
    env.reset(seed=3)
    start = env.data.mocap_pos[0].copy()
    result = lookahead(env, env.data, np.zeros((1, 3, 4)))
    np.testing.assert_allclose(result.ee_path[0], np.tile(start, (3, 1)))
    assert isinstance(env.data, mujoco.MjData)


@pytest.mark.parametrize("task", TASKS)
def test_a_lookahead_from_a_saved_integration_state_predicts_what_one_from_the_live_data_does(task: str) -> None:
    """What a recording process does: roll out from the state vector the loop attached to a decision,
    in its own environment, and get the loop's own prediction, bit for bit."""
    env, actions, start = _env_at_window(task, seed=7, count=60)
    chunks = np.concatenate([np.stack(actions[start : start + 6])[None], np.random.default_rng(3).uniform(-1, 1, (4, len(actions[start : start + 6]), env.action_dim))])
    state = integration_state(env.model, env.data)
    live = Lookahead(env)(env.data, chunks, bodies=True)
    elsewhere = Lookahead(make_env(task))(state, chunks, bodies=True)  # a fresh env, as in another process
    np.testing.assert_array_equal(elsewhere.ee_path, live.ee_path)
    np.testing.assert_array_equal(elsewhere.body_pos, live.body_pos)
    np.testing.assert_array_equal(elsewhere.final_qpos, live.final_qpos)
    with pytest.raises(ValueError, match="integration state"):
        Lookahead(env)(state[:-1], chunks)


@pytest.mark.parametrize("task", TASKS)
def test_chunks_that_share_leading_actions_are_predicted_as_if_each_were_rolled_out_alone(task: str) -> None:
    """MH proposals keep the current chunk's prefix, and repeat one another: the prefix-tree roll-out
    gives every chunk exactly the prediction of a roll-out of that chunk by itself."""
    env, actions, start = _env_at_window(task, seed=11, count=60)
    base = np.stack(actions[start : start + 5])  # [5, D]
    rng = np.random.default_rng(4)
    chunks = []
    for keep in (0, 2, 5, 3, 2, 5, 1, 4, 0):  # repeats, shared prefixes of every length, a full duplicate
        chunk = base.copy()
        chunk[keep:] = rng.uniform(-1, 1, (5 - keep, env.action_dim))
        chunks.append(chunk)
    chunks.append(chunks[3].copy())
    chunks = np.stack(chunks)
    together = Lookahead(env)(env.data, chunks, bodies=True)
    for k, chunk in enumerate(chunks):
        alone = Lookahead(env)(env.data, chunk[None], bodies=True)
        np.testing.assert_array_equal(together.ee_path[k], alone.ee_path[0])
        np.testing.assert_array_equal(together.body_pos[k], alone.body_pos[0])
        np.testing.assert_array_equal(together.final_qpos[k], alone.final_qpos[0])
        np.testing.assert_array_equal(together.final_mocap_pos[k], alone.final_mocap_pos[0])


@pytest.mark.parametrize("task", TASKS)
def test_a_ghost_horizon_rolls_the_chunk_out_then_holds_its_last_action_as_stepping_for_real_would(task: str) -> None:
    """The ghost paths past a chunk: its actions, then its last action repeated up to the horizon, bit for bit
    what stepping those actions in the live environment gives, and no longer than asked."""
    env, actions, start = _env_at_window(task, seed=5, count=60)
    chunk = np.stack(actions[start : start + 4])  # [4, D]
    others = np.random.default_rng(2).uniform(-1, 1, (2, 4, env.action_dim))
    chunks = np.concatenate([chunk[None], others, others[:1]])  # a duplicate shares its whole roll-out
    result = Lookahead(env)(env.data, chunks, bodies=True, horizon=GHOST_HORIZON)
    assert result.ee_path.shape == (4, GHOST_HORIZON, 3) and result.body_pos.shape[:2] == (4, GHOST_HORIZON)
    np.testing.assert_array_equal(result.ee_path[1], result.ee_path[3])
    np.testing.assert_array_equal(result.ee_path[:, :4], Lookahead(env)(env.data, chunks).ee_path)  # the chunk part is the chunk's
    real = []
    for a in [*chunk, *[chunk[-1]] * (GHOST_HORIZON - 4)]:
        env.step(a)
        real.append(env.data.site_xpos[env.physics.ee_site].copy())
    np.testing.assert_array_equal(result.ee_path[0], np.stack(real))
    np.testing.assert_array_equal(result.final_qpos[0], env.data.qpos)
    assert Lookahead(env)(env.data, chunks, horizon=3).ee_path.shape == (4, 4, 3)  # never shorter than the chunk


def test_holding_the_last_action_repeats_it_to_the_horizon_and_leaves_short_horizons_alone() -> None:
    chunks = np.arange(2 * 3 * 2, dtype=np.float64).reshape(2, 3, 2)
    held = hold_last_action(chunks, 5)
    assert held.shape == (2, 5, 2)
    np.testing.assert_array_equal(held[:, :3], chunks)
    np.testing.assert_array_equal(held[:, 3:], np.repeat(chunks[:, -1:], 2, axis=1))
    assert hold_last_action(chunks, None) is chunks and hold_last_action(chunks, 3) is chunks
