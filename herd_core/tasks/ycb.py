"""YCB grasp-and-move: pick up a YCB object and carry it to where a demonstration left it.

The task of the paper's visual-demonstration experiments (§5.2): the scene is
gymnasium-robotics' Relocate scene (same table, same hand, same arm ranges, so the robot
placements of Relocate serve it), with the ball replaced by a YCB object:

* a visual mesh for display (no collision, no mass) and convex collision pieces for physics
  (the object's convex decomposition where the data has one, else MuJoCo's hull of the visual
  mesh), the object's mass shared among the pieces by volume;
* the object starts at the demonstration's first pose (position and orientation) and the
  target is the demonstration's last object *position*; the orientation at the end is not
  part of success (the demonstrations' final orientations are not repeatable by design: the
  object is set down or held, however the human happened to turn it).

Task names: ``ycb:<object>`` (object standing upright at the table centre, target 20 cm above
it: for smoke tests and the explorer) or ``ycb:<object>@<retarget.npz>`` where the file is a
:class:`herd_core.demos.retarget.RetargetResult` whose first and last object poses define the
episode. The name is the whole task identity (a string, so run configs, worker processes and
model caches carry it as they carry ``door``).

Success: the object's origin within ``TARGET_TOLERANCE`` = 0.1 m of the target (Relocate's own
threshold; the mustard bottle is 19 cm tall) *while the robot holds it*, with the Hand
Manipulation Suite episode rule (more than 25 successful steps of 200). Sparse reward +10 / -0.1
as every task. Held means gripped: the object touches at least ``HOLD_BODIES`` = 2 distinct
bodies of the robot, and two of those contacts, on different bodies, push on it from opposing
sides (their contact normals at least 120° apart: ``HOLD_OPPOSITION`` = cos 120°); thumb against
a finger, palm against fingers, or the two pads of a gripper, so the test is the same for the
hand and for every evolved robot. Why:

* without a hold, the demonstrations setting the object down on the table let the target be
  reached by striking the object so that it slides or tumbles there; a reverse-curriculum run
  on the mustard bottle learned exactly that (the bottle thrown over 35 cm, the palm 0.6 m
  away), which is not the paper's "grasping and then moving the object" (§5.2);
* touching alone is not a grip either: the next run learned to flick the bottle up (no contact
  at all at its highest point) and then to touch it with three fingers from one side while it
  lay at the target; all 153 "held" success steps of its policy from demo frame 74 had no
  opposing pair of contacts (the largest angle between two contact normals was under 120°).

Reset: the object's start position is jittered by up to ``START_JITTER`` = 1 cm in x and y (so
that 100 evaluation episodes are 100 different episodes, not one); everything else is the
demonstration's. Episodes may also start from a demonstration state (:meth:`YcbTask.set_object_state`,
the reverse curriculum of :mod:`herd_core.curriculum`).

Observation (39, Relocate's layout, so that a Relocate-sized policy fits): the 30 hand joints,
palm - object, palm - target, object - target.
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np

from herd_core.kinematics import intrinsic_xyz_angles, quat_to_mat
from herd_core.tasks.base import StepResult, TaskKind, sparse_reward
from herd_core.tasks.relocate import RelocateTask
from herd_core.tasks.ycb_objects import YCB_OBJECTS, add_object_geoms, object_mesh, ycb_object

TARGET_TOLERANCE = 0.1   # m, object origin to target
HOLD_BODIES = 2          # distinct robot bodies the object must touch to count as held
HOLD_OPPOSITION = -0.5   # cos of the least angle between two gripping contacts' normals (120°)
START_JITTER = 0.01      # m, uniform in x and y
PREFIX = "ycb:"
OBJECT_JOINTS = ("OBJTx", "OBJTy", "OBJTz", "OBJRx", "OBJRy", "OBJRz")


def is_ycb_task(name: str) -> bool:
    return isinstance(name, str) and name.startswith(PREFIX)


def parse_ycb_task(name: str) -> tuple[str, Path | None]:
    """``ycb:<object>[@<retarget.npz>]`` → (object, demo file or None); clear errors otherwise."""
    if not is_ycb_task(name):
        raise ValueError(f"{name!r} is not a YCB task name (ycb:<object>[@<retarget.npz>])")
    body = name[len(PREFIX):]
    obj, _, demo = body.partition("@")
    ycb_object(obj)  # unknown objects: ValueError listing the known ones
    if not demo:
        return obj, None
    path = Path(demo)
    if not path.is_file():
        raise ValueError(f"task {name!r}: demonstration file {path} does not exist")
    return obj, path


def grips(bodies: np.ndarray, normals: np.ndarray, min_bodies: int = HOLD_BODIES,
          opposition: float = HOLD_OPPOSITION) -> bool:
    """Whether contacts on robot ``bodies`` (n,) with outward unit ``normals`` (n, 3) of the
    object grip it: ``min_bodies`` distinct bodies, and two contacts on different bodies whose
    normals have a dot product of at most ``opposition``."""
    bodies = np.asarray(bodies)
    if np.unique(bodies).size < min_bodies:
        return False
    dots = normals @ normals.T
    return bool(((dots <= opposition) & (bodies[:, None] != bodies[None, :])).any())


class YcbTask(RelocateTask):
    """Relocate's scene, observation and arm; the object, its start, target and success differ."""

    kind = TaskKind.PYTHON   # its success reads the contacts: evaluated in Python

    def __init__(self, name: str) -> None:
        self.object_name, self.demo_path = parse_ycb_task(name)
        self.name = name
        self.object = ycb_object(self.object_name)
        if self.demo_path is not None:
            with np.load(self.demo_path, allow_pickle=False) as f:
                if "object_pose" not in f.files:
                    raise ValueError(f"{self.demo_path}: not a retargeted demonstration "
                                     "(no object_pose array)")
                poses = np.asarray(f["object_pose"], float)
                demo_obj = str(f["object_name"]) if "object_name" in f.files else None
            if poses.ndim != 2 or poses.shape[1] != 7 or len(poses) < 2 \
                    or not np.isfinite(poses).all():
                raise ValueError(f"{self.demo_path}: object_pose must be (T >= 2, 7) finite")
            if demo_obj is not None and demo_obj != self.object_name:
                raise ValueError(f"task {name!r}: the demonstration is of {demo_obj}, "
                                 f"not {self.object_name}")
            self.start_pos, self.start_quat = poses[0, :3].copy(), poses[0, 3:] / np.linalg.norm(poses[0, 3:])
            self.target_pos = poses[-1, :3].copy()
        else:
            lowest = float(object_mesh(self.object_name).bounds[0, 2])
            self.start_pos = np.array([0.0, 0.0, -lowest + 1e-3])
            self.start_quat = np.array([1.0, 0.0, 0.0, 0.0])
            self.target_pos = self.start_pos + np.array([0.0, 0.0, 0.2])

    @property
    def scene_key(self) -> str:
        return "relocate"   # same scene: Relocate's robot placements and home postures serve

    # -- the scene ---------------------------------------------------------------------------
    def edit_scene(self, spec: mujoco.MjSpec) -> None:
        """Replace Relocate's ball by the object (called on the gym scene before compiling)."""
        body = spec.body("Object")
        for geom in list(body.geoms):
            spec.delete(geom)
        body.pos = self.start_pos
        body.quat = self.start_quat
        add_object_geoms(spec, body, self.object)

    # -- binding and scene randomisation --------------------------------------------------------
    def _bind(self, model: mujoco.MjModel) -> None:
        super()._bind(model)
        jids = [self._jnt(j) for j in OBJECT_JOINTS]
        self.obj_qadr = np.array([model.jnt_qposadr[j] for j in jids])
        self.obj_dadr = np.array([model.jnt_dofadr[j] for j in jids])
        # The robot: every body under the palm's root (the ADROIT forearm, or the target
        # robot's base in an assembly); table, tracker and object are not.
        robot_root = model.body_rootid[model.site_bodyid[self.grasp_site]]
        self._robot_body = model.body_rootid == robot_root
        self._geom_body = model.geom_bodyid.copy()

    def randomize(self, model, rng):
        obj = self.start_pos.copy()
        obj[:2] += rng.uniform(-START_JITTER, START_JITTER, size=2)
        scene = {"obj_pos": obj, "obj_quat": self.start_quat.copy(),
                 "target_pos": self.target_pos.copy()}
        self.set_scene(model, scene)
        return scene

    def set_scene(self, model, scene):
        model.body_pos[self.obj_body] = scene["obj_pos"]
        model.body_quat[self.obj_body] = scene["obj_quat"]
        model.site_pos[self.target_site] = scene["target_pos"]

    def read_scene(self, model):
        return {"obj_pos": model.body_pos[self.obj_body].copy(),
                "obj_quat": model.body_quat[self.obj_body].copy(),
                "target_pos": model.site_pos[self.target_site].copy()}

    def set_object_state(self, model: mujoco.MjModel, data: mujoco.MjData, pose: np.ndarray,
                         velocity: np.ndarray | None = None) -> None:
        """Put the object at a world pose (pos + quat wxyz) and velocity (linear, angular;
        world frame) by its six joints, relative to the body frame of the current scene."""
        pose = np.asarray(pose, float)
        p0, r0 = model.body_pos[self.obj_body], quat_to_mat(model.body_quat[self.obj_body])
        rel = r0.T @ quat_to_mat(pose[3:] / np.linalg.norm(pose[3:]))
        angles = intrinsic_xyz_angles(rel)
        data.qpos[self.obj_qadr[:3]] = r0.T @ (pose[:3] - p0)
        data.qpos[self.obj_qadr[3:]] = angles
        qvel = np.zeros(6)
        if velocity is not None:
            v = np.asarray(velocity, float)
            qvel[:3] = r0.T @ v[:3]
            # ω (world) = R0 (e_x ȧ + Rx(a) e_y ḃ + Rx(a)Ry(b) e_z ċ): solve for the rates.
            a, b = angles[0], angles[1]
            ca, sa, cb, sb = np.cos(a), np.sin(a), np.cos(b), np.sin(b)
            basis = np.array([[1.0, 0.0, sb], [0.0, ca, -sa * cb], [0.0, sa, ca * cb]])
            qvel[3:] = np.linalg.lstsq(basis, r0.T @ v[3:], rcond=None)[0]
        data.qvel[self.obj_dadr] = qvel

    # -- reward ------------------------------------------------------------------------------------------
    def _robot_contacts(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Over the current contacts: which are between the object and the robot, whether
        the object is their geom1, and the robot body of each."""
        bodies = self._geom_body[data.contact.geom]          # (ncon, 2)
        first = bodies[:, 0] == self.obj_body
        other = np.where(first, bodies[:, 1], bodies[:, 0])
        mine = (first | (bodies[:, 1] == self.obj_body)) & self._robot_body[other]
        return mine, first, other

    def held(self, data: mujoco.MjData) -> bool:
        """Whether the robot grips the object now (see the module docstring)."""
        if data.ncon == 0:
            return False
        mine, first, other = self._robot_contacts(data)
        if np.count_nonzero(mine) < HOLD_BODIES:   # most steps: cheap exit before the normals
            return False
        # MuJoCo's contact normal points from geom1 to geom2: outward from the object when
        # the object is geom1
        normals = data.contact.frame[mine, :3] * np.where(first[mine], 1.0, -1.0)[:, None]
        return grips(other[mine], normals)

    def hand_penetration(self, data: mujoco.MjData) -> float:
        """Deepest penetration (m, >= 0) between the robot and the object in the current
        contacts (those of the last mj_forward or step)."""
        if data.ncon == 0:
            return 0.0
        mine = self._robot_contacts(data)[0]
        return float(max(0.0, -data.contact.dist[mine].min())) if mine.any() else 0.0

    def evaluate(self, model, data):
        obj, palm, target, dist = self.positions(data)
        success = dist < TARGET_TOLERANCE and self.held(data)
        # Relocate's shaped reward, "lifted" measured from the start height of this object
        dense = -0.1 * float(np.linalg.norm(palm - obj))
        if obj[2] > model.body_pos[self.obj_body][2] + 0.02:
            dense += 1.0 - 0.5 * float(np.linalg.norm(palm - target)) - 0.5 * dist
        dense += 10.0 * (dist < 0.1) + 20.0 * (dist < 0.05)
        return StepResult(success=success, sparse=sparse_reward(success), dense=dense)


__all__ = ["HOLD_BODIES", "HOLD_OPPOSITION", "OBJECT_JOINTS", "START_JITTER", "TARGET_TOLERANCE",
           "YCB_OBJECTS", "YcbTask", "grips", "is_ycb_task", "parse_ycb_task"]
