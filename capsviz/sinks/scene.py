"""The MuJoCo scene as static Rerun meshes: every visible geom converted with trimesh, logged once (a
textured mesh asset or plane with its texture image and coordinates).

Geoms hang under their body's entity (``/world/bodies/<body>/<geom>``) with a static local transform, so
the per-step body transforms the sink sends move them.
"""

from __future__ import annotations

import functools

import mujoco
import numpy as np
import rerun as rr

from capsviz.sim.meshes import geom_mesh, geom_rgba, geom_texture, visible_geoms
from capsviz.trace.schema import WORLD, body_paths, part


@functools.cache
def scene_model(scene: str) -> mujoco.MjModel:
    """The compiled MJCF ``scene`` (one per file for the process: meshes are converted once per model)."""
    from capsviz.sim import load_mjcf

    return load_mjcf(scene)


def log_scene(rec: rr.RecordingStream, model: mujoco.MjModel, body_names: tuple[str, ...]) -> list[str]:
    """Log the world frame and every visible geom of ``model`` as static data; returns the body entity paths.

    Call once per recording. Body 0 (the world body) stays at the identity; the others get their
    transforms from the sink every step. The converted meshes are cached per model.
    """
    paths = body_paths(body_names)
    rec.log(WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    for path, transform, mesh in _scene_archetypes(model, tuple(paths)):
        rec.log(path, transform, mesh, static=True)
    return paths


_CACHE: dict[tuple[int, tuple[str, ...]], list[tuple[str, rr.Transform3D, rr.Mesh3D]]] = {}


def _scene_archetypes(model: mujoco.MjModel, paths: tuple[str, ...]) -> list[tuple[str, rr.Transform3D, rr.Mesh3D]]:
    """(entity path, local transform, mesh) of every visible geom; built once per model object."""
    key = (id(model), paths)
    if key in _CACHE:
        return _CACHE[key]
    out = []
    used: set[str] = set()
    for geom in visible_geoms(model):
        textured = geom_texture(model, geom)
        mesh = textured[0] if textured is not None else geom_mesh(model, geom)
        if mesh is None:
            continue
        body = int(model.geom_bodyid[geom])
        path = f"{paths[body]}/{part(model.geom(geom).name, f'geom_{geom}')}"
        if path in used:
            path = f"{path}_{geom}"
        used.add(path)
        w, x, y, z = model.geom_quat[geom]
        transform = rr.Transform3D(translation=model.geom_pos[geom], quaternion=[x, y, z, w])
        texture = {} if textured is None else {"vertex_texcoords": textured[1], "albedo_texture": textured[2]}
        archetype = rr.Mesh3D(
            vertex_positions=np.asarray(mesh.vertices, np.float32),
            triangle_indices=np.asarray(mesh.faces, np.uint32),
            vertex_normals=np.asarray(mesh.vertex_normals, np.float32),
            albedo_factor=geom_rgba(model, geom) if textured is None else (255, 255, 255, 255),
            **texture,
        )
        out.append((path, transform, archetype))
    _CACHE[key] = out
    return out
