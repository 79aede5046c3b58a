"""A generic MuJoCo → viser converter: every visual geom of an `MjModel` as a viser mesh.

The viewer shows the robot, table and task objects from the *same* `MjModel` the simulator steps,
so nothing is modelled twice. Each geom becomes one triangle mesh built here from its type and
size (MuJoCo's conventions: box half-extents; sphere radius; capsule/cylinder radius and
half-length along the geom's z; ellipsoid semi-axes; plane half-extents in x, y, 0 = infinite) or,
for mesh geoms, from `model.mesh_vert` / `mesh_face` (stored in the geom frame after compilation).
Poses come from `MjData.geom_xpos` / `geom_xmat` after `mj_kinematics`, so any model works.
Height fields and SDF geoms are skipped (reported by `MujocoLayer.skipped`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dtlib.core.se3 import mat_to_quat

# mjtGeom values (mujoco.mjtGeom), spelled out so the primitives need no mujoco import.
GEOM_PLANE, GEOM_HFIELD, GEOM_SPHERE, GEOM_CAPSULE, GEOM_ELLIPSOID, GEOM_CYLINDER, GEOM_BOX, GEOM_MESH = range(8)
GEOM_NAMES = {GEOM_PLANE: "plane", GEOM_SPHERE: "sphere", GEOM_CAPSULE: "capsule", GEOM_ELLIPSOID: "ellipsoid",
              GEOM_CYLINDER: "cylinder", GEOM_BOX: "box", GEOM_MESH: "mesh"}
INFINITE_PLANE_HALF = 1.0  # m, half-extent drawn for a MuJoCo plane of size 0 (infinite)
DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], dtype=np.float32)  # MuJoCo's default geom rgba


def _uv_sphere(radius: float, n: int, z_shift: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A UV sphere; with `z_shift` > 0 the upper half moves up and the lower half down (a capsule)."""
    rings, segs = n, 2 * n
    theta = np.linspace(0.0, math.pi, rings + 1)  # from +z to -z
    phi = np.linspace(0.0, 2 * math.pi, segs, endpoint=False)
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    v = np.stack([radius * st * np.cos(phi), radius * st * np.sin(phi), radius * ct + 0 * phi], -1)
    if z_shift:
        # duplicate the equator ring so the two hemispheres join with a straight wall
        half = rings // 2
        top, bottom = v[: half + 1].copy(), v[half:].copy()
        top[..., 2] += z_shift
        bottom[..., 2] -= z_shift
        v = np.concatenate([top, bottom], 0)
        rings += 1
    verts = v.reshape(-1, 3)
    faces = []
    for i in range(rings):
        for j in range(segs):
            a, b = i * segs + j, i * segs + (j + 1) % segs
            c, d = a + segs, b + segs
            faces += [(a, c, b), (b, c, d)]
    return verts, np.asarray(faces, dtype=np.uint32)


def _cylinder(radius: float, half: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    phi = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    ring = np.stack([radius * np.cos(phi), radius * np.sin(phi)], -1)
    top = np.c_[ring, np.full(n, half)]
    bottom = np.c_[ring, np.full(n, -half)]
    verts = np.vstack([top, bottom, [[0, 0, half], [0, 0, -half]]])
    ct, cb = 2 * n, 2 * n + 1
    faces = []
    for j in range(n):
        k = (j + 1) % n
        faces += [(j, n + j, k), (k, n + j, n + k), (ct, j, k), (cb, n + k, n + j)]
    return verts, np.asarray(faces, dtype=np.uint32)


def _box(half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
    verts = signs * np.asarray(half, dtype=float)
    # vertex index = 4·(x>0) + 2·(y>0) + (z>0); two outward triangles per face
    faces = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1),
             (2, 3, 7), (2, 7, 6), (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3)]
    return verts, np.asarray(faces, dtype=np.uint32)


def primitive_mesh(geom_type: int, size: np.ndarray, n: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``(V, 3)`` (geom frame, m) and triangles ``(F, 3)`` of a MuJoCo primitive geom.

    `size` is MuJoCo's `geom_size` row; `n` sets the tessellation of round shapes.
    """
    size = np.asarray(size, dtype=float)
    if size.shape != (3,) or not np.isfinite(size).all() or (size < 0).any():
        raise ValueError(f"size must be a finite non-negative (3,) geom_size row, got {size}")
    if not isinstance(n, int) or n < 3:
        raise ValueError(f"n must be an integer ≥ 3, got {n!r}")
    if geom_type == GEOM_BOX:
        return _box(size)
    if geom_type == GEOM_SPHERE:
        return _uv_sphere(size[0], n)
    if geom_type == GEOM_ELLIPSOID:
        v, f = _uv_sphere(1.0, n)
        return v * size, f
    if geom_type == GEOM_CAPSULE:
        return _uv_sphere(size[0], n if n % 2 == 0 else n + 1, z_shift=size[1])
    if geom_type == GEOM_CYLINDER:
        return _cylinder(size[0], size[1], 2 * n)
    if geom_type == GEOM_PLANE:
        hx = size[0] if size[0] > 0 else INFINITE_PLANE_HALF
        hy = size[1] if size[1] > 0 else INFINITE_PLANE_HALF
        verts = np.array([[-hx, -hy, 0.0], [hx, -hy, 0.0], [hx, hy, 0.0], [-hx, hy, 0.0]])
        return verts, np.array([[0, 1, 2], [0, 2, 3]], dtype=np.uint32)
    raise ValueError(f"geom_type must be one of {sorted(GEOM_NAMES)} except mesh for a primitive, got {geom_type}")


def geom_mesh(model, geom_id: int) -> tuple[np.ndarray, np.ndarray]:
    """Triangle mesh of geom `geom_id` of `model` in its own frame (primitive or mesh asset)."""
    gtype = int(model.geom_type[geom_id])
    if gtype == GEOM_MESH:
        m = int(model.geom_dataid[geom_id])
        v0, nv = int(model.mesh_vertadr[m]), int(model.mesh_vertnum[m])
        f0, nf = int(model.mesh_faceadr[m]), int(model.mesh_facenum[m])
        return (np.asarray(model.mesh_vert[v0 : v0 + nv], dtype=float),
                np.asarray(model.mesh_face[f0 : f0 + nf], dtype=np.uint32))
    return primitive_mesh(gtype, model.geom_size[geom_id])


def geom_rgba(model, geom_id: int) -> np.ndarray:
    """The colour MuJoCo draws geom `geom_id` with: its material's unless its own rgba was set."""
    rgba = np.asarray(model.geom_rgba[geom_id], dtype=np.float32)
    mat = int(model.geom_matid[geom_id])
    if mat >= 0 and np.allclose(rgba, DEFAULT_RGBA):
        rgba = np.asarray(model.mat_rgba[mat], dtype=np.float32)
    return rgba


@dataclass
class _Geom:
    geom_id: int  # index into the model's geoms
    handle: object  # the viser MeshHandle


class MujocoLayer:
    """All visual geoms of `model` under the scene node `root`; `update(data)` re-poses them.

    `groups` are the geom groups drawn (MuJoCo's viewer shows 0, 1 and 2 by default); geoms with
    alpha 0 are left out.
    """

    def __init__(self, server, model, root: str = "/mujoco", groups: tuple[int, ...] = (0, 1, 2)) -> None:
        self.root = root
        self.geoms: list[_Geom] = []
        self.skipped: list[str] = []
        for g in range(model.ngeom):
            gtype = int(model.geom_type[g])
            name = model.geom(g).name or f"geom{g}"
            rgba = geom_rgba(model, g)
            if int(model.geom_group[g]) not in groups or rgba[3] <= 0:
                continue
            if gtype not in GEOM_NAMES:
                self.skipped.append(f"{name} (type {gtype})")
                continue
            verts, faces = geom_mesh(model, g)
            handle = server.scene.add_mesh_simple(
                f"{root}/{g:03d}_{name}", verts, faces, color=tuple(int(255 * c) for c in rgba[:3]),
                opacity=None if rgba[3] >= 1 else float(rgba[3]),
                flat_shading=gtype in (GEOM_BOX, GEOM_MESH, GEOM_PLANE),
                side="double" if gtype == GEOM_PLANE else "front",
                cast_shadow=False, receive_shadow=False,
            )
            self.geoms.append(_Geom(g, handle))

    def update(self, data) -> None:
        """Pose every geom from `data.geom_xpos` / `geom_xmat` (call `mj_kinematics` first)."""
        for geom in self.geoms:
            geom.handle.position = np.asarray(data.geom_xpos[geom.geom_id], dtype=float)
            geom.handle.wxyz = mat_to_quat(np.reshape(data.geom_xmat[geom.geom_id], (3, 3)))

    def set_visible(self, visible: bool) -> None:
        for geom in self.geoms:
            geom.handle.visible = visible
