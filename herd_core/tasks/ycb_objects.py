"""YCB objects for the grasp-and-move tasks: which mesh files, in which object frame.

An object's *frame* matters because a visual demonstration gives the object's 6-D pose in it.
DexYCB (and the DexMV capture, which follows it) uses the frame of YCB's ``textured_simple``
meshes; the DexMV assets ship those meshes for 006 and 011 (``textured_simple_blender.msh``)
with convex collision pieces in the same frame, so for these two a demonstrated pose can be
applied to the mesh as it is. 007 and 008 exist offline only in vikashplus/YCB_sim, whose
meshes sit in YCB_sim's own frame (it offsets each mesh so that the object rests on z = 0);
a DexYCB pose of those objects would need the offset between the two frames, which is not
available offline, so for them the task uses YCB_sim's frame and documents it.

Meshes are read through MuJoCo (the ``.msh`` format is MuJoCo's own). MuJoCo re-centres a
mesh on its inertial frame at compile time and moves the geom to compensate; :func:`load_mesh`
undoes that, so the trimesh it returns is in the file's coordinates, the object frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from pathlib import Path

import mujoco
import numpy as np

from herd_core.assets import shared_data_dir


@dataclass(frozen=True)
class YcbObject:
    """Where one object's meshes are, relative to the reference-data folder."""

    name: str
    visual: str                      # mesh file, object frame
    collision: tuple[str, ...]       # convex pieces in the same frame; () = the visual's hull
    mass: float                      # kg (YCB_sim's values)
    frame: str                       # "dexycb" or "ycb_sim"
    visual_offset: tuple[float, ...] = (0.0, 0.0, 0.0)  # YCB_sim places its mesh with a pos

    def path(self, relative: str, data_dir: Path | None = None) -> Path:
        root = data_dir if data_dir is not None else shared_data_dir()
        if root is None:
            raise FileNotFoundError(
                f"the YCB meshes of {self.name} are third-party reference data that herd does "
                "not ship; set HERD_DATA_DIR to the folder holding ycb_sim/ and dexmv_sim/")
        path = root / relative
        if not path.is_file():
            raise FileNotFoundError(f"{self.name}: mesh file {path} is missing")
        return path


_DEXMV = "dexmv_sim/hand_imitation/env/models/assets/ycb"
YCB_OBJECTS: dict[str, YcbObject] = {
    "006_mustard_bottle": YcbObject(
        "006_mustard_bottle", f"{_DEXMV}/visual/006_mustard_bottle/textured_simple_blender.msh",
        (f"{_DEXMV}/collision/006_mustard_bottle/006_mustard_bottle_1.stl",
         f"{_DEXMV}/collision/006_mustard_bottle/006_mustard_bottle_2.stl"), 0.431, "dexycb"),
    "011_banana": YcbObject(
        "011_banana", f"{_DEXMV}/visual/011_banana/textured_simple_blender.msh",
        (f"{_DEXMV}/collision/011_banana/011_banana_1.stl",
         f"{_DEXMV}/collision/011_banana/011_banana_2.stl"), 0.066, "dexycb"),
    "007_tuna_fish_can": YcbObject(
        "007_tuna_fish_can", "ycb_sim/meshes/007_tuna_fish_can.msh", (), 0.171, "ycb_sim",
        (0.026, 0.022, 0.002)),
    "008_pudding_box": YcbObject(
        "008_pudding_box", "ycb_sim/meshes/008_pudding_box.msh", (), 0.187, "ycb_sim",
        (0.016, -0.01, 0.0)),
}


def ycb_object(name: str) -> YcbObject:
    """The registry entry of ``name``; unknown names raise a ValueError listing the known ones."""
    try:
        return YCB_OBJECTS[name]
    except KeyError:
        raise ValueError(f"unknown YCB object {name!r}; known: {', '.join(YCB_OBJECTS)}") from None


@cache
def load_mesh(path: str | Path):
    """A mesh file (``.msh``, ``.stl``, ``.obj``) as a ``trimesh.Trimesh`` in file coordinates."""
    import trimesh

    spec = mujoco.MjSpec()
    mesh = spec.add_mesh()
    mesh.name = "m"
    mesh.file = str(path)
    geom = spec.worldbody.add_body().add_geom()
    geom.type = mujoco.mjtGeom.mjGEOM_MESH
    geom.meshname = "m"
    model = spec.compile()
    n_v, n_f = int(model.mesh_vertnum[0]), int(model.mesh_facenum[0])
    vert = model.mesh_vert[:n_v].astype(np.float64)
    face = model.mesh_face[:n_f].astype(np.int64)
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, model.geom_quat[0])
    vert = vert @ rot.reshape(3, 3).T + model.geom_pos[0]
    return trimesh.Trimesh(vertices=vert, faces=face, process=False)


def object_mesh(name: str, data_dir: Path | None = None):
    """The object's visual mesh in its frame (YCB_sim objects: with YCB_sim's offset applied)."""
    obj = ycb_object(name)
    mesh = load_mesh(obj.path(obj.visual, data_dir)).copy()
    mesh.apply_translation(obj.visual_offset)
    return mesh


def add_object_geoms(spec: mujoco.MjSpec, body: mujoco.MjsBody, obj: YcbObject) -> None:
    """Give ``body`` the object: a visual mesh (no collision, no mass) and its convex collision
    pieces (or the visual's hull), with the object's mass spread uniformly over the pieces.

    The mass properties are written explicitly: a scene's ``<inertial>`` (Relocate's ball)
    would otherwise stay, since the compiler only infers inertia for bodies that have none."""
    visual = _add_mesh(spec, f"{obj.name}_visual", obj.path(obj.visual))
    g = body.add_geom()
    g.name, g.type, g.meshname = "ycb_visual", mujoco.mjtGeom.mjGEOM_MESH, visual
    g.pos = obj.visual_offset
    g.contype, g.conaffinity, g.group, g.density = 0, 0, 1, 0.0
    g.rgba = [0.95, 0.8, 0.1, 1.0]
    pieces = obj.collision or (obj.visual,)
    offset = np.zeros(3) if obj.collision else np.array(obj.visual_offset)
    hulls = [load_mesh(obj.path(p)).convex_hull for p in pieces]
    volumes = np.array([h.volume for h in hulls])
    masses = obj.mass * volumes / volumes.sum()
    for k, (piece, mass) in enumerate(zip(pieces, masses, strict=True)):
        c = body.add_geom()
        c.name, c.type = f"ycb_collision_{k}", mujoco.mjtGeom.mjGEOM_MESH
        c.meshname = _add_mesh(spec, f"{obj.name}_collision_{k}", obj.path(piece))
        c.pos = offset
        c.condim, c.group = 4, 3
        c.mass = float(mass)
        c.rgba = [0.9, 0.7, 0.1, 0.0]
    coms = np.array([h.center_mass for h in hulls]) + offset
    com = masses @ coms / masses.sum()
    inertia = np.zeros((3, 3))
    for h, m, c in zip(hulls, masses, coms, strict=True):
        d = c - com
        inertia += h.moment_inertia * (m / h.mass) + m * (d @ d * np.eye(3) - np.outer(d, d))
    body.explicitinertial = True
    body.mass = float(masses.sum())
    body.ipos = com
    body.iquat = [1.0, 0.0, 0.0, 0.0]
    body.inertia = np.zeros(3)
    body.fullinertia = [inertia[0, 0], inertia[1, 1], inertia[2, 2],
                        inertia[0, 1], inertia[0, 2], inertia[1, 2]]


def _add_mesh(spec: mujoco.MjSpec, name: str, path: Path) -> str:
    mesh = spec.add_mesh()
    mesh.name = name
    mesh.scale = [1.0, 1.0, 1.0]   # the ADROIT assets default meshes to millimetres
    mesh.file = str(path.resolve())
    return name
