"""Scenes: every bundled MJCF loads; broken or missing files fail with one clear SceneError."""

from __future__ import annotations

from pathlib import Path

import mujoco
import pytest

from capsviz.sim import SCENES_DIR, SceneError, load_mjcf, scene_path

SCENES = sorted(SCENES_DIR.glob("*.xml"))


def test_scene_dir_holds_the_task_scenes() -> None:
    assert {p.stem for p in SCENES} >= {"fork", "sequential", "stack"}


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
