"""The evolution space: the paper's D robot parameters, each bound to concrete model fields.

A robot is θ = (1−α)⊙θ_S + α⊙θ_T with α ∈ [0,1]^D. Every parameter owns one or more
:class:`FieldBinding` s — a slice of one model field (``body_pos`` of ``ffmiddle``, the radius
entry of ``geom_size`` of ``C_ffproximal`` …) with its value at the source (α_i = 0) and at the
target (α_i = 1). Every bound value is linear in its parameter's α_i, so the table *is* the
evolution: :meth:`EvolutionSpace.table` prints it, the explorer labels its sliders with it.

Two ways to realise a robot, which must agree bit for bit (tested):

* :class:`InPlaceEvolver` writes the values into a compiled ``MjModel`` (vectorised, one fancy
  index per field); ``mj_setConst`` and the model statistics follow, so nothing is recompiled
  when the robot changes (≈0.2 ms);
* :meth:`EvolutionSpace.apply_to_spec` writes them into an ``MjSpec`` before compiling: the
  from-scratch reference, and the way to export an intermediate robot as MJCF.

A growing collision mesh is the one thing a spec cannot express without the compiler
re-centring it: its :class:`HullBinding` is written into the compiled model by
:class:`HullScaler`, in both paths.

One rule is not linear: the source robot's parts that the target does not have
(:class:`TargetRemnants`) stop colliding at the target robot itself, α = 1.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np

# model field prefix, MjSpec accessor, name → id object type
_KINDS = {
    "body": ("body", mujoco.mjtObj.mjOBJ_BODY),
    "geom": ("geom", mujoco.mjtObj.mjOBJ_GEOM),
    "joint": ("jnt", mujoco.mjtObj.mjOBJ_JOINT),
    "actuator": ("actuator", mujoco.mjtObj.mjOBJ_ACTUATOR),
    "site": ("site", mujoco.mjtObj.mjOBJ_SITE),
    "dof": ("dof", mujoco.mjtObj.mjOBJ_JOINT),   # a joint's dof fields, addressed by joint name
}
# MjSpec attribute → model field suffix, where they differ
_MODEL_ATTR = {"ipos": "ipos", "inertia": "inertia", "pos": "pos", "quat": "quat", "mass": "mass",
               "size": "size", "range": "range", "ctrlrange": "ctrlrange", "gravcomp": "gravcomp",
               "armature": "armature", "gainprm": "gainprm", "biasprm": "biasprm",
               "forcerange": "forcerange"}
_SPEC_KIND = {"dof": "joint"}


def alpha_progress(alpha) -> float:
    """‖α‖/‖1‖: how far a robot has evolved, 0 at the source and 1 only at the target (the
    number a of α = a·1 on the diagonal); 0 for an empty α."""
    a = np.asarray(alpha, dtype=np.float64).reshape(-1)
    return float(np.linalg.norm(a) / np.sqrt(a.size)) if a.size else 0.0


@dataclass(frozen=True)
class FieldBinding:
    """One slice of one model field that a parameter moves linearly from source to target."""

    kind: str            # body | geom | joint | actuator | site
    name: str            # element name in the assembly
    attr: str            # pos | quat | mass | inertia | ipos | size | range | ctrlrange
    index: tuple[int, ...]
    source: tuple[float, ...]
    target: tuple[float, ...]
    # MjSpec value = model value + spec_offset. Only mesh geoms need it: the compiler moves a
    # mesh geom's frame to the mesh's centre, a constant offset from the authored position.
    spec_offset: tuple[float, ...] | None = None
    # Interpolate the logarithm of the magnitude (θ = sign·exp(...)): for quantities spanning
    # orders of magnitude; source and target must be nonzero and of one sign.
    log: bool = False

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise ValueError(f"unknown element kind {self.kind!r}")
        if not (len(self.index) == len(self.source) == len(self.target)):
            raise ValueError(f"{self}: index, source and target lengths differ")
        if self.log and any(s * t <= 0 for s, t in zip(self.source, self.target, strict=True)):
            raise ValueError(f"{self}: a log-scale binding needs nonzero source and target of "
                             "one sign")

    @property
    def model_field(self) -> str:
        return f"{_KINDS[self.kind][0]}_{_MODEL_ATTR[self.attr]}"

    def value(self, a: float) -> np.ndarray:
        # The same expression as the in-place writer (src + α·span), so both paths agree to the bit.
        s, t = np.asarray(self.source, dtype=np.float64), np.asarray(self.target, dtype=np.float64)
        if self.log:
            ls = np.log(np.abs(s))
            return np.sign(s) * np.exp(ls + a * (np.log(np.abs(t)) - ls))
        return s + a * (t - s)

    def describe(self) -> str:
        idx = "" if len(self.index) in (1, 3, 4) and self.index == tuple(range(len(self.index))) \
            else f"[{','.join(map(str, self.index))}]"
        return f"{self.model_field}({self.name}){idx}"


@dataclass(frozen=True)
class HullBinding:
    """A growing collision mesh (its convex hull) scaled about its own frame, ``scale`` times
    its true size: ``source`` at α_i = 0, ``target`` at α_i = 1.

    The compiler cannot scale a mesh of a compiled model, so the binding carries the true-size
    geometry and writes it, scaled, into every model field that holds it: ``mesh_vert`` of the
    geom's own mesh (one mesh per hull: the assembly gives each its own copy), and the geom's
    ``geom_aabb``, ``geom_rbound`` and ``geom_size``. What else describes the hull is vertex
    indices and directions (hull graph, polygons, normals, extreme-point tables), which a
    uniform scale leaves alone.
    The mesh's own bounding-volume tree is left at true size: it serves the mid-phase (off in
    the assembly) and ray casts, never the convex collision.
    """

    geom: str
    mesh: str
    source: float
    target: float
    vert: np.ndarray = field(repr=False, compare=False)       # (nvert, 3), true size
    aabb: np.ndarray = field(repr=False, compare=False)       # (6,) centre, half-sizes
    rbound: float = field(repr=False, compare=False, default=0.0)
    size: np.ndarray = field(repr=False, compare=False, default_factory=lambda: np.zeros(3))

    @classmethod
    def from_model(cls, model: mujoco.MjModel, geom: str, source: float,
                   target: float = 1.0) -> HullBinding:
        """The binding of mesh geom ``geom``, its true size read off ``model`` (a model whose
        meshes are at true size, as the assembly compiles them)."""
        g = model.geom(geom).id
        mesh = int(model.geom_dataid[g])
        va, vn = int(model.mesh_vertadr[mesh]), int(model.mesh_vertnum[mesh])
        return cls(geom, model.mesh(mesh).name, source, target,
                   vert=np.array(model.mesh_vert[va:va + vn], dtype=np.float64),
                   aabb=np.array(model.geom_aabb[g], dtype=np.float64),
                   rbound=float(model.geom_rbound[g]),
                   size=np.array(model.geom_size[g], dtype=np.float64))

    def scale(self, a: float) -> float:
        return self.source + a * (self.target - self.source)

    def describe(self) -> str:
        return f"mesh hull({self.geom}) ×{self.source:g}→{self.target:g}"


@dataclass(frozen=True)
class TargetRemnants:
    """Collision geoms of the source robot that the target robot does not have: they collide
    at every α except the target, α = 1 in every component.

    They shrink to ε but stay in the model, so that its topology (and every index) is fixed.
    Their contact margin (ADROIT's 0.5 mm) does not shrink with them, so from about 0.96·1 on
    the collapsed thumb segments, and the middle and ring fingers, come within it of each
    other: on the Sawyer 14 contacts at 0.999·1 and at 1, pressing about 260 N on bodies of
    0.5 g in all. They move nothing (the gripper's path over an episode differs by under
    1 µm) but cost the target robot a quarter of its env steps per second on the Sawyer and
    a third on Jaco (``bench/bench_target_remnants.py``), and robosuite's robot has no such
    parts.
    So the target robot is cut from them, and every α < 1 keeps them: no robot on the way
    changes. (A margin that shrank with its part would change every robot on the way.)

    The cut clears the geoms' contype and conaffinity (and their bodies'). ADROIT's 19
    explicit pairs between neighbouring fingers bypass those filters, and a compiled model
    cannot drop a pair, so they stay: at α = 1 they leave four contacts of about 0.3 N
    between the middle and ring fingers.
    """

    geoms: tuple[str, ...]
    contype: tuple[int, ...]        # the source robot's values, restored below α = 1
    conaffinity: tuple[int, ...]

    @staticmethod
    def cut(alpha: np.ndarray) -> bool:
        """Whether α is the target robot, where the remnants do not collide."""
        return bool(alpha.size) and bool(np.all(alpha == 1.0))


@dataclass(frozen=True)
class EvolutionParameter:
    """One row of the paper's table (appendix A, tables 3 and 4)."""

    name: str
    group: str                       # thumb, first finger, ..., palm, wrist, arm
    description: str                 # what changes, in words
    quantity: str                    # the headline quantity θ and its unit
    theta_source: float              # θ_S of the headline quantity
    theta_target: float              # θ_T
    bindings: tuple[FieldBinding, ...] = field(repr=False)
    hulls: tuple[HullBinding, ...] = field(default=(), repr=False)

    def binding(self, kind: str, name: str, attr: str) -> FieldBinding:
        """The binding of one model field of this parameter (KeyError if it has none)."""
        for b in self.bindings:
            if (b.kind, b.name, b.attr) == (kind, name, attr):
                return b
        raise KeyError(f"{self.name} does not bind {kind} {name!r} {attr}")

    def theta(self, a: float) -> float:
        return (1.0 - a) * self.theta_source + a * self.theta_target


class EvolutionSpace:
    """The D parameters of one robot, in the paper's order."""

    def __init__(self, robot: str, parameters: Sequence[EvolutionParameter],
                 remnants: TargetRemnants | None = None):
        self.robot = robot
        self.parameters: tuple[EvolutionParameter, ...] = tuple(parameters)
        self.remnants = remnants
        names = [p.name for p in self.parameters]
        if len(set(names)) != len(names):
            raise ValueError("duplicate evolution parameter names")
        seen: dict[tuple[str, str, str, int], str] = {}
        for p in self.parameters:
            for b in p.bindings:
                for i in b.index:
                    key = (b.kind, b.name, b.attr, i)
                    if key in seen:
                        raise ValueError(f"{b.describe()}[{i}] is bound by both {seen[key]} and {p.name}")
                    seen[key] = p.name
            for h in p.hulls:
                key = ("hull", h.geom, "", 0)
                if key in seen:
                    raise ValueError(f"hull {h.geom} is bound by both {seen[key]} and {p.name}")
                seen[key] = p.name

    # -- the public description -----------------------------------------------------------
    @property
    def dim(self) -> int:
        return len(self.parameters)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parameters)

    @property
    def groups(self) -> dict[str, tuple[str, ...]]:
        out: dict[str, list[str]] = {}
        for p in self.parameters:
            out.setdefault(p.group, []).append(p.name)
        return {g: tuple(v) for g, v in out.items()}

    def __getitem__(self, name: str) -> EvolutionParameter:
        for p in self.parameters:
            if p.name == name:
                return p
        raise KeyError(f"no evolution parameter {name!r}; valid: {', '.join(self.names)}")

    def table(self) -> list[dict]:
        """The evolution as data: one dict per parameter (what the explorer and docs show)."""
        return [dict(index=i + 1, name=p.name, group=p.group, description=p.description,
                     quantity=p.quantity, theta_source=p.theta_source, theta_target=p.theta_target,
                     fields=[b.describe() for b in p.bindings] + [h.describe() for h in p.hulls])
                for i, p in enumerate(self.parameters)]

    def format_table(self) -> str:
        rows = [f"{'#':>2}  {'name':<22} {'group':<13} {'quantity':<34} {'θ_S':>9} {'θ_T':>9}  fields"]
        for r in self.table():
            rows.append(f"{r['index']:>2}  {r['name']:<22} {r['group']:<13} {r['quantity']:<34} "
                        f"{r['theta_source']:>9.4g} {r['theta_target']:>9.4g}  {len(r['fields'])}")
        return "\n".join(rows)

    # -- α ----------------------------------------------------------------------------------
    def validate(self, alpha: Sequence[float] | np.ndarray | float | None) -> np.ndarray:
        """α as a float64 vector of length D; a clear ValueError for anything else.

        ``None`` means the source robot; a scalar ``a`` means the diagonal α = a·1.
        """
        if alpha is None:
            return np.zeros(self.dim)
        arr = np.asarray(alpha, dtype=np.float64)
        if arr.ndim == 0:
            arr = np.full(self.dim, float(arr))
        if arr.shape != (self.dim,):
            raise ValueError(f"alpha for {self.robot} must have length {self.dim}: {self.dim} "
                             f"numbers, one per evolution parameter; got shape {arr.shape}")
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            i = int(bad[0])
            raise ValueError(f"alpha[{i}] ({self.names[i]}) is {arr[i]}: must be finite")
        bad = np.flatnonzero((arr < 0.0) | (arr > 1.0))
        if bad.size:
            i = int(bad[0])
            raise ValueError(f"alpha[{i}] ({self.names[i]}) = {arr[i]!r} is outside [0, 1]")
        return arr

    def apply_to_spec(self, spec: mujoco.MjSpec, alpha: np.ndarray) -> None:
        """Write θ(α) into an MjSpec (the from-scratch path).

        Collision hulls stay at true size in the spec: compile, then :class:`HullScaler`
        (what :func:`herd_core.assembly.model.compile_model` does); for a standalone file,
        :func:`herd_core.assembly.model.export_mjcf` scales them through their mesh assets."""
        alpha = self.validate(alpha)
        for a, p in zip(alpha, self.parameters, strict=True):
            for b in p.bindings:
                element = getattr(spec, _SPEC_KIND.get(b.kind, b.kind))(b.name)
                if element is None:
                    raise KeyError(f"assembly spec has no {b.kind} {b.name!r}")
                current = np.array(getattr(element, b.attr), dtype=np.float64).reshape(-1)
                value = b.value(a)
                if b.spec_offset is not None:
                    value = value + np.asarray(b.spec_offset)
                current[list(b.index)] = value
                if b.attr == "quat":
                    current /= np.linalg.norm(current)
                setattr(element, b.attr, current if current.size > 1 else float(current[0]))
        if self.remnants is not None and self.remnants.cut(alpha):
            for name in self.remnants.geoms:
                geom = spec.geom(name)
                geom.contype = geom.conaffinity = 0


class InPlaceEvolver:
    """Writes θ(α) into one compiled model in place (vectorised: one fancy index per field).

    The caller then recomputes what depends on those fields (``mj_setConst`` and the model
    statistics): :func:`herd_core.assembly.model.settle`.
    """

    def __init__(self, space: EvolutionSpace, model: mujoco.MjModel):
        self.space = space
        self.model = model
        groups: dict[tuple[str, bool], tuple[list[int], list[int], list[float], list[float]]] = {}
        for p_idx, p in enumerate(space.parameters):
            for b in p.bindings:
                _, obj = _KINDS[b.kind]
                eid = mujoco.mj_name2id(model, obj, b.name)
                if eid < 0:
                    raise KeyError(f"model has no {b.kind} {b.name!r} bound by {p.name}")
                if b.kind == "dof":
                    eid = int(model.jnt_dofadr[eid])
                arr = getattr(model, b.model_field)
                width = arr.shape[1] if arr.ndim == 2 else 1
                flat, params, src, tgt = groups.setdefault((b.model_field, b.log), ([], [], [], []))
                for i, s, t in zip(b.index, b.source, b.target, strict=True):
                    flat.append(eid * width + i)
                    params.append(p_idx)
                    src.append(s)
                    tgt.append(t)
        self._writes = []
        self._signs: dict[str, np.ndarray] = {}
        for (name, log), (f, p, s, t) in groups.items():
            src, tgt = np.array(s), np.array(t)
            if log:
                self._signs[name] = np.sign(src)
                src, tgt = np.log(np.abs(src)), np.log(np.abs(tgt))
            self._writes.append((name, log, np.array(f), np.array(p), src, tgt - src))
        quat_rows = {int(f) // 4 for name, _, fl, *_ in self._writes if name == "body_quat" for f in fl}
        self._quat_rows = np.array(sorted(quat_rows), dtype=int)
        self._hulls = HullScaler(space, model)
        self._remnants = RemnantWriter(space.remnants, model) if space.remnants else None

    def field_values(self, field: str, alpha, base: np.ndarray) -> np.ndarray:
        """``base`` (a copy of one model field) with every entry the evolution binds set to its
        value at α, by exactly the rule :meth:`apply` writes. For readers such as the viewer,
        which need a field's value at some α without touching a model."""
        alpha = self.space.validate(alpha)
        out = np.array(base, dtype=np.float64, copy=True)
        for name, log, flat, params, src, span in self._writes:
            if name == field:
                value = src + alpha[params] * span
                out.reshape(-1)[flat] = self._signs[name] * np.exp(value) if log else value
        return out

    def bound_elements(self, field: str) -> set[int]:
        """Ids of the elements (rows) of ``field`` that some parameter binds."""
        arr = getattr(self.model, field)
        width = arr.shape[1] if arr.ndim == 2 else 1
        return {int(f) // width for name, _, flat, *_ in self._writes if name == field for f in flat}

    def apply(self, alpha: np.ndarray, *, validated: bool = False) -> None:
        alpha = alpha if validated else self.space.validate(alpha)
        m = self.model
        for name, log, flat, params, src, span in self._writes:
            value = src + alpha[params] * span
            getattr(m, name).reshape(-1)[flat] = self._signs[name] * np.exp(value) if log else value
        self._hulls.apply(alpha)
        if self._remnants is not None:
            self._remnants.apply(alpha)
        if self._quat_rows.size:
            q = m.body_quat[self._quat_rows]
            m.body_quat[self._quat_rows] = q / np.linalg.norm(q, axis=1, keepdims=True)


class HullScaler:
    """Writes every :class:`HullBinding` of a space at α into one compiled model.

    Both paths use it: :class:`InPlaceEvolver` and the from-scratch compile, whose spec keeps
    the hulls at true size, so that the two agree bit for bit in these fields too."""

    def __init__(self, space: EvolutionSpace, model: mujoco.MjModel):
        self.model = model
        self._items = []
        users = np.bincount(np.asarray(model.geom_dataid)[np.asarray(model.geom_type)
                                                          == mujoco.mjtGeom.mjGEOM_MESH],
                            minlength=model.nmesh)
        for p_idx, p in enumerate(space.parameters):
            for h in p.hulls:
                g = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, h.geom)
                if g < 0:
                    raise KeyError(f"model has no geom {h.geom!r} scaled by {p.name}")
                mesh = int(model.geom_dataid[g])
                if model.mesh(mesh).name != h.mesh or users[mesh] != 1:
                    raise ValueError(f"hull {h.geom}: its mesh must be {h.mesh!r} and used by "
                                     f"this geom alone (it is {model.mesh(mesh).name!r}, "
                                     f"{users[mesh]} users)")
                va, vn = int(model.mesh_vertadr[mesh]), int(model.mesh_vertnum[mesh])
                if h.vert.shape != (vn, 3):
                    raise ValueError(f"hull {h.geom}: the binding's mesh does not match the model's")
                self._items.append((p_idx, h, g, slice(va, va + vn)))

    def apply(self, alpha: np.ndarray) -> None:
        m = self.model
        for p_idx, h, g, verts in self._items:
            s = h.scale(float(alpha[p_idx]))
            m.mesh_vert[verts] = h.vert * s     # float64 product, stored as MuJoCo's float32
            m.geom_aabb[g] = h.aabb * s
            m.geom_rbound[g] = h.rbound * s
            m.geom_size[g] = h.size * s


class RemnantWriter:
    """:class:`TargetRemnants` on a compiled model: the geoms' contype/conaffinity and their
    bodies' (the compiler's OR over a body's geoms, which the broad phase reads), both states
    worked out once here, since ``set_alpha`` runs once per sampled episode."""

    def __init__(self, remnants: TargetRemnants, model: mujoco.MjModel):
        self.model = model
        ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, g) for g in remnants.geoms]
        missing = [g for g, i in zip(remnants.geoms, ids, strict=True) if i < 0]
        if missing:
            raise KeyError(f"model has no remnant geom(s) {missing}")
        self._geoms = np.array(ids, dtype=int)
        self._contype = np.array(remnants.contype, dtype=model.geom_contype.dtype)
        self._conaffinity = np.array(remnants.conaffinity, dtype=model.geom_conaffinity.dtype)
        self._bodies = np.unique(model.geom_bodyid[self._geoms])
        self._body_values = {}
        for cut in (False, True):
            contype, conaffinity = model.geom_contype.copy(), model.geom_conaffinity.copy()
            contype[self._geoms] = 0 if cut else self._contype
            conaffinity[self._geoms] = 0 if cut else self._conaffinity
            rows = [np.flatnonzero(model.geom_bodyid == b) for b in self._bodies]
            self._body_values[cut] = (
                np.array([np.bitwise_or.reduce(contype[r]) for r in rows], dtype=contype.dtype),
                np.array([np.bitwise_or.reduce(conaffinity[r]) for r in rows],
                         dtype=conaffinity.dtype))

    def apply(self, alpha: np.ndarray) -> None:
        m = self.model
        cut = TargetRemnants.cut(alpha)
        m.geom_contype[self._geoms] = 0 if cut else self._contype
        m.geom_conaffinity[self._geoms] = 0 if cut else self._conaffinity
        m.body_contype[self._bodies], m.body_conaffinity[self._bodies] = self._body_values[cut]
