"""The target robots as robosuite models them, the IK, and the per-task base placement."""

from __future__ import annotations

import math
from functools import cache

import mujoco
import numpy as np
import pytest

from herd_core.assembly import placement
from herd_core.assembly.targets import (
    ROBOTS,
    arm_spec,
    attach_gripper,
    attach_unprefixed,
    compile_quietly,
    gripper_spec,
    robosuite_arm_model,
    robosuite_gripper_model,
    robosuite_reference_model,
)
from herd_core.assets import robosuite_asset_dir
from herd_core.kinematics import body_pose, dls_step, pose_error, quat_error, solve_pose_ik

CASES = [(t, r) for t in placement.TASKS for r in ROBOTS]

# robosuite's own Sawyer model has one zero-depth self-contact at any posture: link0's collision
# sphere rests on the static base cylinder, and parent-child filtering does not apply to bodies
# welded to the world. It is robosuite's, not the placement's.
ROBOSUITE_SELF_CONTACTS = {"sawyer": {"robot0_base_col/robot0_link0_collision"}, "jaco": set()}


@cache
def _reference(robot: str) -> mujoco.MjModel:
    return robosuite_reference_model(robot)


@cache
def _ours(robot: str) -> mujoco.MjModel:
    arm, a_info = arm_spec(robot)
    grip, g_info = gripper_spec(robot)
    attach_gripper(arm, a_info, grip, g_info)
    return compile_quietly(arm)


def _assert_same(ours: mujoco.MjModel, ref: mujoco.MjModel, obj: str, fields: list[str],
                 names: list[str]) -> None:
    for name in names:
        a = getattr(ours, obj)(name).id
        b = getattr(ref, obj)(name).id
        for f in fields:
            np.testing.assert_allclose(getattr(ours, f)[a], getattr(ref, f)[b], rtol=0, atol=1e-12,
                                       err_msg=f"{obj} {name}: {f}")


# ------------------------------------------------------------------------------------------------
# Arms
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("robot", ROBOTS)
def test_arm_spec_matches_robosuites_compiled_model(robot: str) -> None:
    spec, info = arm_spec(robot)
    m = spec.compile()
    ref = _reference(robot)
    assert m.nq == m.nv == m.nu == 7 == info.nq
    assert all(n.startswith("robot0_") for n in info.joint_names + info.link_bodies + info.actuator_names)
    assert info.ee_body == "robot0_right_hand" and info.root_body == "robot0_base"
    _assert_same(m, ref, "joint", ["jnt_range", "jnt_axis", "jnt_pos", "jnt_limited", "jnt_stiffness"],
                 list(info.joint_names))
    dofs_ours = [m.jnt_dofadr[m.joint(j).id] for j in info.joint_names]
    dofs_ref = [ref.jnt_dofadr[ref.joint(j).id] for j in info.joint_names]
    for f in ("dof_armature", "dof_damping", "dof_frictionloss"):
        np.testing.assert_array_equal(getattr(m, f)[dofs_ours], getattr(ref, f)[dofs_ref], err_msg=f)
    _assert_same(m, ref, "body", ["body_mass", "body_inertia", "body_ipos", "body_iquat", "body_pos",
                                  "body_quat"], list(info.link_bodies))
    geoms = [m.geom(g).name for g in range(m.ngeom) if m.geom(g).name]
    _assert_same(m, ref, "geom", ["geom_type", "geom_size", "geom_pos", "geom_quat", "geom_contype",
                                  "geom_conaffinity", "geom_friction"], geoms)
    _assert_same(m, ref, "actuator", ["actuator_ctrlrange", "actuator_gear", "actuator_trnid"],
                 list(info.actuator_names))
    np.testing.assert_array_equal(np.array(info.torque_limits), m.actuator_ctrlrange)
    np.testing.assert_array_equal(np.array(info.link_masses), m.body_mass[1:])
    np.testing.assert_array_equal(info.init_qpos, robosuite_arm_model(robot).init_qpos)


@pytest.mark.parametrize("robot", ROBOTS)
def test_arm_spec_carries_robosuites_joint_defaults(robot: str) -> None:
    """RobotModel.__init__ adds armature 5/(i+1) (and damping/frictionloss 0.1 where unset)."""
    _, info = arm_spec(robot)
    np.testing.assert_allclose(info.armature, [5.0 / (i + 1) for i in range(7)], rtol=1e-15)
    if robot == "sawyer":  # j5/j6 set their own damping in robot.xml
        np.testing.assert_allclose(info.damping, [0.1] * 5 + [0.2, 0.1])
        np.testing.assert_allclose(info.frictionloss, [0.1] * 7)
    else:  # Jaco's robot.xml sets damping and frictionloss itself
        np.testing.assert_allclose(info.damping, [0.1] * 5 + [0.01, 0.01])
        np.testing.assert_allclose(info.frictionloss, [0.01] * 7)
    # The raw robot.xml lacks the armature: loading it directly would silently drop it.
    raw = mujoco.MjModel.from_xml_path(str(robosuite_asset_dir() / "robots" / robot / "robot.xml"))
    assert np.all(raw.dof_armature == 0.0)


# ------------------------------------------------------------------------------------------------
# Grippers
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("robot", ROBOTS)
def test_gripper_spec_matches_robosuites_compiled_model(robot: str) -> None:
    _, info = gripper_spec(robot)
    m, ref = _ours(robot), _reference(robot)
    joints = list(info.actuated_joints + info.passive_joints)
    assert all(n.startswith("gripper0_") for n in joints + [info.root_body, info.eef_body])
    _assert_same(m, ref, "joint", ["jnt_range", "jnt_axis", "jnt_pos", "jnt_type"], joints)
    for j in joints:
        a, b = m.joint(j), ref.joint(j)
        assert m.qpos0[a.qposadr[0]] == ref.qpos0[b.qposadr[0]], j
        for f in ("dof_armature", "dof_damping", "dof_frictionloss"):
            assert getattr(m, f)[a.dofadr[0]] == getattr(ref, f)[b.dofadr[0]], (j, f)
    _assert_same(m, ref, "body", ["body_mass", "body_inertia", "body_ipos", "body_pos", "body_quat"],
                 list(info.bodies))
    _assert_same(m, ref, "geom", ["geom_type", "geom_size", "geom_pos", "geom_quat", "geom_contype",
                                  "geom_conaffinity", "geom_friction", "geom_solref"],
                 [g.name for g in info.geoms])
    _assert_same(m, ref, "actuator", ["actuator_ctrlrange", "actuator_forcerange", "actuator_gainprm",
                                      "actuator_biasprm"], [a.name for a in info.actuators])
    _assert_same(m, ref, "tendon", ["tendon_stiffness", "tendon_lengthspring", "tendon_range",
                                    "tendon_frictionloss"], [t.name for t in info.tendons])
    assert {m.equality(e).name for e in range(m.neq)} == {t.equality for t in info.tendons} - {""}
    # Structure read into the info.
    assert len(info.finger_bodies) == len(info.actuated_joints) == len(info.actuators)
    for body, joint in zip(info.finger_bodies, info.actuated_joints, strict=True):
        assert m.body(m.jnt_bodyid[m.joint(joint).id]).name == body
    for g in info.geoms:
        gid = m.geom(g.name).id
        assert g.is_collision == bool(m.geom_contype[gid] or m.geom_conaffinity[gid])
        assert g.is_mesh == (g.type == "mesh")
    if robot == "jaco":  # the distal joints are passive, coupled to the proximal ones by tendons
        assert len(info.passive_joints) == 3 and len(info.tendons) == 3
        assert all(t.equality for t in info.tendons)
    else:
        assert info.passive_joints == () and info.tendons == ()


@pytest.mark.parametrize("robot", ROBOTS)
def test_gripper_mount_pose_is_robosuites(robot: str) -> None:
    """Root-in-flange pose as robosuite's own arm+gripper model has it, and the grip site offset."""
    _, info = gripper_spec(robot)
    _, arm = arm_spec(robot)
    for m in (_reference(robot), _ours(robot)):
        d = mujoco.MjData(m)
        d.qpos[: 7] = arm.init_qpos
        mujoco.mj_kinematics(m, d)
        e_pos, e_quat = body_pose(m, d, arm.ee_body)
        r_pos, r_quat = body_pose(m, d, info.root_body)
        R = d.xmat[m.body(arm.ee_body).id].reshape(3, 3)
        np.testing.assert_allclose(R.T @ (r_pos - e_pos), info.mount_pos, atol=1e-12)
        assert np.linalg.norm(quat_error(r_quat, _mul(e_quat, info.mount_quat))) < 1e-9
        g_pos, _ = body_pose(m, d, info.eef_body)
        np.testing.assert_allclose(R.T @ (g_pos - e_pos), placement.grip_site_in_flange(robot),
                                   atol=1e-12)
    # Both grippers mount at identity; the grip site sits on the flange z axis.
    np.testing.assert_allclose(info.mount_pos, 0.0)
    np.testing.assert_allclose(info.mount_quat, [1, 0, 0, 0])
    assert info.eef_pos[2] == pytest.approx({"sawyer": 0.109, "jaco": 0.1775}[robot])


def _mul(a, b) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mulQuat(q, np.asarray(a, float), np.asarray(b, float))
    return q


@pytest.mark.parametrize("robot", ROBOTS)
def test_gripper_close_sign_closes_the_fingers(robot: str) -> None:
    """Driving every servo to the end its close_sign points at brings the finger pads together,
    and that end is where robosuite's own format_action(+1 = close) takes the ctrl."""
    spec, info = gripper_spec(robot)
    # Hang the gripper on a (practically immovable) jointed mount: on a body welded to the world
    # MuJoCo's parent-child contact filter would not apply, unlike on the robot.
    world = mujoco.MjSpec()
    world.compiler.degree = False
    world.option.gravity = [0.0, 0.0, 0.0]
    mount = world.worldbody.add_body(name="mount", mass=1.0, inertia=[1.0, 1.0, 1.0])
    mount.add_joint(name="mount_slide", type=mujoco.mjtJoint.mjJNT_SLIDE, armature=1e4)
    attach_unprefixed(mount.add_frame(), spec.body(info.root_body))
    m = compile_quietly(world)
    pads = robosuite_gripper_model(robot).important_geoms
    left = [m.geom(g).id for g in pads["left_fingerpad"]]
    right = [m.geom(g).id for g in pads["right_fingerpad"]]

    lo = np.array([a.ctrlrange[0] for a in info.actuators])
    hi = np.array([a.ctrlrange[1] for a in info.actuators])
    sign = np.array([a.close_sign for a in info.actuators])
    closed = np.where(sign > 0, hi, lo)
    opened = np.where(sign > 0, lo, hi)

    # robosuite: ctrl = mid + half * format_action(a); hold +1 (close) long enough to saturate.
    g = robosuite_gripper_model(robot)
    for _ in range(500):
        act = g.format_action(np.ones(g.dof))
    np.testing.assert_allclose((lo + hi) / 2 + (hi - lo) / 2 * act, closed, atol=1e-12)

    def pad_gap(ctrl: np.ndarray) -> float:
        d = mujoco.MjData(m)
        d.ctrl[:] = ctrl
        for _ in range(1500):
            mujoco.mj_step(m, d)
        return min(float(np.linalg.norm(d.geom_xpos[a] - d.geom_xpos[b])) for a in left for b in right)

    gap_open, gap_closed = pad_gap(opened), pad_gap(closed)
    assert gap_closed < gap_open - 0.02, (gap_open, gap_closed)
    if robot == "sawyer":
        assert [a.close_sign for a in info.actuators] == [1, -1]  # r finger +, l finger -
    else:
        assert [a.close_sign for a in info.actuators] == [-1, -1, -1]  # toward ctrl 0


# ------------------------------------------------------------------------------------------------
# IK
# ------------------------------------------------------------------------------------------------


def test_dls_step_is_the_pseudo_inverse_without_damping() -> None:
    rng = np.random.default_rng(3)
    J, e = rng.normal(size=(6, 7)), rng.normal(size=6)
    np.testing.assert_allclose(dls_step(J, e, 0.0), np.linalg.pinv(J) @ e, atol=1e-10)
    assert np.linalg.norm(dls_step(J, e, 10.0)) < np.linalg.norm(dls_step(J, e, 0.0))


@pytest.mark.parametrize("robot", ROBOTS)
def test_ik_solves_a_reachable_random_pose(robot: str) -> None:
    spec, info = arm_spec(robot)
    m = spec.compile()
    d = mujoco.MjData(m)
    rng = np.random.default_rng(7)
    lo, hi = np.array(info.joint_ranges).T
    for _ in range(5):
        q_true = rng.uniform(lo + 0.2, hi - 0.2)
        d.qpos[:] = q_true
        mujoco.mj_kinematics(m, d)
        pos, quat = body_pose(m, d, info.ee_body)
        d.qpos[:] = 0.0
        before = d.qpos.copy()
        q, pe, re = solve_pose_ik(m, d, info.joint_names, info.ee_body, pos, quat,
                                  np.clip(q_true + rng.normal(0, 0.3, 7), lo, hi))
        assert pe < 1e-9 and re < 1e-9
        assert np.all(q >= lo) and np.all(q <= hi)
        np.testing.assert_array_equal(d.qpos, before)  # the caller's data is untouched
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        assert np.linalg.norm(pose_error(m, d, info.ee_body, pos, quat)) < 1e-9


def test_ik_respects_joint_ranges_for_unreachable_targets() -> None:
    spec, info = arm_spec("sawyer")
    m = spec.compile()
    d = mujoco.MjData(m)
    q, pe, _ = solve_pose_ik(m, d, info.joint_names, info.ee_body, np.array([3.0, 0, 0]), None,
                             np.array(info.init_qpos))
    lo, hi = np.array(info.joint_ranges).T
    assert pe > 1.0 and np.all(q >= lo) and np.all(q <= hi)


# ------------------------------------------------------------------------------------------------
# Placement
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("task", placement.TASKS)
def test_gym_forearm_constants_match_the_scene_xml(task: str) -> None:
    pos, euler = placement.GYM_FOREARM_POSE[task]
    fpos, fquat = placement.gym_forearm_pose(task)
    np.testing.assert_array_equal(fpos, pos)
    q = np.zeros(4)
    mujoco.mju_euler2Quat(q, np.array(euler), "xyz")
    assert np.linalg.norm(quat_error(fquat, q)) < 1e-12


@pytest.mark.parametrize("robot", ROBOTS)
def test_mount_frame_aligns_forearm_z_with_flange_z(robot: str) -> None:
    pos, quat = placement.MOUNT_FRAME[robot]
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.array(quat, float))
    np.testing.assert_allclose(R.reshape(3, 3)[:, 2], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(pos, 0.0)


@cache
def _check_model(task: str, robot: str):
    return placement.build_check_model(task, robot)


@pytest.mark.parametrize(("task", "robot"), CASES)
def test_home_posture_puts_the_forearm_at_the_gym_pose(task: str, robot: str) -> None:
    m, info = _check_model(task, robot)
    home = np.array(placement.HOME_QPOS[(task, robot)])
    assert home.shape == (7,)
    margins = info.joint_margin(home)
    assert margins.min() >= placement.MIN_MARGIN, margins
    d = mujoco.MjData(m)
    d.qpos[[m.joint(j).qposadr[0] for j in info.joint_names]] = home
    mujoco.mj_forward(m, d)
    fpos, fquat = placement.gym_forearm_pose(task)
    pos, quat = body_pose(m, d, placement.FOREARM_BODY)
    assert np.linalg.norm(pos - fpos) <= 1e-9
    assert np.linalg.norm(quat_error(fquat, quat)) <= 1e-9
    # The arm base is where BASE_POSE says.
    base_pos, base_yaw = placement.BASE_POSE[(task, robot)]
    bpos, bquat = body_pose(m, d, info.root_body)
    np.testing.assert_allclose(bpos, base_pos, atol=1e-12)
    assert np.linalg.norm(quat_error(placement.yaw_quat(base_yaw), bquat)) < 1e-12


# relocate/jaco: no base on the search grid reaches the relocate workspace from where it stands
# at alpha = 1 (placement module docstring); strict, so that a placement that does is noticed.
_REACH_AT_ALPHA_1 = [pytest.param(*case, marks=pytest.mark.xfail(
    strict=True, reason="no base found that reaches the relocate workspace at alpha = 1"))
    if case == ("relocate", "jaco") else case for case in CASES]


@pytest.mark.parametrize(("task", "robot"), _REACH_AT_ALPHA_1)
def test_placement_is_contact_free_at_rest_and_reaches_the_workspace(task: str, robot: str) -> None:
    m, info = _check_model(task, robot)
    rep = placement.evaluate_placement(task, robot, placement.BASE_POSE[(task, robot)],
                                       placement.HOME_QPOS[(task, robot)], model=m, info=info)
    assert rep.rest_contacts == 0, rep.summary()
    assert set(rep.rest_self_contacts) <= ROBOSUITE_SELF_CONTACTS[robot], rep.rest_self_contacts
    assert rep.home_pos_err <= 1e-9 and rep.home_rot_err <= 1e-9
    failed = [(r.label, r.approach, r.pos_err) for r in rep.reach
              if r.pos_err > placement.REACH_TOL or r.rot_err > placement.REACH_TOL]
    assert not failed, failed
    assert rep.reach_margin > 0.0


def test_door_sawyer_stands_clear_of_the_door_swing_and_off_the_table_at_alpha_1() -> None:
    """Criteria 5 and 6 at alpha = 1 (placement module docstring), which the first search did
    not check: its base had the door meet the Sawyer's shoulder short of the success angle."""
    m, info = _check_model("door", "sawyer")
    key = ("door", "sawyer")
    rep = placement.evaluate_placement("door", "sawyer", placement.BASE_POSE[key],
                                       placement.HOME_QPOS[key], model=m, info=info)
    assert rep.target_base_outside_table and rep.swing_clear and rep.feasible, rep.summary()
    first = placement.FIRST_BASE_POSE[key]
    arm, arm_info = placement.arm_spec("sawyer")
    fpos, fquat = placement.gym_forearm_pose("door")
    q, _ = placement._home_ik(arm.compile(), arm_info, first,
                              *placement.flange_pose_for_forearm("sawyer", fpos, fquat))
    try:
        old = placement.evaluate_placement("door", "sawyer", first,
                                           placement.polish_home(m, info, "door", first, q),
                                           model=m, info=info)
    finally:
        placement.set_base_pose(m, info, placement.BASE_POSE[key])
    assert old.reach_ok and old.rest_contacts == 0          # criteria 1-4 as the first search had them
    assert not old.target_base_outside_table
    assert old.door_swing < placement.DOOR_OPEN and not old.feasible
    # where it stands at alpha = 1: forward by the forearm's length (0.396 m along +y)
    moved = placement.target_base_pose("door", first)
    np.testing.assert_allclose(np.subtract(moved[0], first[0]), [0, 0.396, 0], atol=2e-3)


def test_attach_keeps_the_hand_exactly_as_gym_has_it() -> None:
    """Hand joints, geoms, actuators and bodies of the mounted hand equal gym's, by name."""
    m, _ = _check_model("door", "sawyer")
    gym = mujoco.MjModel.from_xml_path(str(placement.gym_scene_path("door")))
    assert m.nu == gym.nu + 7 and m.ntendon == gym.ntendon and m.nsensor == gym.nsensor
    assert m.npair == gym.npair
    joints = [gym.joint(j).name for j in range(gym.njnt)]
    _assert_same(m, gym, "joint", ["jnt_range", "jnt_axis", "jnt_pos"], joints)
    geoms = [gym.geom(g).name for g in range(gym.ngeom) if gym.geom(g).name]
    _assert_same(m, gym, "geom", ["geom_size", "geom_contype", "geom_conaffinity", "geom_friction"],
                 geoms)
    _assert_same(m, gym, "actuator", ["actuator_gainprm", "actuator_biasprm", "actuator_ctrlrange"],
                 [gym.actuator(a).name for a in range(gym.nu)])
    _assert_same(m, gym, "body", ["body_mass", "body_inertia"],
                 [gym.body(b).name for b in range(1, gym.nbody)])
    assert math.isclose(m.opt.timestep, gym.opt.timestep)
