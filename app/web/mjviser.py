"""Draw a MuJoCo world in viser from its MjModel and keep it in step with MjData.

Every visible geom of the model is drawn: meshes (decimated to a face budget so a
software-rendered browser keeps up), primitives (plane, sphere, capsule, ellipsoid,
cylinder, box), their material or geom colour and alpha. Translucent geoms (water, the
glass of a tank) are drawn with `add_mesh_simple(opacity=...)` because viser's trimesh path
drops alpha.

Geoms are grouped per body and colour into one mesh each, under one viser frame per moving
body, so a physics frame costs one pose update per moving body (grouped with
`server.atomic()`), not one per geom.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import fast_simplification
import mujoco
import numpy as np
import trimesh
import viser

# Geom groups drawn by MuJoCo's own viewer by default (mjvOption.geomgroup): visual geoms
# of Menagerie models are in group 2, collision geoms in 3.
DEFAULT_GEOM_GROUPS = (0, 1, 2)
# Faces left for all mesh geoms together after decimation. The Menagerie UR5e has about
# 122k; 30k halves the frame time of a SwiftShader browser and still looks like the arm.
DEFAULT_FACE_BUDGET = 30_000
# An infinite MuJoCo plane (size 0) is drawn with this half-extent, metres.
_INFINITE_PLANE_HALF = 2.0

_decimated_cache: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = {}


@dataclass
class _Body:
    body_id: int
    frame: viser.FrameHandle
    meshes: list[viser.MeshHandle] = field(default_factory=list)
    geoms: list[int] = field(default_factory=list)
    moving: bool = True
    last_pos: np.ndarray | None = None
    last_quat: np.ndarray | None = None


def geom_rgba(model: mujoco.MjModel, geom_id: int) -> np.ndarray:
    """(4,) float RGBA in [0, 1] of a geom: its material's colour if it has one."""
    matid = int(model.geom_matid[geom_id])
    # MuJoCo uses the material colour unless the geom sets its own rgba (the default is
    # 0.5 0.5 0.5 1); we cannot tell "set" from "default", so prefer the material.
    if matid >= 0:
        return np.asarray(model.mat_rgba[matid], dtype=np.float64)
    return np.asarray(model.geom_rgba[geom_id], dtype=np.float64)


def geom_trimesh(
    model: mujoco.MjModel, geom_id: int, face_ratio: float = 1.0
) -> trimesh.Trimesh | None:
    """The geom's surface in its body's frame, or None for types not drawn (hfield, sdf).

    Args:
        face_ratio: fraction of a mesh geom's faces to keep (decimation), in (0, 1].
    """
    gtype = int(model.geom_type[geom_id])
    size = np.asarray(model.geom_size[geom_id], dtype=np.float64)
    G = mujoco.mjtGeom
    if gtype == G.mjGEOM_PLANE:
        hx = size[0] if size[0] > 0 else _INFINITE_PLANE_HALF
        hy = size[1] if size[1] > 0 else _INFINITE_PLANE_HALF
        mesh = trimesh.Trimesh(
            vertices=[[-hx, -hy, 0], [hx, -hy, 0], [hx, hy, 0], [-hx, hy, 0]],
            faces=[[0, 1, 2], [0, 2, 3]],
            process=False,
        )
    elif gtype == G.mjGEOM_SPHERE:
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=size[0])
    elif gtype == G.mjGEOM_CAPSULE:
        mesh = trimesh.creation.capsule(height=2 * size[1], radius=size[0], count=[16, 16])
    elif gtype == G.mjGEOM_ELLIPSOID:
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        mesh.apply_scale(size)
    elif gtype == G.mjGEOM_CYLINDER:
        mesh = trimesh.creation.cylinder(radius=size[0], height=2 * size[1], sections=24)
    elif gtype == G.mjGEOM_BOX:
        mesh = trimesh.creation.box(extents=2 * size)
    elif gtype == G.mjGEOM_MESH:
        vertices, faces = _mesh_arrays(model, int(model.geom_dataid[geom_id]), face_ratio)
        mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    else:
        return None
    transform = np.eye(4)
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, model.geom_quat[geom_id])
    transform[:3, :3] = rot.reshape(3, 3)
    transform[:3, 3] = model.geom_pos[geom_id]
    mesh.apply_transform(transform)
    return mesh


def _mesh_arrays(
    model: mujoco.MjModel, mesh_id: int, face_ratio: float
) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) and faces (F, 3) of a MuJoCo mesh, decimated to `face_ratio`."""
    vadr, vnum = int(model.mesh_vertadr[mesh_id]), int(model.mesh_vertnum[mesh_id])
    fadr, fnum = int(model.mesh_faceadr[mesh_id]), int(model.mesh_facenum[mesh_id])
    vertices = np.asarray(model.mesh_vert[vadr : vadr + vnum], dtype=np.float64)
    faces = np.asarray(model.mesh_face[fadr : fadr + fnum], dtype=np.int64)
    if face_ratio >= 1.0 or fnum < 200:
        return vertices, faces
    key = (hashlib.sha1(vertices.tobytes() + faces.tobytes()).hexdigest(), round(face_ratio * 1000))
    if key not in _decimated_cache:
        _decimated_cache[key] = fast_simplification.simplify(vertices, faces, 1.0 - face_ratio)
    return _decimated_cache[key]


def drawn_geoms(
    model: mujoco.MjModel, geom_groups: tuple[int, ...] = DEFAULT_GEOM_GROUPS
) -> list[int]:
    """Ids of the geoms in the drawn groups (fully transparent ones are drawn once visible)."""
    return [g for g in range(model.ngeom) if int(model.geom_group[g]) in geom_groups]


class MjScene:
    """The geoms of an MjModel as viser scene nodes, updated from MjData.

    Args:
        server: the viser server to draw into.
        model: the MuJoCo model; its geoms are read once here.
        root: scene-tree prefix of every node this drawer makes.
        face_budget: total faces kept for mesh geoms after decimation.
        geom_groups: geom groups to draw.
        opacity: {geom name: opacity} drawn see-through in the browser only, whatever the
            model's alpha (the occluder: opaque to the robot's camera, translucent here so
            it does not hide the task from the person watching).
    """

    def __init__(
        self,
        server: viser.ViserServer,
        model: mujoco.MjModel,
        *,
        root: str = "/mujoco",
        face_budget: int = DEFAULT_FACE_BUDGET,
        geom_groups: tuple[int, ...] = DEFAULT_GEOM_GROUPS,
        opacity: dict[str, float] | None = None,
    ) -> None:
        self.server = server
        self.model = model
        self.root = root
        self._geoms = drawn_geoms(model, geom_groups)
        self._opacity: dict[int, float] = {}
        for name, alpha in (opacity or {}).items():
            geom = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
            if geom >= 0:
                self._opacity[geom] = float(alpha)
        self._rgba = self._colours()
        mesh_faces = sum(
            int(model.mesh_facenum[model.geom_dataid[g]])
            for g in self._geoms
            if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH
        )
        self.face_ratio = min(1.0, face_budget / mesh_faces) if mesh_faces else 1.0
        self.num_faces = 0
        self._bodies: dict[int, _Body] = {}
        by_body: dict[int, list[int]] = {}
        for g in self._geoms:
            by_body.setdefault(int(model.geom_bodyid[g]), []).append(g)
        with server.atomic():
            for body_id, geoms in by_body.items():
                self._bodies[body_id] = self._add_body(body_id, geoms)

    # ---- building -----------------------------------------------------------------------
    def _add_body(self, body_id: int, geoms: list[int]) -> _Body:
        model = self.model
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, body_id) or f"body{body_id}"
        frame = self.server.scene.add_frame(f"{self.root}/{body_id}_{_safe(name)}", show_axes=False)
        # Welded to the world and not a mocap body: its pose never changes.
        moving = not (int(model.body_weldid[body_id]) == 0 and int(model.body_mocapid[body_id]) < 0)
        body = _Body(body_id=body_id, frame=frame, geoms=geoms, moving=moving)
        self._add_meshes(body)
        return body

    def _add_meshes(self, body: _Body) -> None:
        # Group geoms by colour and shading so each body is a handful of meshes.
        groups: dict[tuple, list[trimesh.Trimesh]] = {}
        for g in body.geoms:
            mesh = geom_trimesh(self.model, g, self.face_ratio)
            if mesh is None:
                continue
            rgba = self._colour(g)
            flat = int(self.model.geom_type[g]) in (
                mujoco.mjtGeom.mjGEOM_BOX,
                mujoco.mjtGeom.mjGEOM_PLANE,
            )
            key = (tuple(np.round(rgba, 3)), flat)
            groups.setdefault(key, []).append(mesh)
        for i, ((rgba, flat), meshes) in enumerate(groups.items()):
            if rgba[3] <= 0.0:
                continue
            merged = trimesh.util.concatenate(meshes) if len(meshes) > 1 else meshes[0]
            alpha = float(rgba[3])
            handle = self.server.scene.add_mesh_simple(
                f"{body.frame.name}/mesh{i}",
                vertices=np.asarray(merged.vertices, dtype=np.float32),
                faces=np.asarray(merged.faces, dtype=np.uint32),
                color=tuple(int(round(255 * c)) for c in rgba[:3]),
                opacity=alpha if alpha < 0.999 else None,
                flat_shading=flat,
                # Glass and water are seen from inside too.
                side="double" if alpha < 0.999 else "front",
                cast_shadow=False,
                receive_shadow=False,
            )
            self.num_faces += len(merged.faces)
            body.meshes.append(handle)

    # ---- updating -----------------------------------------------------------------------
    def update(self, data: mujoco.MjData, force: bool = False) -> int:
        """Send the poses of the bodies that moved since the last update (from MjData)."""
        return self.update_poses(data.xpos, data.xquat, force)

    def update_poses(self, xpos: np.ndarray, xquat: np.ndarray, force: bool = False) -> int:
        """Send the poses of the bodies that moved since the last update.

        Args:
            xpos, xquat: (nbody, 3) and (nbody, 4) body poses (MjData's, or a copy of them).

        Colour or alpha changes in the model are picked up too.

        Returns:
            The number of body poses sent.
        """
        self._refresh_colours()
        sent = 0
        with self.server.atomic():
            for body in self._bodies.values():
                if not body.moving and body.last_pos is not None and not force:
                    continue
                pos = np.array(xpos[body.body_id])
                quat = np.array(xquat[body.body_id])
                if (
                    not force
                    and body.last_pos is not None
                    and np.abs(pos - body.last_pos).max() < 1e-5
                    and np.abs(quat - body.last_quat).max() < 1e-5
                ):
                    continue
                body.frame.position = pos
                body.frame.wxyz = quat
                body.last_pos, body.last_quat = pos, quat
                sent += 1
        return sent

    def _colour(self, geom: int) -> np.ndarray:
        rgba = geom_rgba(self.model, geom).copy()
        if geom in self._opacity:
            rgba[3] = self._opacity[geom]
        return rgba

    def _colours(self) -> np.ndarray:
        return np.array([self._colour(g) for g in self._geoms]).reshape(-1, 4)

    def _refresh_colours(self) -> None:
        rgba = self._colours()
        if np.array_equal(rgba, self._rgba):
            return
        changed = {
            int(self.model.geom_bodyid[g])
            for g, a, b in zip(self._geoms, rgba, self._rgba, strict=True)
            if not np.array_equal(a, b)
        }
        self._rgba = rgba
        with self.server.atomic():
            for body_id in changed:
                body = self._bodies[body_id]
                for mesh in body.meshes:
                    mesh.remove()
                body.meshes.clear()
                self._add_meshes(body)

    def body_frame(self, name: str) -> viser.FrameHandle | None:
        """The viser frame drawing body `name`, or None if it has no drawn geoms."""
        body_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name)
        body = self._bodies.get(body_id)
        return body.frame if body is not None else None

    @property
    def num_moving_bodies(self) -> int:
        return sum(b.moving for b in self._bodies.values())

    def remove(self) -> None:
        """Remove every node this drawer made."""
        with self.server.atomic():
            for body in self._bodies.values():
                body.frame.remove()
        self._bodies.clear()


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "_-" else "_" for c in name)
