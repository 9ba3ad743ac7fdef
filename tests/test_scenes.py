"""Scenes: every bundled MJCF loads; broken or missing files fail with one clear SceneError; a user's scene
for a task loads when it keeps the parts the task uses and is refused, naming them, when it does not."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import mujoco
import numpy as np
import pytest

from capsviz.envs import check_scene, make_env
from capsviz.sim import SCENES_DIR, SceneError, load_mjcf, scene_path

SCENES = sorted(SCENES_DIR.glob("*.xml"))


def test_scene_dir_holds_the_task_scenes() -> None:
    assert {p.stem for p in SCENES} >= {"fork", "sequential", "stack", "sort"}


@pytest.mark.parametrize("path", SCENES, ids=lambda p: p.stem)
def test_every_scene_loads_and_steps(path: Path) -> None:
    model = load_mjcf(path)
    data = mujoco.MjData(model)
    mujoco.mj_step(model, data)
    assert model.ncam >= 1, "a scene needs a camera"
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "top") >= 0
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "ee") >= 0, "a scene needs an end-effector site"


def test_scene_path_names_the_bundled_file() -> None:
    assert scene_path("fork") == SCENES_DIR / "fork.xml"


def test_a_users_own_mjcf_loads(tmp_path: Path) -> None:
    path = tmp_path / "mine.xml"
    path.write_text('<mujoco><worldbody><body><freejoint/><geom size="0.1"/></body></worldbody></mujoco>')
    assert load_mjcf(path).nbody == 2


def test_malformed_xml_gives_scene_error_naming_the_file(tmp_path: Path) -> None:
    path = tmp_path / "broken.xml"
    path.write_text("<mujoco><worldbody><body></worldbody></mujoco>")
    with pytest.raises(SceneError, match="broken.xml"):
        load_mjcf(path)


def test_invalid_model_gives_scene_error_with_mujocos_reason(tmp_path: Path) -> None:
    path = tmp_path / "bad_attr.xml"
    path.write_text('<mujoco><worldbody><geom type="sphere" size="0.1" bogus="1"/></worldbody></mujoco>')
    with pytest.raises(SceneError) as info:
        load_mjcf(path)
    assert "bad_attr.xml" in str(info.value)
    assert "bogus" in str(info.value), "the message should carry MuJoCo's reason"


def test_missing_file_gives_scene_error_naming_the_file(tmp_path: Path) -> None:
    with pytest.raises(SceneError, match="nowhere.xml"):
        load_mjcf(tmp_path / "nowhere.xml")


def test_scene_error_is_a_value_error() -> None:
    assert issubclass(SceneError, ValueError)


# ---- a user's scene for a task: checked at construction against the parts the task uses ------------------

TASK_NAMES = ("fork", "sequential", "stack", "sort")
DECOR_BOX = '<geom name="decor_box" type="box" pos="0.3 0.2 0.03" size="0.02 0.02 0.03" rgba="0.9 0.2 0.9 1"/>'
PLANE_AND_BOX = '<mujoco><worldbody><geom name="floor" type="plane" size="1 1 0.1"/><body name="box" pos="0 0 0.1"><freejoint/><geom type="box" size="0.05 0.05 0.05"/></body></worldbody></mujoco>'


def users_copy(task: str, folder: Path, edit: Callable[[str], str]) -> Path:
    """A copy of the bundled scene of ``task`` in ``folder`` (with the fragments it includes), changed by ``edit``."""
    shutil.copytree(SCENES_DIR / "include", folder / "include")
    path = folder / f"my_{task}.xml"
    path.write_text(edit(scene_path(task).read_text()))
    return path


@pytest.mark.parametrize("task", TASK_NAMES)
def test_a_valid_mjcf_without_the_tasks_parts_is_refused_naming_file_task_and_parts(task: str, tmp_path: Path) -> None:
    path = tmp_path / "plane_and_box.xml"
    path.write_text(PLANE_AND_BOX)
    with pytest.raises(SceneError) as info:
        make_env(task, scene=path)
    message = str(info.value)
    assert str(path) in message and f"task {task!r}" in message
    assert "site 'ee'" in message, "every task reads the end effector from site 'ee'"
    assert ("body 'puck'" if task == "fork" else "equality 'grasp_red'") in message
    assert f"scenes/{task}.xml" in message, "the message points at the bundled scene to copy"


@pytest.mark.parametrize("task", TASK_NAMES)
def test_a_users_copy_of_the_bundled_scene_with_a_decorative_box_and_new_colours_loads_and_steps(task: str, tmp_path: Path) -> None:
    path = users_copy(task, tmp_path, lambda xml: xml.replace("<worldbody>", f"<worldbody>{DECOR_BOX}", 1)
                      .replace('rgba="0.72 0.72 0.68 1"', 'rgba="0.3 0.5 0.3 1"'))  # fmt: skip
    env = make_env(task, scene=path)
    assert env.scene_file == path.resolve()
    assert mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_GEOM, "decor_box") >= 0
    obs, _ = env.reset(seed=0)
    expert = env.expert()
    expert.reset(seed=0)
    for _ in range(5):
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
    assert np.isfinite(obs["state"]).all() and not info["failure"]


def test_a_gripper_that_is_not_a_mocap_body_is_named(tmp_path: Path) -> None:
    path = users_copy("stack", tmp_path, lambda xml: xml)
    gripper = tmp_path / "include" / "gripper.xml"
    gripper.write_text(gripper.read_text().replace(' mocap="true"', ""))
    with pytest.raises(SceneError, match="body 'gripper' must be a mocap body"):
        make_env("stack", scene=path)


def test_fork_needs_the_puck_joints_first_and_the_flags_in_userdata(tmp_path: Path) -> None:
    extra = '<body name="spinner" pos="0.3 0.2 0.05"><joint name="spin" type="hinge"/><geom size="0.01"/></body>'
    path = users_copy("fork", tmp_path, lambda xml: xml.replace("<worldbody>", f"<worldbody>{extra}", 1)
                      .replace('<size nuserdata="2"/>', ""))  # fmt: skip
    with pytest.raises(SceneError) as info:
        make_env("fork", scene=path)
    assert "joint 'puck_x' must be joint 0" in str(info.value)
    assert 'nuserdata="2"' in str(info.value)


def test_a_render_camera_the_scene_lacks_is_named() -> None:
    with pytest.raises(SceneError, match="camera 'overhead'"):
        make_env("fork", render_camera=True, camera="overhead")


def test_check_scene_returns_the_absolute_path_of_a_good_scene(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    users_copy("fork", tmp_path, lambda xml: xml)
    monkeypatch.chdir(tmp_path)
    assert check_scene("fork", "my_fork.xml") == tmp_path / "my_fork.xml"
