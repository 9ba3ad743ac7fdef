"""capsviz tasks: short MuJoCo episodes with natural-language instructions and scripted experts.

``make_env(task, **kwargs)`` builds one; ``TASKS`` lists the names. See ``base.CapsEnv`` for the API.
"""

from __future__ import annotations

import capsviz.sim  # noqa: F401  # first: it picks the headless GL backend before mujoco is imported

from capsviz.envs.base import CapsEnv, Expert, Obs, Progress
from capsviz.envs.registry import TASKS, UnknownTaskError, env_class, make_env

__all__ = ["TASKS", "CapsEnv", "Expert", "Obs", "Progress", "UnknownTaskError", "env_class", "make_env"]
