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
    forearm = m.body("forearm").id
    start = d.xpos[forearm].copy()
    a = np.zeros(env.action_space.shape[0])
    a[0] = 0.5          # ARTz → +0.3 m along the forearm
    a[3] = -0.4         # ARRz
    for _ in range(120):
        env.step(a)
    # the forearm goes where the ADROIT arm's servos rest for the command (2.5 × ctrl, less
    # the sag under the robot's load), as the hand alone would carry it
    q_cmd = env._act_mid[:4] + a[:4] * env._act_rng[:4]
    p_star, _ = env.controller.arm_kin.transform(env._arm_rest(q_cmd, d.qfrc_bias[env._arm_dadr]))
    h_pos, h_rot = env.evolvable.assembly.mount_home
    desired = h_pos + h_rot @ p_star
    assert np.linalg.norm(d.xpos[forearm] - start) > 0.15, "the end effector did not move"
    assert np.linalg.norm(d.xpos[forearm] - desired) < 0.02
    source = herd_core.make_env("door", robot, alpha=0.0)
    source.reset(seed=0)
    for _ in range(120):
        source.step(a)
    # the same action moves the forearm about as far at α = 0 (Sawyer: 0.38 m against 0.50 m;
    # reading the command 1:1 gave 0.20 m). The rest is sag: the forearm's subtree weighs
    # 4.9 kg at α = 0 (the ADROIT hand), 0.36 kg at α = 1 (the gripper)
    moved = np.linalg.norm(d.xpos[forearm] - start)
    moved_at_0 = np.linalg.norm(source.data.xpos[forearm] - start)
    assert abs(moved - moved_at_0) < 0.35 * moved_at_0

    # Closing moves every actuated servo toward its closed end (robosuite's format_action sign).
    servos = [sv for sv in env.evolvable.assembly.gripper.servos if sv.actuator]
    adr = np.array([m.jnt_qposadr[m.joint(sv.joint).id] for sv in servos])
    sign = np.array([sv.close_sign for sv in servos])
    width = np.array([sv.range[1] - sv.range[0] for sv in servos])

    env.reset(seed=0)      # arm back home, clear of the door
    a[:] = 0.0
    a[env._grasp_idx] = -1.0
    for _ in range(60):
        env.step(a)
    opened = d.qpos[adr].copy()
    a[env._grasp_idx] = 1.0
    for _ in range(60):
        env.step(a)
    closed = d.qpos[adr].copy()
    assert np.all((closed - opened) * sign > 0.2 * width), (opened, closed)
