"""The batched sampler: same episodes whatever the number of workers, exact accounting,
every episode on its own robot, worker errors surfaced, no processes left behind."""

from __future__ import annotations

import numpy as np
import pytest

from herd_core.env import make_env
from herd_core.policy import GaussianMLPPolicy
from herd_core.sampler import (
    Sampler,
    SamplerError,
    _deal,
    _Request,
)

TASK, ROBOT = "door", "sawyer"
H = 25  # short episodes: the tests are about bookkeeping, not about solving the door


@pytest.fixture(scope="module")
def policy() -> GaussianMLPPolicy:
    env = make_env(TASK, ROBOT)
    p = GaussianMLPPolicy.random(env.observation_space.shape[0], env.action_space.shape[0],
                                 seed=3, init_log_std=-0.5)
    # A last layer of ordinary size, so that actions (and so trajectories) depend on obs.
    p.weights[-1] *= 100.0
    return p


@pytest.fixture(scope="module")
def local() -> Sampler:
    with Sampler(TASK, ROBOT, workers=0, seed=7, envs_per_worker=3) as s:
        yield s


def _alphas(n: int, dim: int) -> np.ndarray:
    return np.random.default_rng(11).uniform(0.0, 1.0, (n, dim))


def _same(a, b) -> bool:
    return all(np.array_equal(getattr(p, f), getattr(q, f))
               for p, q in zip(a.paths, b.paths, strict=True)
               for f in ("obs", "act", "rewards", "sparse_rewards", "dense_rewards", "success",
                         "last_obs", "alpha"))


def test_rowwise_mean_is_batch_invariant(policy):
    obs = np.random.default_rng(0).standard_normal((7, policy.obs_dim))
    full = policy.mean_rowwise(obs)
    for i in range(7):
        assert np.array_equal(policy.mean_rowwise(obs[i:i + 1])[0], full[i])
    assert np.array_equal(policy.mean_rowwise(obs[2:5]), full[2:5])
    np.testing.assert_allclose(full, policy.mean(obs), rtol=0, atol=1e-12)
    # act (evaluation, the explorer's replay) rounds a single observation the same way
    assert np.array_equal(policy.act(obs[3]), full[3])


def test_deal_is_balanced_and_covers_every_episode_once():
    assert [d.tolist() for d in _deal(7, 3)] == [[0, 3, 6], [1, 4], [2, 5]]
    assert [d.tolist() for d in _deal(2, 3)] == [[0], [1], []]


def test_bit_identical_for_any_worker_count(policy, local):
    n = 5
    alphas = _alphas(n, local.alpha_dim)
    seeds = np.array([3, 1, 4, 1, 5])  # a repeated seed on a different robot, on purpose
    ref = local.sample(policy, alphas, seeds, deterministic=False, horizon=H)
    # the env history must not matter either: sampling again in another order of envs
    again = local.sample(policy, alphas, seeds, deterministic=False, horizon=H)
    assert _same(ref, again)
    for workers, per in ((1, 2), (2, 1)):
        with Sampler(TASK, ROBOT, workers=workers, seed=7, envs_per_worker=per) as s:
            got = s.sample(policy, alphas, seeds, deterministic=False, horizon=H)
            procs = list(s._procs)
        assert _same(ref, got), f"workers={workers} differs from the local reference"
        assert all(not p.is_alive() and p.exitcode is not None for p in procs)  # reaped


def test_accounting_and_deterministic_mode(policy, local):
    n = 4
    alphas = _alphas(n, local.alpha_dim)
    before = (local.episodes, local.env_steps)
    b = local.sample(policy, alphas, np.arange(n), deterministic=True, horizon=H)
    assert b.episodes == n == len(b.paths)
    assert b.env_steps == n * H == sum(p.length for p in b.paths)
    assert (local.episodes - before[0], local.env_steps - before[1]) == (n, n * H)
    assert b.obs.shape == (n * H, local.obs_dim) and b.act.shape == (n * H, local.act_dim)
    assert np.array_equal(b.steps[:H], np.arange(H))
    # deterministic: the actions are the policy mean (noise seeds play no part)
    b2 = local.sample(policy, alphas, np.arange(n), deterministic=True, horizon=H,
                      noise_seeds=np.arange(n)[:, None] + 100)
    assert _same(b, b2)
    np.testing.assert_allclose(b.paths[0].act, policy.mean(b.paths[0].obs), atol=1e-12)
    # the requested reward is the one returned; both are recorded
    d = local.sample(policy, alphas[:1], np.arange(1), deterministic=True, reward="dense",
                     horizon=H)
    assert np.array_equal(d.paths[0].rewards, d.paths[0].dense_rewards)
    assert np.array_equal(d.paths[0].sparse_rewards, b.paths[0].sparse_rewards)


def test_each_episode_runs_on_its_own_robot(policy, local):
    """Episode i equals a hand-made rollout on a fresh env switched to alphas[i]."""
    alphas = _alphas(3, local.alpha_dim)
    alphas[1] = 0.0
    seeds = np.array([9, 9, 9])
    b = local.sample(policy, alphas, seeds, deterministic=False, horizon=H)
    for i in range(3):
        env = make_env(TASK, ROBOT)
        env.reset(seed=9)  # the sampler's protocol: scene first, then robot, then episode
        env.set_alpha(alphas[i])
        obs, _ = env.reset(seed=9)
        rng = np.random.default_rng([local.seed, 9])
        for t in range(H):
            assert np.array_equal(obs, b.paths[i].obs[t])
            a = policy.act(obs, deterministic=False, rng=rng)
            assert np.array_equal(a, b.paths[i].act[t])
            obs, *_ = env.step(a)
        assert np.array_equal(obs, b.paths[i].last_obs)
        np.testing.assert_array_equal(b.paths[i].alpha, alphas[i])
    # same scene seed, different robots: different trajectories
    assert not np.array_equal(b.paths[0].obs, b.paths[1].obs)
    # the model really changed: the local env, which ran the episodes one after the other
    # (compiled, whole), holds F(alphas[2]) and not the F(0) of episode 1
    (env,) = local._envs
    np.testing.assert_array_equal(env.alpha, alphas[2])
    ref = make_env(TASK, ROBOT, alpha=alphas[2])
    for field in ("geom_size", "jnt_range"):
        assert np.array_equal(getattr(env.model, field), getattr(ref.model, field))
    assert not np.array_equal(make_env(TASK, ROBOT, alpha=alphas[1]).model.geom_size,
                              ref.model.geom_size)


def test_bad_inputs_rejected_before_simulating(policy, local):
    d = local.alpha_dim
    with pytest.raises(ValueError, match="alphas"):
        local.sample(policy, np.zeros((2, d + 1)), np.arange(2))
    with pytest.raises(ValueError, match="inside"):
        local.sample(policy, np.full((1, d), 1.5), np.arange(1))
    with pytest.raises(ValueError, match="seeds"):
        local.sample(policy, np.zeros((2, d)), np.arange(3))
    with pytest.raises(ValueError, match="reward"):
        local.sample(policy, np.zeros((1, d)), np.arange(1), reward="shaped")
    with pytest.raises(ValueError, match="horizon"):
        local.sample(policy, np.zeros((1, d)), np.arange(1), horizon=201)
    with pytest.raises(ValueError, match="policy maps"):
        local.sample(GaussianMLPPolicy.random(3, 2), np.zeros((1, d)), np.arange(1))


def test_worker_errors_carry_their_traceback(policy):
    with pytest.raises(SamplerError, match=r"(?s)Traceback.*unknown task"):
        Sampler("no-such-task", ROBOT, workers=1)
    with Sampler(TASK, ROBOT, workers=1, envs_per_worker=1) as s:
        bad = _Request(policy=policy, alphas=np.zeros((1, 3)), seeds=np.zeros(1, np.int64),
                       noise_seeds=np.zeros((1, 2), np.int64), deterministic=True,
                       reward="sparse", horizon=2)
        with pytest.raises(SamplerError, match=r"(?s)worker 0 failed.*Traceback.*ValueError"):
            s._run_processes([bad])
        # the worker survives an error inside an episode and serves the next request
        ok = s.sample(policy, np.zeros((1, s.alpha_dim)), np.arange(1), horizon=2)
        assert ok.env_steps == 2
        proc = s._procs[0]
    assert not proc.is_alive()
    with pytest.raises(RuntimeError, match="closed"):
        s.sample(policy, np.zeros((1, 40)), np.arange(1))


def test_ray_backend_gives_the_same_episodes(policy, local):
    pytest.importorskip("ray")
    alphas = _alphas(3, local.alpha_dim)
    seeds = np.array([2, 7, 1])
    ref = local.sample(policy, alphas, seeds, deterministic=False, horizon=H)
    with Sampler(TASK, ROBOT, workers=2, seed=7, envs_per_worker=1, backend="ray") as s:
        got = s.sample(policy, alphas, seeds, deterministic=False, horizon=H)
        bad = _Request(policy=policy, alphas=np.zeros((1, 3)), seeds=np.zeros(1, np.int64),
                       noise_seeds=np.zeros((1, 2), np.int64), deterministic=True,
                       reward="sparse", horizon=2)
        with pytest.raises(SamplerError, match=r"(?s)ray worker failed.*ValueError"):
            s._run_ray([bad])
    assert _same(ref, got)
    assert (got.episodes, got.env_steps) == (3, 3 * H)


def test_the_arm_controllers_step_limit_reaches_every_worker_and_binds_only_once_confinement_opens(
        policy, local):
    """ik_max_step (TransferConfig, the env, the sampler) caps the robot arm's DLS step. At
    α = 0 the confinement holds the robot at home whatever the cap, so the source robot is
    bit for bit the same; past it a wider cap lets the arm move further."""
    dim = local.alpha_dim
    alphas = np.stack([np.zeros(dim), np.full(dim, 0.95)])
    seeds = np.array([4, 5])
    with Sampler(TASK, ROBOT, workers=1, seed=7, envs_per_worker=2, ik_max_step=0.6) as wide:
        assert wide.ik_max_step == 0.6
        fast = wide.sample(policy, alphas, seeds, horizon=H)
    with Sampler(TASK, ROBOT, workers=0, seed=7, envs_per_worker=2, ik_max_step=0.6) as here:
        assert _same(fast, here.sample(policy, alphas, seeds, horizon=H))   # plumbed to workers
    slow = local.sample(policy, alphas, seeds, horizon=H)
    assert local.ik_max_step == 0.25
    assert np.array_equal(fast.paths[0].obs, slow.paths[0].obs)             # α = 0: unchanged
    assert not np.array_equal(fast.paths[1].obs, slow.paths[1].obs)         # evolved: it binds
    env = make_env(TASK, ROBOT, ik_max_step=0.4)
    assert env.ik_max_step == env.controller.max_step == 0.4
    env.ik_max_step = 0.3
    assert env.controller.max_step == 0.3
    for bad in (0.0, -0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match=r"ik_max_step must lie in \(0, 1\]"):
            Sampler(TASK, ROBOT, workers=0, ik_max_step=bad)
        with pytest.raises(ValueError, match=r"ik_max_step must lie in \(0, 1\]"):
            env.ik_max_step = bad
