"""capsviz tasks: short MuJoCo episodes with natural-language instructions and scripted experts.

``make_env(task, **kwargs)`` builds one; ``TASKS`` lists the names; ``check_scene(task, path)`` checks a
user's scene file for a task. See ``base.CapsEnv`` for the API.
"""

from __future__ import annotations

import capsviz.sim  # noqa: F401  # first: it picks the headless GL backend before mujoco is imported

from capsviz.envs.base import CapsEnv, Expert, Obs, Progress, SceneCheck
from capsviz.envs.registry import TASKS, UnknownTaskError, check_scene, env_class, is_external, make_env, scene_file

__all__ = ["TASKS", "CapsEnv", "Expert", "Obs", "Progress", "SceneCheck", "UnknownTaskError", "check_scene", "env_class", "is_external", "make_env", "scene_file"]
