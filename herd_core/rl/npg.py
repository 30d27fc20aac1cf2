"""Natural policy gradient with a normalised step (mjrl ``NPG`` semantics), on float64 torch.

One update (:func:`npg_update`):

1. g = d/dθ mean(π_θ(a|s) / π_old(a|s) · A) at θ = θ_old, the vanilla gradient of the CPI
   surrogate with whitened advantages (plus an optional ``extra_grad``, e.g. DAPG's demo term);
2. x ≈ (F + damping·I)^-1 g by conjugate gradient, where F·v is the Hessian-vector product of
   the mean KL(π_old || π_θ) (double backprop; the Fisher matrix at θ_old);
3. θ ← θ + sqrt(δ / gᵀx) · x, no line search, then log_std is clamped at ``min_log_std``.

δ is the *normalised* step size: to second order the step's KL is ½·δ.  Scaling g by any
constant changes nothing (the step is normalised), so only the relative weight of ``extra_grad``
against the RL term matters.

Everything is deterministic for fixed inputs and thread count.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from herd_core.policy import GaussianMLPPolicy
from herd_core.rl.torch_policy import TorchGaussianMLP, flat_grad

_DTYPE = torch.float64


@dataclass(frozen=True)
class NPGConfig:
    """HERD table 5 / the prior code's NPG settings.

    ``gamma`` and ``gae_lambda`` are for the caller's :func:`herd_core.rl.gae.batch_targets`;
    :func:`npg_update` itself takes finished advantages.
    """

    gamma: float = 0.995
    gae_lambda: float = 0.97
    step_size: float = 1e-4  # normalised step δ ("twice the desired KL")
    cg_iters: int = 10
    cg_damping: float = 1e-4
    cg_tol: float = 1e-10  # on the squared residual, as mjrl
    hvp_sample_frac: float = 1.0
    whiten_advantages: bool = True
    # For herd_core.rl.iteration.value_targets: whether a path that the time limit cut
    # bootstraps its returns and last advantage with V(s_T). With the baseline's time
    # features V(s, T) is never fitted (no sample has t = T), so bootstrapping feeds the
    # network's own extrapolation back into its targets; False treats the time limit as the
    # end of the task (V(s_T) = 0), as mjrl's returns do. True was herd's behaviour before.
    bootstrap_time_limit: bool = True
    # Only used to subsample the Fisher batch when hvp_sample_frac < 1; vary it per iteration
    # (e.g. the iteration number) or every update draws the same row positions.
    seed: int = 0


@dataclass(frozen=True)
class NPGStats:
    kl: float  # mean KL(old || new) on the update batch
    surrogate_before: float
    surrogate_after: float
    step_norm: float  # |θ_new - θ_old| (before the log_std clamp)
    alpha: float  # the scalar multiplier sqrt(δ / gᵀx)
    grad_norm: float  # |g|
    cg_residual: float  # |(F + damping I) x - g| / |g|
    stepped: bool  # False when g (or gᵀx) vanished and the policy was left unchanged
    time_s: float


def conjugate_gradient(fvp: Callable[[np.ndarray], np.ndarray], b: np.ndarray,
                       iters: int = 10, tol: float = 1e-10) -> np.ndarray:
    """Approximately solve A x = b for SPD A given only x -> A x, starting at x = 0.

    Stops early when the squared residual falls below ``tol``.  Each iterate minimises the
    quadratic ½xᵀAx - bᵀx over its Krylov space, so xᵀAx = bᵀx holds even before convergence:
    the normalised NPG step keeps its intended KL with a truncated solve.
    """
    b = np.asarray(b, dtype=np.float64)
    x = np.zeros_like(b)
    r = b.copy()
    p = b.copy()
    rr = float(r @ r)
    for _ in range(iters):
        if rr < tol:
            break
        ap = np.asarray(fvp(p), dtype=np.float64)
        pap = float(p @ ap)
        if not pap > 0:  # A not positive along p (or NaN): no further safe progress
            break
        step = rr / pap
        x += step * p
        r -= step * ap
        rr_new = float(r @ r)
        p = r + (rr_new / rr) * p
        rr = rr_new
    return x


def _tensor(x: np.ndarray, name: str, shape: tuple[int, ...]) -> torch.Tensor:
    a = np.asarray(x, dtype=np.float64)
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains NaN or inf")
    return torch.as_tensor(a, dtype=_DTYPE)


def _batch(tp: TorchGaussianMLP, obs: np.ndarray, act: np.ndarray
           ) -> tuple[torch.Tensor, torch.Tensor]:
    obs_dim, act_dim = int(tp.weights[0].shape[1]), tp.act_dim
    n = int(np.shape(obs)[0]) if np.ndim(obs) == 2 else -1
    if n < 1:
        raise ValueError(f"obs must be a non-empty (N, {obs_dim}) batch, got {np.shape(obs)}")
    return _tensor(obs, "obs", (n, obs_dim)), _tensor(act, "act", (n, act_dim))


def fisher_vector_product(tp: TorchGaussianMLP, obs: torch.Tensor,
                          damping: float) -> Callable[[np.ndarray], np.ndarray]:
    """v -> (F + damping I) v with F the Hessian of mean KL(π_current || π_θ) at θ = current.

    The KL gradient graph is built once and reused by every product (one backward each).
    """
    params = tp.trainable()
    with torch.no_grad():
        old_mean = tp(obs)
        old_log_std = tp.log_std.detach().clone()
    kl = tp.mean_kl(obs, old_mean, old_log_std)
    grad_kl = flat_grad(kl, params, create_graph=True)

    def fvp(v: np.ndarray) -> np.ndarray:
        vt = torch.as_tensor(np.asarray(v, dtype=np.float64), dtype=_DTYPE)
        hv = flat_grad(grad_kl @ vt, params, retain_graph=True)
        return hv.numpy() + damping * np.asarray(v, dtype=np.float64)

    return fvp


def policy_gradient(policy: GaussianMLPPolicy | TorchGaussianMLP, obs: np.ndarray,
                    act: np.ndarray, weights: np.ndarray,
                    normalizer: float | None = None) -> np.ndarray:
    """Flat Σ_i weights_i ∇θ log π(act_i | obs_i) / normalizer (default: the batch size).

    With advantages as weights this is the vanilla (CPI-surrogate) gradient; DAPG's demo term is
    the same sum over demonstration pairs with its decaying weights, passed to
    :func:`npg_update` as ``extra_grad`` with ``normalizer`` = the RL batch size.
    """
    tp = policy if isinstance(policy, TorchGaussianMLP) else TorchGaussianMLP.from_policy(policy)
    obs_t, act_t = _batch(tp, obs, act)
    w = _tensor(weights, "weights", (obs_t.shape[0],))
    norm = float(obs_t.shape[0]) if normalizer is None else float(normalizer)
    if not norm > 0:
        raise ValueError(f"normalizer must be > 0, got {normalizer}")
    objective = (tp.log_likelihood(obs_t, act_t) * w).sum() / norm
    return flat_grad(objective, tp.trainable()).numpy()


def npg_update(policy: GaussianMLPPolicy, obs: np.ndarray, act: np.ndarray, adv: np.ndarray,
               config: NPGConfig | None = None, *, extra_grad: np.ndarray | None = None
               ) -> tuple[GaussianMLPPolicy, NPGStats]:
    """One normalised NPG step on a batch; returns a new policy (``policy`` is not modified)."""
    cfg = config or NPGConfig()
    if not (cfg.step_size > 0 and cfg.cg_iters >= 1 and cfg.cg_damping >= 0
            and 0 < cfg.hvp_sample_frac <= 1):
        raise ValueError(f"invalid NPG config: {cfg}")
    t0 = time.perf_counter()
    tp = TorchGaussianMLP.from_policy(policy)
    params = tp.trainable()
    obs_t, act_t = _batch(tp, obs, act)
    n = obs_t.shape[0]
    a = _tensor(adv, "adv", (n,))
    if cfg.whiten_advantages:
        a = (a - a.mean()) / (a.std(unbiased=False) + 1e-6)

    with torch.no_grad():
        ll_old = tp.log_likelihood(obs_t, act_t)
        old_mean = tp(obs_t)
    old_log_std = tp.log_std.detach().clone()

    def surrogate() -> torch.Tensor:
        return torch.mean(torch.exp(tp.log_likelihood(obs_t, act_t) - ll_old) * a)

    surr = surrogate()
    g = flat_grad(surr, params).numpy()
    if extra_grad is not None:
        extra = np.asarray(extra_grad, dtype=np.float64)
        if extra.shape != g.shape or not np.isfinite(extra).all():
            raise ValueError(f"extra_grad must be a finite vector of shape {g.shape}, "
                             f"got {extra.shape}")
        g = g + extra
    surr_before = float(surr.detach())

    if cfg.hvp_sample_frac < 1.0:
        m = max(1, int(round(cfg.hvp_sample_frac * n)))
        idx = np.sort(np.random.default_rng(cfg.seed).choice(n, size=m, replace=False))
        fisher_obs = obs_t[torch.as_tensor(idx)]
    else:
        fisher_obs = obs_t
    fvp = fisher_vector_product(tp, fisher_obs, cfg.cg_damping)
    x = conjugate_gradient(fvp, g, cfg.cg_iters, cfg.cg_tol)
    g_norm = float(np.linalg.norm(g))
    residual = float(np.linalg.norm(fvp(x) - g) / g_norm) if g_norm > 0 else 0.0

    gx = float(g @ x)
    theta = tp.get_flat()
    # gᵀx > 0 whenever g ≠ 0 and F + damping·I is SPD; a vanishing product (all-equal advantages,
    # e.g. a batch of failures under a sparse reward) means no information: do not move.
    stepped = bool(np.isfinite(gx) and gx > 1e-300 and g_norm > 0)
    alpha = float(np.sqrt(cfg.step_size / gx)) if stepped else 0.0
    step = alpha * x if stepped else np.zeros_like(theta)
    if stepped:
        tp.set_flat(theta + step)  # clamps log_std

    with torch.no_grad():
        surr_after = float(surrogate())
        kl = float(tp.mean_kl(obs_t, old_mean, old_log_std))
    new_policy = tp.to_policy()
    stats = NPGStats(kl=kl, surrogate_before=surr_before, surrogate_after=surr_after,
                     step_norm=float(np.linalg.norm(step)), alpha=alpha, grad_norm=g_norm,
                     cg_residual=residual, stepped=stepped, time_s=time.perf_counter() - t0)
    return new_policy, stats
