"""The two ends of the evolution: α = 0 is ADROIT, α = 1 is the robosuite robot."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

import herd_core
from herd_core.assembly import targets
from herd_core.assembly.parameters import FINGER_BODIES
from herd_core.tasks.base import FINGER_JOINTS, WRIST_JOINTS

CASES = [(t, r) for r in herd_core.ROBOTS for t in herd_core.TASKS]


@pytest.mark.parametrize(("task", "robot"), CASES)
def test_dapg_expert_at_alpha_zero(shared_data, task, robot):
    """The DAPG expert solves the task on the source robot of every assembly (≥ 95 %)."""
    policy = herd_core.load_dapg_policy(shared_data / "hand_dapg/dapg/policies" / f"{task}-v0.pickle")
    result = herd_core.evaluate(policy, task, robot, None, episodes=100, seed=0)
    assert result.success_rate >= 0.95, str(result)


@pytest.mark.parametrize("robot", herd_core.ROBOTS)
def test_dapg_expert_carries_along_the_diagonal(shared_data, robot):
    """The untrained door expert still opens the door at α = 0.2·1 (≥ 90 %, 10 episodes).

    This is what the hand-over from the ADROIT arm to the robot must keep: with the robot
    confined by a 1e4 armature and the command about the forearm, it fell to 25 % (Sawyer) and
    35 % (Jaco) there."""
    policy = herd_core.load_dapg_policy(shared_data / "hand_dapg/dapg/policies/door-v0.pickle")
    result = herd_core.evaluate(policy, "door", robot, 0.2, episodes=10, seed=0)
    assert result.success_rate >= 0.9, str(result)


@pytest.mark.parametrize("robot", herd_core.ROBOTS)
def test_wrist_stays_put_at_home_and_confinement_servos_weaken(robot):
    """As the forearm shrinks the robot comes forward, so at the home posture the wrist is
    where the ADROIT arm holds it for every α; the robot's servos go from 10x herd's
    robosuite servos at α = 0 to exactly those at α = 1."""
    from herd_core.assembly.parameters import CONFINEMENT_SERVO_GAIN

    env = herd_core.make_env("door", robot, alpha=0.0)
    m, d = env.model, env.data
    wrist = m.body("wrist").id
    acts = np.array([m.actuator(a).id for a in env.evolvable.assembly.arm.actuators])
    env.reset(seed=0)
    at_zero = (d.xpos[wrist].copy(), d.xmat[wrist].copy())
    strong = (m.actuator_gainprm[acts, 0].copy(), m.actuator_biasprm[acts, 1:3].copy(),
              m.actuator_forcerange[acts].copy())
    for alpha in (0.5, 1.0):
        env.set_alpha(alpha)
        env.reset(seed=0)
        np.testing.assert_allclose(d.xpos[wrist], at_zero[0], atol=1e-9)
        np.testing.assert_allclose(d.xmat[wrist], at_zero[1], atol=1e-9)
    spec = env.evolvable.assembly.spec
    for k, name in enumerate(env.evolvable.assembly.arm.actuators):
        a = spec.actuator(name)
        np.testing.assert_allclose(m.actuator_gainprm[acts[k], 0], a.gainprm[0], rtol=1e-12)
        np.testing.assert_allclose(m.actuator_biasprm[acts[k], 1:3], a.biasprm[1:3], rtol=1e-12)
        np.testing.assert_allclose(m.actuator_forcerange[acts[k]], a.forcerange, rtol=1e-12)
        np.testing.assert_allclose(strong[0][k], CONFINEMENT_SERVO_GAIN * a.gainprm[0], rtol=1e-12)
        np.testing.assert_allclose(strong[1][k], CONFINEMENT_SERVO_GAIN * a.biasprm[1:3], rtol=1e-12)
        np.testing.assert_allclose(strong[2][k], CONFINEMENT_SERVO_GAIN * a.forcerange, rtol=1e-12)


@pytest.mark.parametrize("task", herd_core.TASKS)
def test_observation_matches_gym_at_reset(task):
    import gymnasium as gym
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    name = {"door": "AdroitHandDoor-v1", "hammer": "AdroitHandHammer-v1",
            "relocate": "AdroitHandRelocate-v1"}[task]
    ours = herd_core.make_env(task, "sawyer")
    theirs = gym.make(name).unwrapped
    for seed in range(3):
        a, _ = ours.reset(seed=seed)
        b, _ = theirs.reset(seed=seed)
        assert a.shape == b.shape
        # the robot holds the forearm by a soft lock (≈ µm–mm), everything else is exact
        assert np.allclose(a, b, atol=2e-3), np.abs(a - b).max()


def _hand_geoms(model: mujoco.MjModel) -> list[int]:
    bodies = {model.body(b).id for f in FINGER_BODIES.values() for b in f}
    bodies |= {model.body(b).id for b in ("forearm", "wrist", "palm")}
    return [g for g in range(model.ngeom) if model.geom_bodyid[g] in bodies
            and (model.geom_contype[g] or model.geom_conaffinity[g])]


@pytest.mark.parametrize("robot", herd_core.ROBOTS)
def test_alpha_one_is_the_target_robot(robot):
    env = herd_core.make_env("door", robot, alpha=np.ones(herd_core.evolution_space(robot).dim))
    m = env.model
    asm = env.evolvable.assembly
    _, arm = targets.arm_spec(robot)
    _, grip = targets.gripper_spec(robot)
    ref = targets.robosuite_reference_model(robot)

    # arm joint ranges and link masses as robosuite has them
    for joint, rng in zip(arm.joint_names, arm.joint_ranges, strict=True):
        assert np.allclose(m.joint(joint).range, rng), joint
    for body in arm.link_bodies:
        assert np.isclose(m.body(body).mass, ref.body(body).mass), body
    # the gripper: joint ranges, masses, collision geometry
    for joint, rng in zip(grip.actuated_joints + grip.passive_joints,
                          grip.actuated_ranges + grip.passive_ranges, strict=True):
        assert np.allclose(m.joint(joint).range, rng), joint
    for body in grip.bodies:
        assert np.isclose(m.body(body).mass, ref.body(body).mass), body
    for g in grip.geoms:
        if g.is_collision:
            gid = m.geom(g.name).id
            assert m.geom_contype[gid] == g.contype and m.geom_conaffinity[gid] == g.conaffinity
            if not g.is_mesh:
                assert np.allclose(m.geom_size[gid], g.size), g.name
    # nothing of the hand keeps a collision geom over 1 mm or a joint with a range
    for g in _hand_geoms(m):
        assert np.all(m.geom_size[g] <= 1e-3), m.geom(g).name
    hand_joints = env.task.arm_joints + WRIST_JOINTS + sum(FINGER_JOINTS.values(), ())
    for joint in hand_joints:
        lo, hi = m.joint(joint).range
        assert hi - lo <= 1e-8, joint   # frozen: a 2e-9 point (the compiler wants lo < hi)
    # the hand's masses are negligible next to the gripper's
    hand_mass = sum(m.body(b).mass for f in FINGER_BODIES.values() for b in f)
    hand_mass += sum(m.body(b).mass for b in ("forearm", "wrist", "palm"))
    assert hand_mass < 1e-2 * sum(grip.body_masses)  # ≈ 0.5 g against 0.36 kg (Rethink)
    # the palm closed onto the flange: the gripper sits where robosuite mounts it
    d = env.data
    flange = m.body(asm.arm.ee_body).id
    root = m.body(grip.root_body).id
    rel = d.xmat[flange].reshape(3, 3).T @ (d.xpos[root] - d.xpos[flange])
    assert np.allclose(rel, grip.mount_pos, atol=1e-4)


@pytest.mark.parametrize("robot", herd_core.ROBOTS)
def test_alpha_one_arm_reaches_and_gripper_closes(robot):
    """Scripted: the ADROIT arm command moves the robot flange; the grasp signal closes the gripper."""
    env = herd_core.make_env("door", robot, alpha=1.0)
    m, d = env.model, env.data
    env.reset(seed=0)
    wrist = m.body("wrist").id
    start = d.xpos[wrist].copy()
    a = np.zeros(env.action_space.shape[0])
    a[0] = 0.0          # ARTz: the servo rests at +0.25 m along the forearm
    a[3] = -0.4         # ARRz (a[0] = 0.5 would take the hand into the door at either α)
    for _ in range(120):
        env.step(a)
    # the wrist goes where the ADROIT arm's servos rest for the command (2.5 × ctrl, less the
    # sag under the robot's load), as the hand alone would carry it: at α = 1 the forearm has
    # shrunk to nothing and the robot makes up its 0.396 m
    q_cmd = env._act_mid[:4] + a[:4] * env._act_rng[:4]
    p_star, r_star = env.controller.arm_kin.transform(env._arm_rest(q_cmd, d.qfrc_bias[env._arm_dadr]))
    h_pos, h_rot = env.evolvable.assembly.mount_home
    wrist_source = np.array(env.space["arm_length"].binding("body", "wrist", "pos").source)
    desired = h_pos + h_rot @ (p_star + r_star @ wrist_source)
    assert np.linalg.norm(d.xpos[wrist] - start) > 0.15, "the end effector did not move"
    assert np.linalg.norm(d.xpos[wrist] - desired) < 0.02
    source = herd_core.make_env("door", robot, alpha=0.0)
    source.reset(seed=0)
    for _ in range(120):
        source.step(a)
    # the same action moves the wrist as far at α = 0 (Sawyer 0.243 m against 0.232 m; reading
    # the command 1:1 moved the forearm 2.5 × less)
    moved = np.linalg.norm(d.xpos[wrist] - start)
    moved_at_0 = np.linalg.norm(source.data.xpos[wrist] - start)
    assert abs(moved - moved_at_0) < 0.15 * moved_at_0

    # Closing moves every actuated servo toward its closed end (robosuite's format_action sign).
    servos = [sv for sv in env.evolvable.assembly.gripper.servos if sv.actuator]
    adr = np.array([m.jnt_qposadr[m.joint(sv.joint).id] for sv in servos])
    sign = np.array([sv.close_sign for sv in servos])
    width = np.array([sv.range[1] - sv.range[0] for sv in servos])

    env.reset(seed=0)
    a[:] = 0.0
    a[0] = -1.0    # ARTz pulled back: a zero command rests 0.25 m toward the door, where the
    #                Jaco's pinky meets the handle of scene 0 from the base herd now gives it
    a[env._grasp_idx] = -1.0
    for _ in range(60):
        env.step(a)
    opened = d.qpos[adr].copy()
    a[env._grasp_idx] = 1.0
    for _ in range(60):
        env.step(a)
    closed = d.qpos[adr].copy()
    assert np.all((closed - opened) * sign > 0.2 * width), (opened, closed)


def _robot_self_contacts(env) -> list[str]:
    m, d = env.model, env.data
    asm = env.evolvable.assembly
    robot = {m.body(b).id for b in asm.arm.bodies}
    robot |= {m.body(b).id for part in asm.gripper.part_bodies.values() for b in part}
    out = []
    for c in d.contact[:d.ncon]:
        b1, b2 = int(m.geom_bodyid[c.geom1]), int(m.geom_bodyid[c.geom2])
        if b1 in robot and b2 in robot:
            out.append(f"{m.geom(c.geom1).name}/{m.geom(c.geom2).name} at {c.dist:.2g}")
    return out


@pytest.mark.parametrize("robot", herd_core.ROBOTS)
@pytest.mark.parametrize("a", [0.0, 0.3, 0.5, 0.7, 1.0])
def test_robot_parts_do_not_touch_each_other_at_reset(robot, a):
    """robosuite's model never lets its fingers, gripper, flange or base links collide (parent
    filter); on the hand they are no longer parent and child, so the assembly must say so.
    Half-way, the gripper's parts must not run into each other either: Jaco's fingers once
    crossed paths at 0.5·1 (matched to the hand by name), and its mesh hulls once switched on
    at true size on half-size parts (36 contacts at 0.5·1)."""
    env = herd_core.make_env("door", robot, alpha=a)
    env.reset(seed=0)
    mujoco.mj_forward(env.model, env.data)
    assert _robot_self_contacts(env) == []
    for _ in range(20):
        env.step(np.zeros(env.action_space.shape))
    assert _robot_self_contacts(env) == []


@pytest.mark.parametrize("robot", herd_core.ROBOTS)
def test_the_target_robot_keeps_no_colliding_hand_parts(robot, tmp_path):
    """At α = 1 the ε-sized ADROIT parts touch nothing but through ADROIT's explicit finger
    pairs, under 1 N in all (they pressed about 260 N on each other inside ADROIT's unshrunk
    0.5 mm margin: 14 contacts on the Sawyer); just short of it they still collide, as at
    every α on the way; the exported target carries the same."""
    env = herd_core.make_env("door", robot)
    m, d, space = env.model, env.data, env.space
    remnants = {m.geom(g).id for g in space.remnants.geoms}
    hand = {m.body(b).id for b in env.evolvable.assembly.hand_bodies}
    assert {int(m.geom_bodyid[g]) for g in remnants} <= hand and len(remnants) >= 20
    pairs = {frozenset((int(g1), int(g2))) for g1, g2 in zip(m.pair_geom1, m.pair_geom2, strict=True)}

    def remnant_contacts() -> tuple[int, float]:
        """Contacts of a remnant outside the explicit pairs, and the pairs' normal force."""
        others, force = 0, 0.0
        for i, c in enumerate(d.contact[:d.ncon]):
            if {int(c.geom1), int(c.geom2)} & remnants:
                if frozenset((int(c.geom1), int(c.geom2))) in pairs:
                    f = np.zeros(6)
                    mujoco.mj_contactForce(m, d, i, f)
                    force += f[0]
                else:
                    others += 1
        return others, force

    for a in (1.0, 0.999):
        env.reset(seed=0)
        env.set_alpha(np.full(space.dim, a))
        env.reset(seed=0)
        for _ in range(20):
            env.step(np.zeros(env.action_space.shape))
        others, pair_force = remnant_contacts()
        if a == 1.0:
            assert others == 0 and pair_force < 1.0
            ids = sorted(remnants)
            assert np.all(m.geom_contype[ids] == 0) and np.all(m.geom_conaffinity[ids] == 0)
        else:
            ids = [m.geom(g).id for g in space.remnants.geoms]
            assert m.geom_contype[ids].tolist() == list(space.remnants.contype)
            if robot == "sawyer":
                assert others > 0   # what the cut removes at the target
    path = herd_core.export_mjcf("door", robot, np.ones(space.dim), tmp_path / "target.xml")
    exported = mujoco.MjModel.from_xml_path(str(path))
    ids = [exported.geom(g).id for g in space.remnants.geoms]
    assert np.all(exported.geom_contype[ids] == 0) and np.all(exported.geom_conaffinity[ids] == 0)


def test_jaco_hulls_grow_with_their_part_and_its_fingers_stay_in_sync():
    """A growing part's collision mesh is scaled with the part (radius, box, vertices), in the
    simulation, the from-scratch compile and the exported file alike; the three synchronised
    finger servos then close alike at every stage (they once read 0.77/0.74/1.22 at 0.5·1)."""
    space = herd_core.evolution_space("jaco")
    hulls = [(p.name, h) for p in space.parameters for h in p.hulls]
    assert {h.geom for _, h in hulls} >= {"gripper0_hand_collision",
                                          "gripper0_index_proximal_collision"}
    env = herd_core.make_env("door", "jaco")
    rng = np.random.default_rng(2)
    alpha = rng.uniform(0.0, 1.0, space.dim)
    env.set_alpha(alpha)
    m = env.model
    fresh = herd_core.compile_model("door", "jaco", alpha)
    for name, h in hulls:
        s = h.scale(alpha[space.names.index(name)])
        g = m.geom(h.geom).id
        mesh = int(m.geom_dataid[g])
        assert np.sum(m.geom_dataid == mesh) == 1            # a mesh of its own
        verts = m.mesh_vert[m.mesh_vertadr[mesh]:m.mesh_vertadr[mesh] + m.mesh_vertnum[mesh]]
        assert np.allclose(verts, s * h.vert, rtol=1e-6, atol=1e-9)
        assert m.geom_rbound[g] == pytest.approx(s * h.rbound, rel=1e-12)
        assert np.allclose(m.geom_aabb[g], s * h.aabb, rtol=1e-12, atol=0)
        assert np.array_equal(m.mesh_vert, fresh.mesh_vert) and m.geom_rbound[g] == fresh.geom_rbound[g]
        assert m.geom_contype[g] != 0                        # collides at every α
    for a in (0.3, 0.5, 0.7, 1.0):
        env.reset(seed=0)
        env.set_alpha(np.full(space.dim, a))
        env.reset(seed=0)
        for _ in range(20):
            env.step(np.zeros(env.action_space.shape))
        q = [env.data.qpos[m.jnt_qposadr[m.joint(f"gripper0_joint_{f}").id]]
             for f in ("thumb", "index", "pinky")]
        assert np.ptp(q) < 1e-3, (a, q)


def test_exported_jaco_carries_its_scaled_hulls(tmp_path):
    space = herd_core.evolution_space("jaco")
    alpha = np.full(space.dim, 0.5)
    path = herd_core.export_mjcf("door", "jaco", alpha, tmp_path / "door_jaco_half.xml")
    exported = mujoco.MjModel.from_xml_path(str(path))
    reference = herd_core.compile_model("door", "jaco", alpha)
    for h in (h for p in space.parameters for h in p.hulls):
        a, b = exported.geom(h.geom).id, reference.geom(h.geom).id
        # the compiler re-centres and rounds the scaled vertices itself: equal to ~1e-6
        assert exported.geom_rbound[a] == pytest.approx(reference.geom_rbound[b], rel=1e-5)
        assert np.allclose(exported.geom_aabb[a], reference.geom_aabb[b], atol=1e-6)
        assert np.allclose(exported.geom_pos[a], reference.geom_pos[b], atol=1e-6)


def test_a_robot_and_its_neighbour_1e_7_away_move_alike():
    """Episodes must depend smoothly on α. The Sawyer's base and link 0 touch at distance
    exactly 0; while that contact was live, 1e-7 in α decided whether it braked j0, by 2 mrad
    in the first step, and a robot's success rate jumped between 0.23 and 0.73."""
    rng = np.random.default_rng(0)
    dim = herd_core.evolution_space("sawyer").dim
    alphas = [np.full(dim, 0.5)] + [rng.uniform(0.2, 0.8, dim) for _ in range(3)]
    for alpha in alphas:
        qpos = []
        for k in (0, 1):
            env = herd_core.make_env("door", "sawyer", alpha=alpha + k * 1e-7)
            env.reset(seed=0)
            act = np.random.default_rng(1).uniform(-1, 1, (5,) + env.action_space.shape)
            for u in act:
                env.step(u)
            qpos.append(env.data.qpos.copy())
        assert np.abs(qpos[0] - qpos[1]).max() < 1e-5, alpha
