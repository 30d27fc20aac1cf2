"""NPG, its torch policy mirror, and the value baseline on tiny networks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from herd_core.policy import GaussianMLPPolicy
from herd_core.rl.baseline import BaselineConfig, MLPBaseline, baseline_features
from herd_core.rl.npg import (
    NPGConfig,
    conjugate_gradient,
    fisher_vector_product,
    npg_update,
    policy_gradient,
)
from herd_core.rl.torch_policy import TorchGaussianMLP

torch.set_num_threads(1)


def _tiny(seed: int = 1) -> GaussianMLPPolicy:
    p = GaussianMLPPolicy.random(3, 2, (4,), seed=seed)
    # Non-trivial normalisation, so the mirror must apply it exactly like numpy.
    p.in_shift[:] = [0.1, -0.2, 0.3]
    p.in_scale[:] = [2.0, 0.5, 1.0]
    p.out_shift[:] = [0.05, -0.05]
    p.out_scale[:] = [1.5, 0.7]
    p.log_std[:] = [-0.5, 0.2]
    return p


def _batch(p: GaussianMLPPolicy, n: int = 64, seed: int = 0):
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((n, p.obs_dim))
    act = p.act(obs, deterministic=False, rng=rng)
    adv = rng.standard_normal(n)
    return obs, act, adv


def test_policy_load_names_a_broken_file(tmp_path) -> None:
    """A policy file cut short (kept zip magic) or of random bytes is a ValueError naming it,
    not a zipfile traceback."""
    path = tmp_path / "policy.npz"
    _tiny().save(path)
    assert GaussianMLPPolicy.load(path).obs_dim == 3
    whole = path.read_bytes()
    for broken in (whole[:300], whole[:len(whole) // 2], b"\x93NUMPY junk"):
        path.write_bytes(broken)
        with pytest.raises(ValueError, match="not a readable herd policy file"):
            GaussianMLPPolicy.load(path)


# -- torch mirror ----------------------------------------------------------------------------
def test_torch_mirror_matches_numpy_policy() -> None:
    p = _tiny()
    obs, act, _ = _batch(p)
    tp = TorchGaussianMLP.from_policy(p)
    mean = tp(torch.as_tensor(obs)).detach().numpy()
    np.testing.assert_allclose(mean, p.mean(obs), rtol=1e-13, atol=1e-14)
    std = np.exp(p.log_std)
    ref = (-0.5 * (((act - p.mean(obs)) / std) ** 2).sum(1) - p.log_std.sum()
           - np.log(2 * np.pi))  # act_dim = 2: 2 * 0.5 * log(2 pi)
    ll = tp.log_likelihood(torch.as_tensor(obs), torch.as_tensor(act)).detach().numpy()
    np.testing.assert_allclose(ll, ref, rtol=1e-12)
    back = tp.to_policy()
    for a, b in zip(back.weights + back.biases, p.weights + p.biases, strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(back.in_scale, p.in_scale)
    np.testing.assert_array_equal(back.log_std, p.log_std)


def test_flat_params_roundtrip_and_clamp() -> None:
    p = _tiny()
    tp = TorchGaussianMLP.from_policy(p)
    flat = tp.get_flat()
    assert flat.shape == (3 * 4 + 4 + 4 * 2 + 2 + 2,)
    np.testing.assert_array_equal(flat[-2:], p.log_std)
    flat2 = flat.copy()
    flat2[-2:] = [-10.0, 0.3]
    tp.set_flat(flat2)
    np.testing.assert_array_equal(tp.get_flat()[:-2], flat[:-2])
    np.testing.assert_array_equal(tp.get_flat()[-2:], [p.min_log_std, 0.3])
    with pytest.raises(ValueError):
        tp.set_flat(flat[:-1])
    buffers = dict(tp.named_buffers())
    assert set(buffers) == {"in_shift", "in_scale", "out_shift", "out_scale"}
    assert all(not b.requires_grad for b in buffers.values())  # fixed during training


def test_mean_kl_zero_at_old_and_matches_closed_form() -> None:
    p = _tiny()
    obs, _, _ = _batch(p)
    tp = TorchGaussianMLP.from_policy(p)
    o = torch.as_tensor(obs)
    old_mean = tp(o).detach()
    old_log_std = tp.log_std.detach().clone()
    assert float(tp.mean_kl(o, old_mean, old_log_std).detach()) == pytest.approx(0.0, abs=1e-15)
    # Shift only log_std by d: KL = sum_j (exp(-2d) - 1)/2 + d
    d = 0.1
    tp.set_flat(np.concatenate([tp.get_flat()[:-2], p.log_std + d]))
    expected = 2 * ((np.exp(-2 * d) - 1) / 2 + d)
    assert float(tp.mean_kl(o, old_mean, old_log_std).detach()) == pytest.approx(expected, rel=1e-12)


# -- CG and the Fisher-vector product -----------------------------------------------------------
def test_conjugate_gradient_solves_spd_system() -> None:
    rng = np.random.default_rng(0)
    m = rng.standard_normal((8, 8))
    a = m.T @ m + np.eye(8)
    b = rng.standard_normal(8)
    x = conjugate_gradient(lambda v: a @ v, b, iters=30, tol=1e-20)
    np.testing.assert_allclose(x, np.linalg.solve(a, b), rtol=1e-8)
    # A truncated solve still satisfies x^T A x = b^T x (what keeps the NPG step's KL right).
    x3 = conjugate_gradient(lambda v: a @ v, b, iters=3, tol=0.0)
    assert x3 @ a @ x3 == pytest.approx(b @ x3, rel=1e-10)
    np.testing.assert_array_equal(conjugate_gradient(lambda v: a @ v, np.zeros(8)), np.zeros(8))


def _explicit_fisher(tp: TorchGaussianMLP, obs: torch.Tensor) -> np.ndarray:
    """F = mean_i J_i^T diag(1/sigma^2) J_i for the mean parameters, 2 I for log_std."""
    params = tp.trainable()
    mean_params = params[:-1]
    shapes = [q.shape for q in mean_params]
    sizes = [q.numel() for q in mean_params]
    flat0 = torch.cat([q.detach().reshape(-1) for q in mean_params])

    def mean_of(flat: torch.Tensor) -> torch.Tensor:
        chunks = torch.split(flat, sizes)
        ws = [c.reshape(s) for c, s in zip(chunks[0::2], shapes[0::2], strict=True)]
        bs = [c.reshape(s) for c, s in zip(chunks[1::2], shapes[1::2], strict=True)]
        h = (obs - tp.in_shift) / (tp.in_scale + 1e-8)
        for i, (w, b) in enumerate(zip(ws, bs, strict=True)):
            h = h @ w.T + b
            if i < len(ws) - 1:
                h = torch.tanh(h)
        return h * tp.out_scale + tp.out_shift

    jac = torch.autograd.functional.jacobian(mean_of, flat0).numpy()  # (N, act, P)
    inv_var = np.exp(-2 * tp.log_std.detach().numpy())
    f_mean = np.einsum("nap,a,naq->pq", jac, inv_var, jac) / obs.shape[0]
    k = tp.act_dim
    f = np.zeros((f_mean.shape[0] + k, f_mean.shape[0] + k))
    f[:-k, :-k] = f_mean
    f[-k:, -k:] = 2.0 * np.eye(k)
    return f


def test_fvp_matches_explicit_fisher() -> None:
    p = _tiny()
    obs, _, _ = _batch(p, n=16)
    tp = TorchGaussianMLP.from_policy(p)
    o = torch.as_tensor(obs)
    f = _explicit_fisher(tp, o)
    damping = 1e-3
    fvp = fisher_vector_product(tp, o, damping)
    rng = np.random.default_rng(5)
    for _ in range(3):
        v = rng.standard_normal(tp.num_params)
        np.testing.assert_allclose(fvp(v), f @ v + damping * v, rtol=1e-9, atol=1e-12)


# -- the update --------------------------------------------------------------------------------
def test_npg_step_kl_is_half_delta() -> None:
    p = _tiny()
    obs, act, adv = _batch(p)
    for delta in (1e-4, 1e-3):
        new, stats = npg_update(p, obs, act, adv, NPGConfig(step_size=delta))
        assert stats.stepped
        assert stats.kl == pytest.approx(delta / 2, rel=0.05)
        assert stats.surrogate_after > stats.surrogate_before
        assert stats.step_norm > 0 and stats.time_s >= 0
    np.testing.assert_array_equal(p.weights[0], _tiny().weights[0])  # input policy untouched


def test_npg_is_deterministic() -> None:
    p = _tiny()
    obs, act, adv = _batch(p)
    cfg = NPGConfig(hvp_sample_frac=0.5, seed=3)
    a, sa = npg_update(p, obs, act, adv, cfg)
    b, sb = npg_update(p, obs, act, adv, cfg)
    for x, y in zip(a.weights + a.biases + [a.log_std], b.weights + b.biases + [b.log_std],
                    strict=True):
        np.testing.assert_array_equal(x, y)
    assert sa.kl == sb.kl


def test_npg_zero_advantage_is_no_step() -> None:
    p = _tiny()
    obs, act, _ = _batch(p)
    new, stats = npg_update(p, obs, act, np.full(len(obs), 3.0))  # whitened to zeros
    assert not stats.stepped and stats.kl == 0.0
    np.testing.assert_array_equal(new.weights[0], p.weights[0])


def test_npg_extra_grad() -> None:
    p = _tiny()
    obs, act, adv = _batch(p)
    base, _ = npg_update(p, obs, act, adv)
    same, _ = npg_update(p, obs, act, adv, extra_grad=np.zeros(TorchGaussianMLP(p).num_params))
    np.testing.assert_allclose(same.weights[0], base.weights[0], rtol=0, atol=0)
    # A demo-style term: increase the likelihood of demo actions (DAPG's augmentation).
    demo_obs, demo_act, _ = _batch(p, n=16, seed=9)
    extra = policy_gradient(p, demo_obs, demo_act, np.full(16, 5.0), normalizer=len(obs))
    aug, stats = npg_update(p, obs, act, adv, extra_grad=extra)
    assert stats.stepped and not np.allclose(aug.weights[0], base.weights[0])

    def demo_ll(q: GaussianMLPPolicy) -> float:
        t = TorchGaussianMLP.from_policy(q)
        with torch.no_grad():
            ll = t.log_likelihood(torch.as_tensor(demo_obs), torch.as_tensor(demo_act))
        return float(ll.sum())

    assert demo_ll(aug) > demo_ll(base)
    with pytest.raises(ValueError, match="extra_grad"):
        npg_update(p, obs, act, adv, extra_grad=np.zeros(3))


def test_npg_log_std_clamped_and_validation() -> None:
    p = _tiny()
    p.log_std[:] = p.min_log_std + 1e-6
    obs, act, _ = _batch(p)
    # Advantage that rewards actions close to the mean pushes log_std down, into the clamp.
    tp = TorchGaussianMLP.from_policy(p)
    adv = -np.abs(act - p.mean(obs)).sum(1)
    new, _ = npg_update(p, obs, act, adv, NPGConfig(step_size=0.1))
    assert (new.log_std >= p.min_log_std).all()
    assert (new.log_std == p.min_log_std).any()  # the clamp engaged
    assert tp.num_params == TorchGaussianMLP.from_policy(new).num_params
    with pytest.raises(ValueError):
        npg_update(p, obs[:, :2], act, adv)
    with pytest.raises(ValueError):
        npg_update(p, obs, act, adv[:-1])


# -- value baseline ------------------------------------------------------------------------------
def test_baseline_features() -> None:
    f = baseline_features(np.array([[20.0, -3.0], [0.5, -50.0]]), np.array([0, 500]))
    np.testing.assert_allclose(f, [[1.0, -0.3, 0, 0, 0, 0], [0.05, -1.0, 0.5, 0.25, 0.125, 0.0625]])


def test_baseline_fit_reduces_mse_and_is_deterministic() -> None:
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((600, 5))
    t = np.tile(np.arange(200), 3)  # three 200-step paths
    returns = obs @ np.array([1.0, -2.0, 0.5, 0.0, 1.0]) + 3.0 * (1 - t / 200)
    base = MLPBaseline(5, seed=1)
    history = [base.fit(obs, t, returns, seed=k) for k in range(10)]
    assert all(h["mse_after"] < h["mse_before"] for h in history)
    assert history[-1]["mse_after"] < 0.6 * history[0]["mse_before"]
    twins = [MLPBaseline(5, seed=1), MLPBaseline(5, seed=1)]
    fits = [[b.fit(obs, t, returns, seed=k) for k in range(2)] for b in twins]
    assert fits[0] == fits[1] == history[:2]
    np.testing.assert_array_equal(twins[0].predict(obs, t), twins[1].predict(obs, t))


def test_baseline_visits_every_sample() -> None:
    # 65 samples with batch 64: two minibatches per epoch (mjrl's int(N/64) - 1 would run none).
    base = MLPBaseline(2, BaselineConfig(epochs=1), seed=0)
    base.fit(np.zeros((65, 2)), None, np.ones(65), seed=0)
    step = base.state_dict()["adam_step0"]
    assert float(step) == 2.0


def test_baseline_state_dict_roundtrip(tmp_path) -> None:
    rng = np.random.default_rng(1)
    obs = rng.standard_normal((130, 4))
    returns = rng.standard_normal(130)
    base = MLPBaseline(4, seed=2)
    base.fit(obs, None, returns, seed=0)
    path = tmp_path / "baseline.npz"
    np.savez(path, **base.state_dict())
    with np.load(path, allow_pickle=False) as z:
        loaded = MLPBaseline.from_state_dict(dict(z))
    np.testing.assert_array_equal(loaded.predict(obs), base.predict(obs))
    # Adam's moments came along: the next fit continues identically.
    s1 = base.fit(obs, None, returns, seed=1)
    s2 = loaded.fit(obs, None, returns, seed=1)
    assert s1 == s2
    with pytest.raises(ValueError):
        MLPBaseline.from_state_dict({"header": np.zeros(3, dtype=np.uint8)})


def test_the_time_limit_ends_the_task_unless_bootstrapping_is_asked_for() -> None:
    """value_targets with bootstrap_time_limit=False: a path the time limit cut gets the Monte
    Carlo returns of its own rewards, whatever V says at s_T (with the baseline's time
    features V(s, T) is an extrapolation that bootstrapping fed back into the targets)."""
    from types import SimpleNamespace

    from herd_core.rl.gae import discounted_returns
    from herd_core.rl.iteration import value_targets

    class Constant:
        def predict(self, obs, t):
            return np.full(len(obs), -15000.0)

    rewards = np.array([-0.1, -0.1, 10.0, -0.1])
    path = SimpleNamespace(rewards=rewards, length=4, terminated=False,
                           last_obs=np.zeros(3))
    batch = SimpleNamespace(obs=np.zeros((4, 3)), steps=np.arange(4), paths=[path])
    _, cut = value_targets(Constant(), batch, 0.995, 0.97, bootstrap_time_limit=False)
    np.testing.assert_array_equal(cut, discounted_returns(rewards, 0.995))
    _, boot = value_targets(Constant(), batch, 0.995, 0.97, bootstrap_time_limit=True)
    np.testing.assert_allclose(boot, discounted_returns(rewards, 0.995, -15000.0))
    assert boot[-1] < -14000 and cut[-1] == -0.1
    assert NPGConfig().bootstrap_time_limit   # herd's behaviour before, for old runs


def test_runs_from_before_a_setting_keep_their_old_behaviour() -> None:
    from herd_core.transfer import TransferConfig

    new = TransferConfig(expert="x")
    assert not new.bootstrap_time_limit and new.final_confirm_episodes == 96
    old = TransferConfig.from_json({"expert": "x"})                      # a file without them
    assert old.bootstrap_time_limit and old.final_confirm_episodes == 0
    assert TransferConfig.changed_settings({"expert": "x"}, old.to_json(), ()) == []
    assert sorted(TransferConfig.changed_settings({"expert": "x"}, new.to_json(), ())) == \
        ["bootstrap_time_limit", "final_confirm_episodes"]
