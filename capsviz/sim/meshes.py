"""MuJoCo geoms as triangle meshes (trimesh), for any viewer: Rerun's sink and the viser view share them."""

from __future__ import annotations

import mujoco
import numpy as np
import trimesh

_PLANE_HALF_EXTENT = 1.0
"""Half extent (m) drawn for an infinite MJCF plane (size 0)."""
_MAX_VISIBLE_GROUP = 2
"""MuJoCo's viewer shows geom groups 0-2 by default; higher groups are usually collision geometry."""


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


def visible_geoms(model: mujoco.MjModel) -> list[int]:
    """Geoms a viewer draws: groups 0-2 (MuJoCo's default), not fully transparent, of a drawable type."""
    return [
        geom for geom in range(model.ngeom)
        if int(model.geom_group[geom]) <= _MAX_VISIBLE_GROUP and model.geom_rgba[geom][3] > 0.0
        and int(model.geom_type[geom]) != mujoco.mjtGeom.mjGEOM_HFIELD
    ]  # fmt: skip


_TEXROLE_RGB = int(mujoco.mjtTextureRole.mjTEXROLE_RGB)
_TEXTURE_2D = int(mujoco.mjtTexture.mjTEXTURE_2D)


def geom_texture(model: mujoco.MjModel, geom: int) -> tuple[trimesh.Trimesh, np.ndarray, np.ndarray] | None:
    """``(mesh, uv, image)`` of a textured geom: a mesh asset with texture coordinates, or a plane, whose
    material has a 2-D colour texture; None otherwise (the geom is drawn in ``geom_rgba``).

    ``mesh`` has one vertex per face corner (``[3F, 3]`` metres, faces ``[F, 3]``), ``uv`` is ``[3F, 2]``
    float32 texture coordinates of those vertices, ``image`` the ``[H, W, C]`` uint8 texture (C 3 or 4)."""
    mat = int(model.geom_matid[geom])
    if mat < 0:
        return None
    tex = int(model.mat_texid[mat, _TEXROLE_RGB])
    if tex < 0 or int(model.tex_type[tex]) != _TEXTURE_2D:
        return None
    kind = int(model.geom_type[geom])
    if kind == mujoco.mjtGeom.mjGEOM_MESH:
        mesh_id = int(model.geom_dataid[geom])
        t0, nt = int(model.mesh_texcoordadr[mesh_id]), int(model.mesh_texcoordnum[mesh_id])
        if t0 < 0 or nt == 0:
            return None
        v0, f0, nf = int(model.mesh_vertadr[mesh_id]), int(model.mesh_faceadr[mesh_id]), int(model.mesh_facenum[mesh_id])
        corners = model.mesh_vert[v0 + model.mesh_face[f0 : f0 + nf].reshape(-1)]  # vertex and texcoord indices differ
        uv = model.mesh_texcoord[t0 + model.mesh_facetexcoord[f0 : f0 + nf].reshape(-1)]
    elif kind == mujoco.mjtGeom.mjGEOM_PLANE:
        plane = geom_mesh(model, geom)
        if plane is None:
            return None
        corners = np.asarray(plane.vertices)[np.asarray(plane.faces).reshape(-1)]
        half = np.maximum(np.abs(corners[:, :2]).max(axis=0), 1e-9)
        uv = (corners[:, :2] / half + 1.0) * 0.5 * model.mat_texrepeat[mat]  # the texture repeated texrepeat times
    else:
        return None
    mesh = trimesh.Trimesh(vertices=corners, faces=np.arange(len(corners)).reshape(-1, 3), process=False)
    width, height, channels = int(model.tex_width[tex]), int(model.tex_height[tex]), int(model.tex_nchannel[tex])
    adr = int(model.tex_adr[tex])
    image = np.asarray(model.tex_data[adr : adr + width * height * channels], np.uint8).reshape(height, width, channels)
    return mesh, np.asarray(uv, np.float32), image[..., :4] if channels >= 3 else np.repeat(image[..., :1], 3, axis=2)
