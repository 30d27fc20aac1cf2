"""Compiled evolvable models: one compile per (task, robot), α applied in place afterwards.

:func:`compile_model` is the from-scratch reference (α written into the MjSpec, then compiled,
then the collision hulls scaled and the mesh geoms' bound positions written, which a spec
cannot hold without the compiler re-centring them);
:class:`EvolvableModel` is what simulation uses (α written into the compiled model). Both end
with :func:`settle`, so they agree to the bit (``tests/test_evolution.py``).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import mujoco
import numpy as np

from herd_core.assembly.build import SOURCE_ROBOT, build_assembly, check_robot
from herd_core.assembly.parameters import build_space
from herd_core.assembly.targets import compile_quietly
from herd_core.evolution import EvolutionSpace, HullScaler, InPlaceEvolver
from herd_core.tasks import make_task


def settle(model: mujoco.MjModel, data: mujoco.MjData | None = None) -> None:
    """Recompute what depends on the evolved fields: mj_setConst, then two statistics.

    (The robot's home posture is *not* qpos0: MuJoCo measures hinge angles from qpos0, so it
    is written into the state at every reset instead; see :meth:`EvolvableModel.reset_data`.)
    """
    mujoco.mj_setConst(model, data if data is not None else mujoco.MjData(model))
    # The compiler derives these two statistics as well and mj_setConst does not.
    model.stat.meaninertia = float(np.mean(model.dof_M0)) if model.nv else 1.0
    model.stat.meanmass = float(np.mean(model.body_mass[1:])) if model.nbody > 1 else 1.0


@cache
def _space(task: str, robot: str) -> EvolutionSpace:
    return build_space(build_assembly(task, robot))


def evolution_space(robot: str, task: str = "door") -> EvolutionSpace:
    """The evolution space of ``robot`` (D = 40 for sawyer, 42 for jaco, 0 for adroit alone).

    Names, groups and headline θ are the same for every task; the bound fields differ in the
    task's ADROIT arm joints and the robot's home posture.
    """
    make_task(task)
    if robot == SOURCE_ROBOT:
        return EvolutionSpace(SOURCE_ROBOT, ())
    check_robot(robot)
    return _space(task, robot)


@cache
def _pristine_model(task: str, robot: str) -> mujoco.MjModel:
    asm = build_assembly(task, robot)
    model = compile_quietly(asm.spec)
    settle(model)
    return model


def compile_model(task: str, robot: str, alpha=None) -> mujoco.MjModel:
    """Compile the robot F(α) of (task, robot) from scratch, α baked into the spec."""
    asm = build_assembly(task, robot)
    space = _space(task, robot)
    alpha = space.validate(alpha)
    space.apply_to_spec(asm.spec, alpha)
    model = compile_quietly(asm.spec)
    HullScaler(space, model).apply(alpha)
    _write_mesh_centres(model, space, alpha)
    settle(model)
    return model


def _write_mesh_centres(model: mujoco.MjModel, space: EvolutionSpace, alpha: np.ndarray) -> None:
    """Write the bound positions of mesh geoms as the in-place path does.

    A spec holds a mesh geom's authored position, and the compiler adds the mesh's centre to
    it; bound value + spec_offset + centre rounds differently from the bound value by up to an
    ulp (seen on Jaco's finger hulls), and contacts amplify an ulp into 3e-5 within 200 steps.
    The position is an input, θ(α), not something the compiler derives, so the from-scratch
    path writes it like the hulls, by the binding's own expression."""
    for a, p in zip(alpha, space.parameters, strict=True):
        for b in p.bindings:
            if b.spec_offset is not None and (b.kind, b.attr) == ("geom", "pos"):
                model.geom_pos[model.geom(b.name).id, list(b.index)] = b.value(float(a))


def _scale_hulls_in_spec(spec: mujoco.MjSpec, space: EvolutionSpace, alpha: np.ndarray) -> None:
    """Scale the collision hulls through their mesh assets, for a file that stands alone.

    The compiler centres a mesh geom on its mesh, by an offset that scales with the mesh; the
    geom position written by apply_to_spec assumed the true-size offset (``spec_offset``).
    Equal to the in-place hulls up to the compiler's float32 rounding of the vertices."""
    for a, p in zip(alpha, space.parameters, strict=True):
        for h in p.hulls:
            s = h.scale(float(a))
            mesh = spec.mesh(h.mesh)
            mesh.scale = np.asarray(mesh.scale, dtype=np.float64) * s
            geom = spec.geom(h.geom)
            for b in p.bindings:
                if (b.kind, b.name, b.attr) == ("geom", h.geom, "pos") and b.spec_offset:
                    geom.pos = np.asarray(geom.pos, dtype=np.float64) \
                        + (s - 1.0) * np.asarray(b.spec_offset)


def export_mjcf(task: str, robot: str, alpha, path: str | Path) -> Path:
    """Write F(α) as a standalone MJCF file (meshes referenced by absolute path)."""
    asm = build_assembly(task, robot)
    space = _space(task, robot)
    alpha = space.validate(alpha)
    space.apply_to_spec(asm.spec, alpha)
    spec = asm.spec
    _scale_hulls_in_spec(spec, space, alpha)
    compile_quietly(spec)  # validates before writing
    # Make every asset path absolute so the file stands alone.
    base = Path(spec.modelfiledir)
    for items, folder in ((spec.meshes, spec.meshdir), (spec.textures, spec.texturedir)):
        for item in items:
            if item.file and not Path(item.file).is_absolute():
                item.file = str((base / folder / item.file).resolve())
    spec.meshdir = spec.texturedir = ""
    xml = spec.to_xml()
    path = Path(path)
    path.write_text(xml)
    return path


@dataclass
class EvolvableModel:
    """A private compiled model of (task, robot) that changes robot in ≈0.2 ms."""

    task: str
    robot: str

    def __post_init__(self) -> None:
        self.assembly = build_assembly(self.task, self.robot)
        self.space = _space(self.task, self.robot)
        self.model = copy.copy(_pristine_model(self.task, self.robot))
        self._evolver = InPlaceEvolver(self.space, self.model)
        self._data = mujoco.MjData(self.model)
        self.alpha = np.zeros(self.space.dim)
        self.set_alpha(self.alpha)

    def set_alpha(self, alpha) -> np.ndarray:
        alpha = self.space.validate(alpha)
        self._evolver.apply(alpha, validated=True)
        settle(self.model, self._data)
        self.alpha = alpha.copy()
        return self.alpha

    def reset_data(self, data: mujoco.MjData) -> None:
        """mj_resetData plus the robot's home posture (where the confinement holds it at α = 0)."""
        mujoco.mj_resetData(self.model, data)
        data.qpos[self._home_adr] = self._home_q

    @property
    def _home_adr(self) -> np.ndarray:
        m = self.model
        return np.array([m.jnt_qposadr[m.joint(j).id] for j in self.assembly.arm.joints])

    @property
    def _home_q(self) -> np.ndarray:
        return np.asarray(self.assembly.home_q)
