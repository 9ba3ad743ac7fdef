"""Every episode says how it ended: scripted scenarios on each bundled task produce each end reason (success,
timeout and the task's own failure modes) at the step where it happens, detected from the MuJoCo state."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from capsviz.envs import make_env
from capsviz.envs.endings import EndCode, EndReason, unknown_reason
from capsviz.envs.fork import CHANNEL_X, MAX_SPEED, SERVO_KV, ForkEnv, disturbance
from capsviz.envs.tabletop import BLOCK_HALF, BLOCKS, CARRY_HEIGHT, MAX_STEP, TabletopEnv

# -- driving an env with a script -----------------------------------------------------------------------------


def run(env, actions: Iterator[np.ndarray]) -> tuple[EndReason, int, list[dict]]:
    """Step ``env`` with ``actions`` until the episode ends: (its end reason, the last step's index, every info)."""
    infos = []
    for step, action in enumerate(actions):
        *_, terminated, truncated, info = env.step(action)
        infos.append(info)
        if terminated or truncated:
            assert info["end_reason"] is env.ending
            return env.ending, step, infos
    raise AssertionError("the script ran out before the episode ended")


def forever(action) -> Iterator[np.ndarray]:
    while True:
        yield np.asarray(action, np.float32)


class Gripper:
    """Waypoint scripts for the tabletop gripper; records the step index of every action it sends."""

    def __init__(self, env: TabletopEnv) -> None:
        self.env, self.sent = env, 0
        self.marks: dict[str, int] = {}

    def _act(self, move: np.ndarray, grip: float) -> np.ndarray:
        self.sent += 1
        return np.array([*np.clip(move / MAX_STEP, -1, 1), grip], np.float32)

    def go(self, target, grip: float) -> Iterator[np.ndarray]:
        target = np.asarray(target, np.float64)
        while np.max(np.abs(target - self.env.ee())) > 0.002:
            yield self._act(target - self.env.ee(), grip)

    def hold(self, grip: float, steps: int, mark: str | None = None) -> Iterator[np.ndarray]:
        for _ in range(steps):
            if mark is not None and mark not in self.marks:
                self.marks[mark] = self.sent  # the index of the step this action is sent in
            yield self._act(np.zeros(3), grip)

    def pick(self, block: int) -> Iterator[np.ndarray]:
        xyz = self.env.blocks()[block]
        yield from self.go([*xyz[:2], CARRY_HEIGHT], -1.0)
        yield from self.go(xyz, -1.0)
        yield from self.hold(1.0, 2, mark=f"grasp {BLOCKS[block]}")
        yield from self.go([*xyz[:2], CARRY_HEIGHT], 1.0)

    def put(self, xyz, mark: str) -> Iterator[np.ndarray]:
        xyz = np.asarray(xyz, np.float64)
        yield from self.go([*xyz[:2], CARRY_HEIGHT], 1.0)
        yield from self.go(xyz, 1.0)
        yield from self.hold(-1.0, 2, mark=mark)
        yield from self.go([*xyz[:2], CARRY_HEIGHT], -1.0)


def idle() -> Iterator[np.ndarray]:
    return forever([0.0, 0.0, 0.0, -1.0])


# -- fork -----------------------------------------------------------------------------------------------------


def fork(seed: int = 0) -> ForkEnv:
    env = make_env("fork")
    env.reset(seed=seed)
    return env


def first_touch(infos: list[dict]) -> int:
    return next(i for i, info in enumerate(infos) if info["touched_wall"])


@pytest.mark.parametrize(("action", "wall", "face"), [
    ([1.0, 0.0], "wall_right", (0, 0.40)),  # straight right into the arena's right wall
    ([0.0, 1.0], "wall_barrier_left", (1, -0.06)),  # straight up into the barrier's underside
])  # fmt: skip
def test_driving_the_puck_into_a_wall_ends_with_that_wall_at_the_contact_step(action, wall, face) -> None:
    env = fork()
    reason, last, infos = run(env, forever(action))
    assert reason.code == EndCode.WALL_CONTACT and reason.subject == wall and reason.ended_episode
    assert reason.step == last == first_touch(infos)  # it ends the episode at the step the wall was touched
    axis, coordinate = face
    assert reason.position is not None and reason.position[axis] == pytest.approx(coordinate, abs=0.003)
    assert f"at step {reason.step}" in reason.text


def test_a_puck_pushed_sideways_inside_the_channel_touches_the_channel_wall() -> None:
    env = fork()

    def steer(target: tuple[float, float]) -> Iterator[np.ndarray]:
        # Half-speed feedback plus the gust's own cancellation (a script may read it), so the puck lines up untouched.
        target_xy = np.asarray(target)
        while np.max(np.abs(target_xy - env.data.qpos[:2])) > 0.002:
            x, y = env.data.qpos[:2]
            action = 0.5 * np.clip((target_xy - env.data.qpos[:2]) / (MAX_SPEED * env.control_dt), -1.0, 1.0)
            action[0] -= disturbance(x, y, env.data.userdata[1]) / SERVO_KV / MAX_SPEED
            yield action

    def script() -> Iterator[np.ndarray]:
        yield from steer((CHANNEL_X, -0.10))  # below the channel's mouth
        yield from steer((CHANNEL_X, -0.02))  # up into its middle, clear of both walls
        yield from forever([-0.6, 0.0])  # then sideways into its left wall

    reason, last, infos = run(env, script())
    assert reason.code == EndCode.WALL_CONTACT and reason.subject == "wall_barrier_left"
    assert "the channel's left wall" in reason.text and reason.step == last == first_touch(infos)
    assert reason.position[0] == pytest.approx(CHANNEL_X - 0.025, abs=0.003)  # the channel's left face, x = 0.095


def test_the_fork_expert_succeeds_and_a_still_puck_times_out_at_the_step_limit() -> None:
    env = fork(seed=3)
    expert = env.expert()
    expert.reset(3)
    reason, last, _ = run(env, (expert.act({"state": env.state()}) for _ in range(1000)))
    assert reason.code == EndCode.SUCCESS and reason.step == last and reason.ended_episode and not reason.failure
    assert "reached the goal" in reason.text

    env = fork()
    reason, last, _ = run(env, forever([0.0, 0.0]))
    assert reason.code == EndCode.TIMEOUT and reason.step == last == env.max_steps - 1 and reason.failure


# -- stack ----------------------------------------------------------------------------------------------------


def stack(seed: int = 0) -> tuple[TabletopEnv, Gripper, int, int]:
    env = make_env("stack")
    env.reset(seed=seed)
    top, bottom = env.spec
    return env, Gripper(env), top, bottom


def test_stack_a_block_let_go_in_the_air_is_dropped_at_the_release_step() -> None:
    env, g, top, _ = stack()

    def script():
        yield from g.pick(top)
        yield from g.hold(-1.0, 1, mark="release")
        yield from idle()

    reason, last, _ = run(env, script())
    assert reason.code == EndCode.BLOCK_DROPPED and reason.subject == BLOCKS[top] and not reason.ended_episode
    assert reason.step == g.marks["release"] and last == env.max_steps - 1
    assert reason.position[2] == pytest.approx(CARRY_HEIGHT, abs=0.01)  # where it was let go: up in the air


def test_stack_a_block_put_down_off_centre_is_misaligned_at_the_release_step() -> None:
    env, g, top, bottom = stack()
    place = env.blocks()[bottom] + np.array([0.015, 0.0, 2 * BLOCK_HALF + 0.003])  # 1.5 cm off: beyond the 1 cm tolerance

    def script():
        yield from g.pick(top)
        yield from g.put(place, mark="release")
        yield from idle()

    reason, _, _ = run(env, script())
    assert reason.code == EndCode.MISALIGNED and reason.step == g.marks["release"] and "off centre" in reason.text


def test_stack_a_bottom_block_knocked_away_topples_the_tower_at_the_step_it_moves() -> None:
    env, g, top, bottom = stack()
    start = env.blocks()[bottom].copy()
    side = start + np.array([-0.07, 0.0, 0.004])
    moved: list[int] = []

    def script():
        yield from g.pick(top)
        yield from g.go([*side[:2], CARRY_HEIGHT], 1.0)
        yield from g.go(side, 1.0)
        yield from g.go(side + np.array([0.14, 0.0, 0.0]), 1.0)  # sweep the held block through the bottom one
        yield from idle()

    def watched():
        for step, action in enumerate(script()):
            yield action
            xyz = env.blocks()[bottom]
            if not moved and float(np.linalg.norm(xyz[:2] - start[:2])) > 0.02:
                moved.append(step)

    reason, _, _ = run(env, watched())
    assert reason.code == EndCode.TOPPLED and reason.subject == BLOCKS[bottom] and not reason.ended_episode
    assert moved and reason.step == moved[0]  # the step after which it stands more than 2 cm from where it stood
    assert reason.step > g.marks[f"grasp {BLOCKS[top]}"]


def test_stack_picking_the_third_block_is_a_wrong_block_at_its_grasp() -> None:
    env, g, top, bottom = stack()
    other = ({0, 1, 2} - {top, bottom}).pop()

    def script():
        yield from g.pick(other)
        yield from idle()

    reason, _, _ = run(env, script())
    # It was let go again (grip open while idle): the block it should have picked was never picked.
    assert reason.code == EndCode.WRONG_BLOCK and reason.subject == BLOCKS[other]
    assert reason.step == g.marks[f"grasp {BLOCKS[other]}"]


def test_stack_closing_the_gripper_on_nothing_is_a_missed_grasp() -> None:
    env, g, _, _ = stack()

    def script():
        yield from g.hold(-1.0, 3)
        yield from g.hold(1.0, 1, mark="close")
        yield from idle()

    reason, _, _ = run(env, script())
    assert reason.code == EndCode.MISSED_GRASP and reason.step == g.marks["close"] == 3


def test_stack_the_expert_succeeds_and_an_idle_gripper_times_out() -> None:
    env, _, _, _ = stack()
    expert = env.expert()
    expert.reset(0)
    reason, last, _ = run(env, (expert.act({"state": env.state()}) for _ in range(1000)))
    assert reason.code == EndCode.SUCCESS and reason.step == last < env.max_steps - 1
    env, _, _, _ = stack()
    reason, last, _ = run(env, idle())
    assert reason.code == EndCode.TIMEOUT and reason.step == last == env.max_steps - 1 and "never picked up" in reason.text


# -- sequential -----------------------------------------------------------------------------------------------


def sequential(seed: int) -> tuple[TabletopEnv, Gripper]:
    env = make_env("sequential")
    env.reset(seed=seed)
    return env, Gripper(env)


def bin_spot(name: str) -> np.ndarray:
    from capsviz.envs.sequential import BIN_FLOOR, BINS

    return np.array([*BINS[name], BIN_FLOOR + BLOCK_HALF + 0.005])


def test_sequential_a_block_put_into_the_other_bin_is_a_wrong_bin_at_its_release() -> None:
    env, g = sequential(seed=next(s for s in range(50) if not _preplaced(s)))
    (block, target), _ = env.spec
    other = next(b for b in ("left", "right") if b != target)

    def script():
        yield from g.pick(block)
        yield from g.put(bin_spot(other), mark="release")
        yield from idle()

    reason, _, _ = run(env, script())
    assert reason.code == EndCode.WRONG_BIN and reason.subject == BLOCKS[block] and reason.step == g.marks["release"]
    assert f"not the {target} bin" in reason.text


def test_sequential_the_block_the_instruction_does_not_name_put_into_a_bin_is_a_wrong_block() -> None:
    seed = next(s for s in range(50) if not _preplaced(s))
    env, g = sequential(seed)
    distractor = ({0, 1, 2} - {b for b, _ in env.spec}).pop()

    def script():
        yield from g.pick(distractor)
        yield from g.put(bin_spot("left"), mark="release")
        yield from idle()

    reason, _, _ = run(env, script())
    assert reason.code == EndCode.WRONG_BLOCK and reason.subject == BLOCKS[distractor] and reason.step == g.marks["release"]


def test_sequential_a_block_dropped_on_the_way_and_the_expert_success() -> None:
    env, g = sequential(seed=1)
    (block, _), _ = env.spec

    def script():
        yield from g.pick(block)
        yield from g.hold(-1.0, 1, mark="release")
        yield from idle()

    reason, _, _ = run(env, script())
    assert reason.code == EndCode.BLOCK_DROPPED and reason.step == g.marks["release"] and reason.subject == BLOCKS[block]

    env, _ = sequential(seed=1)
    expert = env.expert()
    expert.reset(1)
    reason, last, _ = run(env, (expert.act({"state": env.state()}) for _ in range(1000)))
    assert reason.code == EndCode.SUCCESS and reason.step == last


def _preplaced(seed: int) -> bool:
    from capsviz.envs.sequential import in_bin

    env = make_env("sequential")
    env.reset(seed=seed)
    return any(in_bin(xyz, b) for xyz in env.blocks() for b in ("left", "right"))


# -- the reason as data ---------------------------------------------------------------------------------------


def test_fields_round_trip_and_a_record_without_them_reads_as_unknown() -> None:
    reason = EndReason(EndCode.WALL_CONTACT, "the puck touched x", 37, (0.1, -0.2, 0.03), "wall_left", True)
    assert EndReason.from_fields(reason.to_fields()) == reason
    timeout = EndReason(EndCode.TIMEOUT, "t", 79)
    assert EndReason.from_fields(timeout.to_fields()) == timeout and "end_position" not in timeout.to_fields()
    old = EndReason.from_fields({})
    assert old.code == EndCode.UNKNOWN and old.step == -1 and not old.failure and old == unknown_reason()
    assert EndReason.from_fields({"end_reason": "a_code_from_the_future"}).code == EndCode.UNKNOWN
