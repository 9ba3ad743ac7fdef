"""A user's own pieces by name: ``--env`` (a registered gymnasium id or ``module:factory``) and ``--policy``
(``module:factory``, a callable returning a ``TokenModel``), loaded and checked in one place.

Every backend that runs a user's episodes (the local control loop, a worker process, a Ray actor) loads them
through ``load_env`` and ``load_policy_for`` (``load_token_model``), so a factory that fails, returns the wrong type, or an env
without MuJoCo ``model``/``data`` gets the same one-line ``FactoryError`` everywhere.
"""

from __future__ import annotations

import importlib
import os
import re
import sys
from collections.abc import Callable
from typing import Any

_FACTORY = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*(\.[A-Za-z_]\w*)*$")


class FactoryError(ValueError):
    """A user's env or policy could not be loaded or is not usable; the message is one line naming it and the fix."""


def is_factory_spec(spec: str) -> bool:
    """``spec`` has the form ``module:attribute`` (``package.module:make_env``)."""
    return bool(_FACTORY.match(spec))


def resolve_factory(spec: str, flag: str) -> Callable[[], Any]:
    """The callable named by ``module:attribute``; ``flag`` (``--env``, ``--policy``) names it in errors."""
    if not is_factory_spec(spec):
        raise FactoryError(f"{flag} {spec!r} is not of the form module:factory (e.g. my_robot.envs:make_env)")
    module_name, attribute = spec.split(":")
    if "" not in sys.path and os.getcwd() not in sys.path:  # the console script lacks it; `python -m` has it
        sys.path.insert(0, os.getcwd())
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        missing = f"module {exc.name!r} is not installed" if exc.name != module_name else f"no module {module_name!r}"
        raise FactoryError(f"{flag} {spec}: {missing} on the Python path or in {os.getcwd()}; install it, or run from the directory that holds it") from None
    except Exception as exc:  # noqa: BLE001 - the user's module raised while importing: say what, in one line
        raise FactoryError(f"{flag} {spec}: importing {module_name} failed: {_first_line(exc)}") from None
    target: Any = module
    for part in attribute.split("."):
        if not hasattr(target, part):
            raise FactoryError(f"{flag} {spec}: module {module_name} has no attribute {attribute!r}")
        target = getattr(target, part)
    if not callable(target):
        raise FactoryError(f"{flag} {spec}: {attribute} is a {type(target).__name__}, not a callable factory")
    return target


def call_factory(factory: Callable[[], Any], spec: str, flag: str, **kwargs: Any) -> Any:
    """``factory(**kwargs)``, any exception it raises turned into one ``FactoryError`` line."""
    try:
        return factory(**kwargs)
    except Exception as exc:  # noqa: BLE001 - the user's code failed: one line naming the factory
        raise FactoryError(f"{flag} {spec}: the factory raised {_first_line(exc)}") from None


def gym_ids() -> set[str]:
    """The environment ids registered with gymnasium (its own MuJoCo tasks among them)."""
    import gymnasium

    return set(gymnasium.registry)


def load_env(spec: str) -> Any:
    """A gymnasium environment from ``spec``: ``module:factory`` (called with no arguments) or a registered
    gymnasium id (``gymnasium.make``). Its ``unwrapped`` must hold MuJoCo ``model`` and ``data``
    (``mujoco_of`` checks).

    Raises:
        FactoryError: unknown id, a factory that cannot be imported or raises, or not a MuJoCo environment.
    """
    import gymnasium

    if is_factory_spec(spec):
        env = call_factory(resolve_factory(spec, "--env"), spec, "--env")
    elif spec in gym_ids():
        try:
            env = gymnasium.make(spec)
        except Exception as exc:  # noqa: BLE001 - a registered env whose dependencies are missing, say
            raise FactoryError(f"--env {spec}: gymnasium.make failed: {_first_line(exc)}") from None
    else:
        close = [i for i in sorted(gym_ids()) if i.lower().split("-")[0] == spec.lower().split("-")[0]][:3]
        hint = f" (registered: {', '.join(close)})" if close else ""
        raise FactoryError(f"--env {spec!r} is neither module:factory nor a registered gymnasium id{hint}")
    if not (callable(getattr(env, "reset", None)) and callable(getattr(env, "step", None))):
        raise FactoryError(f"--env {spec}: the factory returned a {type(env).__name__}, not a gymnasium environment "
                           "(it needs reset() and step())")  # fmt: skip
    mujoco_of(env, f"--env {spec}")
    return env


def mujoco_of(env: Any, name: str = "the environment") -> tuple[Any, Any]:
    """``(MjModel, MjData)`` of ``env``: ``env.unwrapped.model``/``.data`` (or ``env.model``/``.data``).

    Raises:
        FactoryError: ``env`` holds no MuJoCo model and data there.
    """
    import mujoco

    for holder in (getattr(env, "unwrapped", env), env):
        model, data = getattr(holder, "model", None), getattr(holder, "data", None)
        if isinstance(model, mujoco.MjModel) and isinstance(data, mujoco.MjData):
            return model, data
    raise FactoryError(f"{name}: {type(getattr(env, 'unwrapped', env)).__name__} has no MuJoCo model/data; capsviz reads "
                       "env.unwrapped.model (mujoco.MjModel) and env.unwrapped.data (mujoco.MjData)")  # fmt: skip


def load_token_model(spec: str, **kwargs: Any) -> Any:
    """The ``TokenModel`` that the ``module:factory`` in ``spec`` returns (``kwargs`` go to the factory).

    Raises:
        FactoryError: the factory cannot be imported or raises, or returns no ``TokenModel``.
    """
    from capsviz.caps.errors import CapsInputError
    from capsviz.caps.model import check_model

    model = call_factory(resolve_factory(spec, "--policy"), spec, "--policy", **kwargs)
    try:
        check_model(model)
    except CapsInputError as exc:
        raise FactoryError(f"--policy {spec}: the factory returned a {type(model).__name__}, not a TokenModel: {exc}") from None
    return model


def load_policy_for(task: str, spec: str) -> Any:
    """The ``TokenModel`` of ``--policy spec`` (``module:factory``) ready for episodes of ``task`` (a bundled task or
    an ``--env``): an ``ExternalPolicy`` whose tokens decode to that env's actions. The env is made once to learn
    its action size, so that a broken env fails here, before anything runs or is written.

    Raises:
        FactoryError: the env or the policy cannot be loaded, or the policy's tokens do not fit the env's actions.
    """
    from capsviz.envs import TASKS, env_class
    from capsviz.policy.external import ExternalPolicy

    if task in TASKS:
        action_dim = env_class(task).action_dim
    else:
        from capsviz.envs.external import ExternalEnv

        env = ExternalEnv(task)
        action_dim = env.action_dim
        env.close()
    return ExternalPolicy(load_token_model(spec), action_dim, name=f"--policy {spec}")


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__
