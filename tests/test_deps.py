"""DEPS math (herd_core.deps) on synthetic rewards: no simulator."""

from __future__ import annotations

import numpy as np
import pytest

from herd_core.deps import (
    beta_schedule,
    confine_step,
    estimate_jacobian,
    expected_jacobian_error,
    next_alpha,
    perturbed_alphas,
    sample_sphere,
    step_direction,
)

D, N, XI = 40, 72, 0.03  # HERD table 5: n = 72 perturbations, xi = 0.03; D ~ 42 in the paper


def _cos(a: np.ndarray, b: np.ndarray) -> float:
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))


def _synthetic_problem(seed: int, noise_rel: float, fit_offset: bool = False) -> float:
    """Cosine between the estimated and the true gradient of a noisy quadratic reward.

    rho(alpha) = g.(alpha - a0) + 1/2 (alpha - a0)^T H (alpha - a0) + noise, |g| = 1, |H|_2 = 1.
    The noise std is ``noise_rel`` times the typical reward change of one perturbation,
    xi |g| / sqrt(D) (~0.0047 here), and hits rho_0 as well as every rho_i.
    """
    rng = np.random.default_rng(seed)
    g = rng.standard_normal(D)
    g /= np.linalg.norm(g)
    m = rng.standard_normal((D, D))
    h = (m + m.T) / 2
    h /= np.linalg.norm(h, 2)
    a0 = rng.uniform(0.2, 0.8, D)
    sigma = noise_rel * XI * np.linalg.norm(g) / np.sqrt(D)

    def rho(x: np.ndarray) -> float:
        dx = x - a0
        return float(g @ dx + 0.5 * dx @ h @ dx + sigma * rng.standard_normal())

    alphas, deltas = perturbed_alphas(a0, sample_sphere(rng, N, D, XI))
    returns = np.array([rho(x) for x in alphas])
    j = estimate_jacobian(deltas, returns, rho(a0), fit_offset=fit_offset)
    return _cos(j, g)


# -- sampling --------------------------------------------------------------------------------
def test_sample_sphere_radius_and_isotropy() -> None:
    x = sample_sphere(np.random.default_rng(0), 20000, 5, 0.03)
    assert x.shape == (20000, 5)
    np.testing.assert_allclose(np.linalg.norm(x, axis=1), 0.03, rtol=1e-12)
    # Uniform on the sphere: E[x x^T] = r^2 / dim * I, mean 0.
    np.testing.assert_allclose(x.T @ x / len(x), 0.03**2 / 5 * np.eye(5), atol=2e-5)
    np.testing.assert_allclose(x.mean(0), 0.0, atol=1e-3)


def test_sample_sphere_is_seeded() -> None:
    a = sample_sphere(np.random.default_rng(3), 4, 3, 1.0)
    b = sample_sphere(np.random.default_rng(3), 4, 3, 1.0)
    np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError):
        sample_sphere(np.random.default_rng(0), 3, 2, 0.0)


# -- Jacobian --------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(5))
def test_jacobian_recovers_gradient(seed: int) -> None:
    # Noise 10% of one perturbation's reward change: an expected return averaged over enough
    # episodes, not a 12-episode success rate (see test_jacobian_degrades_with_noise).
    assert _synthetic_problem(seed, noise_rel=0.1) >= 0.95
    assert _synthetic_problem(seed, noise_rel=0.1, fit_offset=True) >= 0.95


def test_jacobian_noiseless_linear_is_exact() -> None:
    rng = np.random.default_rng(1)
    g = rng.standard_normal(D)
    deltas = sample_sphere(rng, N, D, XI)
    np.testing.assert_allclose(estimate_jacobian(deltas, 2.0 + deltas @ g, 2.0), g, rtol=1e-8)


def test_jacobian_degrades_with_noise() -> None:
    """The estimate's quality follows expected_jacobian_error; at noise equal to the per-step
    reward change it is still positively aligned on average, but no longer a reliable direction."""
    cos = {k: np.mean([_synthetic_problem(s, k) for s in range(20)]) for k in (0.1, 0.5, 1.0)}
    assert cos[0.1] > cos[0.5] > cos[1.0] > 0.3
    assert cos[1.0] < 0.8


def test_expected_jacobian_error_matches_simulation() -> None:
    rng = np.random.default_rng(7)
    sigma = 1e-3
    errs = []
    for _ in range(200):
        deltas = sample_sphere(rng, N, D, XI)
        noise = sigma * rng.standard_normal(N)
        errs.append(np.linalg.norm(estimate_jacobian(deltas, noise, 0.0)))
    predicted = expected_jacobian_error(N, D, XI, sigma)
    assert 0.8 < np.sqrt(np.mean(np.square(errs))) / predicted < 1.25
    assert expected_jacobian_error(D, D, XI, sigma) == float("inf")


def test_jacobian_input_validation() -> None:
    rng = np.random.default_rng(0)
    deltas = sample_sphere(rng, N, D, XI)
    returns = rng.standard_normal(N)
    with pytest.raises(ValueError, match="n >= D"):
        estimate_jacobian(deltas[: D - 1], returns[: D - 1], 0.0)
    bad = returns.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        estimate_jacobian(deltas, bad, 0.0)
    with pytest.raises(ValueError, match="finite"):
        estimate_jacobian(deltas, returns, float("nan"))
    with pytest.raises(ValueError, match="shape"):
        estimate_jacobian(deltas, returns[:-1], 0.0)
    with pytest.raises(ValueError, match="scalar"):
        estimate_jacobian(deltas, returns, np.zeros(2))  # pyright: ignore[reportArgumentType]
    with pytest.raises(ValueError, match="matrix"):
        estimate_jacobian(deltas[0], returns[:1], 0.0)


def test_jacobian_rank_deficient_is_finite() -> None:
    # All perturbations along one axis: lstsq gives the minimum-norm answer instead of inf.
    deltas = np.zeros((5, 3))
    deltas[:, 0] = np.linspace(-0.03, 0.03, 5)
    j = estimate_jacobian(deltas, 2.0 * deltas[:, 0], 0.0)
    np.testing.assert_allclose(j, [2.0, 0.0, 0.0], atol=1e-10)


# -- perturbed robots at the box boundary ------------------------------------------------------
def test_perturbed_alphas_stay_in_box_and_keep_length() -> None:
    rng = np.random.default_rng(0)
    alpha = np.zeros(D)
    alpha[:10] = 1.0
    alpha[10:20] = 0.01
    deltas = sample_sphere(rng, N, D, XI)
    alphas, used = perturbed_alphas(alpha, deltas)
    assert (alphas >= 0).all() and (alphas <= 1).all()
    np.testing.assert_allclose(alphas, alpha + used, atol=1e-15)
    np.testing.assert_allclose(np.abs(used), np.abs(deltas), atol=1e-15)  # flip keeps |delta_i|
    assert (used[:, alpha == 1] <= 0).all() and (used[:, alpha == 0] >= 0).all()
    clipped, used_c = perturbed_alphas(alpha, deltas, mode="clip")
    assert (clipped >= 0).all() and (clipped <= 1).all()
    assert (np.linalg.norm(used_c, axis=1) <= XI + 1e-15).all()


def test_jacobian_at_boundary_uses_effective_deltas() -> None:
    """At alpha = 0 half of every raw perturbation is infeasible; with the realised offsets the
    regression still recovers a linear reward exactly."""
    rng = np.random.default_rng(2)
    g = rng.standard_normal(D)
    alpha = np.zeros(D)
    for mode in ("flip", "clip"):
        alphas, used = perturbed_alphas(alpha, sample_sphere(rng, N, D, XI), mode=mode)
        returns = (alphas - alpha) @ g
        np.testing.assert_allclose(estimate_jacobian(used, returns, 0.0), g, rtol=1e-6)


# -- step direction --------------------------------------------------------------------------
def test_step_direction_norm_and_attraction() -> None:
    rng = np.random.default_rng(0)
    alpha = rng.uniform(0.0, 0.5, D)
    j = rng.standard_normal(D)
    to_target = 1.0 - alpha
    cosines = []
    for lam in (0.0, 0.5, 1.0, 2.0, 10.0, 1e6):
        l = step_direction(j, alpha, lam, XI)  # noqa: E741
        assert np.linalg.norm(l) == pytest.approx(XI, rel=1e-12)
        cosines.append(_cos(l, to_target))
    assert all(b > a for a, b in zip(cosines, cosines[1:], strict=False))
    assert _cos(step_direction(j, alpha, 0.0, XI), j) == pytest.approx(1.0, abs=1e-12)
    straight = to_target / np.linalg.norm(to_target) * XI
    np.testing.assert_allclose(step_direction(j, alpha, 1e6, XI), straight, atol=1e-7)
    np.testing.assert_allclose(step_direction(j, alpha, float("inf"), XI), straight, atol=1e-15)


def test_step_direction_edge_cases() -> None:
    alpha = np.full(4, 0.2)
    attract = np.full(4, 0.5) * XI  # unit (1 - alpha) direction times xi
    np.testing.assert_allclose(step_direction(np.zeros(4), alpha, 1.0, XI), attract)
    # lam = 1 and J exactly opposite: the two unit terms cancel; the attraction wins.
    np.testing.assert_allclose(step_direction(-(1 - alpha), alpha, 1.0, XI), attract)
    # At the target nothing moves, whatever J says.
    np.testing.assert_array_equal(step_direction(np.ones(4), np.ones(4), 1.0, XI), np.zeros(4))
    np.testing.assert_array_equal(step_direction(np.zeros(4), np.ones(4), 1.0, XI), np.zeros(4))
    # Within xi of the target: land on it (or take a normal xi step when snap is off).
    near = np.full(4, 1.0 - 0.004)
    np.testing.assert_allclose(next_alpha(near, step_direction(np.ones(4), near, 1.0, XI)), 1.0)
    assert np.linalg.norm(step_direction(-np.ones(4), near, 1.0, XI, snap=False)) == pytest.approx(XI)
    for lam, xi in ((-1.0, XI), (float("nan"), XI), (1.0, 0.0)):
        with pytest.raises(ValueError):
            step_direction(np.ones(4), alpha, lam, xi)
    with pytest.raises(ValueError, match="NaN"):
        step_direction(np.array([np.nan, 0, 0, 0]), alpha, 1.0, XI)
    with pytest.raises(ValueError, match="\\[0, 1\\]"):
        step_direction(np.ones(4), np.full(4, 1.5), 1.0, XI)


def _adversarial_j(alpha: np.ndarray, lam: float, side: np.ndarray) -> np.ndarray:
    """The J that slows progress most for a given lam: at angle arccos(-1/lam) from the target."""
    t = (1.0 - alpha) / np.linalg.norm(1.0 - alpha)
    p = side - (side @ t) * t
    p /= np.linalg.norm(p)
    c = -1.0 / lam
    return c * t + np.sqrt(1.0 - c * c) * p


@pytest.mark.parametrize("lam", [1.5, 2.0])
def test_evolution_reaches_target_against_adversarial_jacobian(lam: float) -> None:
    """With lam > 1 each step makes >= xi sqrt(1 - 1/lam^2) progress, whatever J does.

    (For lam = 1.5 this is within the looser |1-alpha_0| / (xi (lam - 1)); for lam >= 2 that
    simpler bound is too optimistic, the worst-angle J needs the sqrt form.)"""
    side = np.random.default_rng(0).standard_normal(D)
    alpha = np.zeros(D)
    bound = np.linalg.norm(1.0 - alpha) / (XI * np.sqrt(1.0 - 1.0 / lam**2))
    for kind in ("away", "worst"):
        alpha = np.zeros(D)
        steps = 0
        while not np.array_equal(alpha, np.ones(D)) and steps < 10 * bound:
            j = -(1.0 - alpha) if kind == "away" else _adversarial_j(alpha, lam, side)
            alpha = next_alpha(alpha, step_direction(j, alpha, lam, XI))
            steps += 1
        assert np.array_equal(alpha, np.ones(D)), kind
        assert steps <= np.ceil(bound) + 3, (kind, steps, bound)
        if lam == 1.5:
            assert steps <= np.sqrt(D) / (XI * (lam - 1.0)) + 3


def test_confine_step_keeps_length_inside_box() -> None:
    rng = np.random.default_rng(4)
    alpha = np.zeros(D)
    l = step_direction(rng.standard_normal(D), alpha, 1.0, XI)  # noqa: E741
    assert (alpha + l < 0).any()  # the raw step leaves the box at alpha = 0
    s = confine_step(alpha, l)
    assert (alpha + s >= 0).all() and (alpha + s <= 1).all()
    assert np.linalg.norm(s) == pytest.approx(XI, rel=1e-9)
    assert _cos(s, l) > 0
    # Near the target the box cannot hold a full step: the clipped step comes back.
    near = np.full(3, 0.999)
    np.testing.assert_allclose(near + confine_step(near, np.full(3, 0.03)), 1.0)


def test_next_alpha_clips() -> None:
    np.testing.assert_array_equal(next_alpha(np.array([0.0, 0.99, 0.5]),
                                             np.array([-0.02, 0.02, 0.01])), [0.0, 1.0, 0.51])


def test_beta_schedule_window_shrinks() -> None:
    rng = np.random.default_rng(0)
    b0 = beta_schedule(rng, 0, 0.995, size=5000)
    assert b0.min() >= 0.0 and b0.max() <= 1.0 and b0.min() < 0.01  # e = 0: whole segment
    b = beta_schedule(rng, 200, 0.995, size=5000)
    low = 1.0 - 0.995**200
    assert b.min() >= low and b.max() <= 1.0
    assert isinstance(beta_schedule(rng, 3, 0.995), float)
    with pytest.raises(ValueError):
        beta_schedule(rng, 1, 1.0)
    with pytest.raises(ValueError):
        beta_schedule(rng, -1, 0.5)


def test_thresholds_are_compared_at_three_decimals():
    from herd_core.transfer import reaches

    assert reaches(16 / 24, 0.667)          # the paper's q is 2/3
    assert not reaches(15 / 24, 0.667)
    assert not reaches(19 / 24, 0.8) and reaches(20 / 25, 0.8)
