"""Differentiable Evolution Path Search (DEPS, HERD Algorithm 1): the math, as pure numpy.

One DEPS round at evolution parameter ``alpha`` in [0, 1]^D:

1. ``deltas = sample_sphere(rng, n, D, xi)``; ``alphas, deltas = perturbed_alphas(alpha, deltas)``
2. the caller rolls the policy out on ``F(alpha)`` (rho_0) and on every ``F(alphas[i])`` (rho_i)
3. ``J = estimate_jacobian(deltas, rho, rho_0)``                         (eq. 4/5)
4. ``l = step_direction(J, alpha, lam, xi)``                             (eq. 6, Algorithm 1 l.9-10)
5. train on ``F(alpha + beta * l)`` with ``beta = beta_schedule(rng, e, lambda1)`` for e = 0..N_e
   (``confine_step`` optionally keeps alpha + l inside the box; the paper does not)
6. ``alpha = next_alpha(alpha, l)``

Nothing here runs a simulator, so every piece is testable on synthetic rewards.

How noisy can rho be?  With the deltas uniform on S^{D-1}(r), the least-squares error is about
``noise_std * D / (r * sqrt(n - D - 1))`` (see :func:`expected_jacobian_error`): at n = 72,
D = 40, r = xi = 0.03 that is ~240x the per-robot reward noise.  Measured on a synthetic
quadratic reward, with noise std = k * (the typical reward change of one perturbation,
``r * |J| / sqrt(D)``), the cosine to the true gradient averages 0.99 / 0.94 / 0.58 for
k = 0.1 / 0.25 / 1; a reliable >= 0.95 needs k <= ~0.1.  A 12-episode success rate is far
noisier than that, so callers should average several episodes per robot, sample the deltas
on a larger radius than xi (nothing here ties the two), use ``fit_offset=True``, or rely on
the attraction term (lambda >= 1).
"""

from __future__ import annotations

from typing import Literal, overload

import numpy as np

# Below this an l2 norm counts as zero; far under any meaningful xi (the paper uses 0.03).
_TINY = 1e-12


def _as_vector(x: np.ndarray, name: str, size: int | None = None) -> np.ndarray:
    v = np.asarray(x, dtype=np.float64)
    if v.ndim != 1:
        raise ValueError(f"{name} must be a vector, got shape {v.shape}")
    if size is not None and v.shape[0] != size:
        raise ValueError(f"{name} has {v.shape[0]} entries, expected {size}")
    if not np.isfinite(v).all():
        raise ValueError(f"{name} contains NaN or inf")
    return v


def _as_alpha(alpha: np.ndarray) -> np.ndarray:
    a = _as_vector(alpha, "alpha")
    if a.size == 0:
        raise ValueError("alpha must have at least one entry")
    if (a < 0).any() or (a > 1).any():
        raise ValueError("alpha must lie in [0, 1]^D")
    return a


def sample_sphere(rng: np.random.Generator, n: int, dim: int, radius: float) -> np.ndarray:
    """``n`` points uniform on the sphere S^{dim-1}(radius), shaped (n, dim).

    Normalised Gaussians are exactly uniform on the sphere (rotation invariance).
    """
    if n < 0 or dim < 1:
        raise ValueError(f"need n >= 0 and dim >= 1, got n={n}, dim={dim}")
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be a positive number, got {radius}")
    x = rng.standard_normal((n, dim))
    norms = np.linalg.norm(x, axis=1)
    # A zero Gaussian draw has probability 0; redraw rather than divide by zero.
    while (bad := norms < _TINY).any():
        x[bad] = rng.standard_normal((int(bad.sum()), dim))
        norms = np.linalg.norm(x, axis=1)
    return x * (radius / norms)[:, None]


def perturbed_alphas(alpha: np.ndarray, deltas: np.ndarray,
                     mode: Literal["flip", "clip"] = "flip") -> tuple[np.ndarray, np.ndarray]:
    """The perturbed robots ``alpha + delta`` kept inside [0, 1]^D, and the deltas they realise.

    Returns ``(alphas, deltas_used)`` with ``alphas = alpha + deltas_used`` in [0, 1]^D.  Pass
    ``deltas_used`` (not the sampled deltas) to :func:`estimate_jacobian`: the rewards are measured
    on the robots actually built, so the regression must use their offsets or it is biased.

    ``mode="flip"`` (default): a coordinate that would leave the box is mirrored through alpha
    (delta_i -> -delta_i).  The perturbation keeps its length exactly (|delta_i| <= xi < 1/2
    guarantees the mirrored coordinate is inside), so each design column keeps its full variance
    and the sample stays on S^{D-1}(xi); at a bound the column becomes one-sided, which estimates
    the derivative from inside the box, the only side a (clipped) step can move to.
    ``mode="clip"``: clip into the box; offending offsets shrink to zero, which halves the
    information about a coordinate sitting on a bound.  Flip falls back to clip where mirroring
    is also outside (only possible for perturbations longer than 1/2).
    """
    a = _as_alpha(alpha)
    d = np.asarray(deltas, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] != a.shape[0]:
        raise ValueError(f"deltas must be (n, {a.shape[0]}), got shape {d.shape}")
    if not np.isfinite(d).all():
        raise ValueError("deltas contain NaN or inf")
    if mode not in ("flip", "clip"):
        raise ValueError(f"mode must be 'flip' or 'clip', got {mode!r}")
    x = a + d
    if mode == "flip":
        outside = (x < 0) | (x > 1)
        x = np.where(outside, a - d, x)
    x = np.clip(x, 0.0, 1.0)
    return x, x - a


def estimate_jacobian(deltas: np.ndarray, returns: np.ndarray, return0: float, *,
                      fit_offset: bool = False) -> np.ndarray:
    """Least-squares Jacobian of the expected reward w.r.t. alpha (eq. 4/5).

    Solves ``min_J |deltas @ J - (returns - return0)|^2``, i.e. J = (Δ^T Δ)^-1 Δ^T (ρ - ρ0·1),
    with ``np.linalg.lstsq`` so that a rank-deficient Δ gives the minimum-norm solution instead
    of blowing up.

    ``fit_offset=True`` (not in the paper) treats rho_0 as one more noisy sample at delta = 0 and
    fits an intercept too: rho_i = c + J·delta_i.  Eq. 4 puts all of rho_0's noise into every
    residual, which biases J along Δ^T 1; the intercept absorbs it (and the mean curvature term
    xi^2 tr(H) / 2D) at the cost of one degree of freedom (needs n + 1 >= D + 1).
    """
    d = np.asarray(deltas, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"deltas must be a (n, D) matrix, got shape {d.shape}")
    n, dim = d.shape
    r = np.asarray(returns, dtype=np.float64)
    if r.shape != (n,):
        raise ValueError(f"returns must have shape ({n},) to match deltas {d.shape}, got {r.shape}")
    r0 = np.asarray(return0, dtype=np.float64)
    if r0.shape != ():
        raise ValueError(f"return0 must be a scalar, got shape {r0.shape}")
    if n < dim:
        raise ValueError(f"need at least as many perturbations as dimensions (n >= D) for a "
                         f"determined least-squares Jacobian, got n={n} < D={dim}")
    if not (np.isfinite(d).all() and np.isfinite(r).all() and np.isfinite(r0)):
        raise ValueError("deltas, returns and return0 must be finite (no NaN or inf)")
    if fit_offset:
        design = np.vstack([np.hstack([d, np.ones((n, 1))]), np.append(np.zeros(dim), 1.0)])
        target = np.append(r, r0)
        sol = np.linalg.lstsq(design, target, rcond=None)[0]
        return sol[:dim]
    return np.linalg.lstsq(d, r - r0, rcond=None)[0]


def expected_jacobian_error(n: int, dim: int, radius: float, noise_std: float) -> float:
    """Typical l2 error of :func:`estimate_jacobian` for i.i.d. reward noise, deltas on S(radius).

    Cov(J_hat) = s^2 (Δ^T Δ)^-1 with E[(Δ^T Δ)^-1] ~ D / (r^2 (n - D - 1)) * I (inverse Wishart),
    so |J_hat - J| ~ s * D / (r * sqrt(n - D - 1)).  Ignores rho_0's noise and curvature; use it to
    choose n, the radius, or how many episodes to average per perturbed robot.
    """
    if n <= dim + 1:
        return float("inf")
    return float(noise_std * dim / (radius * np.sqrt(n - dim - 1)))


def step_direction(J: np.ndarray, alpha: np.ndarray, lam: float, xi: float, *,
                   snap: bool = True) -> np.ndarray:
    """The evolution step l of eq. 6: J/|J| + lam (1-alpha)/|1-alpha|, rescaled to length xi.

    Edge cases, chosen so that the loop "while alpha != 1" always makes progress:

    * ``alpha == 1`` (already the target): returns zeros.  There is nowhere left to go; a step
      along J would only move away from the target and be undone by the attraction later.
    * ``J == 0`` (flat reward, or every perturbation scored the same): the reward term has no
      direction, so l is the pure attraction (1-alpha)/|1-alpha| * xi.
    * ``J/|J| + lam (1-alpha)/|1-alpha| == 0`` (lam == 1 and J exactly opposite): undefined
      direction; the attraction term wins, as for J == 0.
    * ``lam == inf``: the straight line to the target (REvolveR-style evolution).
    * ``snap=True`` and ``|1-alpha| <= xi``: returns ``1 - alpha``, the step that lands on the
      target (length <= xi; :func:`next_alpha` makes the landing exact).  Without it the target
      is only reached once a step overshoots every remaining coordinate and is clipped, which
      may take a few extra steps when J pulls sideways.

    With lam > 1 every step has a component of at least xi * sqrt(1 - 1/lam^2) towards the target
    (worst case over the angle of J), so the target is reached after at most about
    |1-alpha_0| / (xi sqrt(1 - 1/lam^2)) steps whatever J does.  With lam <= 1 a J pointing away
    can stall the evolution.
    """
    a = _as_alpha(alpha)
    j = _as_vector(J, "J", a.shape[0])
    if not (lam >= 0):  # also rejects NaN
        raise ValueError(f"lam must be >= 0, got {lam}")
    if not (np.isfinite(xi) and xi > 0):
        raise ValueError(f"xi must be a positive number, got {xi}")
    to_target = 1.0 - a
    dist = float(np.linalg.norm(to_target))
    if dist < _TINY:
        return np.zeros_like(a)
    if snap and dist <= xi:
        return to_target
    attract = to_target / dist
    j_norm = float(np.linalg.norm(j))
    if np.isinf(lam) or j_norm < _TINY:
        return attract * xi
    direction = j / j_norm + lam * attract
    l_norm = float(np.linalg.norm(direction))
    if l_norm < _TINY:
        return attract * xi
    return direction * (xi / l_norm)


def confine_step(alpha: np.ndarray, l: np.ndarray,  # noqa: E741 (the paper's name)
                 max_iter: int = 100) -> np.ndarray:
    """A step of the same length as ``l`` whose endpoint stays inside [0, 1]^D, if one exists.

    Not in the paper, which trains on alpha + beta*l (possibly outside the box, i.e. extrapolated
    robots) and only clips alpha afterwards.  This drops the components that push against a bound
    and spreads the lost length over the free coordinates (projection onto the box, renormalise,
    repeat), the way the prior code's forward step was confined.  Where the free coordinates
    cannot absorb the full length (near the target) the clipped step is returned.
    """
    a = _as_alpha(alpha)
    step = _as_vector(l, "l", a.shape[0])
    length = float(np.linalg.norm(step))
    if length < _TINY:
        return np.zeros_like(a)
    s = step
    for _ in range(max_iter):
        clipped = np.clip(a + s, 0.0, 1.0) - a
        norm = float(np.linalg.norm(clipped))
        if norm < _TINY:
            return clipped
        if np.allclose(clipped, s, rtol=0.0, atol=1e-15):
            return clipped
        rescaled = clipped * (length / norm)
        if np.allclose(rescaled, clipped, rtol=0.0, atol=1e-15):
            return clipped
        s = rescaled
    return np.clip(a + s, 0.0, 1.0) - a


def next_alpha(alpha: np.ndarray, l: np.ndarray) -> np.ndarray:  # noqa: E741 (paper)
    """Algorithm 1 line 15: alpha <- min(max(alpha + l, 0), 1).

    Coordinates within 1e-12 of a bound are set onto it, so that the snapping step ``1 - alpha``
    of :func:`step_direction` ends exactly on the target (``alpha + (1 - alpha)`` can round to
    1 - 1 ulp) and the caller's ``while alpha != 1`` loop terminates.
    """
    a = _as_alpha(alpha)
    step = _as_vector(l, "l", a.shape[0])
    out = np.clip(a + step, 0.0, 1.0)
    out[out > 1.0 - _TINY] = 1.0
    out[out < _TINY] = 0.0
    return out


@overload
def beta_schedule(rng: np.random.Generator, e: int, lambda1: float,
                  size: None = None) -> float: ...


@overload
def beta_schedule(rng: np.random.Generator, e: int, lambda1: float,
                  size: int | tuple[int, ...]) -> np.ndarray: ...


def beta_schedule(rng: np.random.Generator, e: int, lambda1: float,
                  size: int | tuple[int, ...] | None = None) -> float | np.ndarray:
    """beta ~ U(1 - lambda1^e, 1) (Algorithm 1 line 12): training robots alpha + beta*l.

    At e = 0 the robots spread over the whole segment [alpha, alpha + l]; the window shrinks
    towards the next robot geometrically as training goes on.  A float when ``size`` is None.
    """
    if not (0.0 < lambda1 < 1.0):
        raise ValueError(f"lambda1 must lie in (0, 1), got {lambda1}")
    if e < 0:
        raise ValueError(f"e must be >= 0, got {e}")
    low = 1.0 - lambda1 ** e
    if size is None:
        return float(rng.uniform(low, 1.0))
    return rng.uniform(low, 1.0, size=size)


def jacobian_returns(simulate, draw_seeds, robots: np.ndarray, episodes: int = 1,
                     redraws: int = 0, common_seeds: bool = True) -> tuple[np.ndarray, list]:
    """ρ of each of the m robots (δ₀ first), from ``episodes`` rollouts each.

    ``simulate(alphas, seeds)`` returns a batch with ``returns``; ``draw_seeds(n)`` gives n
    scene seeds. While all m returns so far are equal (a flat sample: J = 0) and fewer than
    ``redraws`` extra scene sets were drawn, the same robots run on a new set; every draw is
    averaged into ρ (a flat draw adds one constant to every ρ_i). Returns ρ and the batches."""
    k, m = int(episodes), robots.shape[0]
    rho_sum, batches = np.zeros(m), []
    while not batches or (len(batches) <= redraws and np.ptp(rho_sum) == 0):
        seeds = np.tile(draw_seeds(k), m) if common_seeds else draw_seeds(k * m)
        batch = simulate(np.repeat(robots, k, axis=0), seeds)
        rho_sum += batch.returns.reshape(m, k).mean(axis=1)
        batches.append(batch)
    return rho_sum / len(batches), batches
