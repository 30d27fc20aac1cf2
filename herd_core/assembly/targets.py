"""The target robots and grippers exactly as robosuite 1.5.2 models them, as MjSpecs.

The source of truth is robosuite itself: every spec here is parsed from the MJCF that robosuite's own
model classes generate (``Sawyer().get_xml()``, ``RethinkGripper().get_xml()``, ...), so nothing is
re-typed and whatever the classes add to the raw files is kept. Two of those additions matter:

* ``RobotModel.__init__`` writes per-joint defaults into joints that do not set them (``force=False``):
  frictionloss 0.1, damping 0.1, armature 5/(i+1). Loading ``robot.xml`` directly drops them, and the
  armature alone decides whether a soft freeze of the arm holds the hand's mount (alpha0-feasibility.md,
  pitfall 4). Sawyer gets all three (its j5/j6 keep damping 0.2/0.1 from the XML); Jaco gets only the
  armature (its XML sets damping 0.1/0.01 and frictionloss 0.01 itself).
* Gripper MJCF files carry no ``<compiler angle=...>``: robosuite merges them into the robot's XML,
  whose compiler says ``angle="radian"``. Compiled on their own they would read Jaco's joint ranges,
  ``ref`` values and eulers in degrees, so the gripper specs are switched to radians explicitly.

What is not included: robosuite's pedestal (``RethinkMount``, the robots' ``default_base``) is added
by ``robosuite.robots.Robot``, not by the model classes, so the arm specs end at ``robot0_base``;
the placement code positions that body directly. The torque motors stay in the arm specs (the
assembly converts them); the grippers keep their position actuators.

Names keep robosuite's prefixes: ``robot0_`` for the arm, ``gripper0_`` for the gripper.
"""

from __future__ import annotations

import contextlib
import logging
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

ROBOTS: tuple[str, ...] = ("sawyer", "jaco")
ARM_PREFIX = "robot0_"
GRIPPER_PREFIX = "gripper0_"

# robosuite class names per target robot (robosuite/models/robots/manipulators/*_robot.py,
# ``default_gripper``): the HERD paper's Sawyer + Rethink gripper and Jaco + Jaco three-finger gripper.
_ROBOSUITE_CLASSES: dict[str, tuple[str, str]] = {
    "sawyer": ("Sawyer", "RethinkGripper"),
    "jaco": ("Jaco", "JacoThreeFingerGripper"),
}

# robosuite's logger (robosuite/utils/log_utils.py); it warns about missing private macros and
# optional packages on import.
_ROBOSUITE_LOGGER = "robosuite_logs"


class _OnlyErrors(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno >= logging.ERROR


@contextlib.contextmanager
def _quiet_robosuite() -> Iterator[None]:
    """Drop robosuite's import-time warnings; a logger filter survives robosuite's own setLevel."""
    logger = logging.getLogger(_ROBOSUITE_LOGGER)
    only_errors = _OnlyErrors()
    logger.addFilter(only_errors)
    try:
        yield
    finally:
        logger.removeFilter(only_errors)


def _check_robot(robot: str) -> None:
    if robot not in _ROBOSUITE_CLASSES:
        raise ValueError(f"unknown target robot {robot!r}; expected one of {ROBOTS}")


def robosuite_arm_model(robot: str) -> Any:
    """A fresh robosuite arm model object (``robosuite.models.robots.Sawyer`` / ``Jaco``), idn 0."""
    _check_robot(robot)
    with _quiet_robosuite():
        from robosuite.models import robots

        return getattr(robots, _ROBOSUITE_CLASSES[robot][0])(idn=0)


def robosuite_gripper_model(robot: str) -> Any:
    """A fresh robosuite gripper model object for ``robot``'s default gripper, idn 0."""
    _check_robot(robot)
    with _quiet_robosuite():
        from robosuite.models import grippers

        return getattr(grippers, _ROBOSUITE_CLASSES[robot][1])(idn=0)


def robosuite_reference_model(robot: str, *, with_gripper: bool = True) -> mujoco.MjModel:
    """robosuite's own compiled arm (+ gripper) model, merged the way robosuite merges it.

    This is the reference the specs of this module are checked against: ``add_gripper`` then
    ``MujocoWorldBase().merge`` and compile, as ``robosuite.robots.Robot`` does (without the mount).
    """
    arm = robosuite_arm_model(robot)
    if with_gripper:
        arm.add_gripper(robosuite_gripper_model(robot))
    with _quiet_robosuite():
        from robosuite.models.world import MujocoWorldBase

        world = MujocoWorldBase()
        world.merge(arm)
        return world.get_model(mode="mujoco")


def self_collision_excludes(robot: str) -> tuple[tuple[str, str], ...]:
    """Body pairs of robosuite's arm + gripper that must never collide with each other.

    MuJoCo's parent filter skips a body pair that shares a weld, or where one body is welded to
    the other's parent. robosuite's model relies on it: the fingers of the Jaco hand overlap its
    palm by 13 mm, and the gripper touches the flange. The assembly re-parents the gripper onto
    the ADROIT palm and knuckles, so those relations are gone and must be stated as excludes.

    The filter's one exception, a parent welded to the world, is not kept: robosuite's Sawyer
    base (``robot0_right_arm_base_link``, static) and link 0 (``robot0_right_l0``, on j0) touch
    at distance exactly 0 in every posture. Whether that contact is active flips with changes of
    1e-7 in the state and brakes j0 by milliradians within a step, so one robot's success rate
    became a coin toss shared by all its episodes. The pair is excluded; nothing else changes.
    """
    m = robosuite_reference_model(robot)
    weld = m.body_weldid
    parent_weld = weld[m.body_parentid]
    pairs = []
    for a in range(1, m.nbody):
        for b in range(a + 1, m.nbody):
            if weld[a] == weld[b] or weld[a] == parent_weld[b] or weld[b] == parent_weld[a]:
                pairs.append((m.body(a).name, m.body(b).name))
    return tuple(pairs)


# --------------------------------------------------------------------------------------------
# Arms
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ArmInfo:
    """Facts about a target arm, read from the compiled robosuite model (names are prefixed).

    ``torque_limits`` are the torque motors' ctrlrange (N m); joint parameters are per joint, in
    ``joint_names`` order, with the robosuite defaults applied. ``link_bodies`` lists every body of
    the arm below the world in tree order (including robosuite's zero-mass helper bodies), with
    ``link_masses`` alongside. ``ee_body`` is robosuite's ``right_hand``, the flange the gripper
    mounts on.
    """

    robot: str
    root_body: str
    ee_body: str
    joint_names: tuple[str, ...]
    joint_ranges: tuple[tuple[float, float], ...]
    armature: tuple[float, ...]
    damping: tuple[float, ...]
    frictionloss: tuple[float, ...]
    actuator_names: tuple[str, ...]
    torque_limits: tuple[tuple[float, float], ...]
    link_bodies: tuple[str, ...]
    link_masses: tuple[float, ...]
    init_qpos: tuple[float, ...]
    robosuite_class: str
    default_mount: str  # robosuite's default base for this arm; NOT part of the spec

    @property
    def nq(self) -> int:
        return len(self.joint_names)

    # Short aliases used by the assembly code.
    @property
    def joints(self) -> tuple[str, ...]:
        return self.joint_names

    @property
    def actuators(self) -> tuple[str, ...]:
        return self.actuator_names

    @property
    def ranges(self) -> tuple[tuple[float, float], ...]:
        return self.joint_ranges

    @property
    def bodies(self) -> tuple[str, ...]:
        return self.link_bodies

    def joint_margin(self, q: np.ndarray) -> np.ndarray:
        """Distance of each joint of ``q`` to its nearer range limit (negative when outside)."""
        rng = np.asarray(self.joint_ranges)
        q = np.asarray(q, dtype=float)
        return np.minimum(q - rng[:, 0], rng[:, 1] - q)


def _pairs(a: np.ndarray) -> tuple[tuple[float, float], ...]:
    return tuple((float(lo), float(hi)) for lo, hi in np.asarray(a).reshape(-1, 2))


def _floats(a: np.ndarray) -> tuple[float, ...]:
    return tuple(float(x) for x in np.asarray(a).reshape(-1))


def _vec3(a: np.ndarray) -> tuple[float, float, float]:
    x, y, z = (float(v) for v in np.asarray(a).reshape(3))
    return (x, y, z)


def _quat4(a: np.ndarray) -> tuple[float, float, float, float]:
    w, x, y, z = (float(v) for v in np.asarray(a).reshape(4))
    return (w, x, y, z)


def _arm_info(robot: str, rs_model: Any, m: mujoco.MjModel) -> ArmInfo:
    joints = tuple(m.joint(j).name for j in range(m.njnt))
    dofs = m.jnt_dofadr
    return ArmInfo(
        robot=robot,
        root_body=rs_model.root_body,
        ee_body=rs_model.eef_name["right"],
        joint_names=joints,
        joint_ranges=_pairs(m.jnt_range),
        armature=_floats(m.dof_armature[dofs]),
        damping=_floats(m.dof_damping[dofs]),
        frictionloss=_floats(m.dof_frictionloss[dofs]),
        actuator_names=tuple(m.actuator(a).name for a in range(m.nu)),
        torque_limits=_pairs(m.actuator_ctrlrange),
        link_bodies=tuple(m.body(b).name for b in range(1, m.nbody)),
        link_masses=_floats(m.body_mass[1:]),
        init_qpos=_floats(rs_model.init_qpos),
        robosuite_class=_ROBOSUITE_CLASSES[robot][0],
        default_mount=str(rs_model.default_base),
    )


def arm_spec(robot: str) -> tuple[mujoco.MjSpec, ArmInfo]:
    """The arm of ``robot`` ("sawyer" / "jaco") as robosuite models it, and its facts.

    The spec's only world child is ``robot0_base``; attach it wherever the base should stand.
    """
    rs_model = robosuite_arm_model(robot)
    spec = mujoco.MjSpec.from_string(rs_model.get_xml())
    spec.compiler.degree = False  # robot.xml says angle="radian"; keep it explicit for attaching
    return spec, _arm_info(robot, rs_model, spec.compile())


# --------------------------------------------------------------------------------------------
# Grippers
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GeomInfo:
    """One gripper geom as compiled; ``pos``/``quat`` are in the frame of ``body``."""

    name: str
    body: str
    type: str  # "box", "mesh", "cylinder", ... (mjtGeom without the prefix)
    size: tuple[float, float, float]
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]
    mesh: str  # "" unless is_mesh
    group: int
    contype: int
    conaffinity: int
    is_collision: bool  # contype | conaffinity nonzero
    is_mesh: bool


@dataclass(frozen=True)
class GripperActuatorInfo:
    """A gripper position servo. ``close_sign`` is +1 when a larger ctrl closes the finger.

    robosuite maps its gripper action a in [-1, 1] (+1 = close) to
    ``ctrl = mid(ctrlrange) + half(ctrlrange) * format_action(a)``; ``close_sign`` is the sign of
    ``format_action(+1)`` for this actuator.
    """

    name: str
    joint: str
    ctrlrange: tuple[float, float]
    kp: float
    forcerange: tuple[float, float]
    close_sign: int


@dataclass(frozen=True)
class TendonCouplingInfo:
    """A fixed tendon coupling gripper joints (Jaco: proximal-distal), with its equality if any."""

    name: str
    joints: tuple[str, ...]
    coefs: tuple[float, ...]
    stiffness: float
    springlength: float
    frictionloss: float
    range: tuple[float, float]
    equality: str  # name of the tendon equality that holds the length, "" if none


@dataclass(frozen=True)
class ServoInfo:
    """One actuated gripper joint with its servo, flattened for the assembly code.

    ``qpos0`` is the joint's reference position (MuJoCo ``qpos0``, i.e. its ``ref``); ``body`` is
    the finger body the joint moves.
    """

    joint: str
    actuator: str
    body: str
    range: tuple[float, float]
    ctrlrange: tuple[float, float]
    kp: float
    forcerange: tuple[float, float]
    damping: float
    armature: float
    qpos0: float
    close_sign: int


@dataclass(frozen=True)
class GripperInfo:
    """Facts about a target gripper, read from the compiled robosuite gripper model.

    ``mount_pos``/``mount_quat`` give the pose of ``root_body`` in the arm's ``ee_body`` frame when
    robosuite mounts the gripper (``ManipulatorModel.add_gripper`` merges the gripper's root body
    verbatim under ``right_hand``; ``Robot`` overrides it only if the arm model defines
    ``gripper_mount_pos_offset``/``gripper_mount_quat_offset``, which Sawyer and Jaco do not).
    ``eef_pos``/``eef_quat`` give robosuite's ``eef`` body (the grip site) in the root frame.
    ``finger_bodies[i]`` carries ``actuated_joints[i]``.
    """

    robot: str
    robosuite_class: str
    root_body: str
    eef_body: str
    eef_pos: tuple[float, float, float]
    eef_quat: tuple[float, float, float, float]
    mount_pos: tuple[float, float, float]
    mount_quat: tuple[float, float, float, float]
    finger_bodies: tuple[str, ...]
    actuated_joints: tuple[str, ...]
    actuated_ranges: tuple[tuple[float, float], ...]
    actuated_damping: tuple[float, ...]
    actuated_armature: tuple[float, ...]
    actuated_frictionloss: tuple[float, ...]
    passive_joints: tuple[str, ...]
    passive_ranges: tuple[tuple[float, float], ...]
    tendons: tuple[TendonCouplingInfo, ...]
    actuators: tuple[GripperActuatorInfo, ...]
    geoms: tuple[GeomInfo, ...]
    bodies: tuple[str, ...]
    body_masses: tuple[float, ...]
    init_qpos: tuple[float, ...]  # robosuite's gripper init_qpos, in joint order of the model
    grip_site: str  # robosuite's "grip_site" (on the eef body)
    servos: tuple[ServoInfo, ...]  # one per actuator, in actuator order
    prefix: str = GRIPPER_PREFIX


def _geom_type_name(t: int) -> str:
    return mujoco.mjtGeom(int(t)).name.removeprefix("mjGEOM_").lower()


def _tendons(m: mujoco.MjModel) -> tuple[TendonCouplingInfo, ...]:
    held_by: dict[int, str] = {}
    for e in range(m.neq):
        if int(m.eq_type[e]) == int(mujoco.mjtEq.mjEQ_TENDON):
            held_by[int(m.eq_obj1id[e])] = m.equality(e).name
    out = []
    for t in range(m.ntendon):
        adr, num = m.tendon_adr[t], m.tendon_num[t]
        if any(int(m.wrap_type[adr + i]) != int(mujoco.mjtWrap.mjWRAP_JOINT) for i in range(num)):
            continue  # only fixed (joint) tendons couple gripper joints
        out.append(
            TendonCouplingInfo(
                name=m.tendon(t).name,
                joints=tuple(m.joint(int(m.wrap_objid[adr + i])).name for i in range(num)),
                coefs=_floats(m.wrap_prm[adr : adr + num]),
                stiffness=float(m.tendon_stiffness[t]),
                springlength=float(m.tendon_lengthspring[t][0]),
                frictionloss=float(m.tendon_frictionloss[t]),
                range=(float(m.tendon_range[t][0]), float(m.tendon_range[t][1])),
                equality=held_by.get(t, ""),
            )
        )
    return tuple(out)


def _relative_pose(
    pos_a: np.ndarray, quat_a: np.ndarray, pos_b: np.ndarray, quat_b: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pose of frame b expressed in frame a (both given in a common frame)."""
    qa_inv = np.zeros(4)
    mujoco.mju_negQuat(qa_inv, quat_a)
    rel_pos = np.zeros(3)
    mujoco.mju_rotVecQuat(rel_pos, np.asarray(pos_b) - np.asarray(pos_a), qa_inv)
    rel_quat = np.zeros(4)
    mujoco.mju_mulQuat(rel_quat, qa_inv, quat_b)
    return rel_pos, rel_quat


def _gripper_info(robot: str, rs_gripper: Any, rs_arm: Any, m: mujoco.MjModel) -> GripperInfo:
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    root = m.body(rs_gripper.root_body).id
    eef = m.body(rs_gripper.correct_naming("eef")).id
    eef_pos, eef_quat = _relative_pose(d.xpos[root], d.xquat[root], d.xpos[eef], d.xquat[eef])

    # The root body's own pose is what robosuite merges under right_hand (see GripperInfo).
    mount_pos = np.array(m.body_pos[root])
    mount_quat = np.array(m.body_quat[root])
    custom_pos = rs_arm.gripper_mount_pos_offset.get("right")
    custom_quat = rs_arm.gripper_mount_quat_offset.get("right")
    if custom_pos is not None:
        mount_pos = np.asarray(custom_pos, dtype=float)
    if custom_quat is not None:
        mount_quat = np.asarray(custom_quat, dtype=float)

    close = np.sign(np.asarray(rs_gripper.format_action(np.ones(rs_gripper.dof)), dtype=float))
    if close.shape != (m.nu,) or not np.all(close != 0):
        raise RuntimeError(f"unexpected robosuite format_action output {close} for {robot}")

    act_joints = [int(m.actuator_trnid[a][0]) for a in range(m.nu)]
    actuators = tuple(
        GripperActuatorInfo(
            name=m.actuator(a).name,
            joint=m.joint(act_joints[a]).name,
            ctrlrange=(float(m.actuator_ctrlrange[a][0]), float(m.actuator_ctrlrange[a][1])),
            kp=float(m.actuator_gainprm[a][0]),
            forcerange=(float(m.actuator_forcerange[a][0]), float(m.actuator_forcerange[a][1])),
            close_sign=int(close[a]),
        )
        for a in range(m.nu)
    )
    passive = [j for j in range(m.njnt) if j not in act_joints]
    servos = tuple(
        ServoInfo(
            joint=a.joint,
            actuator=a.name,
            body=m.body(int(m.jnt_bodyid[j])).name,
            range=(float(m.jnt_range[j][0]), float(m.jnt_range[j][1])),
            ctrlrange=a.ctrlrange,
            kp=a.kp,
            forcerange=a.forcerange,
            damping=float(m.dof_damping[m.jnt_dofadr[j]]),
            armature=float(m.dof_armature[m.jnt_dofadr[j]]),
            qpos0=float(m.qpos0[m.jnt_qposadr[j]]),
            close_sign=a.close_sign,
        )
        for a, j in zip(actuators, act_joints, strict=True)
    )
    mesh_type = int(mujoco.mjtGeom.mjGEOM_MESH)
    geoms = tuple(
        GeomInfo(
            name=m.geom(g).name,
            body=m.body(int(m.geom_bodyid[g])).name,
            type=_geom_type_name(m.geom_type[g]),
            size=_vec3(m.geom_size[g]),
            pos=_vec3(m.geom_pos[g]),
            quat=_quat4(m.geom_quat[g]),
            mesh=m.mesh(int(m.geom_dataid[g])).name if int(m.geom_type[g]) == mesh_type else "",
            group=int(m.geom_group[g]),
            contype=int(m.geom_contype[g]),
            conaffinity=int(m.geom_conaffinity[g]),
            is_collision=bool(m.geom_contype[g] | m.geom_conaffinity[g]),
            is_mesh=int(m.geom_type[g]) == mesh_type,
        )
        for g in range(m.ngeom)
    )
    return GripperInfo(
        robot=robot,
        robosuite_class=_ROBOSUITE_CLASSES[robot][1],
        root_body=rs_gripper.root_body,
        eef_body=m.body(eef).name,
        eef_pos=_vec3(eef_pos),
        eef_quat=_quat4(eef_quat),
        mount_pos=_vec3(mount_pos),
        mount_quat=_quat4(mount_quat),
        finger_bodies=tuple(m.body(int(m.jnt_bodyid[j])).name for j in act_joints),
        actuated_joints=tuple(m.joint(j).name for j in act_joints),
        actuated_ranges=_pairs(m.jnt_range[act_joints]),
        actuated_damping=_floats(m.dof_damping[m.jnt_dofadr[act_joints]]),
        actuated_armature=_floats(m.dof_armature[m.jnt_dofadr[act_joints]]),
        actuated_frictionloss=_floats(m.dof_frictionloss[m.jnt_dofadr[act_joints]]),
        passive_joints=tuple(m.joint(j).name for j in passive),
        passive_ranges=_pairs(m.jnt_range[passive]) if passive else (),
        tendons=_tendons(m),
        actuators=actuators,
        geoms=geoms,
        bodies=tuple(m.body(b).name for b in range(1, m.nbody)),
        body_masses=_floats(m.body_mass[1:]),
        init_qpos=_floats(rs_gripper.init_qpos),
        grip_site=rs_gripper.important_sites["grip_site"],
        servos=servos,
    )


def gripper_spec(robot: str) -> tuple[mujoco.MjSpec, GripperInfo]:
    """The default gripper of ``robot`` as robosuite models it (prefix ``gripper0_``), and its facts.

    Rethink (sawyer) or JacoThreeFinger (jaco). Attach ``info.root_body`` to the arm's ``ee_body``
    at ``(info.mount_pos, info.mount_quat)``, e.g. with :func:`attach_gripper`.
    """
    rs_gripper = robosuite_gripper_model(robot)
    spec = mujoco.MjSpec.from_string(rs_gripper.get_xml())
    # robosuite compiles grippers inside the robot's XML (angle="radian"); the gripper files have
    # no compiler element, so MuJoCo's default (degrees) would misread Jaco's ranges and refs.
    spec.compiler.degree = False
    info = _gripper_info(robot, rs_gripper, robosuite_arm_model(robot), spec.compile())
    return spec, info


def attach_gripper(
    arm: mujoco.MjSpec, arm_info: ArmInfo, gripper: mujoco.MjSpec, gripper_info: GripperInfo
) -> mujoco.MjsBody:
    """Mount ``gripper`` on ``arm``'s flange the way robosuite does; returns the attached root body.

    The root body gets the mount pose (robosuite's merge keeps the root's own pose, which is what
    ``mount_pos``/``mount_quat`` hold). Names are already ``gripper0_``-prefixed, so the attach
    prefix is empty.
    """
    root = gripper.body(gripper_info.root_body)
    root.pos = list(gripper_info.mount_pos)
    root.quat = list(gripper_info.mount_quat)
    return attach_unprefixed(arm.body(arm_info.ee_body).add_frame(), root)


def compile_quietly(spec: mujoco.MjSpec) -> mujoco.MjModel:
    """``spec.compile()`` without the empty-prefix attach warning (see :func:`attach_unprefixed`)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Attaching a spec with an empty prefix")
        return spec.compile()


def attach_unprefixed(frame: mujoco.MjsFrame, body: mujoco.MjsBody) -> mujoco.MjsBody:
    """``frame.attach_body(body, "", "")`` without MuJoCo's empty-prefix warning.

    The warning only says that such a model may not round-trip through XML saving; the names
    attached here are unique already (robosuite prefixes them, the ADROIT hand replaces its own).
    MuJoCo also prints it from C (and appends it to MUJOCO_LOG.TXT); that copy goes only where
    the process's MuJoCo warning handler sends it, which herd's entry points set
    (:mod:`herd_core.mujoco_warnings`); a library call does not replace a process-wide handler.
    """
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Attaching a spec with an empty prefix")
        return frame.attach_body(body, "", "")
