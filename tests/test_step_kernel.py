"""The compiled env step (herd_core.step_kernel) against gymnasium-robotics, and its two ways
of running an episode (step by step, whole) against each other."""

from __future__ import annotations

import numpy as np
import pytest

import herd_core
from herd_core.assets import shared_data_dir
from herd_core.env import make_env
from herd_core.policy import GaussianMLPPolicy

_GYM = {"door": "AdroitHandDoor-v1", "hammer": "AdroitHandHammer-v1",
        "relocate": "AdroitHandRelocate-v1"}


@pytest.mark.parametrize("task", herd_core.TASKS)
def test_compiled_observation_and_rewards_match_gymnasium_robotics(task):
    """On the ADROIT hand alone (gym's own scene) every step's observation, success and dense
    reward are gym's, for actions that move every joint."""
    import gymnasium as gym
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    ours = make_env(task, "adroit", reward="dense")
    theirs = gym.make(_GYM[task], reward_type="dense").unwrapped
    a, _ = ours.reset(seed=4)
    b, _ = theirs.reset(seed=4)
    rng = np.random.default_rng(0)
    for t in range(30):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9, err_msg=f"step {t}")
        u = rng.uniform(-1.2, 1.2, size=ours.action_space.shape)   # some clipped
        a, r_ours, _, _, info = ours.step(u)
        b, r_theirs, _, _, info_theirs = theirs.step(u)
        assert info["success"] == info_theirs["success"]
        assert r_ours == pytest.approx(r_theirs, abs=1e-9), t


@pytest.mark.parametrize(("task", "robot", "a"), [
    ("door", "sawyer", 0.6), ("door", "jaco", 0.3), ("door", "adroit", None),
    ("hammer", "sawyer", 0.4), ("hammer", "jaco", 0.8), ("relocate", "sawyer", 0.2),
    ("relocate", "jaco", 1.0)])
def test_a_whole_episode_is_the_step_by_step_episode_bit_for_bit(task, robot, a):
    env = make_env(task, robot)
    if a is not None:
        env.set_alpha(np.full(env.space.dim, a))
    policy = GaussianMLPPolicy.random(env.task.obs_dim, env.task.act_dim, seed=3,
                                      init_log_std=-0.5)
    steps = 40
    env.reset(seed=11)
    whole = env.rollout(policy, np.random.default_rng(5).standard_normal((steps, env.task.act_dim)),
                        steps)
    obs, _ = env.reset(seed=11)
    rng = np.random.default_rng(5)
    for t in range(steps):
        assert np.array_equal(obs, whole["obs"][t]), t
        act = policy.act(obs, deterministic=False, rng=rng)
        assert np.array_equal(act, whole["act"][t]), t
        obs, _, _, _, info = env.step(act)
        assert info["success"] == whole["success"][t]
        assert info["dense_reward"] == whole["dense"][t]
    assert np.array_equal(obs, whole["last_obs"])


def test_rollout_stops_at_the_horizon_and_refuses_bad_noise():
    env = make_env("door", "sawyer")
    policy = GaussianMLPPolicy.random(39, 28, seed=0)
    env.reset(seed=0)
    assert env.rollout(policy, None, 150)["obs"].shape == (150, 39)
    # 50 steps are left of the 200-step episode
    assert env.rollout(policy, None, 150)["act"].shape == (50, 28)
    assert env.rollout(policy, None, 10)["obs"].shape == (0, 39)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="noise must be"):
        env.rollout(policy, np.zeros((5, 28)), 10)
    with pytest.raises(ValueError, match="noise must be"):
        env.rollout(policy, np.zeros((10, 27)), 10)


@pytest.mark.skipif(shared_data_dir() is None,
                    reason="the YCB meshes are third-party reference data (../shared/data or HERD_DATA_DIR)")
def test_a_python_task_has_no_whole_episode():
    env = make_env("ycb:006_mustard_bottle", "sawyer")
    with pytest.raises(ValueError, match="no compiled episode"):
        env.rollout(GaussianMLPPolicy.random(39, 30, seed=0), None, 5)


@pytest.mark.parametrize("deterministic", [True, False])
def test_evaluate_runs_episodes_whole_with_the_step_by_step_results(deterministic):
    from herd_core.evaluation import evaluate, run_episode

    policy = GaussianMLPPolicy.random(39, 28, seed=2, init_log_std=-1.0)
    alpha = np.full(herd_core.evolution_space("sawyer").dim, 0.3)
    result = evaluate(policy, "door", "sawyer", alpha, episodes=3, seed=8,
                      deterministic=deterministic)
    env = make_env("door", "sawyer", alpha=alpha)
    for i in range(3):
        rng = None if deterministic else np.random.default_rng([8, i])
        hits, ret = run_episode(env, policy, 8 + i, deterministic=deterministic, rng=rng)
        assert (hits, ret) == (result.success_steps[i], result.returns[i])


def test_every_module_with_compiled_functions_keys_the_compile_cache():
    """herd_core.compiled drops the whole cache when one of these sources changes (numba alone
    would keep a caller's inlined copy of a changed callee)."""
    from pathlib import Path

    from herd_core.compiled import COMPILED_SOURCES

    root = Path(herd_core.__file__).parent
    found = {str(p.relative_to(root)) for p in root.rglob("*.py")
             if "@compiled" in p.read_text() or "ExternalFunction(" in p.read_text()}
    assert found | {"compiled.py"} == set(COMPILED_SOURCES)


def test_a_non_finite_action_is_refused_before_it_reaches_the_simulation():
    env = make_env("door", "sawyer")
    env.reset(seed=0)
    qpos = env.data.qpos.copy()
    for bad in (np.nan, np.inf):
        u = np.zeros(28)
        u[5] = bad
        with pytest.raises(ValueError, match="entry 5"):
            env.step(u)
    assert np.array_equal(env.data.qpos, qpos)
