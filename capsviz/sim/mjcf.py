"""Load MJCF scene files into ``mujoco.MjModel`` with a single, clear error type."""

from __future__ import annotations

import copy
import math
import os
import warnings
from pathlib import Path

import mujoco

# The repository's hand-written scenes (``scenes/*.xml``; fragments they include live in scenes/include/).
SCENES_DIR: Path = Path(__file__).resolve().parents[2] / "scenes"


class SceneError(ValueError):
    """An MJCF file could not be loaded. The message names the file and gives MuJoCo's reason."""


def load_mjcf(path: str | Path) -> mujoco.MjModel:
    """Compile the MJCF file at ``path`` (or load a compiled model, ``.mjb``: ``capsviz.sim.save_compiled``).

    Raises:
        SceneError: the file is missing, is not a file, MuJoCo rejects it (XML or model error), or its
            timestep is not a finite positive number.
    """
    path = Path(path).expanduser()
    if not path.is_file():
        reason = "no such file" if not path.exists() else "not a file"
        raise SceneError(f"cannot load MJCF scene {path}: {reason}")
    # MuJoCo's own warnings (e.g. "XML contains a 'NaN'") would print and write MUJOCO_LOG.TXT in the working
    # directory; collected here, they are dropped with a refused scene and re-issued as Python warnings otherwise.
    noted: list[str] = []
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(noted.append)
    try:
        model = copy.copy(_compiled(str(path.resolve()), path.stat().st_mtime_ns, path.stat().st_size))
    except Exception as exc:  # mujoco raises ValueError for XML and compile errors; keep any other too
        message = str(exc).strip() or type(exc).__name__
        raise SceneError(f"cannot load MJCF scene {path}: {message}") from exc
    finally:
        mujoco.set_mju_user_warning(previous)
    timestep = float(model.opt.timestep)
    if not (math.isfinite(timestep) and timestep > 0):  # MuJoCo compiles both, then steps nothing or NaN
        raise SceneError(f"cannot load MJCF scene {path}: <option timestep> must be a finite number > 0 (got {timestep:g}); "
                         "the bundled scenes use 0.005")  # fmt: skip
    for message in noted:
        warnings.warn(f"MuJoCo, loading {path}: {message}", stacklevel=2)
    return model


_CACHE: dict[tuple[str, int, int], mujoco.MjModel] = {}


def _compiled(path: str, mtime_ns: int, size: int) -> mujoco.MjModel:
    """The compiled model of a scene file as it is now (keyed by its modification time and size): compiling
    the XML costs far more than copying the model, and branching makes an environment per branch."""
    key = (path, mtime_ns, size)
    model = _CACHE.get(key)
    if model is None:
        load = mujoco.MjModel.from_binary_path if path.endswith(COMPILED_SUFFIX) else mujoco.MjModel.from_xml_path
        model = _CACHE[key] = load(path)
    return model


COMPILED_SUFFIX = ".mjb"
"""A compiled MuJoCo model (``mj_saveModel``): meshes and textures inside, no asset paths to resolve."""


def save_compiled(model: mujoco.MjModel, directory: str | Path) -> Path:
    """Write ``model`` as ``<directory>/<model_hash>.mjb`` (once per distinct model) and return the path: the
    scene file of an environment that was not loaded from an MJCF file capsviz can read back (a user's
    gymnasium env, an ``MjModel`` built in code), for the sinks and viewers that load scenes by path."""
    from capsviz.sim.lookahead import model_hash

    directory = Path(directory).expanduser()
    path = directory / f"{model_hash(model)}{COMPILED_SUFFIX}"
    if not path.is_file():
        directory.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp-{os.getpid()}")
        mujoco.mj_saveModel(model, str(tmp), None)
        os.replace(tmp, path)
    return path.resolve()


def scene_path(name: str) -> Path:
    """Path of a bundled scene by file stem, e.g. ``scene_path("fork")`` -> ``scenes/fork.xml``."""
    return SCENES_DIR / f"{name}.xml"
