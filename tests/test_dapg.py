"""Behaviour cloning and the DAPG gradient (herd_core.dapg) on real demos and tiny hand cases."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from herd_core.dapg import (
    BCConfig,
    DAPGWeights,
    action_mse,
    bc_initial_policy,
    behaviour_clone,
    dapg_update,
    demo_arrays,
    demo_gradient,
    demo_transformations,
    whiten,
)
from herd_core.demos.glove import load_glove_demos
from herd_core.policy import GaussianMLPPolicy
from herd_core.rl.npg import NPGConfig, npg_update, policy_gradient

torch.set_num_threads(1)


def _door_demos(shared_data: Path):
    path = shared_data / "hand_dapg" / "dapg" / "demonstrations" / "door-v0_demos.pickle"
    return load_glove_demos(path, obs_dim=39, act_dim=28)


# -- behaviour cloning ------------------------------------------------------------------------------
def test_bc_on_real_demos_reduces_mse_and_beats_random(shared_data: Path) -> None:
    demos = _door_demos(shared_data)
    train_obs, train_act = demo_arrays(demos[:20])
    test_obs, test_act = demo_arrays(demos[20:])       # 5 held-out demonstrations
    cfg = BCConfig(epochs=2)
    res = behaviour_clone(train_obs, train_act, cfg, seed=0)
    assert res.updates == 2 * math.ceil(train_obs.shape[0] / 32)
    # the loss falls epoch by epoch, far below the untrained start
    assert res.epoch_mse[0] < res.mse_before and res.epoch_mse[1] < res.epoch_mse[0]
    assert res.mse_after < 0.3 * res.mse_before
    assert res.mse_after == pytest.approx(action_mse(res.policy, train_obs, train_act))
    # ... and generalises: on unseen demonstrations it beats a random policy (with or without
    # DAPG's normalisation) by a wide margin
    held_out = action_mse(res.policy, test_obs, test_act)
    random_plain = action_mse(GaussianMLPPolicy.random(39, 28, seed=1), test_obs, test_act)
    random_norm = action_mse(bc_initial_policy(train_obs, train_act, cfg, seed=1),
                             test_obs, test_act)
    assert held_out < 0.5 * random_norm and held_out < 0.5 * random_plain
    # deterministic given the seed (checked on a slice: the same code path, less time)
    small = BCConfig(epochs=1)
    one, two = (behaviour_clone(train_obs[:500], train_act[:500], small, seed=3)
                for _ in range(2))
    for a, b in zip(one.policy.weights, two.policy.weights, strict=True):
        np.testing.assert_array_equal(a, b)


def test_bc_uses_dapgs_normalisation() -> None:
    rng = np.random.default_rng(0)
    obs = rng.normal(3.0, 2.0, (200, 4))
    obs[:, 2] = 5.0                                   # a constant dimension
    act = rng.normal(-0.5, 0.3, (200, 2))
    p = bc_initial_policy(obs, act, BCConfig(hidden_sizes=(8,)), seed=0)
    np.testing.assert_allclose(p.in_shift, obs.mean(0))
    np.testing.assert_allclose(p.in_scale[[0, 1, 3]], obs.std(0)[[0, 1, 3]])
    assert p.in_scale[2] == 1.0                       # not 0: no 1e8 gain in rollouts
    np.testing.assert_allclose(p.out_shift, act.mean(0))
    np.testing.assert_allclose(p.out_scale, act.std(0))
    np.testing.assert_allclose(p.log_std, np.log(act.std(0) + 1e-12))   # set_variance_with_data
    assert demo_transformations(obs, act)[1][2] == 1.0
    trained = behaviour_clone(obs, act, BCConfig(epochs=1, hidden_sizes=(8,)), seed=0).policy
    np.testing.assert_array_equal(trained.log_std, p.log_std)   # the MSE leaves log_std alone
    np.testing.assert_array_equal(trained.in_scale, p.in_scale)


@pytest.mark.parametrize("changes, match", [
    (dict(epochs=-1), "epochs"), (dict(batch_size=0), "batch_size"), (dict(lr=0.0), "lr"),
    (dict(hidden_sizes=(0,)), "hidden_sizes")])
def test_bc_config_validation(changes, match) -> None:
    with pytest.raises(ValueError, match=match):
        BCConfig(**changes)


# -- the DAPG gradient -------------------------------------------------------------------------------
def _linear_policy(w: float, b: float, log_std: float) -> GaussianMLPPolicy:
    """mean = w·s + b (one layer, identity normalisation), std = exp(log_std)."""
    return GaussianMLPPolicy(weights=[np.array([[w]])], biases=[np.array([b])],
                             log_std=np.array([log_std]), in_shift=np.zeros(1),
                             in_scale=np.ones(1) - 1e-8,   # (s - 0) / (scale + 1e-8) = s
                             out_shift=np.zeros(1), out_scale=np.ones(1))


def _hand_grad_log_pi(w: float, b: float, log_std: float, s: float, a: float) -> np.ndarray:
    """∇_(w, b, log σ) log N(a; w s + b, σ²), by hand."""
    sigma2 = math.exp(2 * log_std)
    r = a - (w * s + b)
    return np.array([r * s / sigma2, r / sigma2, r * r / sigma2 - 1.0])


def test_dapg_gradient_is_npg_gradient_plus_weighted_demo_gradient() -> None:
    w, b, ls = 0.5, -0.2, math.log(0.8)
    pol = _linear_policy(w, b, ls)
    obs = np.array([[1.0], [-2.0], [0.5]])
    act = np.array([[0.3], [-1.0], [0.9]])
    adv = np.array([1.0, -0.5, 2.0])
    demo_obs = np.array([[0.2], [1.5]])
    demo_act = np.array([[0.0], [1.0]])
    n = len(obs)
    # whitened advantages and the paper's weight w_k = λ₀ λ₁^k max Â, k = 3
    a_hat = (adv - adv.mean()) / (adv.std() + 1e-6)
    np.testing.assert_allclose(whiten(adv), a_hat)
    weights = DAPGWeights(lam0=0.1, lam1=0.95)
    wk = weights.weight(3, a_hat)
    assert wk == pytest.approx(0.1 * 0.95 ** 3 * a_hat.max())
    # by hand: g_RL = 1/N Σ Â ∇log π, g_demo = 1/N Σ_demos w_k ∇log π
    g_rl = sum(ai * _hand_grad_log_pi(w, b, ls, s[0], a[0])
               for ai, s, a in zip(a_hat, obs, act, strict=True)) / n
    g_demo = sum(wk * _hand_grad_log_pi(w, b, ls, s[0], a[0])
                 for s, a in zip(demo_obs, demo_act, strict=True)) / n
    np.testing.assert_allclose(policy_gradient(pol, obs, act, a_hat), g_rl, rtol=1e-12)
    np.testing.assert_allclose(demo_gradient(pol, demo_obs, demo_act, wk, n), g_demo, rtol=1e-12)
    # the DAPG step is the NPG step taken on g_RL + g_demo
    cfg = NPGConfig(step_size=0.01)
    new, stats, info = dapg_update(pol, obs, act, adv, demo_obs, demo_act, 3, weights, cfg)
    ref, _ = npg_update(pol, obs, act, adv, cfg, extra_grad=g_demo)
    assert info.demo_weight == pytest.approx(wk)
    assert stats.grad_norm == pytest.approx(float(np.linalg.norm(g_rl + g_demo)), rel=1e-12)
    assert info.rl_grad_norm == pytest.approx(float(np.linalg.norm(g_rl)), rel=1e-12)
    np.testing.assert_allclose(new.weights[0], ref.weights[0], rtol=1e-12)
    np.testing.assert_allclose(new.biases[0], ref.biases[0], rtol=1e-12)
    np.testing.assert_allclose(new.log_std, ref.log_std, rtol=1e-12)
    # the step moves along F⁻¹(g_RL + g_demo): it raises the likelihood of the demo pairs more
    # than the plain NPG step does
    plain, _ = npg_update(pol, obs, act, adv, cfg)

    def demo_ll(p):
        mu = p.mean(demo_obs)
        return float((-0.5 * ((demo_act - mu) / np.exp(p.log_std)) ** 2 - p.log_std).sum())

    assert demo_ll(new) > demo_ll(plain)


def test_zero_demo_weight_is_plain_npg() -> None:
    rng = np.random.default_rng(0)
    pol = GaussianMLPPolicy.random(3, 2, (4,), seed=2)
    obs = rng.standard_normal((40, 3))
    act = pol.act(obs, deterministic=False, rng=rng)
    adv = rng.standard_normal(40)
    demo_obs, demo_act = rng.standard_normal((10, 3)), rng.standard_normal((10, 2))
    cfg = NPGConfig(step_size=0.01)
    plain, _ = npg_update(pol, obs, act, adv, cfg)
    for weights, k in ((DAPGWeights(lam0=0.0), 0), (DAPGWeights(lam1=0.0), 2)):   # 0.95^.. → 0
        new, _, info = dapg_update(pol, obs, act, adv, demo_obs, demo_act, k, weights, cfg)
        assert info.demo_weight == 0.0 and info.demo_grad_norm == 0.0
        for a, b in zip(new.weights + new.biases + [new.log_std],
                        plain.weights + plain.biases + [plain.log_std], strict=True):
            np.testing.assert_array_equal(a, b)


def test_demo_weight_schedule() -> None:
    a_hat = np.array([-1.0, 0.5, 2.5])
    paper = DAPGWeights()
    assert (paper.lam0, paper.lam1, paper.scale) == (0.1, 0.95, "max_advantage")
    assert [paper.weight(k, a_hat) for k in (0, 1, 10)] == pytest.approx(
        [0.25, 0.25 * 0.95, 0.25 * 0.95 ** 10])
    assert DAPGWeights(lam0=0.01, scale="unit").weight(2, a_hat) == pytest.approx(0.01 * 0.95 ** 2)
    assert paper.weight(0, np.zeros(3)) == 0.0         # all-equal advantages: no demo term
    for bad, match in ((dict(lam0=-1.0), "lam0"), (dict(lam1=1.5), "lam1"),
                       (dict(scale="max"), "scale")):
        with pytest.raises(ValueError, match=match):
            DAPGWeights(**bad)
    with pytest.raises(ValueError, match="iteration"):
        paper.weight(-1, a_hat)
