"""The MuJoCo scene in viser: a handful of batched mesh nodes, whose instance poses move every step.

Thousands of scene nodes choke viser's client, so geoms are not one node each: geoms with the same mesh
(type, size, mesh asset) and colour share one ``add_batched_meshes_trimesh`` node, one instance per geom.
A step update sends only the instances' positions and orientations.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import trimesh
import viser

from capsviz.sim.meshes import geom_mesh, geom_rgba, geom_texture, visible_geoms


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of ``[..., 4]`` quaternions (w, x, y, z)."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)  # fmt: skip


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate ``[..., 3]`` vectors by ``[..., 4]`` unit quaternions (w, x, y, z)."""
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


@dataclass(frozen=True)
class _Batch:
    handle: viser.BatchedGlbHandle
    geoms: np.ndarray
    """``[G]`` geom ids drawn by this node, in instance order."""


class MjcfScene:
    """Every visible geom of ``model`` under ``root`` in ``server``'s scene; ``set_pose`` moves them.

    Args:
        server: the viser server.
        model: the compiled MJCF.
        root: scene-tree prefix (two scenes side by side use two roots).
        offset: ``[3]`` world translation of this copy of the scene, metres.
    """

    def __init__(self, server: viser.ViserServer, model: mujoco.MjModel, root: str = "/scene",
                 offset: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:  # fmt: skip
        self.model, self.root = model, root
        self.offset = np.asarray(offset, np.float64)
        self._geom_body = model.geom_bodyid.copy()
        self._geom_pos = model.geom_pos.copy()
        self._geom_quat = model.geom_quat.copy()
        groups: dict[tuple, list[int]] = {}
        meshes: dict[tuple, object] = {}
        for geom in visible_geoms(model):
            key = (int(model.geom_type[geom]), tuple(np.round(model.geom_size[geom], 6)), int(model.geom_dataid[geom]),
                   tuple(geom_rgba(model, geom)), int(model.geom_matid[geom]))  # fmt: skip
            if key not in meshes:
                textured = geom_texture(model, geom)
                mesh = textured[0] if textured is not None else geom_mesh(model, geom)
                if mesh is None:
                    continue
                if textured is not None:
                    from PIL import Image

                    mesh.visual = trimesh.visual.TextureVisuals(uv=textured[1], image=Image.fromarray(textured[2]))
                else:
                    mesh.visual.face_colors = np.tile(geom_rgba(model, geom), (len(mesh.faces), 1))
                meshes[key] = mesh
            groups.setdefault(key, []).append(geom)
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        body_pos, body_quat = data.xpos.copy(), data.xquat.copy()
        self._batches: list[_Batch] = []
        for index, (key, geoms) in enumerate(groups.items()):
            ids = np.asarray(geoms)
            pos, quat = self._geom_world(ids, body_pos, body_quat)
            handle = server.scene.add_batched_meshes_trimesh(f"{root}/geoms_{index}", meshes[key], batched_wxyzs=quat,
                                                             batched_positions=pos, lod="off")  # fmt: skip
            self._batches.append(_Batch(handle, ids))

    @property
    def node_count(self) -> int:
        """Scene nodes this scene uses (one per distinct geom mesh)."""
        return len(self._batches)

    def _geom_world(self, geoms: np.ndarray, body_pos: np.ndarray, body_quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        bodies = self._geom_body[geoms]
        bq = body_quat[bodies]
        pos = body_pos[bodies] + quat_rotate(bq, self._geom_pos[geoms]) + self.offset
        quat = quat_mul(bq, self._geom_quat[geoms])
        return pos.astype(np.float32), quat.astype(np.float32)

    def set_pose(self, body_pos: np.ndarray, body_quat: np.ndarray) -> None:
        """Move every geom to the bodies' world poses: ``body_pos [nbody, 3]`` (m), ``body_quat [nbody, 4]`` (w, x, y, z)."""
        for batch in self._batches:
            pos, quat = self._geom_world(batch.geoms, body_pos, body_quat)
            batch.handle.batched_positions = pos
            batch.handle.batched_wxyzs = quat
