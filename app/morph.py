"""How the explorer draws an evolving robot: pure functions of the model and the evolution space.

MuJoCo cannot resize a mesh, and the hand's visual meshes (``V_*``, contype 0) and the target
gripper's meshes are exactly what a viewer sees. Their shape parameters act on the collision
primitives of the same body (``C_*`` capsules and boxes, the gripper's boxes), so the visual
scale of a mesh is read off those: the half-extent of the body's bound collision geoms,
measured along the mesh geom's own axes, now versus at the end of the evolution where
the mesh is true to size (α = 0 for ADROIT's meshes, α = 1 for the gripper's, whichever end
has the larger collision volume). A body with no bound collision geometry but a bound mass
(a finger's knuckle) scales uniformly with the cube root of its mass ratio. A body whose
collision geometry is a mesh hull that the evolution scales (Jaco's gripper) scales its
visual meshes by the hull's own factor. Everything else is rigid.

Nothing here imports viser or touches a scene: :mod:`app.explorer` hands the results to
:class:`app.scene.MujocoScene`.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from herd_core.evolution import alpha_progress

# Which id space a binding's element name lives in ("dof" fields are addressed by joint name).
_OBJ = {"body": mujoco.mjtObj.mjOBJ_BODY, "geom": mujoco.mjtObj.mjOBJ_GEOM,
        "joint": mujoco.mjtObj.mjOBJ_JOINT, "dof": mujoco.mjtObj.mjOBJ_JOINT,
        "actuator": mujoco.mjtObj.mjOBJ_ACTUATOR, "site": mujoco.mjtObj.mjOBJ_SITE}

_MESH = int(mujoco.mjtGeom.mjGEOM_MESH)
_SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
_CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
_CYLINDER = int(mujoco.mjtGeom.mjGEOM_CYLINDER)
_BOX = int(mujoco.mjtGeom.mjGEOM_BOX)
_ELLIPSOID = int(mujoco.mjtGeom.mjGEOM_ELLIPSOID)
_VISUAL_GROUP = 1  # ADROIT and robosuite both draw their visual meshes in group 1

# A ratio this small means the part has vanished (EPS scales are 1e-3).
_TINY = 1e-9


def _quat2mat(q: np.ndarray) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, dtype=np.float64))
    return m.reshape(3, 3)


class FieldMap:
    """One model field of the evolution, evaluated at any α without touching a model.

    A thin view of the core's :class:`~herd_core.evolution.InPlaceEvolver`, so the explorer's
    mesh scales follow exactly the rule the simulation uses.
    """

    def __init__(self, space, model: mujoco.MjModel, field: str) -> None:
        from herd_core.evolution import InPlaceEvolver

        self.field = field
        self._evolver = InPlaceEvolver(space, model)   # reads the model, writes nothing
        self.elements = self._evolver.bound_elements(field)

    def at(self, alpha: np.ndarray, base: np.ndarray) -> np.ndarray:
        return self._evolver.field_values(self.field, alpha, base)


def _half_extents(gtype: int, size: np.ndarray) -> np.ndarray:
    """Half-extents of a primitive in its own frame (capsule: caps included)."""
    r = size[0]
    if gtype == _CAPSULE:
        return np.array([r, r, size[1] + r])
    if gtype == _CYLINDER:
        return np.array([r, r, size[1]])
    if gtype == _SPHERE:
        return np.array([r, r, r])
    return np.array(size[:3], dtype=np.float64)  # box, ellipsoid


def collider_extent(types: np.ndarray, sizes: np.ndarray, quats: np.ndarray,
                    frame_quat: np.ndarray) -> np.ndarray:
    """Half-extent (3,) of primitives along the axes of another frame (e.g. a mesh geom's).

    Each primitive's own half-extents are projected onto the frame's axes (the half-size of
    its axis-aligned box there), and the largest per axis is kept. Positions are left out
    on purpose: two gripper boxes shrunk to nothing still sit centimetres apart, and a box
    spanning that gap would read as a part that never vanishes.
    """
    rf = _quat2mat(frame_quat)
    out = np.zeros(3)
    for t, s, q in zip(types, sizes, quats, strict=True):
        rel = rf.T @ _quat2mat(q)
        out = np.maximum(out, np.abs(rel) @ _half_extents(int(t), np.asarray(s)))
    return out


@dataclass(frozen=True)
class _ExtentRule:
    geom: int                # the mesh geom
    colliders: np.ndarray    # bound primitive geoms of its body
    reference: np.ndarray    # their half-extent at the true-size end, in the mesh frame


@dataclass(frozen=True)
class _HullRule:
    geom: int                # the mesh geom
    hull: int                # the collision hull of its body, scaled by the evolution
    reference: float         # the hull's bounding radius at true size


@dataclass(frozen=True)
class _MassRule:
    geom: int
    body: int
    reference: float         # body mass at the true-size end


class MeshMorph:
    """Per-geom visual scale of mesh geoms, from the current model (built once per model).

    ``scale(model)`` reads the model's current ``geom_size``/``geom_pos``/``body_mass`` (the
    live model after ``set_alpha``) and returns an (ngeom, 3) array, 1 for every rigid geom:
    the ``mesh_scale`` argument of :meth:`app.scene.MujocoScene.refresh_shapes`.
    """

    def __init__(self, model: mujoco.MjModel, space) -> None:
        self.ngeom = int(model.ngeom)
        sizes = FieldMap(space, model, "geom_size")
        masses = FieldMap(space, model, "body_mass")
        ends = (np.zeros(space.dim), np.ones(space.dim))
        size_at = [sizes.at(a, model.geom_size) for a in ends]
        mass_at = [masses.at(a, model.body_mass) for a in ends]
        types = np.asarray(model.geom_type)
        bodies = np.asarray(model.geom_bodyid)
        self.extent_rules: list[_ExtentRule] = []
        self.hull_rules: list[_HullRule] = []
        self.mass_rules: list[_MassRule] = []
        hull_of_body = {}
        for p in space.parameters:
            for h in p.hulls:
                hid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, h.geom)
                hull_of_body[int(bodies[hid])] = (hid, h.rbound)
        for g in np.flatnonzero(types == _MESH):
            g = int(g)
            b = int(bodies[g])
            if b in hull_of_body:    # the body's own hull says how big the part is now
                hid, rbound = hull_of_body[b]
                if hid != g and rbound > _TINY:
                    self.hull_rules.append(_HullRule(g, hid, rbound))
                continue
            coll = np.array([c for c in np.flatnonzero(bodies == b)
                             if types[c] != _MESH and int(c) in sizes.elements], dtype=np.int64)
            if coll.size:
                ext = [collider_extent(types[coll], size_at[k][coll], model.geom_quat[coll],
                                       model.geom_quat[g]) for k in (0, 1)]
                ref = ext[0] if np.prod(ext[0]) >= np.prod(ext[1]) else ext[1]
                self.extent_rules.append(_ExtentRule(g, coll, ref))
            elif b in masses.elements:
                ref = float(max(mass_at[0][b], mass_at[1][b]))
                if ref > 0.0:
                    self.mass_rules.append(_MassRule(g, b, ref))
        self.scaled_geoms = frozenset([r.geom for r in self.extent_rules]
                                      + [r.geom for r in self.hull_rules]
                                      + [r.geom for r in self.mass_rules])

    def scale(self, model: mujoco.MjModel) -> np.ndarray:
        out = np.ones((self.ngeom, 3))
        for r in self.extent_rules:
            c = r.colliders
            now = collider_extent(model.geom_type[c], model.geom_size[c], model.geom_quat[c],
                                  model.geom_quat[r.geom])
            ratio = np.where(r.reference > _TINY, now / np.maximum(r.reference, _TINY), 1.0)
            out[r.geom] = ratio
        for r in self.hull_rules:
            out[r.geom] = float(model.geom_rbound[r.hull]) / r.reference
        for r in self.mass_rules:
            out[r.geom] = (max(float(model.body_mass[r.body]), 0.0) / r.reference) ** (1 / 3)
        return out


def bound_geom_names(space) -> frozenset[str]:
    """Names of geoms with any field bound by the evolution (size, position, ...)."""
    return frozenset(b.name for p in space.parameters for b in p.bindings if b.kind == "geom")


def collision_standins(model: mujoco.MjModel) -> frozenset[int]:
    """Geoms outside the visual group in kinematic trees that carry visual meshes.

    robosuite puts its collision primitives in group 0, which MuJoCo shows by default, so
    drawn as-is the arm and the gripper are doubled by grey capsules and boxes. A tree (by
    ``body_rootid``) with group-1 meshes is drawn by those meshes alone; trees without
    (table, door, objects) keep their primitives.
    """
    types = np.asarray(model.geom_type)
    groups = np.asarray(model.geom_group)
    roots = np.asarray(model.body_rootid)[np.asarray(model.geom_bodyid)]
    visual_roots = set(roots[(types == _MESH) & (groups == _VISUAL_GROUP)].tolist())
    return frozenset(int(g) for g in range(model.ngeom)
                     if groups[g] != _VISUAL_GROUP and int(roots[g]) in visual_roots)


def rigid_mesh_geoms(model: mujoco.MjModel, space, scaled: frozenset[int]) -> frozenset[int]:
    """Mesh geoms that never scale and whose own frame the evolution never moves."""
    bound = bound_geom_names(space)
    return frozenset(
        g for g in range(model.ngeom)
        if int(model.geom_type[g]) == _MESH and g not in scaled
        and (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or "") not in bound)


# -- key numbers -----------------------------------------------------------------------------
@dataclass(frozen=True)
class AlphaSummary:
    """The numbers the explorer shows for the current robot."""

    dim: int
    distance: float            # ‖1 − α‖₂, the straight-line distance left to the target
    progress: float            # ‖α‖₂ / ‖1‖₂ (the core's alpha_progress)
    mean: float
    top: tuple[tuple[str, str, float, float, str], ...]  # name, group, α_i, θ(α_i), quantity

    def markdown(self) -> str:
        lines = [f"**D = {self.dim}**, ‖1−α‖ = {self.distance:.3f}, "
                 f"progress ‖α‖/‖1‖ = {self.progress:.3f}, mean α = {self.mean:.3f}"]
        if self.top:
            lines.append("\n| most evolved | α | θ |\n|---|---|---|")
            lines += [f"| {n} ({g}) | {a:.2f} | {t:.4g} {q} |" for n, g, a, t, q in self.top]
        else:
            lines.append("\nthe source robot (every α_i = 0)")
        return "\n".join(lines)


def summarize(space, alpha: np.ndarray, top: int = 5) -> AlphaSummary:
    """D, ‖1−α‖, progress and the ``top`` parameters furthest from the source."""
    a = np.asarray(alpha, dtype=np.float64)
    order = [int(i) for i in np.argsort(-a, kind="stable")[:top] if a[i] > 0.0]
    rows = tuple((space.parameters[i].name, space.parameters[i].group, float(a[i]),
                  float(space.parameters[i].theta(a[i])), space.parameters[i].quantity)
                 for i in order)
    return AlphaSummary(dim=int(a.size), distance=float(np.linalg.norm(1.0 - a)),
                        progress=alpha_progress(a),
                        mean=float(a.mean()) if a.size else 0.0, top=rows)


def step_angle(l: np.ndarray, alpha: np.ndarray) -> float | None:  # noqa: E741 (paper's name)
    """Angle in degrees between the step l and the straight line 1 − α (None if undefined)."""
    to_target = 1.0 - np.asarray(alpha, dtype=np.float64)
    nl, nt = float(np.linalg.norm(l)), float(np.linalg.norm(to_target))
    if nl < _TINY or nt < _TINY:
        return None
    c = float(np.dot(l, to_target) / (nl * nt))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
