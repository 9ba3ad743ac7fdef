"""The MuJoCo scene as static Rerun meshes: every visible geom converted with trimesh, logged once.

Geoms hang under their body's entity (``/world/bodies/<body>/<geom>``) with a static local transform, so
the per-step body transforms the sink sends move them.
"""

from __future__ import annotations

import functools

import mujoco
import numpy as np
import rerun as rr
import trimesh

from capsviz.sinks.schema import WORLD, body_paths, part

_PLANE_HALF_EXTENT = 1.0
"""Half extent (m) drawn for an infinite MJCF plane (size 0)."""
_MAX_VISIBLE_GROUP = 2
"""MuJoCo's viewer shows geom groups 0-2 by default; higher groups are usually collision geometry."""


@functools.cache
def scene_model(scene: str) -> mujoco.MjModel:
    """The compiled MJCF ``scene`` (one per file for the process: meshes are converted once per model)."""
    from capsviz.sim import load_mjcf

    return load_mjcf(scene)


def geom_mesh(model: mujoco.MjModel, geom: int) -> trimesh.Trimesh | None:
    """Triangle mesh of ``geom`` in its own frame (metres), or None for types we do not draw (height fields)."""
    kind = int(model.geom_type[geom])
    size = model.geom_size[geom]
    g = mujoco.mjtGeom
    if kind == g.mjGEOM_BOX:
        return trimesh.creation.box(extents=2.0 * size)
    if kind == g.mjGEOM_SPHERE:
        return trimesh.creation.icosphere(subdivisions=2, radius=float(size[0]))
    if kind == g.mjGEOM_CAPSULE:
        return trimesh.creation.capsule(height=2.0 * float(size[1]), radius=float(size[0]), count=[16, 16])
    if kind == g.mjGEOM_CYLINDER:
        return trimesh.creation.cylinder(radius=float(size[0]), height=2.0 * float(size[1]), sections=24)
    if kind == g.mjGEOM_ELLIPSOID:
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        mesh.apply_scale(size)
        return mesh
    if kind == g.mjGEOM_PLANE:
        hx = float(size[0]) or _PLANE_HALF_EXTENT
        hy = float(size[1]) or _PLANE_HALF_EXTENT
        return trimesh.Trimesh(vertices=[[-hx, -hy, 0], [hx, -hy, 0], [hx, hy, 0], [-hx, hy, 0]], faces=[[0, 1, 2], [0, 2, 3]])
    if kind == g.mjGEOM_MESH:
        mesh_id = int(model.geom_dataid[geom])
        v0, nv = int(model.mesh_vertadr[mesh_id]), int(model.mesh_vertnum[mesh_id])
        f0, nf = int(model.mesh_faceadr[mesh_id]), int(model.mesh_facenum[mesh_id])
        return trimesh.Trimesh(vertices=model.mesh_vert[v0 : v0 + nv], faces=model.mesh_face[f0 : f0 + nf], process=False)
    return None


def geom_rgba(model: mujoco.MjModel, geom: int) -> np.ndarray:
    """``[4]`` uint8 colour of ``geom`` (its material's colour when it has one)."""
    mat = int(model.geom_matid[geom])
    rgba = model.mat_rgba[mat] if mat >= 0 else model.geom_rgba[geom]
    return (np.clip(rgba, 0.0, 1.0) * 255).astype(np.uint8)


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
    for geom in range(model.ngeom):
        if int(model.geom_group[geom]) > _MAX_VISIBLE_GROUP or model.geom_rgba[geom][3] == 0.0:
            continue
        mesh = geom_mesh(model, geom)
        if mesh is None:
            continue
        body = int(model.geom_bodyid[geom])
        path = f"{paths[body]}/{part(model.geom(geom).name, f'geom_{geom}')}"
        if path in used:
            path = f"{path}_{geom}"
        used.add(path)
        w, x, y, z = model.geom_quat[geom]
        transform = rr.Transform3D(translation=model.geom_pos[geom], quaternion=[x, y, z, w])
        archetype = rr.Mesh3D(
            vertex_positions=np.asarray(mesh.vertices, np.float32),
            triangle_indices=np.asarray(mesh.faces, np.uint32),
            vertex_normals=np.asarray(mesh.vertex_normals, np.float32),
            albedo_factor=geom_rgba(model, geom),
        )
        out.append((path, transform, archetype))
    _CACHE[key] = out
    return out
