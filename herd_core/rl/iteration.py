"""One policy-optimisation iteration on a sampled batch: value targets, NPG step, baseline fit.

The one place this sequence is written; the transfer loops, the DAPG expert and the explorer's
"train k iterations" call it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from herd_core.policy import GaussianMLPPolicy
from herd_core.rl.baseline import MLPBaseline
from herd_core.rl.gae import batch_targets
from herd_core.rl.npg import NPGConfig, NPGStats, npg_update


@dataclass(frozen=True)
class IterationUpdate:
    policy: GaussianMLPPolicy
    stats: NPGStats
    fit: dict
    advantages: np.ndarray
    returns: np.ndarray


def value_targets(baseline: MLPBaseline, batch, gamma: float, gae_lambda: float,
                  bootstrap_time_limit: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """GAE advantages and returns of every step of ``batch`` (a sampler Batch).

    With ``bootstrap_time_limit`` truncated paths bootstrap with V of the state after their
    last action, predicted in the same call as the per-step values; without, every path ends
    its task where it stops (``NPGConfig.bootstrap_time_limit``).
    """
    obs, steps = batch.obs, batch.steps
    last_obs = np.stack([p.last_obs for p in batch.paths])
    last_t = np.array([p.length for p in batch.paths])
    values_all = baseline.predict(np.vstack([obs, last_obs]), np.concatenate([steps, last_t]))
    values, last_values = values_all[: obs.shape[0]], values_all[obs.shape[0]:]
    paths, start = [], 0
    for p, lv in zip(batch.paths, last_values, strict=True):
        paths.append({"rewards": p.rewards, "values": values[start:start + p.length],
                      "terminated": p.terminated or not bootstrap_time_limit,
                      "last_value": float(lv)})
        start += p.length
    return batch_targets(paths, gamma, gae_lambda)


def npg_iteration(policy: GaussianMLPPolicy, baseline: MLPBaseline, batch, config: NPGConfig,
                  *, fit_seed: int, extra_grad: np.ndarray | None = None) -> IterationUpdate:
    """NPG step on ``batch`` (optionally with an extra gradient term, DAPG's), then refit V."""
    adv, returns = value_targets(baseline, batch, config.gamma, config.gae_lambda,
                                 config.bootstrap_time_limit)
    new_policy, stats = npg_update(policy, batch.obs, batch.act, adv, config, extra_grad=extra_grad)
    fit = baseline.fit(batch.obs, batch.steps, returns, seed=fit_seed)
    return IterationUpdate(policy=new_policy, stats=stats, fit=fit, advantages=adv, returns=returns)
