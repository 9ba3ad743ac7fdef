"""Checks shared by the commands that run a bundled task under a decoding method."""

from __future__ import annotations


def task_method_error(task: str, method: str | None = None) -> str | None:
    """The one-line complaint about an unknown task or method preset, or None when both are known."""
    from capsviz.caps import PRESETS
    from capsviz.envs import TASKS

    if task not in TASKS:
        return f"unknown task {task!r}; valid tasks: {', '.join(TASKS)}"
    if method is not None and method not in PRESETS:
        return f"unknown method {method!r}; choose from {', '.join(PRESETS)}"
    return None
