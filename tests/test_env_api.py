"""The public environment API: gymnasium registration, spaces, set_alpha, herd export."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import herd_core
from herd_core.cli import main as herd_main


def test_registered_with_gymnasium():
    import herd_core.env  # noqa: F401 - registers herd/* ids

    env = gym.make("herd/DoorJaco-v0")
    obs, _ = env.reset(seed=1)
    assert obs.shape == (39,) and env.action_space.shape == (28,)
    assert isinstance(env.unwrapped.model, mujoco.MjModel)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert "success" in info and reward in (10.0, -0.1)


@pytest.mark.parametrize(("task", "obs_dim", "act_dim"),
                         [("door", 39, 28), ("hammer", 46, 26), ("relocate", 39, 30)])
def test_spaces_keep_the_adroit_shapes_at_every_alpha(task, obs_dim, act_dim):
    env = herd_core.make_env(task, "sawyer", seed=0)
    for alpha in (0.0, 0.37, 1.0):
        env.set_alpha(alpha)
        obs, _ = env.reset(seed=0)
        assert obs.shape == (obs_dim,) and env.action_space.shape == (act_dim,)
        obs, *_ = env.step(np.zeros(act_dim))
        assert obs.shape == (obs_dim,) and np.isfinite(obs).all()
    assert np.array_equal(env.alpha, np.ones(env.space.dim))


def test_set_alpha_rejects_bad_input_and_keeps_the_robot():
    env = herd_core.make_env("door", "sawyer", alpha=0.5)
    for bad in (np.zeros(41), np.full(40, np.nan), np.full(40, 2.0)):
        with pytest.raises(ValueError, match="alpha"):
            env.set_alpha(bad)
    assert np.array_equal(env.alpha, np.full(40, 0.5))


def test_same_seed_same_episode():
    a, b = herd_core.make_env("relocate", "jaco"), herd_core.make_env("relocate", "jaco")
    rng = np.random.default_rng(3)
    actions = rng.uniform(-1, 1, size=(30, 30))
    oa, _ = a.reset(seed=5)
    ob, _ = b.reset(seed=5)
    for u in actions:
        oa, *_ = a.step(u)
        ob, *_ = b.step(u)
    assert np.array_equal(oa, ob)


def test_herd_export(tmp_path, capsys):
    out = tmp_path / "door_sawyer_0.3.xml"
    assert herd_main(["export", "--task", "door", "--robot", "sawyer", "--alpha", "0.3",
                      "--out", str(out)]) == 0
    model = mujoco.MjModel.from_xml_path(str(out))
    assert model.nu == herd_core.make_env("door", "sawyer").model.nu
    assert herd_main(["export", "--task", "door", "--robot", "ur5", "--alpha", "0",
                      "--out", str(out)]) == 2
    assert "valid robots" in capsys.readouterr().err


def test_arm_tracking_reports_the_arm_command_against_the_wrist():
    env = herd_core.make_env("door", "sawyer", alpha=0.5)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="no action has been applied"):
        env.arm_tracking()
    for _ in range(40):
        obs, *_ = env.step(np.zeros(28))
    held = env.arm_tracking()
    assert held.asked.shape == held.reached.shape == (len(env.task.arm_joints),)
    # the door observation drops ARTz and then holds the wrist's ARRx/y/z: the same numbers
    assert np.array_equal(obs[:3], held.reached[1:])
    # a held command is followed, within a few cm / 0.05 rad, and no entry is at its range's end
    assert np.abs(held.reached - held.asked).max() < 0.05 and not held.at_limit.any()
    for _ in range(5):
        env.step(np.r_[np.ones(4), np.zeros(24)])
    pushed = env.arm_tracking()
    assert pushed.at_limit.all() and np.array_equal(pushed.asked, [0.5, 0.75, 0.75, 2.0])
    env.reset(seed=0)
    with pytest.raises(ValueError, match="no action has been applied"):
        env.arm_tracking()
    hand = herd_core.make_env("door", "adroit")
    hand.step(np.zeros(28))
    with pytest.raises(ValueError, match="ADROIT hand alone"):
        hand.arm_tracking()
