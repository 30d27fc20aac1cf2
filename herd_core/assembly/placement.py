"""Where the target robot stands, and its home posture, for each (task, robot).

In the combined scene the ADROIT arm root (gym's ``forearm`` body, which still carries the hand's
own arm joints) is fixed to the robot's flange ``ee_body`` through ``MOUNT_FRAME[robot]``, and the
robot base is placed at ``BASE_POSE[(task, robot)]``. ``HOME_QPOS[(task, robot)]`` is the arm posture
that puts the forearm exactly where gym has it, so that at alpha = 0 the hand sees its original world.

Criteria the constants satisfy (all checked by ``python -m herd_core.assembly.placement``, which
recomputes and prints them, and by tests/test_targets.py):

1. Home is exact: at ``HOME_QPOS`` the forearm body sits at gym's forearm pose (residual <= 1e-9 m
   and 1e-9 rad; the final posture is polished by IK in the combined scene itself).
2. Joint-limit margin at home >= 0.3 rad where possible (the search maximises it).
3. No contact involving a robot geom at rest, over the task's randomised scene states (door frame
   positions, object positions, board heights), hand-robot pairs excluded as in the assembly.
4. Reach at alpha = 1: the hand's forearm and wrist shrink away and the gripper sits on the flange,
   so the flange must carry robosuite's grip site (``eef``) to the task's workspace, from where
   the base stands at alpha = 1 (:func:`target_base_pose`: ``arm_length`` brings it forward by
   the forearm's length as the forearm shrinks, 0.396 m, so that the wrist stays put at home). Workspace
   points come from the gym env sources (``gymnasium_robotics/envs/adroit_hand/*.py``,
   ``reset_model`` ranges and the success angle) and the scene XMLs; see
   :func:`workspace_targets`. Points in the air are solved with the gripper along the forearm's
   rest orientation (the DAPG experts keep the hand axis within about +-20 deg of it); objects
   lying on the table with the gripper pitched down by 0.75 rad (the ADROIT arm's own ARRx limit),
   since a horizontal gripper would put its lower finger through the table. Every target must be
   reached by IK seeded at home with residual <= 1 mm (and 1 mrad).
5. The base stands outside the table's footprint at alpha = 0 and at alpha = 1 and faces the
   workspace (yaw within 60 deg of the direction to the centre of the home and target flange
   positions), at robosuite's height relative to the table top (BASE_HEIGHT, 0.112 m above it)
   unless no base there meets 1-6; then the search also tries FALLBACK_HEIGHTS. The specs carry
   no pedestal.
6. The door opens past its success angle without meeting the robot: with the base where it
   stands at alpha = 1 and the arm at home, the door swings from 0 to DOOR_SWING rad in every
   randomised door scene state without touching a robot geom short of the wrist (``door_swing``;
   the wrist, the links the arm's last two joints move, holds the hand and goes where it goes:
   at home the hand rests where the door's handle passes in the nearest, lowest frames). The door opens toward the
   robot; the first placement (base at y = -0.7, so at y = -0.304 at alpha = 1) had the Sawyer's
   shoulder in its way at 0.57-0.82 rad, from arm_length ~0.5 on (reference_runs/door_sweep.py).

Criteria 4-6 at alpha = 1 were added after the first search. door/sawyer, door/jaco and
hammer/jaco were searched again with them; hammer/sawyer and relocate/sawyer meet them where they
stood. relocate/jaco meets them nowhere on the grid (the best base, at a fallback height, reaches
7 of its 14 targets from where it stands at alpha = 1), so it keeps the first search's base,
which stands on the table's footprint at alpha = 1 and misses 2 targets from there.

The search (:func:`search_placement`) is a coarse grid over base position and yaw, a damped least
squares IK for the home posture per candidate (several seeds, null-space pull toward robosuite's
``init_qpos``), reach IK seeded from home, a local refinement around the best candidates, then a
contact/clearance check in the combined scene. Ranking: the hard criteria first (everything
reached, no rest contact), then home margin >= 0.3 rad, then the score: the smaller of the joint
margin at home and over all reach solutions, minus 0.1 per reach posture in which a robot link
touches fixed scene geometry (table, door frame, nail board); ties go to the larger home margin,
then to the larger clearance.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from herd_core.assembly.targets import (
    ROBOTS,
    ArmInfo,
    arm_spec,
    attach_unprefixed,
    compile_quietly,
    gripper_spec,
)
from herd_core.assets import adroit_asset_dir
from herd_core.kinematics import body_pose, is_below, quat_error, solve_pose_ik
from herd_core.mujoco_warnings import route_mujoco_warnings

TASKS: tuple[str, ...] = ("door", "hammer", "relocate")
FOREARM_BODY = "forearm"

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
Vec = Sequence[float] | np.ndarray  # anything np.asarray turns into a float vector

# gym's forearm pose, as written in gymnasium_robotics/envs/assets/adroit_hand/adroit_{task}.xml:
# <body name="forearm" pos="0 -0.7 0.2" euler="-1.57 0 3.14"> (compiler angle="radian", eulerseq
# "xyz"), identical in all three tasks. The exact target is always read from the compiled XML
# (gym_forearm_pose); these literals are the provenance and are checked against it in the tests.
GYM_FOREARM_POSE: dict[str, tuple[Vec3, Vec3]] = {
    "door": ((0.0, -0.7, 0.2), (-1.57, 0.0, 3.14)),
    "hammer": ((0.0, -0.7, 0.2), (-1.57, 0.0, 3.14)),
    "relocate": ((0.0, -0.7, 0.2), (-1.57, 0.0, 3.14)),
}

# Pose (pos, quat wxyz) of the forearm frame in the flange (ee_body) frame. Both robots: at the
# flange, rotated pi about the flange z axis, so forearm z (the hand's long axis, pointing from the
# forearm to the fingers) = flange z (the gripper's approach axis). Sawyer's choice is the one
# measured in alpha0-feasibility.md. Jaco gets the same frame because robosuite models both
# flanges alike: each gripper mounts at identity on right_hand, closes along right_hand's y axis
# and has its eef (grip site) at Rz(-90 deg) and +z (0.109 m Rethink, 0.1775 m Jaco) in the
# right_hand frame (GripperInfo.mount_*/eef_*). The same mount therefore gives both grippers the
# same pose relative to the hand: closing axis along the palm normal (forearm y), Jaco's thumb on
# the back-of-hand side and its two fingers on the palm side.
MOUNT_FRAME: dict[str, tuple[Vec3, Quat]] = {
    "sawyer": ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)),
    "jaco": ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)),
}

# Base placement: (pos of robot0_base in the world, yaw about world z in rad; the base frame is
# attached with quat yaw_quat(yaw)). Output of ``python -m herd_core.assembly.placement``
# (search_placement, mujoco 4.0.1, gymnasium-robotics 1.4.2, robosuite 1.5.2), whose printout also
# gives residuals, margins and clearances. relocate/jaco is the only one off BASE_HEIGHT: no base
# at 0.112 m reaches the whole relocate workspace with 0.3 rad home margin (Jaco is the smaller arm).
# door/sawyer, door/jaco and hammer/jaco come from the search with criteria 4-6 at alpha = 1
# (see the module docstring): on the door the Sawyer stands beside the hinge side, facing -x,
# so that the door swings open between it and the workspace instead of into its shoulder.
BASE_POSE: dict[tuple[str, str], tuple[Vec3, float]] = {
    ('door', 'sawyer'): ((0.8, -0.8, 0.112), 3.141592653589793),
    ('hammer', 'sawyer'): ((0.6, -0.7, 0.112), 3.141592653589793),
    ('relocate', 'sawyer'): ((-0.5, -0.5, 0.112), 1.5707963267948966),
    ('door', 'jaco'): ((0.3, -1.1, 0.112), 2.6179938779914944),
    ('hammer', 'jaco'): ((0.4, -0.9, 0.112), 1.3089969389957472),
    ('relocate', 'jaco'): ((0.0, -0.5, 0.0), 1.832595714594046),
}

# Where the first search stood the bases that criteria 4-6 at alpha = 1 have moved since: the
# robots of runs made before herd recorded its placement (the run folder's placement.json).
FIRST_BASE_POSE: dict[tuple[str, str], tuple[Vec3, float]] = {
    ('door', 'sawyer'): ((-0.2, -0.7, 0.112), 1.5707963267948966),
    ('door', 'jaco'): ((0.3, -0.7, 0.112), 2.356194490192345),
    ('hammer', 'jaco'): ((0.4, -0.7, 0.112), 2.0943951023931953),
}


def base_pose_record(task: str, robot: str, base_pose: tuple[Vec, float] | None = None
                     ) -> dict[str, list[float] | float] | None:
    """``{"base": [x, y, z], "yaw": yaw}``: where herd stands ``robot``'s base for ``task``
    (``base_pose`` instead, given), as a run folder records it; None for the ADROIT hand alone."""
    from herd_core.tasks import make_task

    if robot == "adroit":   # build.SOURCE_ROBOT (build imports this module)
        return None
    pos, yaw = base_pose or BASE_POSE[(make_task(task).scene_key, robot)]
    return {"base": [float(v) for v in pos], "yaw": float(yaw)}


# Home arm posture (robot0_ joints in ArmInfo.joint_names order), polished in the combined scene.
HOME_QPOS: dict[tuple[str, str], tuple[float, ...]] = {
    # home margin 1.61 rad, reach 18 targets, reach margin 1.24 rad, rest clearance >= 20 cm
    ('door', 'sawyer'): (
        0.05560842897996999, 0.2023746568735862, -0.9122065786138321, 0.33089323956787514,
        -0.6638817622752502, 1.3623170858967124, 2.148222594694329,
    ),
    # home margin 1.64 rad, reach 5 targets, reach margin 1.71 rad, rest clearance >= 20 cm
    ('hammer', 'sawyer'): (
        0.392472654928825, -0.11388702178010884, -0.5852217481736636, 1.0679768066252369,
        -0.9560264334096379, 1.336849456834139, 2.5050747368839503,
    ),
    # home margin 0.95 rad, reach 14 targets, reach margin 0.71 rad, rest clearance 11.2 cm
    ('relocate', 'sawyer'): (
        -1.9917441252571095, -0.2875021924767183, -0.22058825441872545, 1.1928051476143369,
        -1.8502914822584837, -2.0218523417711274, 0.7284242720918308,
    ),
    # home margin 0.59 rad, reach 18 targets, reach margin 0.34 rad, rest clearance >= 20 cm
    ('door', 'jaco'): (
        -2.9512140585477677, 4.4122001910597435, 0.12233362185313314, 1.3650195917137735,
        -0.8254770129574228, 1.7211711065690185, 1.5636788742829824,
    ),
    # home margin 0.81 rad, reach 5 targets, reach margin 0.74 rad, rest clearance >= 20 cm
    ('hammer', 'jaco'): (
        1.1939790855745451, 4.490778609398043, 0.5190318329916168, 1.3293737252373785,
        -1.5663726988397095, 2.07518691639657, 1.5811548252753678,
    ),
    # home margin 0.33 rad, reach 14 targets, reach margin 0.00 rad, rest clearance 1.5 cm
    ('relocate', 'jaco'): (
        -0.5737833543546841, 4.735892423485154, 1.3129759797539116, 0.8531909501795105,
        2.9356017832375363, 1.474176406429519, 2.964906545312492,
    ),
}

# How far table-level grasp points are also checked pitched down (rad): the ADROIT arm's ARRx
# range is +-0.75 rad (adroit_door.xml / adroit_relocate.xml), the most the source hand can pitch.
APPROACH_PITCH = 0.75
REACH_TOL = 1e-3  # m and rad: IK residual accepted for a workspace target
CLEARANCE_CAP = 0.2  # m: rest clearances are computed up to this distance
MIN_MARGIN = 0.3  # rad: wanted joint-limit margin at home

# Base height: robosuite stands both arms on its RethinkMount, base 0.912 m above the floor
# (RobotModel.bottom_offset with the mount), at tables 0.8 m high (robosuite TableArena), i.e. the
# base 0.112 m above the table top. The ADROIT table top is at z = 0 (its floor at -1), so the
# search keeps that relation unless no base at this height meets the criteria.
BASE_HEIGHT = 0.912 - 0.8
FALLBACK_HEIGHTS = (-0.4, -0.2, 0.0, 0.2, 0.3)


# --------------------------------------------------------------------------------------------
# Frames
# --------------------------------------------------------------------------------------------


def yaw_quat(yaw: float) -> np.ndarray:
    """Quaternion (wxyz) of a rotation by ``yaw`` about world z."""
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def _mat(quat: Vec) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(quat, float))
    return m.reshape(3, 3)


def _mul_quat(a: Vec, b: Vec) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mulQuat(q, np.asarray(a, float), np.asarray(b, float))
    return q


def _inv_quat(a: Vec) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_negQuat(q, np.asarray(a, float))
    return q


def gym_scene_path(task: str) -> Path:
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; expected one of {TASKS}")
    return adroit_asset_dir() / f"adroit_{task}.xml"


def gym_forearm_pose(task: str) -> tuple[np.ndarray, np.ndarray]:
    """World pose (pos, quat) of gym's ``forearm`` body with its joints at zero, as MuJoCo compiles it."""
    m = mujoco.MjModel.from_xml_path(str(gym_scene_path(task)))
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    return body_pose(m, d, FOREARM_BODY)


def flange_pose_for_forearm(
    robot: str, forearm_pos: Vec, forearm_quat: Vec
) -> tuple[np.ndarray, np.ndarray]:
    """World pose of the flange that puts the forearm frame at the given pose (F = E * M)."""
    m_pos, m_quat = MOUNT_FRAME[robot]
    e_quat = _mul_quat(forearm_quat, _inv_quat(m_quat))
    e_pos = np.asarray(forearm_pos, float) - _mat(e_quat) @ np.asarray(m_pos, float)
    return e_pos, e_quat


def grip_site_in_flange(robot: str) -> np.ndarray:
    """robosuite's grip site (gripper ``eef``) in the flange frame, with the gripper mounted."""
    _, g = gripper_spec(robot)
    return np.asarray(g.mount_pos) + _mat(g.mount_quat) @ np.asarray(g.eef_pos)


# --------------------------------------------------------------------------------------------
# The combined scene (throwaway version of the assembly: no gripper, robosuite torque motors)
# --------------------------------------------------------------------------------------------


def _subtree_bodies(body: mujoco.MjsBody) -> list[str]:
    return [body.name] + [b.name for b in body.find_all(mujoco.mjtObj.mjOBJ_BODY)]


def _hand_assets(forearm: mujoco.MjsBody) -> tuple[set[str], set[str]]:
    geoms = forearm.find_all(mujoco.mjtObj.mjOBJ_GEOM)
    sites = forearm.find_all(mujoco.mjtObj.mjOBJ_SITE)
    meshes = {g.meshname for g in geoms} - {""}
    materials = ({g.material for g in geoms} | {s.material for s in sites}) - {""}
    return meshes, materials


def attach_adroit_to_robot(
    scene: mujoco.MjSpec,
    task: str,
    robot: str,
    *,
    base_pose: tuple[Vec, float] | None = None,
    exclude_hand_robot: bool = True,
) -> ArmInfo:
    """Replace gym's free-standing hand in ``scene`` by the hand mounted on the target arm.

    ``scene`` is gym's task scene (``MjSpec.from_file(gym_scene_path(task))``), edited in place:
    its ``forearm`` subtree is deleted, the arm (robosuite model, torque motors, ``robot0_``
    names) is attached at ``base_pose`` (default ``BASE_POSE[(task, robot)]``), and a fresh copy of
    gym's ``forearm`` subtree, with its actuators, tendons, sensors and contact pairs and its
    original names, is attached to the flange at ``MOUNT_FRAME[robot]``. With
    ``exclude_hand_robot`` every hand body / arm body pair gets a contact exclude (the hand's
    collision geoms would otherwise touch the flange links, HERD appendix "Disabling Collision").
    The arm's joints stay at qpos0 = 0; write the home posture after every reset.
    Returns the arm's :class:`ArmInfo`.
    """
    hand = mujoco.MjSpec.from_file(str(gym_scene_path(task)))
    forearm = hand.body(FOREARM_BODY)
    # attach carries along elements of the child spec that are not in the attached subtree
    # (e.g. hammer's touch sensor S_nail on the nail): reduce the copy to the hand alone, which
    # also deletes the sensors, pairs and excludes that refer to the other bodies.
    for body in list(hand.worldbody.bodies):
        if body.name != FOREARM_BODY:
            hand.delete(body)
    meshes, materials = _hand_assets(forearm)
    # attach also copies every asset of the child spec, and the scene holds the same names: keep
    # in the hand copy only what the hand uses, and drop those from the scene before re-adding.
    textures = {t for mat in materials for t in hand.material(mat).textures} - {""}
    for kind, keep in ((hand.meshes, meshes), (hand.materials, materials), (hand.textures, textures)):
        for asset in list(kind):
            if asset.name not in keep:
                hand.delete(asset)
    for asset in list(hand.hfields) + list(hand.skins):
        hand.delete(asset)

    scene.delete(scene.body(FOREARM_BODY))
    still_used_meshes = {g.meshname for g in scene.geoms}
    still_used_mats = {g.material for g in scene.geoms} | {s.material for s in scene.sites}
    for name in meshes - still_used_meshes:
        scene.delete(scene.mesh(name))
    for name in materials - still_used_mats:
        scene.delete(scene.material(name))
    for name in textures:
        tex = scene.texture(name)
        if tex is not None and not any(name in mat.textures for mat in scene.materials):
            scene.delete(tex)

    arm, info = arm_spec(robot)
    pos, yaw = base_pose if base_pose is not None else BASE_POSE[(task, robot)]
    attach_unprefixed(
        scene.worldbody.add_frame(pos=list(map(float, pos)), quat=list(yaw_quat(yaw))),
        arm.body(info.root_body),
    )

    # The forearm is given by euler in the XML; switch to quat or the euler would win.
    forearm.alt.type = mujoco.mjtOrientation.mjORIENTATION_QUAT
    forearm.pos = [0.0, 0.0, 0.0]
    forearm.quat = [1.0, 0.0, 0.0, 0.0]
    m_pos, m_quat = MOUNT_FRAME[robot]
    attach_unprefixed(scene.body(info.ee_body).add_frame(pos=list(m_pos), quat=list(m_quat)), forearm)

    if exclude_hand_robot:
        hand_bodies = _subtree_bodies(scene.body(FOREARM_BODY))
        for hb, rb in itertools.product(hand_bodies, info.link_bodies):
            scene.add_exclude(bodyname1=hb, bodyname2=rb)
    return info


def build_check_model(
    task: str, robot: str, base_pose: tuple[Vec, float] | None = None
) -> tuple[mujoco.MjModel, ArmInfo]:
    """Compile gym's ``task`` scene with the hand mounted on ``robot`` (see attach_adroit_to_robot)."""
    scene = mujoco.MjSpec.from_file(str(gym_scene_path(task)))
    info = attach_adroit_to_robot(scene, task, robot, base_pose=base_pose)
    return compile_quietly(scene), info


def set_base_pose(model: mujoco.MjModel, info: ArmInfo, base_pose: tuple[Vec, float]) -> None:
    """Move the arm base of a compiled check/assembly model in place (model state, no recompile)."""
    bid = model.body(info.root_body).id
    model.body_pos[bid] = np.asarray(base_pose[0], float)
    model.body_quat[bid] = yaw_quat(base_pose[1])


# --------------------------------------------------------------------------------------------
# Workspace
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WorkspaceTarget:
    """A point the gripper's grip site must reach at alpha = 1, with the approach to use.

    ``approach`` is "forearm" (the forearm's rest orientation: gripper axis horizontal along +y,
    closing axis vertical) or "pitched" (that, pitched down by APPROACH_PITCH about world x).
    Objects lying on the table are grasped pitched: with a horizontal gripper the lower finger
    would have to pass through the table top. ``scene_state`` lists (body, pos) overrides and
    ``scene_qpos`` (joint, value) settings that put the scene in the state this target belongs
    to (where the door frame is, how far the door is open).
    """

    label: str
    grip_pos: Vec3
    approach: str
    scene_state: tuple[tuple[str, Vec3], ...] = ()
    scene_qpos: tuple[tuple[str, float], ...] = ()


def _corners(lo: Vec, hi: Vec) -> list[np.ndarray]:
    return [np.array(c, float) for c in itertools.product(*zip(lo, hi, strict=True))]


def _site_after(
    m: mujoco.MjModel, state: dict[str, np.ndarray], site: str, qpos: dict[str, float] | None = None
) -> np.ndarray:
    """World position of ``site`` with bodies moved as in ``state`` and joints set as in
    ``qpos`` (``m`` is restored)."""
    saved = {b: np.array(m.body_pos[m.body(b).id]) for b in state}
    for body, pos in state.items():
        m.body_pos[m.body(body).id] = pos
    d = mujoco.MjData(m)
    for joint, value in (qpos or {}).items():
        d.qpos[m.joint(joint).qposadr[0]] = value
    mujoco.mj_kinematics(m, d)
    for body, pos in saved.items():
        m.body_pos[m.body(body).id] = pos
    return np.array(d.site(site).xpos)


def _v3(a: Iterable[float]) -> Vec3:
    x, y, z = (float(v) for v in a)
    return (x, y, z)


# adroit_door.py: the episode counts as solved when door_hinge >= 1.35 rad.
DOOR_OPEN = 1.35
DOOR_SWING = 1.6        # rad: how far criterion 6 swings the door (a little past square, pi/2)
DOOR_SWING_STEP = 0.01  # rad between the hinge angles it checks


def target_base_shift(task: str) -> np.ndarray:
    """How far ``arm_length`` moves the base by alpha = 1: the wrist's offset on gym's forearm,
    in world (herd_core.assembly.parameters), 0.396 m along +y in all three tasks."""
    gym = mujoco.MjModel.from_xml_path(str(gym_scene_path(task)))
    return _mat(gym_forearm_pose(task)[1]) @ gym.body("wrist").pos


def target_base_pose(task: str, base_pose: tuple[Vec, float],
                     shift: np.ndarray | None = None) -> tuple[Vec3, float]:
    """Where the base stands at alpha = 1 (``shift``: :func:`target_base_shift`, if known)."""
    shift = target_base_shift(task) if shift is None else shift
    return _v3(np.asarray(base_pose[0], float) + shift), float(base_pose[1])


def workspace_targets(task: str) -> tuple[WorkspaceTarget, ...]:
    """Grip-site targets covering ``task``'s workspace (sources in the comments)."""
    out: list[WorkspaceTarget] = []
    gym = mujoco.MjModel.from_xml_path(str(gym_scene_path(task)))
    if task == "door":
        # adroit_door.py reset_model: frame body_pos x ~ U(-0.3, -0.2), y ~ U(0.25, 0.35),
        # z ~ U(0.252, 0.35). Target: the handle site S_handle, at the corners and the centre,
        # with the door closed and opened to the success angle (the handle's sweep toward -y).
        lo, hi = (-0.3, 0.25, 0.252), (-0.2, 0.35, 0.35)
        frames = _corners(lo, hi) + [(np.array(lo) + np.array(hi)) / 2]
        for i, f in enumerate(frames):
            state = (("frame", _v3(f)),)
            for hinge in (0.0, DOOR_OPEN):
                handle = _site_after(gym, {"frame": f}, "S_handle", {"door_hinge": hinge})
                label = f"handle{i}" + ("_open" if hinge else "")
                out.append(WorkspaceTarget(label, _v3(handle), "forearm", state,
                                           (("door_hinge", hinge),) if hinge else ()))
    elif task == "hammer":
        # adroit_hammer.xml: the hammer ("Object") lies on the table at (0, -0.2, 0.035), handle
        # along x. adroit_hammer.py reset_model: nail_board z ~ U(0.1, 0.25); the nail head is
        # site S_target.
        handle = np.array([0.0, -0.2, 0.035])
        out.append(WorkspaceTarget("tool", _v3(handle), "pitched"))
        out.append(WorkspaceTarget("tool_lifted", _v3(handle + [0, 0, 0.15]), "forearm"))
        for z in (0.1, 0.175, 0.25):
            nail = _site_after(gym, {"nail_board": np.array([0.05, 0.0, z])}, "S_target")
            board = (("nail_board", (0.05, 0.0, z)),)
            out.append(WorkspaceTarget(f"nail_z{z:g}", _v3(nail), "forearm", board))
    elif task == "relocate":
        # adroit_relocate.py reset_model: Object x ~ U(-0.15, 0.15), y ~ U(-0.15, 0.3), z = 0.035
        # (the XML's, on the table); target site x, y ~ U(-0.2, 0.2), z ~ U(0.15, 0.35).
        objs = _corners((-0.15, -0.15), (0.15, 0.3)) + [np.array([0.0, 0.075])]
        for i, (x, y) in enumerate(objs):
            p = (float(x), float(y), 0.035)
            out.append(WorkspaceTarget(f"object{i}", p, "pitched", (("Object", p),)))
        goals = _corners((-0.2, -0.2, 0.15), (0.2, 0.2, 0.35)) + [np.array([0.0, 0.0, 0.25])]
        for i, g in enumerate(goals):
            out.append(WorkspaceTarget(f"goal{i}", _v3(g), "forearm"))
    else:
        raise ValueError(f"unknown task {task!r}")
    return tuple(out)


def approach_quat(forearm_quat: Vec, approach: str) -> np.ndarray:
    """World orientation of the forearm frame for an approach (see WorkspaceTarget), given the
    forearm's rest orientation (``gym_forearm_pose(task)[1]``)."""
    fq = np.asarray(forearm_quat, float)
    if approach == "forearm":
        return fq
    if approach == "pitched":
        # Rotating about world x by -pitch tilts forearm z (world +y at rest) down toward -z.
        pitch = np.array([math.cos(-APPROACH_PITCH / 2), math.sin(-APPROACH_PITCH / 2), 0.0, 0.0])
        return _mul_quat(pitch, fq)
    raise ValueError(f"unknown approach {approach!r}")


# --------------------------------------------------------------------------------------------
# Evaluation
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ReachResult:
    label: str
    approach: str
    pos_err: float
    rot_err: float
    margin: float  # min joint-limit margin of the IK solution (rad)
    robot_contacts: int  # contacts of robot geoms with static scene geoms (table, door frame, ...)
    q: tuple[float, ...]


@dataclass(frozen=True)
class PlacementReport:
    task: str
    robot: str
    base_pose: tuple[Vec3, float]
    home_qpos: tuple[float, ...]
    home_pos_err: float
    home_rot_err: float
    home_margins: tuple[float, ...]
    rest_contacts: int  # robot-scene contacts, summed over all randomised scene states
    rest_self_contacts: tuple[str, ...]  # robot-robot contact pairs at rest ("geom1/geom2")
    rest_clearance: float  # smallest robot-geom / scene-geom distance at rest (m, <= CLEARANCE_CAP)
    reach: tuple[ReachResult, ...]  # from the base at alpha = 1 (target_base_pose)
    target_base_outside_table: bool  # criterion 5 at alpha = 1
    door_swing: float  # criterion 6: first hinge angle touching the robot (inf: clear; non-door)

    @property
    def home_margin(self) -> float:
        return min(self.home_margins)

    @property
    def reach_ok(self) -> bool:
        return all(r.pos_err <= REACH_TOL and r.rot_err <= REACH_TOL for r in self.reach)

    @property
    def reach_margin(self) -> float:
        return min((r.margin for r in self.reach), default=math.inf)

    @property
    def reach_contacts(self) -> int:
        return sum(r.robot_contacts > 0 for r in self.reach)

    @property
    def swing_clear(self) -> bool:
        return self.door_swing > DOOR_SWING

    @property
    def feasible(self) -> bool:
        """The module's criteria: exact home, margin, no rest contact, everything reached, the
        base off the table at alpha = 1 and the door's swing clear."""
        return (self.home_pos_err <= 1e-9 and self.home_rot_err <= 1e-9
                and self.home_margin >= MIN_MARGIN and self.rest_contacts == 0 and self.reach_ok
                and self.target_base_outside_table and self.swing_clear)

    @property
    def score(self) -> float:
        return min(self.home_margin, self.reach_margin) - 0.1 * self.reach_contacts

    def summary(self) -> str:
        worst = max(self.reach, key=lambda r: r.pos_err, default=None)
        return (
            f"{self.task:8s} {self.robot:6s} base={tuple(round(v, 3) for v in self.base_pose[0])} "
            f"yaw={math.degrees(self.base_pose[1]):.0f}deg  home err {self.home_pos_err:.1e} m "
            f"{self.home_rot_err:.1e} rad, margin {self.home_margin:.2f} rad, rest contacts "
            f"{self.rest_contacts} (self {len(self.rest_self_contacts)}), clearance "
            f"{_cm(self.rest_clearance)} | reach "
            f"{sum(r.pos_err <= REACH_TOL and r.rot_err <= REACH_TOL for r in self.reach)}"
            f"/{len(self.reach)} (worst {worst.pos_err if worst else 0:.1e} m), margin "
            f"{self.reach_margin:.2f} rad, postures touching fixed scene {self.reach_contacts} | "
            f"alpha=1 base {'off' if self.target_base_outside_table else 'ON'} the table, door "
            + ("swings clear" if self.swing_clear else f"meets the robot at {self.door_swing:.2f} rad")
        )


def _reach_nullspace(info: ArmInfo) -> dict:
    """IK options for reach postures: a null-space pull toward the joint-range centre, so the
    redundant arm uses its self-motion to stay away from limits (what a differential-IK
    controller with a posture task would do)."""
    return {"rest_q": np.array(info.joint_ranges).mean(axis=1), "rest_gain": 0.1}


def _cm(distance: float) -> str:
    return f">= {CLEARANCE_CAP * 100:.0f} cm" if distance >= CLEARANCE_CAP else f"{distance * 100:.1f} cm"


def _wrap_continuous(q: np.ndarray, info: ArmInfo) -> np.ndarray:
    """Shift joints whose range spans more than 2 pi by +-2 pi toward the range centre."""
    q = np.array(q, float)
    for i, (lo, hi) in enumerate(info.joint_ranges):
        if hi - lo <= 2 * math.pi:
            continue
        options = [q[i] + k * 2 * math.pi for k in (-1, 0, 1)]
        options = [v for v in options if lo <= v <= hi]
        q[i] = max(options, key=lambda v: min(v - lo, hi - v))
    return q


def _robot_geoms(model: mujoco.MjModel, info: ArmInfo) -> np.ndarray:
    bodies = {model.body(b).id for b in info.link_bodies}
    return np.array([g for g in range(model.ngeom) if int(model.geom_bodyid[g]) in bodies])


def _robot_contacts(model: mujoco.MjModel, data: mujoco.MjData, robot_geoms: set[int]) -> int:
    """Contacts between a robot geom and a non-robot geom (self-contacts are counted apart)."""
    return sum(
        (int(data.contact.geom1[i]) in robot_geoms) != (int(data.contact.geom2[i]) in robot_geoms)
        for i in range(data.ncon)
    )


def _static_contacts(
    model: mujoco.MjModel, data: mujoco.MjData, robot_geoms: set[int]
) -> int:
    """Contacts between a robot geom and a geom fixed to the world (table, door frame, board).

    Used for reach postures: touching the object being manipulated (the door's handle and
    panel, the ball) is part of the task, running a link into the furniture is not.
    """
    count = 0
    for i in range(data.ncon):
        g1, g2 = int(data.contact.geom1[i]), int(data.contact.geom2[i])
        if (g1 in robot_geoms) == (g2 in robot_geoms):
            continue
        other = g2 if g1 in robot_geoms else g1
        count += int(model.body_weldid[model.geom_bodyid[other]]) == 0
    return count


def _self_contacts(model: mujoco.MjModel, data: mujoco.MjData, robot_geoms: set[int]) -> set[str]:
    """Robot-robot contact pairs, as "geom1/geom2" names."""
    out = set()
    for i in range(data.ncon):
        g1, g2 = int(data.contact.geom1[i]), int(data.contact.geom2[i])
        if g1 in robot_geoms and g2 in robot_geoms:
            out.add("/".join(sorted((model.geom(g1).name, model.geom(g2).name))))
    return out


def _collides(model: mujoco.MjModel, g1: int, g2: int) -> bool:
    return bool(
        (model.geom_contype[g1] & model.geom_conaffinity[g2])
        or (model.geom_contype[g2] & model.geom_conaffinity[g1])
    )


def _clearance(
    model: mujoco.MjModel, data: mujoco.MjData, info: ArmInfo, cap: float = CLEARANCE_CAP
) -> float:
    """Smallest distance between a colliding robot geom and a colliding non-robot, non-hand geom."""
    robot = set(_robot_geoms(model, info).tolist())
    hand_bodies = {model.body(FOREARM_BODY).id}
    hand_bodies |= {b for b in range(model.nbody) if is_below(model, b, model.body(FOREARM_BODY).id)}
    others = [
        g for g in range(model.ngeom)
        if g not in robot and int(model.geom_bodyid[g]) not in hand_bodies
    ]
    best = cap
    fromto = np.zeros(6)
    for g1 in robot:
        for g2 in others:
            if _collides(model, g1, g2):
                best = min(best, mujoco.mj_geomDistance(model, data, g1, g2, cap, fromto))
    return float(best)


def _scene_states(targets: Sequence[WorkspaceTarget]) -> list[tuple[tuple[str, Vec3], ...]]:
    states = {t.scene_state for t in targets}
    return [()] + sorted(s for s in states if s)


def _apply_state(model: mujoco.MjModel, defaults: dict[str, np.ndarray], state: Iterable) -> None:
    for body, pos in defaults.items():
        model.body_pos[model.body(body).id] = pos
    for body, pos in state:
        model.body_pos[model.body(body).id] = pos


def evaluate_placement(
    task: str,
    robot: str,
    base_pose: tuple[Vec, float],
    home_qpos: Vec,
    *,
    model: mujoco.MjModel | None = None,
    info: ArmInfo | None = None,
) -> PlacementReport:
    """Check a placement against the criteria of this module (see the module docstring).

    ``model``/``info`` may pass a compiled check model of the same (task, robot) to reuse; its
    base is moved to ``base_pose`` and its randomised bodies restored afterwards.
    """
    if model is None or info is None:
        model, info = build_check_model(task, robot, base_pose)
    assert model is not None and info is not None
    set_base_pose(model, info, base_pose)
    targets = workspace_targets(task)
    state_bodies = {b for t in targets for b, _ in t.scene_state}
    defaults = {b: np.array(model.body_pos[model.body(b).id]) for b in state_bodies}
    d = mujoco.MjData(model)
    qadr = np.array([model.jnt_qposadr[model.joint(j).id] for j in info.joint_names])
    robot_geoms = set(_robot_geoms(model, info).tolist())
    q_home = np.asarray(home_qpos, float)

    fpos, fquat = gym_forearm_pose(task)
    d.qpos[qadr] = q_home
    mujoco.mj_kinematics(model, d)
    pos, quat = body_pose(model, d, FOREARM_BODY)
    home_pos_err = float(np.linalg.norm(pos - fpos))
    home_rot_err = float(np.linalg.norm(quat_error(fquat, quat)))

    rest_contacts = 0
    self_contacts: set[str] = set()
    clearance = math.inf
    for state in _scene_states(targets):
        _apply_state(model, defaults, state)
        d.qpos[:] = model.qpos0
        d.qpos[qadr] = q_home
        mujoco.mj_forward(model, d)
        rest_contacts += _robot_contacts(model, d, robot_geoms)
        self_contacts |= _self_contacts(model, d, robot_geoms)
        clearance = min(clearance, _clearance(model, d, info))

    target_base = target_base_pose(task, base_pose)
    set_base_pose(model, info, target_base)
    grip = grip_site_in_flange(robot)
    reach: list[ReachResult] = []
    for t in targets:
        _apply_state(model, defaults, t.scene_state)
        _, e_quat = flange_pose_for_forearm(robot, np.zeros(3), approach_quat(fquat, t.approach))
        e_pos = np.asarray(t.grip_pos) - _mat(e_quat) @ grip
        d.qpos[:] = model.qpos0
        for joint, value in t.scene_qpos:
            d.qpos[model.joint(joint).qposadr[0]] = value
        q, pe, re = solve_pose_ik(model, d, info.joint_names, info.ee_body, e_pos, e_quat, q_home,
                                  pos_tol=1e-9, rot_tol=1e-9, max_iters=300, **_reach_nullspace(info))
        d.qpos[qadr] = q
        mujoco.mj_forward(model, d)
        reach.append(ReachResult(t.label, t.approach, pe, re, float(info.joint_margin(q).min()),
                                 _static_contacts(model, d, robot_geoms), tuple(map(float, q))))
    swing = math.inf
    if task == "door":
        arm_geoms = robot_geoms - _wrist_geoms(model, info)
        # the randomised frame positions only: the XML's own (the () state) lies outside them
        for state in [s for s in _scene_states(targets) if s]:
            _apply_state(model, defaults, state)
            swing = min(swing, _door_swing(model, d, qadr, q_home, arm_geoms))
    set_base_pose(model, info, base_pose)
    _apply_state(model, defaults, ())
    return PlacementReport(
        task=task, robot=robot,
        base_pose=(_v3(base_pose[0]), float(base_pose[1])),
        home_qpos=tuple(map(float, q_home)),
        home_pos_err=home_pos_err, home_rot_err=home_rot_err,
        home_margins=tuple(map(float, info.joint_margin(q_home))),
        rest_contacts=rest_contacts, rest_self_contacts=tuple(sorted(self_contacts)),
        rest_clearance=float(clearance),
        reach=tuple(reach),
        target_base_outside_table=not inside_table_footprint(target_base[0]),
        door_swing=swing,
    )


def _wrist_geoms(model: mujoco.MjModel, info: ArmInfo) -> set[int]:
    """Geoms of the bodies that the arm's last two joints move (the wrist, which carries the hand)."""
    root = int(model.jnt_bodyid[model.joint(info.joint_names[-2]).id])
    bodies = {root}
    for b in range(root + 1, model.nbody):   # MuJoCo numbers a subtree after its root
        if int(model.body_parentid[b]) in bodies:
            bodies.add(b)
    return {g for g in range(model.ngeom) if int(model.geom_bodyid[g]) in bodies}


def _door_swing(model: mujoco.MjModel, d: mujoco.MjData, qadr: np.ndarray, q_home: np.ndarray,
                robot_geoms: set[int]) -> float:
    """The first hinge angle (0 to DOOR_SWING) at which the door or its handle touches a robot
    geom, the arm at ``q_home``; inf if none."""
    hinge = model.joint("door_hinge").qposadr[0]
    door = {model.body("door").id, model.body("latch").id}
    robot = np.zeros(model.ngeom, dtype=bool)
    robot[list(robot_geoms)] = True
    for angle in np.arange(0.0, DOOR_SWING + DOOR_SWING_STEP / 2, DOOR_SWING_STEP):
        d.qpos[:] = model.qpos0
        d.qpos[qadr] = q_home
        d.qpos[hinge] = angle
        mujoco.mj_kinematics(model, d)
        mujoco.mj_collision(model, d)
        geoms = d.contact.geom[:d.ncon]
        on_door = np.isin(model.geom_bodyid[geoms], list(door))
        if (on_door & robot[geoms[:, ::-1]]).any():
            return float(angle)
    return math.inf


# --------------------------------------------------------------------------------------------
# Search
# --------------------------------------------------------------------------------------------

# Home postures per base, shared by the tasks of one robot (the forearm pose is the same in all
# three scenes). Created by the caller and passed in; the module keeps no state of its own.
HomeCache = dict[tuple[Vec3, float], tuple[np.ndarray, float]]


@dataclass(frozen=True)
class _Candidate:
    base: tuple[Vec3, float]
    q_home: np.ndarray
    home_margin: float
    reach_margin: float
    reach_ok: bool

    @property
    def key(self) -> tuple[bool, bool, float, float]:
        # Sort order: reaches everything, has the wanted margin at home, larger worst margin.
        return (not self.reach_ok, self.home_margin < MIN_MARGIN,
                -min(self.home_margin, self.reach_margin), -self.home_margin)


def _to_base(base: tuple[Vec, float], pos: np.ndarray, quat: np.ndarray):
    inv = yaw_quat(-base[1])
    return _mat(inv) @ (np.asarray(pos) - np.asarray(base[0])), _mul_quat(inv, quat)


def _home_ik(arm_m: mujoco.MjModel, info: ArmInfo, base, e_pos, e_quat) -> tuple[np.ndarray, float]:
    """Best home posture for a base (max joint margin among exact solutions); margin -inf if none.

    Seeds: robosuite's init_qpos and the range centre, with a null-space pull toward init_qpos
    (a familiar elbow-up posture) or toward the range centre.
    """
    d = mujoco.MjData(arm_m)
    p, q = _to_base(base, e_pos, e_quat)
    rng = np.array(info.joint_ranges)
    centre = rng.mean(axis=1)
    init = np.array(info.init_qpos)
    best, best_margin = init, -math.inf
    for seed, rest in ((init, init), (init, centre)):
        sol, pe, re = solve_pose_ik(arm_m, d, info.joint_names, info.ee_body, p, q, seed,
                                    pos_tol=1e-9, rot_tol=1e-9, max_iters=80,
                                    rest_q=rest, rest_gain=0.2)
        if pe > 1e-6 or re > 1e-6:
            continue
        sol = _wrap_continuous(sol, info)
        margin = float(info.joint_margin(sol).min())
        if margin > best_margin:
            best, best_margin = sol, margin
    return best, best_margin


def _reach_ik(arm_m, info: ArmInfo, base, q_home, flange_targets) -> tuple[bool, float]:
    """All flange targets reachable from home (IK seeded at home)? And the smallest joint margin."""
    d = mujoco.MjData(arm_m)
    margin = math.inf
    for e_pos, e_quat in flange_targets:
        p, q = _to_base(base, e_pos, e_quat)
        sol, pe, re = solve_pose_ik(arm_m, d, info.joint_names, info.ee_body, p, q, q_home,
                                    pos_tol=1e-6, rot_tol=1e-6, max_iters=100, **_reach_nullspace(info))
        margin = min(margin, float(info.joint_margin(sol).min()))
        if pe > REACH_TOL or re > REACH_TOL:
            return False, margin
    return True, margin


def _flange_targets(task: str, robot: str) -> list[tuple[np.ndarray, np.ndarray]]:
    grip = grip_site_in_flange(robot)
    fquat = gym_forearm_pose(task)[1]
    out = []
    for t in workspace_targets(task):
        _, e_quat = flange_pose_for_forearm(robot, np.zeros(3), approach_quat(fquat, t.approach))
        out.append((np.asarray(t.grip_pos) - _mat(e_quat) @ grip, e_quat))
    return out


def inside_table_footprint(pos: Vec) -> bool:
    # The ADROIT table top is the box |x|, |y| <= 0.45, z in [-0.05, 0] (adroit_*.xml "table"):
    # keep the base out of its footprint, with 5 cm to spare, at any height (the table is the
    # workspace; a base on or over it would stand in the way).
    return abs(pos[0]) < 0.5 and abs(pos[1]) < 0.5


def _faces(base: tuple[Vec, float], centre: np.ndarray, tol: float) -> bool:
    """Does the base's x axis point at ``centre`` (xy) within ``tol`` rad? Robots face their work."""
    dx, dy = centre[0] - base[0][0], centre[1] - base[0][1]
    diff = math.atan2(dy, dx) - base[1]
    return abs(math.atan2(math.sin(diff), math.cos(diff))) <= tol


def search_placement(
    task: str,
    robot: str,
    *,
    xs: Vec = (-1.0, -0.8, -0.6, -0.4, -0.2, 0.0, 0.2, 0.4, 0.6, 0.8, 1.0),
    ys: Vec = (-1.4, -1.2, -1.0, -0.8, -0.6, -0.4, -0.2, 0.0, 0.2, 0.4),
    zs: Vec = (BASE_HEIGHT,),
    yaws_deg: Vec = (-135, -90, -45, 0, 45, 90, 135, 180),
    facing_tol_deg: float = 60.0,
    n_refine: int = 3,
    n_check: int = 6,
    home_cache: HomeCache | None = None,
    verbose: bool = False,
) -> tuple[tuple[Vec3, float], tuple[float, ...], PlacementReport]:
    """Grid + IK search for (task, robot); returns (base_pose, home_qpos, report).

    Bases inside the table footprint or not facing the workspace (yaw more than
    ``facing_tol_deg`` off the direction to the workspace centre) are skipped. Candidates are
    ranked by (all targets reached, min(home margin, reach margin)) on the bare arm; the best
    ``n_refine`` are refined on a finer local grid, and the best ``n_check`` are polished and
    evaluated in the combined scene, where rest contacts with the scene rule a candidate out.
    """
    arm, info = arm_spec(robot)
    arm_m = arm.compile()
    fpos, fquat = gym_forearm_pose(task)
    e_pos, e_quat = flange_pose_for_forearm(robot, fpos, fquat)
    flange_targets = _flange_targets(task, robot)
    centre = np.mean([e_pos] + [p for p, _ in flange_targets], axis=0)
    shift = target_base_shift(task)
    cache: HomeCache = {} if home_cache is None else home_cache
    tol = math.radians(facing_tol_deg)

    def rank(bases: Iterable[tuple[Vec3, float]]) -> list[_Candidate]:
        out = []
        for base in bases:
            if (inside_table_footprint(base[0]) or not _faces(base, centre, tol)
                    or inside_table_footprint(target_base_pose(task, base, shift)[0])):
                continue
            if base not in cache:
                cache[base] = _home_ik(arm_m, info, base, e_pos, e_quat)
            q_home, margin = cache[base]
            if margin == -math.inf:
                continue
            ok, reach_margin = _reach_ik(arm_m, info, target_base_pose(task, base, shift),
                                         q_home, flange_targets)
            out.append(_Candidate(base, q_home, margin, reach_margin, ok))
        return sorted(out, key=lambda c: c.key)

    def grid(pxs, pys, pzs, pyaws) -> list[tuple[Vec3, float]]:
        return [((round(float(x), 3), round(float(y), 3), round(float(z), 3)), float(a))
                for x, y, z, a in itertools.product(pxs, pys, pzs, pyaws)]

    coarse = rank(grid(xs, ys, zs, [math.radians(a) for a in yaws_deg]))
    if not coarse:
        raise RuntimeError(f"no base in the grid reaches the home pose for {task}/{robot}")
    fine: list[tuple[Vec3, float]] = []
    for c in coarse[:n_refine]:
        (x0, y0, z0), yaw0 = c.base
        steps = (-0.1, 0.0, 0.1)
        z_steps = steps if len(zs) > 1 else (0.0,)  # a single height stays fixed
        fine += grid([x0 + s for s in steps], [y0 + s for s in steps], [z0 + s for s in z_steps],
                     [yaw0 + math.radians(a) for a in (-15.0, 0.0, 15.0)])
    ranked = sorted({c.base: c for c in rank(dict.fromkeys(fine)) + coarse}.values(),
                    key=lambda c: c.key)

    model, _ = build_check_model(task, robot, ranked[0].base)
    best: tuple[tuple[bool, bool, float, float, float], PlacementReport] | None = None
    for c in ranked[:n_check]:
        q = polish_home(model, info, task, c.base, c.q_home)
        rep = evaluate_placement(task, robot, c.base, q, model=model, info=info)
        key = (rep.rest_contacts == 0 and rep.reach_ok and rep.target_base_outside_table
               and rep.swing_clear, rep.home_margin >= MIN_MARGIN, rep.score, rep.home_margin,
               rep.rest_clearance)
        if verbose:
            print("  candidate", rep.summary(), flush=True)
        if best is None or key > best[0]:
            best = (key, rep)
    assert best is not None
    rep = best[1]
    return rep.base_pose, rep.home_qpos, rep


def polish_home(
    model: mujoco.MjModel, info: ArmInfo, task: str, base: tuple[Vec, float], q0
) -> tuple[float, ...]:
    """Home posture from ``q0``, polished so the forearm body of ``model`` meets gym's pose exactly."""
    set_base_pose(model, info, base)
    fpos, fquat = gym_forearm_pose(task)
    d = mujoco.MjData(model)
    q, _, _ = solve_pose_ik(model, d, info.joint_names, FOREARM_BODY, fpos, fquat, q0,
                            pos_tol=1e-13, rot_tol=1e-13, max_iters=100, polish_iters=30)
    return tuple(map(float, _wrap_continuous(q, info)))


def _literal_tables(reports: Sequence[PlacementReport]) -> str:
    """BASE_POSE / HOME_QPOS as Python source, with each entry's margins as a comment."""
    lines = ["BASE_POSE: dict[tuple[str, str], tuple[Vec3, float]] = {"]
    for r in reports:
        lines.append(f"    ({r.task!r}, {r.robot!r}): ({r.base_pose[0]!r}, {r.base_pose[1]!r}),")
    lines += ["}", "", "HOME_QPOS: dict[tuple[str, str], tuple[float, ...]] = {"]
    for r in reports:
        q = [repr(v) for v in r.home_qpos]
        lines.append(f"    # home margin {r.home_margin:.2f} rad, reach {len(r.reach)} targets, "
                     f"reach margin {r.reach_margin:.2f} rad, rest clearance "
                     f"{_cm(r.rest_clearance)}")
        lines.append(f"    ({r.task!r}, {r.robot!r}): (")
        lines.append("        " + ", ".join(q[:4]) + ",")
        lines.append("        " + ", ".join(q[4:]) + ",")
        lines.append("    ),")
    lines.append("}")
    return "\n".join(lines)


def main() -> None:
    route_mujoco_warnings()
    reports: list[PlacementReport] = []
    for robot in ROBOTS:
        cache: HomeCache = {}
        for task in TASKS:
            _, _, rep = search_placement(task, robot, home_cache=cache)
            if not rep.feasible:
                print(f"{task}/{robot}: no base at height {BASE_HEIGHT:.3f} meets the criteria; "
                      f"searching heights {FALLBACK_HEIGHTS}", flush=True)
                _, _, rep = search_placement(task, robot, zs=FALLBACK_HEIGHTS, home_cache=cache)
            print(rep.summary(), flush=True)
            reports.append(rep)
    print()
    print(_literal_tables(reports))


if __name__ == "__main__":
    main()
