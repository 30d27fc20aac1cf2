"""Build the combined robot of one (task, robot): compiled once, evolved in place afterwards.

The assembly is a *superset* model whose topology never changes along the evolution:

* the task scene exactly as gymnasium-robotics builds it (its XML, gym's actuator gain edits);
* robosuite's arm (with robosuite's joint defaults), its base placed so that, in the home
  posture, the flange carries the ADROIT forearm exactly at the gym forearm pose
  (:mod:`herd_core.assembly.placement`);
* the ADROIT forearm subtree (hand, 6-or-fewer arm joints, wrist, actuators, tendons, sensors)
  attached to the flange through a fixed mount frame;
* robosuite's gripper split into parts that ride on the hand: the gripper base under the palm,
  each gripper finger under the knuckle of the hand finger it replaces. The parts' fixed offsets
  are chosen so that, once the hand has fully evolved (every ADROIT joint frozen at its target
  point, forearm and palm offsets closed), the gripper sits on the flange exactly as robosuite
  mounts it;
* the robot's torque motors become joint position servos (kp/kv below, force-limited to
  robosuite's torque limits) with gravity compensation on the arm links, driven by the
  end-effector controller of :mod:`herd_core.control`;
* every hand–robot (and hand–gripper) body pair excluded from collision, and the robot's own
  pairs that robosuite's model never lets collide (:func:`targets.self_collision_excludes`).

What α changes is data on the compiled model (:mod:`herd_core.assembly.parameters`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cache

import mujoco
import numpy as np

from herd_core.assembly import placement, targets
from herd_core.assets import adroit_asset_dir
from herd_core.tasks import Task, make_task

ROBOTS = ("sawyer", "jaco")
ROBOT_BASE = "herd_robot_base"   # the static body that carries the robot arm
SOURCE_ROBOT = "adroit"   # the hand alone in gym's scene (herd_core.assembly.source), D = 0

# Hand finger → the robosuite gripper finger that replaces it (the rest shrink away), matched
# by where they sit: mounted on the hand, robosuite's Jaco "pinky" lies on the side of the
# ADROIT first finger and its "index" on the ring finger's side. Matched by name instead, the
# two knuckles would pass through each other half-way (0.3 mm apart at 0.5·1), with the two
# fingers' hulls 12 mm deep in each other; matched by place, they stay 44 mm apart throughout.
FINGER_MAP = {
    "sawyer": {"th": "l_finger", "ff": "r_finger"},
    "jaco": {"th": "thumb_proximal", "ff": "pinky_proximal", "rf": "index_proximal"},
}
KNUCKLE = {"th": "thbase", "ff": "ffknuckle", "mf": "mfknuckle", "rf": "rfknuckle",
           "lf": "lfmetacarpal"}
# Robot arm position servos. kp is per joint (shoulder → wrist); kv is explicit actuator
# damping, kept small against the armature so that the Euler integrator ADROIT uses stays stable.
SERVO_GAINS = {
    "sawyer": dict(kp=(3000, 3000, 1500, 1500, 400, 400, 200), kv=(300, 300, 150, 150, 40, 40, 20)),
    "jaco": dict(kp=(1000, 1000, 600, 600, 150, 100, 100), kv=(100, 100, 60, 60, 15, 10, 10)),
}


def check_robot(robot: str) -> str:
    if robot not in ROBOTS:
        raise ValueError(f"unknown robot {robot!r}; valid robots: {', '.join(ROBOTS)} "
                         "(and adroit, the source hand alone, for environments)")
    return robot


@dataclass(frozen=True)
class Servo:
    """A synchronised gripper joint (finger synchronisation)."""

    finger: str           # hand finger it belongs to (th, ff, rf)
    joint: str
    actuator: str | None
    range: tuple[float, float]
    ctrlrange: tuple[float, float]
    frozen: float         # its value while frozen (qpos0)
    close_sign: float     # +1: a larger ctrl closes


@dataclass(frozen=True)
class GripperLayout:
    finger_map: dict[str, str]
    part_bodies: dict[str, tuple[str, ...]]     # "base" and each kept hand finger → bodies
    servos: tuple[Servo, ...]
    knuckle_targets: dict[str, np.ndarray]      # kept finger → knuckle position in the palm frame
    palm_centre: np.ndarray                     # where redundant knuckles retract to
    grasp_site_in_palm: np.ndarray


@dataclass(frozen=True)
class ArmLayout:
    joints: tuple[str, ...]
    actuators: tuple[str, ...]
    ranges: tuple[tuple[float, float], ...]
    ee_body: str
    bodies: tuple[str, ...]


@dataclass
class Assembly:
    task: Task
    robot: str
    spec: mujoco.MjSpec
    arm: ArmLayout
    gripper: GripperLayout
    home_q: tuple[float, ...]
    mount_home: tuple[np.ndarray, np.ndarray]       # gym forearm world pose (H)
    mount_on_flange: tuple[np.ndarray, np.ndarray]  # forearm pose in the flange frame (M)
    hand_bodies: tuple[str, ...] = field(default=())


def _quat_from_mat(r: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(r, float).reshape(-1))
    return q


def _mat(q) -> np.ndarray:
    r = np.zeros(9)
    mujoco.mju_quat2Mat(r, np.asarray(q, float))
    return r.reshape(3, 3)


def _inv(p, r):
    return -r.T @ p, r.T


def _mul(a, b):
    return a[0] + a[1] @ b[0], a[1] @ b[1]


def gym_gain_edits(spec: mujoco.MjSpec, task: Task) -> None:
    """gymnasium-robotics edits actuator gains after loading; do the same, by name."""
    for name in task.actuators:
        act = spec.actuator(name)
        if name in ("A_WRJ1", "A_WRJ0"):
            act.gainprm[0], act.biasprm[1] = 10.0, -10.0
        elif name not in tuple(f"A_{j}" for j in task.arm_joints):
            act.gainprm[0], act.biasprm[1] = 1.0, -1.0


def _subtree(body: mujoco.MjsBody) -> list[str]:
    out = [body.name]
    for child in body.bodies:
        out += _subtree(child)
    return out


def _body_world_pose(model: mujoco.MjModel, data: mujoco.MjData, name: str):
    i = model.body(name).id
    return data.xpos[i].copy(), data.xmat[i].reshape(3, 3).copy()


@cache
def _pristine(task_name: str, robot: str) -> tuple[mujoco.MjSpec, dict]:
    return _build(task_name, robot)


def build_assembly(task_name: str, robot: str) -> Assembly:
    """A fresh spec of the combined robot of (task, robot), all α-bound values at α = 0."""
    check_robot(robot)
    task = make_task(task_name)
    spec, meta = _pristine(task_name, robot)
    return Assembly(task=task, robot=robot, spec=spec.copy(), **meta)


def _build(task_name: str, robot: str) -> tuple[mujoco.MjSpec, dict]:
    task = make_task(task_name)
    xml = adroit_asset_dir() / task.xml
    scene = mujoco.MjSpec.from_file(str(xml))
    task.edit_scene(scene)
    hand = mujoco.MjSpec.from_file(str(xml))
    gym_gain_edits(hand, task)

    # H: the forearm's world pose in the original scene, all joints at zero.
    ref = scene.compile()
    ref_data = mujoco.MjData(ref)
    mujoco.mj_kinematics(ref, ref_data)
    h_pose = _body_world_pose(ref, ref_data, "forearm")
    scene.delete(scene.body("forearm"))

    # -- the robot arm ------------------------------------------------------------------------
    arm_spec, arm_info = targets.arm_spec(robot)
    base_pos, base_yaw = placement.BASE_POSE[(task.scene_key, robot)]
    # A body of its own carries the robot, so that arm_length can move it (a frame's pose is
    # not a model field): see ROBOT_BASE in parameters.py.
    base = scene.worldbody.add_body(name=ROBOT_BASE, pos=base_pos, quat=_yaw_quat(base_yaw))
    # Massless and static; an explicit (empty) inertial keeps the compiler from deriving an
    # inertial frame from the body's position, which an in-place move would leave behind.
    base.explicitinertial = True
    base.ipos, base.iquat, base.mass, base.inertia = [0, 0, 0], [1, 0, 0, 0], 0.0, [0, 0, 0]
    targets.attach_unprefixed(base.add_frame(), arm_spec.body(arm_info.root_body))
    gains = SERVO_GAINS[robot]
    for name, kp, kv, (lo, hi) in zip(arm_info.actuator_names, gains["kp"], gains["kv"],
                                      arm_info.torque_limits, strict=True):
        act = scene.actuator(name)
        act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
        act.gainprm[:3] = [kp, 0, 0]
        act.biastype = mujoco.mjtBias.mjBIAS_AFFINE
        act.biasprm[:3] = [0, -kp, -kv]
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [lo, hi]
    for body in arm_info.link_bodies:
        scene.body(body).gravcomp = 1.0

    # -- the hand on the flange -----------------------------------------------------------------
    mount_pos, mount_quat = placement.MOUNT_FRAME[robot]
    # attach_body brings the source's sensors and other non-tree elements along: keep only the
    # hand in its copy of the scene (deleting a body deletes what refers to it).
    for body in list(hand.worldbody.bodies):
        if body.name != "forearm":
            hand.delete(body)
    fa = hand.body("forearm")
    fa.alt.type = mujoco.mjtOrientation.mjORIENTATION_QUAT
    fa.pos = [0, 0, 0]
    fa.quat = [1, 0, 0, 0]
    mount = scene.body(arm_info.ee_body).add_frame(pos=mount_pos, quat=mount_quat)
    _drop_shared_assets(scene, hand)
    targets.attach_unprefixed(mount, fa)
    hand_bodies = tuple(_subtree(scene.body("forearm")))

    # -- the gripper, split over palm and knuckles ---------------------------------------------
    g_spec, g_info = targets.gripper_spec(robot)
    m_pose = (np.asarray(mount_pos, float), _mat(mount_quat))
    g_pose = (np.asarray(g_info.mount_pos, float), _mat(g_info.mount_quat))
    gripper_in_palm = _mul(_inv(*m_pose), g_pose)   # F_g = M⁻¹·G: palm = flange·M at α = 1

    # Part poses relative to the gripper root, from a compile of the gripper alone.
    gm = targets.compile_quietly(g_spec.copy())
    gd = mujoco.MjData(gm)
    mujoco.mj_kinematics(gm, gd)
    root_pose = _body_world_pose(gm, gd, g_info.root_body)
    finger_map = {f: _gripper_body(g_info, b) for f, b in FINGER_MAP[robot].items()}

    base_only = g_spec.copy()
    for fb in finger_map.values():
        base_only.delete(base_only.body(fb))
    palm_frame = scene.body("palm").add_frame(pos=gripper_in_palm[0],
                                              quat=_quat_from_mat(gripper_in_palm[1]))
    targets.attach_unprefixed(palm_frame, base_only.body(g_info.root_body))
    part_bodies: dict[str, tuple[str, ...]] = {"base": tuple(_subtree(scene.body(g_info.root_body)))}
    knuckle_targets: dict[str, np.ndarray] = {}
    for f, fb in finger_map.items():
        finger_pose = _mul(_inv(*root_pose), _body_world_pose(gm, gd, fb))   # P_f
        q_f = _mul(gripper_in_palm, finger_pose)                              # in the palm frame
        knuckle = scene.body(KNUCKLE[f])
        # The knuckle keeps its orientation and moves to the finger's mount (knuckle_position):
        # the finger rides on it with the fixed offset that is exact once it arrives.
        rel = _mul(_inv(q_f[0], _mat(knuckle.quat)), q_f)
        # the attached body keeps its own offset from its gripper parent: the frame takes the rest
        own = (np.array(g_spec.body(fb).pos, float), _mat(g_spec.body(fb).quat))
        rel = _mul(rel, _inv(*own))
        knuckle_targets[f] = q_f[0]
        # A copy holding only this finger: attach_body brings the source's sensors, actuators
        # and assets along, and those of the base and the other fingers are attached elsewhere.
        finger_src = g_spec.copy()
        for other in finger_map.values():
            if other != fb:
                finger_src.delete(finger_src.body(other))
        for sensor in list(finger_src.sensors):
            finger_src.delete(sensor)
        _drop_shared_assets(scene, finger_src)
        targets.attach_unprefixed(knuckle.add_frame(pos=rel[0], quat=_quat_from_mat(rel[1])),
                                  finger_src.body(fb))
        part_bodies[f] = tuple(_subtree(scene.body(fb)))

    # Name the gripper's anonymous (visual) geoms, so the evolution and the viewer can address
    # them, and give each collision mesh a mesh of its own: the evolution scales a growing
    # part's hull in the compiled model's vertex array, and robosuite shares one finger mesh
    # between fingers that grow with different parameters (and with the visual geoms).
    for bodies in part_bodies.values():
        for body in bodies:
            for k, geom in enumerate(scene.body(body).geoms):
                if not geom.name:
                    geom.name = f"{body}_geom{k}"
                if geom.type == mujoco.mjtGeom.mjGEOM_MESH and (geom.contype or geom.conaffinity):
                    geom.meshname = _own_mesh(scene, geom.meshname, f"{geom.name}_hull").name

    eef = (np.asarray(g_info.eef_pos, float), _mat(g_info.eef_quat))
    grasp_site_in_palm = _mul(gripper_in_palm, eef)[0]

    owner = {b: f for f, bodies in part_bodies.items() if f != "base" for b in bodies}
    close = {a.joint: (a.name, a.ctrlrange, a.close_sign) for a in g_info.actuators}
    servos = []
    for joint in g_info.actuated_joints + g_info.passive_joints:
        jid = gm.joint(joint).id
        body = gm.body(int(gm.jnt_bodyid[jid])).name
        if body not in owner:
            raise AssertionError(f"gripper joint {joint} is not on a finger part")
        lo, hi = map(float, gm.jnt_range[jid])
        act, ctrlrange, sign = close.get(joint, (None, (lo, hi), 0.0))
        servos.append(Servo(finger=owner[body], joint=joint, actuator=act, range=(lo, hi),
                            ctrlrange=(float(ctrlrange[0]), float(ctrlrange[1])),
                            frozen=float(gm.qpos0[gm.jnt_qposadr[jid]]), close_sign=float(sign)))

    # -- collisions ------------------------------------------------------------------------------
    # The mid-phase's per-body bounding-volume trees (bvh_aabb) are built by the compiler and
    # are not refreshed by mj_setConst, so they would go stale as geoms grow in place. Without
    # the mid-phase every pair that passes the broad-phase (whose bounds *are* refreshed) goes to
    # the narrow-phase: the same contacts, with or without recompiling.
    scene.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_MIDPHASE
    robot_bodies = tuple(arm_info.link_bodies) + tuple(b for p in part_bodies.values() for b in p)
    for hb in hand_bodies:
        for rb in robot_bodies:
            scene.add_exclude(bodyname1=hb, bodyname2=rb)
    # The robot's own pairs that MuJoCo's parent filter skips in robosuite (the fingers and
    # their gripper, the gripper and the flange), which riding on the hand no longer relates,
    # and the Sawyer base / link 0 pair that touches at distance 0 (see the function).
    for b1, b2 in targets.self_collision_excludes(robot):
        scene.add_exclude(bodyname1=b1, bodyname2=b2)

    home_q = _polish_home(scene, arm_info.joint_names, h_pose,
                          np.asarray(placement.HOME_QPOS[(task.scene_key, robot)], float))
    meta = dict(
        arm=ArmLayout(joints=tuple(arm_info.joint_names), actuators=tuple(arm_info.actuator_names),
                      ranges=tuple(arm_info.joint_ranges), ee_body=arm_info.ee_body,
                      bodies=tuple(arm_info.link_bodies)),
        gripper=GripperLayout(finger_map=finger_map, part_bodies=part_bodies,
                              servos=tuple(servos), knuckle_targets=knuckle_targets,
                              palm_centre=np.asarray(gripper_in_palm[0], float),
                              grasp_site_in_palm=np.asarray(grasp_site_in_palm, float)),
        home_q=tuple(map(float, home_q)),
        mount_home=h_pose,
        mount_on_flange=m_pose,
        hand_bodies=hand_bodies,
    )
    return scene, meta


_MESH_ATTRS = ("file", "content_type", "refpos", "refquat", "scale", "inertia", "smoothnormal",
               "maxhullvert", "uservert", "usernormal", "usertexcoord", "userface",
               "userfacenormal", "userfacetexcoord")


def _own_mesh(scene: mujoco.MjSpec, name: str, copy_name: str):
    """A copy of mesh asset ``name`` under ``copy_name`` (same file, scale and frame)."""
    src = scene.mesh(name)
    if src is None:
        raise AssertionError(f"gripper mesh {name!r} not found in the assembly")
    dst = scene.add_mesh(name=copy_name)
    for attr in _MESH_ATTRS:
        setattr(dst, attr, getattr(src, attr))
    return dst


def _polish_home(scene: mujoco.MjSpec, joints, h_pose, q0: np.ndarray) -> np.ndarray:
    """The home posture to machine precision: the tabled one (4-6 digits) polished by IK."""
    from herd_core.kinematics import solve_pose_ik

    model = targets.compile_quietly(scene)
    quat = _quat_from_mat(h_pose[1])
    q, pos_err, rot_err = solve_pose_ik(model, mujoco.MjData(model), joints, "forearm",
                                        h_pose[0], quat, q0)
    if pos_err > 1e-9 or rot_err > 1e-9 or np.abs(q - q0).max() > 1e-2:
        raise AssertionError(f"home posture does not hold the forearm at its gym pose "
                             f"({pos_err:.2e} m, {rot_err:.2e} rad from {q0})")
    return q


def _drop_shared_assets(scene: mujoco.MjSpec, source: mujoco.MjSpec) -> None:
    """Delete from ``scene`` the assets that attaching a body of ``source`` brings along again.

    The hand comes from a second copy of the scene file, and ``attach_body`` copies that copy's
    meshes, materials and textures; the scene's own copies would then clash by name.
    """
    names = {e.name for e in list(source.meshes) + list(source.materials) + list(source.textures)}
    for element in list(scene.meshes) + list(scene.materials) + list(scene.textures):
        if element.name in names:
            scene.delete(element)
    # Default classes come along too; the scene's copies keep serving the scene under a new name
    # (two classes of one name would make the exported MJCF unreadable).
    for name in _default_names(source):
        clash = scene.find_default(name)
        if clash is not None and name != "main":
            clash.name = f"{name}_scene"


def _default_names(spec: mujoco.MjSpec) -> list[str]:
    import re

    return re.findall(r'<default\s+class="([^"]*)"', spec.to_xml())


def _gripper_body(info, short: str) -> str:
    for b in info.bodies:
        if b.endswith(short) and (b == short or b.endswith("_" + short)):
            return b
    raise KeyError(f"{info.robosuite_class} has no body {short!r}")


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


