"""YCB grasp-and-move tasks: scene, object state, start states, success (needs the YCB meshes)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from herd_core.assets import shared_data_dir
from herd_core.curriculum import DemoStates, ReverseCurriculum
from herd_core.tasks import make_task
from herd_core.tasks.ycb import TARGET_TOLERANCE, YCB_OBJECTS

needs_data = pytest.mark.skipif(
    shared_data_dir() is None,
    reason="the YCB meshes are third-party reference data (../shared/data or HERD_DATA_DIR)")

MUSTARD = "ycb:006_mustard_bottle"


def _pose(pos, axis=(0.0, 0.0, 1.0), angle=0.0) -> np.ndarray:
    q = np.zeros(4)
    axis = np.asarray(axis, float)
    mujoco.mju_axisAngle2Quat(q, axis / np.linalg.norm(axis), angle)
    return np.concatenate([pos, q])


def _hold(env) -> np.ndarray:
    """The action whose joint targets are the hand's joint values now."""
    return np.clip(env.action_for_targets(env.hand_qpos()), -1, 1)


def test_bad_task_names():
    with pytest.raises(ValueError, match="unknown YCB object"):
        make_task("ycb:999_nothing")
    with pytest.raises(ValueError, match="does not exist"):
        make_task("ycb:006_mustard_bottle@/no/such/retarget.npz")
    with pytest.raises(ValueError, match="valid tasks"):
        make_task("ycb")


def test_demo_file_of_another_object_is_refused(tmp_path):
    path = tmp_path / "r.npz"
    np.savez(path, object_pose=np.tile(_pose([0, 0, 0.1]), (3, 1)),
             object_name=np.array("011_banana"))
    with pytest.raises(ValueError, match="011_banana"):
        make_task(f"{MUSTARD}@{path}")
    np.savez(path, object_pose=np.full((3, 7), np.nan))
    with pytest.raises(ValueError, match="finite"):
        make_task(f"{MUSTARD}@{path}")


@needs_data
@pytest.mark.parametrize("robot", ["sawyer", "jaco"])
def test_object_in_the_scene(robot):
    from herd_core.env import make_env

    env = make_env(MUSTARD, robot, seed=0)
    m = env.model
    body = m.body("Object").id
    assert m.body_mass[body] == pytest.approx(YCB_OBJECTS["006_mustard_bottle"].mass)
    geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == body]
    visual = [g for g in geoms if m.geom(g).name == "ycb_visual"]
    collision = [g for g in geoms if m.geom(g).name.startswith("ycb_collision")]
    assert len(visual) == 1 and len(collision) == 2
    assert m.geom_contype[visual[0]] == 0 and m.geom_conaffinity[visual[0]] == 0
    # metres, not the ADROIT assets' millimetre default: the bottle is about 19 cm tall
    assert 0.09 < m.geom_size[visual[0]].max() < 0.2
    obs, info = env.reset(seed=3)
    assert obs.shape == (39,)
    start = info["scene"]["obj_pos"]
    assert np.abs(start[:2] - env.task.start_pos[:2]).max() <= 0.01 + 1e-12
    # at rest on the table, hand holding its reset posture: the bottle stands
    hold = _hold(env)
    for _ in range(100):
        env.step(hold)
    assert np.linalg.norm(env.data.xpos[body] - start) < 3e-3


@needs_data
def test_targets_are_where_the_servos_rest():
    """ADROIT's arm servos rest at 2.5 × ctrl (gain 500, bias -200) less the hand's weight
    over their stiffness: an action made from targets holds the arm there, from any posture."""
    from herd_core.env import make_env

    env = make_env(MUSTARD, "adroit", seed=0)
    env.reset(seed=0)
    q = env.hand_qpos()
    q[:6] += [0.05, 0.05, 0.1, 0.2, -0.2, 0.3]           # away from the reset posture
    env.reset(seed=0, options={"start": {"hand_qpos": q, "object_pose": [1.0, 0, 0.1, 1, 0, 0, 0]}})
    hold = env.action_for_targets(q)
    assert np.abs(hold[:6]).max() <= 1.0
    for _ in range(50):
        env.step(hold)
    # a 1:1 mapping drove the rotations 0.2 rad away within 3 steps; without the weight
    # the slide carrying the hand sagged 9 cm
    assert np.abs(env.hand_qpos()[:6] - q[:6]).max() < 0.005


@needs_data
def test_object_state_round_trip_and_success():
    from herd_core.env import make_env

    env = make_env(MUSTARD, "sawyer", seed=0)
    env.reset(seed=0)
    m, d = env.model, env.data
    body = m.body("Object").id
    pose = _pose([0.05, -0.02, 0.2], axis=(1.0, 2.0, 0.5), angle=0.7)
    vel = np.array([0.1, -0.2, 0.3, 1.0, -0.5, 0.25])
    env.task.set_object_state(m, d, pose, vel)
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.xpos[body], pose[:3], atol=1e-12)
    q = d.xquat[body] * np.sign(d.xquat[body][0] * pose[3])
    np.testing.assert_allclose(q, pose[3:], atol=1e-9)
    v6 = np.zeros(6)   # mj_objectVelocity: (angular, linear at the centre of mass), world axes
    mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, body, v6, 0)
    at_com = vel[:3] + np.cross(vel[3:], d.xipos[body] - d.xpos[body])
    np.testing.assert_allclose(v6[3:], at_com, atol=1e-9)
    np.testing.assert_allclose(v6[:3], vel[3:], atol=1e-9)
    # At the target but not held (the hand is at its reset pose, far away): no success step.
    target = env.task.target_pos
    hand = env.hand_qpos()
    obs, _ = env.reset(seed=0, options={"start": {"hand_qpos": hand, "object_pose": _pose(target)}})
    np.testing.assert_allclose(obs[-3:], 0.0, atol=1e-9)
    assert not env.task.held(d) and not env.task.evaluate(m, d).success
    assert env.task.hand_penetration(d) == 0.0
    # Held (the object in the palm touches palm and fingers) at the target: a success step;
    # held away from it: not.
    palm = env.task.palm_pos(d).copy()
    scene = {**env.task.read_scene(m), "target_pos": palm}
    env.reset(seed=0, options={"scene": scene, "start": {"hand_qpos": hand,
                                                          "object_pose": _pose(palm)}})
    touching = {m.geom_bodyid[g] for c in d.contact[:d.ncon] for g in c.geom}
    assert env.task.held(d), f"object in the palm touches bodies {touching}"
    assert env.task.hand_penetration(d) > 0.0    # put there, it overlaps the hand
    assert env.task.evaluate(m, d).success
    scene["target_pos"] = palm + np.array([0.0, 0.0, 1.5 * TARGET_TOLERANCE])
    env.reset(seed=0, options={"scene": scene, "start": {"hand_qpos": hand,
                                                          "object_pose": _pose(palm)}})
    assert env.task.held(d) and not env.task.evaluate(m, d).success


@needs_data
def test_start_states_are_checked():
    from herd_core.env import make_env

    env = make_env(MUSTARD, "sawyer", seed=0)
    good = {"hand_qpos": np.zeros(30), "object_pose": _pose([0, 0, 0.1])}
    with pytest.raises(ValueError, match="hand_qpos"):
        env.reset(options={"start": {"object_pose": good["object_pose"]}})
    with pytest.raises(ValueError, match="finite"):
        env.reset(options={"start": {**good, "hand_qvel": np.full(30, np.nan)}})
    with pytest.raises(ValueError, match="7 finite"):
        env.reset(options={"start": {**good, "object_pose": np.zeros(3)}})
    env.set_alpha(np.full(env.space.dim, 0.1))
    with pytest.raises(ValueError, match="alpha = 0"):
        env.reset(options={"start": good})
    door = make_env("door", "sawyer", seed=0)
    with pytest.raises(ValueError, match="no demonstration states"):
        door.reset(options={"start": good})


@needs_data
def test_sampler_starts_are_deterministic():
    from herd_core.policy import GaussianMLPPolicy
    from herd_core.sampler import Sampler

    policy = GaussianMLPPolicy.random(39, 30, seed=1)
    starts = [{"hand_qpos": np.full(30, 0.05 * k), "object_pose": _pose([0.01 * k, 0, 0.09])}
              for k in range(3)] + [None]
    with Sampler(MUSTARD, "sawyer", workers=0, seed=0, envs_per_worker=2) as s:
        alphas = np.zeros((4, s.alpha_dim))
        a = s.sample(policy, alphas, np.arange(4), horizon=5, starts=starts)
        b = s.sample(policy, alphas, np.arange(4), horizon=5, starts=starts[::-1][::-1])
        for p, q in zip(a.paths, b.paths, strict=True):
            np.testing.assert_array_equal(p.obs, q.obs)
        # episode k starts where it was told: the first observation's hand joints
        for k in range(3):
            np.testing.assert_allclose(a.paths[k].obs[0, 6:30], 0.05 * k)
        with pytest.raises(ValueError, match="one entry"):
            s.sample(policy, alphas, np.arange(4), horizon=5, starts=starts[:2])
    # dealt to two workers, every episode still starts where it was told, in its place
    with Sampler(MUSTARD, "sawyer", workers=2, seed=0, envs_per_worker=2) as s2:
        c = s2.sample(policy, alphas, np.arange(4), horizon=5, starts=starts)
    for p, q in zip(a.paths, c.paths, strict=True):
        np.testing.assert_array_equal(p.obs, q.obs)


def test_reverse_curriculum_stages():
    t = 25
    states = DemoStates(hand_qpos=np.arange(t)[:, None] * np.ones((t, 30)),
                        hand_qvel=np.ones((t, 30)), object_pose=np.tile(_pose([0, 0, 0.1]), (t, 1)),
                        object_vel=np.zeros((t, 6)))
    c = ReverseCurriculum(states, reset_hand_qpos=np.full(30, -10.0), stage_frames=10,
                          bridge_stages=1, replay=0.25)
    assert c.n_stages == 3 + 1 + 1
    assert [c.window(k) for k in range(3)] == [(15, 24), (5, 14), (0, 4)]
    rng = np.random.default_rng(0)

    def frames(starts):
        return {int(s["hand_qpos"][0]) for s in starts}

    for k in range(3):
        lo, hi = c.window(k)
        starts, own = c.starts(k, rng, 400)
        mine = [s for s, o in zip(starts, own, strict=True) if o]
        replayed = [s for s, o in zip(starts, own, strict=True) if not o]
        assert frames(mine) == set(range(lo, hi + 1))
        # a quarter replays the frames already passed (none at the first stage)
        assert len(replayed) == (0 if k == 0 else 100)
        assert frames(replayed) == set(range(hi + 1, t))
    bridge, own = c.starts(3, rng, 4)
    assert own.tolist() == [True, True, True, False] and bridge[0] is not None
    np.testing.assert_allclose(bridge[0]["hand_qpos"], -5.0)    # halfway: frame 0 to reset
    assert not bridge[0]["hand_qvel"].any()
    final, own = c.starts(4, rng, 4)
    assert final[:3] == [None, None, None] and final[3] is not None and c.is_final(4)
    with pytest.raises(ValueError, match="stage"):
        c.starts(5, rng, 1)
    with pytest.raises(ValueError, match="replay"):
        ReverseCurriculum(states, reset_hand_qpos=np.zeros(30), replay=1.0)
    with pytest.raises(ValueError, match="shape"):
        DemoStates(np.zeros((3, 30)), np.zeros((3, 29)), np.zeros((3, 7)), np.zeros((3, 6)))

    # Cut after the last goal state: stages count back from frame 19, replays stay within it.
    cut = ReverseCurriculum(states, reset_hand_qpos=np.zeros(30), stage_frames=10,
                            bridge_stages=0, replay=0.5, end_frame=19)
    assert cut.demo_stages == 2 and [cut.window(k) for k in range(2)] == [(10, 19), (0, 9)]
    starts, own = cut.starts(1, rng, 400)
    assert frames([s for s, o in zip(starts, own, strict=True) if not o]) == set(range(10, 20))
    with pytest.raises(ValueError, match="end_frame"):
        ReverseCurriculum(states, reset_hand_qpos=np.zeros(30), end_frame=t)


def test_replay_near_the_window():
    t = 25
    states = DemoStates(hand_qpos=np.arange(t)[:, None] * np.ones((t, 30)),
                        hand_qvel=np.ones((t, 30)), object_pose=np.tile(_pose([0, 0, 0.1]), (t, 1)),
                        object_vel=np.zeros((t, 6)))
    c = ReverseCurriculum(states, reset_hand_qpos=np.zeros(30), stage_frames=2, bridge_stages=1,
                          replay=0.5, replay_recent=3)
    rng = np.random.default_rng(0)
    assert c.window(5) == (13, 14)
    starts, own = c.starts(5, rng, 400)
    replayed = np.array([int(s["hand_qpos"][0]) for s in np.array(starts)[~own]])
    assert replayed.size == 200
    # half from the 3 frames right after the window, half uniform over all 10 passed frames
    assert set(replayed[:100]) == {15, 16, 17} and set(replayed[100:]) == set(range(15, 25))
    near = np.isin(replayed, [15, 16, 17]).mean()
    assert 0.55 < near < 0.75                           # 0.5 + 0.5 * 3/10 expected
    # at the bridge, "right after" is the demonstration's start
    starts, own = c.starts(c.demo_stages, rng, 40)
    assert {int(s["hand_qpos"][0]) for s in np.array(starts)[~own][:10]} <= {0, 1, 2}
    # without it, the replay is uniform, drawn as before the setting existed (runs started
    # then resume to the same episodes)
    plain = ReverseCurriculum(states, reset_hand_qpos=np.zeros(30), stage_frames=2, replay=0.5)
    a, _ = plain.starts(5, np.random.default_rng(1), 40)
    expect = np.random.default_rng(1)
    drawn = np.concatenate([expect.integers(13, 15, size=20), expect.integers(15, 25, size=20)])
    assert [int(s["hand_qpos"][0]) for s in a] == drawn.tolist()
    with pytest.raises(ValueError, match="replay_recent"):
        ReverseCurriculum(states, reset_hand_qpos=np.zeros(30), replay_recent=-1)


def test_grip_needs_two_bodies_pushing_from_opposing_sides():
    from herd_core.tasks.ycb import grips

    x, y = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    # thumb and finger on opposite sides: a grip
    assert grips(np.array([3, 7]), np.stack([x, -x]))
    # two fingers side by side, on the same face: touching, not gripping
    assert not grips(np.array([3, 7]), np.stack([x, x]))
    # at right angles (a corner) or 119 degrees: not opposed enough; 121 degrees is
    def at(degrees):
        return np.array([np.cos(np.radians(degrees)), np.sin(np.radians(degrees)), 0.0])

    assert not grips(np.array([3, 7]), np.stack([x, y]))
    assert not grips(np.array([3, 7]), np.stack([x, at(119)]))
    assert grips(np.array([3, 7]), np.stack([x, at(121)]))
    # opposed contacts on one body (a finger pinching an edge with itself) do not count
    assert not grips(np.array([3, 3]), np.stack([x, -x]))
    assert not grips(np.array([3, 3, 7]), np.stack([x, -x, y]))
    assert grips(np.array([3, 3, 7]), np.stack([x, y, -x]))


@needs_data
def test_alpha0_of_each_assembly_is_the_hand_alone():
    """Same scene randomisation and observation on the hand alone and at α = 0 of both
    assemblies, and the same episode start from a demonstration state."""
    from herd_core.env import make_env

    hand = make_env(MUSTARD, "adroit", seed=0)
    start = {"hand_qpos": np.linspace(-0.1, 0.2, 30), "object_pose": _pose([0.02, 0.05, 0.09])}
    for robot in ("sawyer", "jaco"):
        env = make_env(MUSTARD, robot, seed=0)
        for options in (None, {"start": start}):
            a, info_a = hand.reset(seed=4, options=options)
            b, info_b = env.reset(seed=4, options=options)
            for key in info_a["scene"]:
                np.testing.assert_array_equal(info_a["scene"][key], info_b["scene"][key])
            np.testing.assert_allclose(a, b, atol=1e-9)
