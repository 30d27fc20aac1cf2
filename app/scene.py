"""MuJoCo model -> viser scene nodes, and nothing else.

Layout (why it looks like this: see shared/reference/viser-and-mujoco.md §1.3 and §2.5):

* Python setter cost, not the network, limits the frame rate: one node pose costs about
  60 µs (mostly ``np.allclose``), one batched handle with 60 instances about 0.16 ms. So
  geoms are drawn as *instances* of a few batched meshes: one batch per shape (unit box,
  unit sphere, unit cylinder, and one per mesh asset), split into a static part (bodies
  welded to the world, posed once) and a moving part (re-posed by :meth:`update`).
* Primitives are unit shapes scaled per instance, so a morphing robot (``model.geom_size``
  edited in place) is a scale change (:meth:`refresh_shapes`): nothing is re-sent but an
  (N, 3) float array per batch. A capsule is a cylinder plus two sphere caps, because
  scaling a capsule mesh along its axis would squash the caps.
* Planes become viser grids (MuJoCo draws them as infinite when their size is 0).

* Optional, for robots built from many rigid meshes (robosuite arms: about 50 meshes on 8
  moving links): mesh geoms named *rigid* by the caller (never scaled, their frame fixed in
  their body) are merged per body into one vertex-coloured mesh, a one-instance batch posed
  from the body's first such geom. That cuts the per-frame setter count roughly in half.
* Optional vertex-clustering decimation (``SceneConfig.max_mesh_faces``), for recordings
  that must stay small; the live explorer sends the full meshes.

Per-instance colour follows MuJoCo's rule: ``geom_rgba``, unless the geom has a material
and its rgba is still the default (0.5, 0.5, 0.5, 1), in which case ``mat_rgba``.
Textures are not drawn (flat colours only). Height fields and SDF geoms are skipped.

The scene is not thread-safe by design: exactly one thread (the viewer's simulation
thread) may call :meth:`MujocoScene.update` and :meth:`MujocoScene.refresh_shapes`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import mujoco
import numpy as np
import trimesh
import viser

# Geom type ids as plain ints: the model arrays hold ints, comparing enums is slower.
_PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
_SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
_CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
_ELLIPSOID = int(mujoco.mjtGeom.mjGEOM_ELLIPSOID)
_CYLINDER = int(mujoco.mjtGeom.mjGEOM_CYLINDER)
_BOX = int(mujoco.mjtGeom.mjGEOM_BOX)
_MESH = int(mujoco.mjtGeom.mjGEOM_MESH)

# What an instance draws of its geom. A capsule has three instances.
_ROLE_MAIN = 0
_ROLE_CAP_POS = 1  # sphere cap at +half-length along the geom's z axis
_ROLE_CAP_NEG = 2  # sphere cap at -half-length

# MuJoCo's default geom rgba; a geom still carrying it shows its material's colour.
_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], dtype=np.float32)


@dataclass(frozen=True)
class SceneConfig:
    """How a model is turned into nodes."""

    # Geom groups that get nodes. MuJoCo shows 0, 1, 2 by default (MjvOption.geomgroup).
    # ADROIT draws its hand meshes in group 1 and keeps the collision capsules in group 4,
    # so the default shows the visual hand; add 4 to see the capsules that actually morph.
    visible_groups: frozenset[int] = frozenset({0, 1, 2})
    # Root of every node this scene creates, so several scenes can share one server.
    root: str = "/mujoco"
    # A geom whose defining size (or mesh scale) is at or below this is hidden.
    hide_below: float = 1e-6
    sphere_subdivisions: int = 2
    cylinder_sections: int = 24
    show_planes: bool = True
    # Decimate every mesh (asset or merged body) above this many faces; None keeps them all.
    max_mesh_faces: int | None = None


@dataclass(frozen=True)
class GeomNode:
    """Where a geom is drawn: a batched handle and its instance index, or a grid (index None)."""

    handle: viser.BatchedMeshHandle | viser.BatchedGlbHandle | viser.GridHandle
    index: int | None


@dataclass
class _Batch:
    """One batched-mesh handle; its instances are rows ``start:stop`` of the scene arrays."""

    name: str
    handle: viser.BatchedMeshHandle | viser.BatchedGlbHandle
    start: int
    stop: int
    static: bool
    shown: bool = True


@dataclass
class _Plane:
    geom: int
    handle: viser.GridHandle
    static: bool


@dataclass
class _Instance:
    geom: int
    role: int


@dataclass
class _BatchSpec:
    """A batch being collected before its handle exists."""

    label: str
    static: bool
    vertices: np.ndarray
    faces: np.ndarray
    lod: Literal["auto", "off"]
    flat_shading: bool
    instances: list[_Instance] = field(default_factory=list)
    # Per-vertex uint8 rgba of a merged rigid body (one instance); None: per-instance colour.
    vertex_colors: np.ndarray | None = None
    members: tuple[int, ...] = ()  # the geoms merged into it


def decimate_mesh(vertices: np.ndarray, faces: np.ndarray, max_faces: int,
                  colors: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Vertex-clustering decimation down to at most ``max_faces`` faces (pure numpy).

    Vertices are snapped to a grid, each cell becomes its mean vertex, collapsed and duplicate
    faces are dropped; the coarsest grid is searched that still keeps ``max_faces`` or fewer.
    Crude next to quadric decimation, but dependency-free and good enough for meshes that
    are a few centimetres on screen. ``colors`` (one row per vertex) follow their cells.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if len(f) <= max_faces or len(v) == 0:
        return v, f, colors
    lo = v.min(axis=0)
    extent = float(np.max(v.max(axis=0) - lo)) or 1.0

    def cluster(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        cells = np.minimum(np.floor((v - lo) * (n / extent)).astype(np.int64), n)
        # One int64 key per cell (1-D unique is far faster than unique over rows).
        keys = cells[:, 0] + (n + 1) * (cells[:, 1] + (n + 1) * cells[:, 2])
        _, inv = np.unique(keys, return_inverse=True)
        inv = inv.reshape(-1)
        counts = np.bincount(inv).astype(np.float64)
        nv = np.stack([np.bincount(inv, weights=v[:, k]) for k in range(3)], axis=1)
        nv /= counts[:, None]
        ff = inv[f]
        keep = (ff[:, 0] != ff[:, 1]) & (ff[:, 1] != ff[:, 2]) & (ff[:, 0] != ff[:, 2])
        ff = ff[keep]
        srt = np.sort(ff, axis=1)
        nvert = int(len(counts))
        _, first = np.unique(srt[:, 0] + nvert * (srt[:, 1] + nvert * srt[:, 2]),
                             return_index=True)
        ff = ff[np.sort(first)]
        nc = None
        if colors is not None:
            nc = np.zeros((len(nv), colors.shape[1]), dtype=colors.dtype)
            nc[inv] = colors  # any member's colour: neighbours in a cell share a part
        return nv, ff, nc

    best = cluster(2)
    lo_n, hi_n = 2, 1024  # 1024^3 cells x face keys stay inside int64 for < 2M vertices
    while lo_n <= hi_n:  # finest grid that fits the budget (face count grows with n)
        n = (lo_n + hi_n) // 2
        out = cluster(n)
        if len(out[1]) <= max_faces:
            best, lo_n = out, n + 1
        else:
            hi_n = n - 1
    return best


# --------------------------------------------------------------------------------------
# Small numeric helpers (public so that tests and benchmarks share them).


def mat2quat(mats: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 9) or (N, 3, 3) -> unit quaternions (N, 4), wxyz with w >= 0.

    Vectorised Shepperd method: for each matrix the numerically best of the four formulas
    is taken. The sign is fixed (w >= 0) so an unchanged rotation gives an identical array
    and viser skips re-sending it.
    """
    r = np.asarray(mats, dtype=np.float64).reshape(-1, 3, 3)
    m00, m01, m02 = r[:, 0, 0], r[:, 0, 1], r[:, 0, 2]
    m10, m11, m12 = r[:, 1, 0], r[:, 1, 1], r[:, 1, 2]
    m20, m21, m22 = r[:, 2, 0], r[:, 2, 1], r[:, 2, 2]
    diag = np.stack([m00 + m11 + m22, m00 - m11 - m22, m11 - m00 - m22, m22 - m00 - m11])
    case = np.argmax(diag, axis=0)
    s = 2.0 * np.sqrt(np.maximum(1.0 + diag[case, np.arange(r.shape[0])], 1e-12))
    cand = np.stack([
        np.stack([0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s], axis=1),
        np.stack([(m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s], axis=1),
        np.stack([(m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s], axis=1),
        np.stack([(m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s], axis=1),
    ])
    q = cand[case, np.arange(r.shape[0])]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1.0
    return q


def geom_rgba(model: mujoco.MjModel, geom_id: int) -> np.ndarray:
    """The rgba MuJoCo renders for a geom (geom rgba, or the material's if rgba is default)."""
    rgba = model.geom_rgba[geom_id]
    matid = int(model.geom_matid[geom_id])
    if matid >= 0 and np.array_equal(rgba, _DEFAULT_RGBA):
        return model.mat_rgba[matid].copy()
    return rgba.copy()


def _unit_box() -> tuple[np.ndarray, np.ndarray]:
    # Half-size 1, so the instance scale is MuJoCo's box size. Vertices are split per face
    # (unmerged): with shared corners the client would smooth the normals into a blob.
    mesh = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    mesh.unmerge_vertices()
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def _unit_sphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def _unit_cylinder(sections: int) -> tuple[np.ndarray, np.ndarray]:
    """Radius 1, z from -1 to 1 (half-height 1, like MuJoCo's size[1]).

    Side and caps have their own rim vertices so the side shades smooth and the caps flat
    (trimesh's cylinder shares the rim, which smears the cap normals).
    """
    a = np.linspace(0.0, 2.0 * np.pi, sections, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a)], axis=1)
    n = sections
    side_lo = np.column_stack([ring, -np.ones(n)])
    side_hi = np.column_stack([ring, np.ones(n)])
    cap_lo = np.vstack([side_lo, [[0.0, 0.0, -1.0]]])
    cap_hi = np.vstack([side_hi, [[0.0, 0.0, 1.0]]])
    vertices = np.vstack([side_lo, side_hi, cap_lo, cap_hi])
    i = np.arange(n)
    j = (i + 1) % n
    side = np.vstack([np.column_stack([i, j, n + j]), np.column_stack([i, n + j, n + i])])
    lo0, hi0 = 2 * n, 3 * n + 1  # first vertex of each cap block; its centre is last
    bottom = np.column_stack([lo0 + j, lo0 + i, np.full(n, lo0 + n)])
    top = np.column_stack([hi0 + i, hi0 + j, np.full(n, hi0 + n)])
    return vertices, np.vstack([side, bottom, top])


# --------------------------------------------------------------------------------------


class MujocoScene:
    """Viser nodes for the visual geoms of one ``MjModel``.

    Build once, then call :meth:`update` with the current ``MjData`` every frame and
    :meth:`refresh_shapes` whenever geom sizes (or mesh scales) changed in the model.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        model: mujoco.MjModel,
        config: SceneConfig | None = None,
        *,
        exclude: frozenset[int] | set[int] = frozenset(),
        rigid_meshes: frozenset[int] | set[int] = frozenset(),
    ) -> None:
        """``exclude``: geom ids that get no node (e.g. collision stand-ins of visual meshes).
        ``rigid_meshes``: mesh geom ids that never scale and whose pose in their body never
        changes; those sharing a body are merged into one node (see the module docstring)."""
        self.server = server
        self.config = config or SceneConfig()
        self._exclude = frozenset(int(g) for g in exclude)
        self._rigid = frozenset(int(g) for g in rigid_meshes)
        self._model = model
        # Private data for the poses of static geoms; never the simulation's MjData.
        self._kin = mujoco.MjData(model)
        mujoco.mj_kinematics(model, self._kin)
        self._geom_type = np.asarray(model.geom_type, dtype=np.int64).copy()
        self._mesh_scale = np.ones((model.ngeom, 3))
        # Last known world pose of every geom: updated by update(), used by refresh_shapes()
        # to re-place instances whose offset (capsule caps) or visibility changed.
        self._xpos = self._kin.geom_xpos.copy()
        self._xmat = self._kin.geom_xmat.copy()
        self._batches: list[_Batch] = []
        self._planes: list[_Plane] = []
        self._nodes: dict[int, GeomNode] = {}
        self.skipped: list[int] = []  # visible-group geoms of a type this scene cannot draw
        self._build(model)

    # -- public queries ----------------------------------------------------------------
    @property
    def geom_ids(self) -> np.ndarray:
        """Ids of the geoms that have a node, ascending."""
        return np.array(sorted(self._nodes), dtype=np.int64)

    @property
    def handles(self) -> list[viser.BatchedMeshHandle | viser.BatchedGlbHandle
                             | viser.GridHandle]:
        """Every scene handle this scene owns (batches, then planes)."""
        return [b.handle for b in self._batches] + [p.handle for p in self._planes]

    def node(self, geom_id: int) -> GeomNode:
        """Where geom ``geom_id`` is drawn (for a capsule: its cylinder part)."""
        return self._nodes[geom_id]

    def is_shown(self, geom_id: int) -> bool:
        """False when the geom is hidden because its size (or mesh scale) collapsed."""
        return not bool(self._geom_hidden[geom_id])

    # -- per frame -----------------------------------------------------------------------
    def update(self, data: mujoco.MjData) -> None:
        """Pose every moving node from ``data.geom_xpos``/``geom_xmat`` (one atomic frame)."""
        # Cache the poses: refresh_shapes() needs them to re-place capsule caps when paused.
        self._xpos[:] = data.geom_xpos
        self._xmat[:] = data.geom_xmat
        pos, quat = self._instance_poses(0, self._n_moving)
        # atomic(): the client never sees half a frame (viser cuts its 1/60 s windows anywhere).
        with self.server.atomic():
            for b in self._moving_batches:
                if not b.shown:
                    continue  # hidden batches are re-posed when refresh_shapes shows them
                b.handle.batched_positions = pos[b.start:b.stop]
                b.handle.batched_wxyzs = quat[b.start:b.stop]
            for p in self._moving_planes:
                p.handle.position = data.geom_xpos[p.geom]
                p.handle.wxyz = mat2quat(data.geom_xmat[p.geom])[0]

    def refresh_shapes(self, model: mujoco.MjModel, mesh_scale: np.ndarray | None = None) -> None:
        """Re-scale existing nodes from the current ``model.geom_size``; no mesh is re-sent.

        Primitives are unit shapes, so an instance's scale is simply its geom's current size
        (which equals build-time scale x current / build-time size). Only the per-instance
        scale, position and orientation arrays of each batch are sent again.

        Args:
            model: the model whose ``geom_size`` (and ``geom_pos``/``body_pos`` of static
                bodies) changed in place; same structure as the one the scene was built from.
            mesh_scale: optional visual scale of mesh geoms, (ngeom, 3) or (ngeom,) for
                uniform scale, applied in the geom frame (about the mesh's centre). None
                keeps the last one given (initially all ones). Rows of non-mesh geoms are
                ignored.

        A geom whose defining size is <= ``config.hide_below`` is hidden (its instances get
        scale 0): sphere and capsule radius; cylinder radius or half-length; any box or
        ellipsoid half-size; any mesh-scale component. Planes are not rescaled (size 0
        means infinite to MuJoCo).
        """
        if model.ngeom != self._model.ngeom or not np.array_equal(model.geom_type,
                                                                 self._geom_type):
            raise ValueError("refresh_shapes needs a model with the same geoms as the scene's")
        if mesh_scale is not None:
            ms = np.asarray(mesh_scale, dtype=np.float64)
            if ms.shape == (model.ngeom,):
                ms = np.repeat(ms[:, None], 3, axis=1)
            if ms.shape != (model.ngeom, 3):
                raise ValueError(f"mesh_scale must be ({model.ngeom}, 3) or ({model.ngeom},), "
                                 f"got {ms.shape}")
            self._mesh_scale = ms.copy()
        if model is not self._model:
            self._model = model
            self._kin = mujoco.MjData(model)
        # Static bodies are posed from the model alone; their geom_pos may have morphed too.
        mujoco.mj_kinematics(model, self._kin)
        self._xpos[self._static_geoms] = self._kin.geom_xpos[self._static_geoms]
        self._xmat[self._static_geoms] = self._kin.geom_xmat[self._static_geoms]

        self._compute_shapes(model.geom_size)
        pos, quat = self._instance_poses(0, len(self._inst_geom))
        with self.server.atomic():
            for b in self._batches:
                scales = self._scales[b.start:b.stop]
                shown = bool(np.any(scales > 0.0))
                if shown:
                    b.handle.batched_scales = scales
                    b.handle.batched_positions = pos[b.start:b.stop]
                    b.handle.batched_wxyzs = quat[b.start:b.stop]
                b.handle.visible = shown
                b.shown = shown
            for p in self._planes:
                p.handle.position = self._xpos[p.geom]
                p.handle.wxyz = mat2quat(self._xmat[p.geom])[0]

    def remove(self) -> None:
        """Remove every node of this scene from the server."""
        for h in self.handles:
            h.remove()
        self._batches.clear()
        self._planes.clear()
        self._moving_batches.clear()
        self._moving_planes.clear()
        self._nodes.clear()

    # -- construction ----------------------------------------------------------------------
    def _build(self, model: mujoco.MjModel) -> None:
        cfg = self.config
        static_body = np.asarray(model.body_weldid) == 0  # welded to the world (mocap is not)
        box = _unit_box()
        sphere = _unit_sphere(cfg.sphere_subdivisions)
        cylinder = _unit_cylinder(cfg.cylinder_sections)
        specs: dict[tuple[str, bool], _BatchSpec] = {}

        def add(label: str, static: bool, shape: tuple[np.ndarray, np.ndarray],
                inst: _Instance, flat: bool = False,
                lod: Literal["auto", "off"] = "off") -> None:
            key = (label, static)
            if key not in specs:
                specs[key] = _BatchSpec(label, static, shape[0], shape[1], lod, flat)
            specs[key].instances.append(inst)

        static_geoms: list[int] = []
        rigid_by_body: dict[int, list[int]] = {}
        for g in range(model.ngeom):
            if int(model.geom_group[g]) not in cfg.visible_groups or g in self._exclude:
                continue
            rgba = geom_rgba(model, g)
            if rgba[3] <= 0.0:
                continue  # fully transparent: MuJoCo draws nothing either
            t = int(model.geom_type[g])
            static = bool(static_body[model.geom_bodyid[g]])
            if static:
                static_geoms.append(g)
            if t == _MESH and g in self._rigid and rgba[3] >= 1.0:
                rigid_by_body.setdefault(int(model.geom_bodyid[g]), []).append(g)
                continue
            if t == _PLANE:
                if cfg.show_planes:
                    self._add_plane(model, g, rgba, static)
            elif t == _BOX:
                add("box", static, box, _Instance(g, _ROLE_MAIN), flat=True)
            elif t in (_SPHERE, _ELLIPSOID):
                add("sphere", static, sphere, _Instance(g, _ROLE_MAIN))
            elif t == _CYLINDER:
                add("cylinder", static, cylinder, _Instance(g, _ROLE_MAIN))
            elif t == _CAPSULE:
                add("cylinder", static, cylinder, _Instance(g, _ROLE_MAIN))
                add("sphere", static, sphere, _Instance(g, _ROLE_CAP_POS))
                add("sphere", static, sphere, _Instance(g, _ROLE_CAP_NEG))
            elif t == _MESH:
                mid = int(model.geom_dataid[g])
                name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_MESH, mid) or str(mid)
                v0, nv = int(model.mesh_vertadr[mid]), int(model.mesh_vertnum[mid])
                f0, nf = int(model.mesh_faceadr[mid]), int(model.mesh_facenum[mid])
                shape = (model.mesh_vert[v0:v0 + nv], model.mesh_face[f0:f0 + nf])
                # Let the client simplify only heavy meshes at a distance.
                add(f"mesh_{name}", static, shape, _Instance(g, _ROLE_MAIN),
                    lod="auto" if nf > 1000 else "off")
            else:
                self.skipped.append(g)
        for body, geoms in rigid_by_body.items():
            spec = self._merged_spec(model, body, geoms, bool(static_body[body]))
            specs[(spec.label, spec.static)] = spec
        self._static_geoms = np.array(static_geoms, dtype=np.int64)

        # Moving batches first, so the per-frame pose math is one slice [0:n_moving].
        ordered = sorted(specs.values(), key=lambda s: s.static)
        instances = [i for s in ordered for i in s.instances]
        self._inst_geom = np.array([i.geom for i in instances], dtype=np.int64)
        self._inst_role = np.array([i.role for i in instances], dtype=np.int64)
        self._n_moving = sum(len(s.instances) for s in ordered if not s.static)
        self._compute_shapes(model.geom_size)
        pos, quat = self._instance_poses(0, len(instances))

        start = 0
        for spec in ordered:
            stop = start + len(spec.instances)
            geoms = self._inst_geom[start:stop]
            name = f"{cfg.root}/{'static' if spec.static else 'moving'}/{spec.label}"
            scales = self._scales[start:stop]
            shown = bool(np.any(scales > 0.0))
            vertices, faces, vcolors = spec.vertices, spec.faces, spec.vertex_colors
            if cfg.max_mesh_faces is not None and len(faces) > cfg.max_mesh_faces:
                vertices, faces, vcolors = decimate_mesh(vertices, faces, cfg.max_mesh_faces,
                                                         vcolors)
            handle: viser.BatchedMeshHandle | viser.BatchedGlbHandle
            if vcolors is not None:
                mesh = trimesh.Trimesh(vertices=vertices, faces=faces, vertex_colors=vcolors,
                                       process=False)
                handle = self.server.scene.add_batched_meshes_trimesh(
                    name, mesh, batched_wxyzs=quat[start:stop],
                    batched_positions=pos[start:stop], batched_scales=scales,
                    lod=spec.lod, visible=shown)
            else:
                rgba = np.array([geom_rgba(model, g) for g in geoms])
                colors = np.round(np.clip(rgba[:, :3], 0.0, 1.0) * 255.0).astype(np.uint8)
                opacities = rgba[:, 3] if np.any(rgba[:, 3] < 1.0) else None
                handle = self.server.scene.add_batched_meshes_simple(
                    name,
                    vertices=np.asarray(vertices, dtype=np.float32),
                    faces=np.asarray(faces, dtype=np.uint32),
                    batched_wxyzs=quat[start:stop],
                    batched_positions=pos[start:stop],
                    batched_scales=scales,
                    batched_colors=colors,
                    batched_opacities=opacities,
                    lod=spec.lod,
                    flat_shading=spec.flat_shading,
                    visible=shown,
                )
            self._batches.append(_Batch(name, handle, start, stop, spec.static, shown))
            for k, (g, role) in enumerate(zip(geoms, self._inst_role[start:stop], strict=True)):
                if role == _ROLE_MAIN:
                    self._nodes[int(g)] = GeomNode(handle, k)
            for g in spec.members:  # merged geoms all live in the body's single instance
                self._nodes[int(g)] = GeomNode(handle, 0)
            start = stop
        self._moving_batches = [b for b in self._batches if not b.static]
        self._moving_planes = [p for p in self._planes if not p.static]

    def _merged_spec(self, model: mujoco.MjModel, body: int, geoms: list[int],
                     static: bool) -> _BatchSpec:
        """One vertex-coloured mesh of a body's rigid mesh geoms, in its first geom's frame.

        The instance is posed like that first geom, so the per-frame pose math stays the
        geom-based one; every other geom's vertices are baked relative to it.
        """
        g0 = geoms[0]
        r0 = np.zeros(9)
        mujoco.mju_quat2Mat(r0, model.geom_quat[g0])
        r0 = r0.reshape(3, 3)
        p0 = np.asarray(model.geom_pos[g0], dtype=np.float64)
        verts, faces, colors = [], [], []
        offset = 0
        for g in geoms:
            mid = int(model.geom_dataid[g])
            v0, nv = int(model.mesh_vertadr[mid]), int(model.mesh_vertnum[mid])
            f0, nf = int(model.mesh_faceadr[mid]), int(model.mesh_facenum[mid])
            rg = np.zeros(9)
            mujoco.mju_quat2Mat(rg, model.geom_quat[g])
            rg = rg.reshape(3, 3)
            v_body = model.mesh_vert[v0:v0 + nv].astype(np.float64) @ rg.T + model.geom_pos[g]
            verts.append((v_body - p0) @ r0)  # body frame -> first geom's frame
            faces.append(model.mesh_face[f0:f0 + nf].astype(np.int64) + offset)
            rgba = np.round(np.clip(geom_rgba(model, g), 0.0, 1.0) * 255.0).astype(np.uint8)
            colors.append(np.tile(rgba, (nv, 1)))
            offset += nv
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, body) or str(body)
        nface = sum(len(f) for f in faces)
        return _BatchSpec(f"body_{name}", static, np.vstack(verts), np.vstack(faces),
                          "auto" if nface > 1000 else "off", False,
                          instances=[_Instance(g0, _ROLE_MAIN)],
                          vertex_colors=np.vstack(colors), members=tuple(geoms))

    def _add_plane(self, model: mujoco.MjModel, g: int, rgba: np.ndarray, static: bool) -> None:
        sx, sy, spacing = (float(v) for v in model.geom_size[g])
        infinite = sx <= 0.0 or sy <= 0.0
        cell = spacing if spacing > 0.0 else 0.1
        r, g_, b = (int(c) for c in np.round(np.clip(rgba[:3], 0.0, 1.0) * 255.0))
        handle = self.server.scene.add_grid(
            f"{self.config.root}/planes/geom{g}",
            width=10.0 if infinite else 2.0 * sx,
            height=10.0 if infinite else 2.0 * sy,
            plane="xy",  # MuJoCo planes face their local +z
            cell_size=cell,
            section_size=4.0 * cell,
            infinite_grid=infinite,
            fade_distance=50.0,
            shadow_opacity=0.2,
            plane_color=(r, g_, b),
            plane_opacity=0.5 * float(rgba[3]),
            position=self._xpos[g],
            wxyz=mat2quat(self._xmat[g])[0],
        )
        self._planes.append(_Plane(g, handle, static))
        self._nodes[g] = GeomNode(handle, None)

    # -- shape math ----------------------------------------------------------------------
    def _compute_shapes(self, size: np.ndarray) -> None:
        """Per-instance scale (M, 3) and local offset (M, 3) from geom sizes, plus hiding."""
        eps = self.config.hide_below
        t = self._geom_type
        size = np.asarray(size, dtype=np.float64)
        # Which size components define each type's shape; "not > eps" also hides NaN.
        hidden = np.zeros(len(t), dtype=bool)
        r_only = (t == _SPHERE) | (t == _CAPSULE)
        hidden[r_only] = ~(size[r_only, 0] > eps)
        cyl = t == _CYLINDER
        hidden[cyl] = ~(np.minimum(size[cyl, 0], size[cyl, 1]) > eps)
        full = (t == _BOX) | (t == _ELLIPSOID)
        hidden[full] = ~(size[full].min(axis=1) > eps)
        mesh = t == _MESH
        hidden[mesh] = ~(self._mesh_scale[mesh].min(axis=1) > eps)
        self._geom_hidden = hidden

        g = self._inst_geom
        role = self._inst_role
        s = size[g]
        gt = t[g]
        r = s[:, 0]
        scales = np.ones((len(g), 3))
        offsets = np.zeros((len(g), 3))
        box_like = (gt == _BOX) | (gt == _ELLIPSOID)
        scales[box_like] = s[box_like]
        sph = (gt == _SPHERE) | ((gt == _CAPSULE) & (role != _ROLE_MAIN))
        scales[sph] = r[sph, None]
        tube = ((gt == _CAPSULE) & (role == _ROLE_MAIN)) | (gt == _CYLINDER)
        scales[tube] = np.column_stack([r[tube], r[tube], s[tube, 1]])
        is_mesh = gt == _MESH
        scales[is_mesh] = self._mesh_scale[g[is_mesh]]
        offsets[role == _ROLE_CAP_POS, 2] = s[role == _ROLE_CAP_POS, 1]
        offsets[role == _ROLE_CAP_NEG, 2] = -s[role == _ROLE_CAP_NEG, 1]
        scales[hidden[g]] = 0.0
        self._scales = scales.astype(np.float32)
        self._offsets = offsets
        self._has_offsets = bool(np.any(offsets != 0.0))

    def _instance_poses(self, lo: int, hi: int) -> tuple[np.ndarray, np.ndarray]:
        """World position (n, 3) and wxyz (n, 4) of instances ``lo:hi`` from cached poses."""
        g = self._inst_geom[lo:hi]
        rot = self._xmat[g].reshape(-1, 3, 3)
        pos = self._xpos[g]
        if self._has_offsets:
            pos = pos + np.einsum("nij,nj->ni", rot, self._offsets[lo:hi])
        # float32 is what viser stores: handing it over skips a cast per assignment.
        return pos.astype(np.float32), mat2quat(rot).astype(np.float32)
