"""Task name -> environment class, imported lazily so listing tasks stays cheap."""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

from capsviz.envs.base import CapsEnv

# name -> "module:Class" under capsviz.envs
_REGISTRY: dict[str, str] = {
    "fork": "fork:ForkEnv",
    "sequential": "sequential:SequentialEnv",
    "stack": "stack:StackEnv",
    "sort": "sort:SortEnv",
}
TASKS: tuple[str, ...] = tuple(_REGISTRY)


class UnknownTaskError(ValueError):
    """A task name that is not in ``TASKS``; the message lists the valid ones."""


def env_class(task: str) -> type[CapsEnv]:
    """The environment class registered as ``task``."""
    if task not in _REGISTRY:
        raise UnknownTaskError(f"unknown task {task!r}; valid tasks: {', '.join(TASKS)}")
    module_name, class_name = _REGISTRY[task].split(":")
    module = importlib.import_module(f"capsviz.envs.{module_name}")
    return getattr(module, class_name)


def is_external(task: str) -> bool:
    """``task`` names an environment capsviz did not write: ``module:factory`` or a registered gymnasium id
    (``capsviz.envs.external.ExternalEnv``), not a bundled task."""
    from capsviz.factories import gym_ids, is_factory_spec

    return task not in _REGISTRY and (is_factory_spec(task) or task in gym_ids())


def make_env(task: str, **kwargs: Any) -> CapsEnv:
    """Build the ``task`` environment; ``kwargs`` go to ``CapsEnv.__init__`` (render_camera, camera, image_size, scene).
    An external ``task`` (``is_external``) is made by ``ExternalEnv`` (which raises ``FactoryError``)."""
    if is_external(task):
        from capsviz.envs.external import ExternalEnv

        return ExternalEnv(task, **kwargs)  # type: ignore[return-value]  # the interface the loop drives
    return env_class(task)(**kwargs)


def scene_file(task: str, scene: str | Path | None = None) -> Path:
    """The scene file episodes of ``task`` run in: ``scene``, the bundled scene, or an external env's compiled model."""
    if is_external(task):
        env = make_env(task)
        env.close()
        return env.scene_file
    return env_class(task).scene_file_for(scene)


def check_scene(task: str, scene: str | Path) -> Path:
    """Load ``scene`` as ``task``'s scene and check it has the parts the task uses; returns its absolute path.

    Raises:
        UnknownTaskError: ``task`` is not in ``TASKS``.
        SceneError: the file does not load, or lacks a part the task uses (the message names them).
    """
    env = make_env(task, scene=scene)
    env.close()
    return env.scene_file
