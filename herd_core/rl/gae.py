"""Discounted returns and generalised advantage estimation (GAE), per path, in numpy.

A path of length T holds rewards r_0..r_{T-1} and baseline values V(s_0)..V(s_{T-1}).  Whether
the value after the last step counts depends on why the path ended:

* ``terminated=True`` (a true terminal state): V(s_T) = 0, nothing is bootstrapped.
* ``terminated=False`` (truncated, e.g. by the 200-step time limit): the future beyond T is
  estimated by ``last_value`` = V(s_T), the baseline at the observation *after* the last action.

mjrl instead bootstraps truncated paths with V(s_{T-1}) (its last stored value) and never
bootstraps the returns; pass ``last_value=values[-1]`` to reproduce its advantages.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np


def _vector(x: np.ndarray, name: str) -> np.ndarray:
    v = np.asarray(x, dtype=np.float64)
    if v.ndim != 1:
        raise ValueError(f"{name} must be a vector, got shape {v.shape}")
    if not np.isfinite(v).all():
        raise ValueError(f"{name} contains NaN or inf")
    return v


def _check_discount(gamma: float, lam: float = 1.0) -> None:
    if not (0.0 <= gamma <= 1.0 and 0.0 <= lam <= 1.0):
        raise ValueError(f"gamma and lambda must lie in [0, 1], got gamma={gamma}, lambda={lam}")


def _discount_cumsum(x: np.ndarray, factor: float, tail: float) -> np.ndarray:
    """y_t = x_t + factor * y_{t+1}, with y_T = tail."""
    out = np.empty_like(x)
    acc = tail
    for t in range(x.shape[0] - 1, -1, -1):
        acc = x[t] + factor * acc
        out[t] = acc
    return out


def discounted_returns(rewards: np.ndarray, gamma: float, last_value: float = 0.0) -> np.ndarray:
    """R_t = sum_k gamma^k r_{t+k} (+ gamma^{T-t} last_value for a truncated path)."""
    r = _vector(rewards, "rewards")
    _check_discount(gamma)
    if not np.isfinite(last_value):
        raise ValueError("last_value must be finite")
    return _discount_cumsum(r, gamma, float(last_value))


def gae_advantages(rewards: np.ndarray, values: np.ndarray, gamma: float, lam: float,
                   terminated: bool, last_value: float | None = None) -> np.ndarray:
    """GAE(gamma, lambda): A_t = sum_k (gamma lam)^k d_{t+k}, d_t = r_t + gamma V_{t+1} - V_t.

    ``V_T`` is 0 when ``terminated`` and ``last_value`` otherwise (required then, since a silent
    0 would tell the policy that every truncated path ends in a zero-value state).
    """
    r = _vector(rewards, "rewards")
    v = _vector(values, "values")
    if v.shape != r.shape:
        raise ValueError(f"values {v.shape} and rewards {r.shape} must have the same length")
    _check_discount(gamma, lam)
    if terminated:
        tail = 0.0
    else:
        if last_value is None:
            raise ValueError("a truncated path (terminated=False) needs last_value = V(s_T)")
        if not np.isfinite(last_value):
            raise ValueError("last_value must be finite")
        tail = float(last_value)
    next_v = np.append(v[1:], tail)
    deltas = r + gamma * next_v - v
    return _discount_cumsum(deltas, gamma * lam, 0.0)


def batch_targets(paths: Sequence[Mapping], gamma: float, lam: float
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Advantages and value targets of a batch of paths, concatenated in path order.

    Each path maps ``"rewards"`` and ``"values"`` to (T,) arrays and ``"terminated"`` to a bool;
    a truncated path also needs ``"last_value"``.  The returns are bootstrapped exactly like
    the advantages, so the baseline is fitted to the same quantity GAE assumes it predicts.
    """
    advantages, returns = [], []
    for i, path in enumerate(paths):
        try:
            terminated = bool(path["terminated"])
            last = 0.0 if terminated else float(path["last_value"])
            adv = gae_advantages(path["rewards"], path["values"], gamma, lam, terminated, last)
            ret = discounted_returns(path["rewards"], gamma, last)
        except (KeyError, ValueError) as e:
            raise ValueError(f"path {i}: {e}") from e
        advantages.append(adv)
        returns.append(ret)
    if not advantages:
        return np.zeros(0), np.zeros(0)
    return np.concatenate(advantages), np.concatenate(returns)
