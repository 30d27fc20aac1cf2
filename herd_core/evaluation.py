"""Seeded evaluation of a policy on one robot F(α): the success-rate protocol used everywhere.

Episode ``i`` of an evaluation with seed ``s`` resets the scene with seed ``s + i`` and, when
stochastic, draws its action noise from ``default_rng([s, i])``; so any episode can be replayed
alone, and results do not depend on how episodes are split across workers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from herd_core.env import HerdEnv, make_env
from herd_core.tasks import HORIZON, SUCCESS_STEPS


@dataclass(frozen=True)
class EvalResult:
    success_rate: float
    successes: np.ndarray       # (episodes,) bool
    success_steps: np.ndarray   # (episodes,) steps on which the task was achieved
    returns: np.ndarray         # (episodes,) sparse return
    seeds: np.ndarray

    def __str__(self) -> str:
        return (f"success {self.success_rate:.0%} over {len(self.successes)} episodes "
                f"(mean success steps {self.success_steps.mean():.1f})")


def run_episode(env: HerdEnv, policy, seed: int, *, deterministic: bool = True,
                rng: np.random.Generator | None = None) -> tuple[int, float]:
    """One episode; returns (steps with success, sparse return)."""
    obs, _ = env.reset(seed=seed)
    hits, ret = 0, 0.0
    for _ in range(HORIZON):
        action = policy.act(obs, deterministic=deterministic, rng=rng)
        obs, _, _, truncated, info = env.step(action)
        hits += info["success"]
        ret += info["sparse_reward"]
        if truncated:
            break
    return hits, ret


def evaluate(policy, task: str, robot: str, alpha=None, *, episodes: int = 100, seed: int = 0,
             deterministic: bool = True, env: HerdEnv | None = None) -> EvalResult:
    """Success rate of ``policy`` on F(α) over ``episodes`` seeded episodes."""
    if episodes < 1:
        raise ValueError("episodes must be at least 1")
    env = env or make_env(task, robot, alpha=alpha)
    if alpha is not None:
        env.set_alpha(alpha)
    obs_dim, act_dim = env.task.obs_dim, env.task.act_dim
    if getattr(policy, "obs_dim", obs_dim) != obs_dim or getattr(policy, "act_dim", act_dim) != act_dim:
        raise ValueError(f"policy maps {policy.obs_dim} → {policy.act_dim} observations to actions "
                         f"but {task} needs {obs_dim} → {act_dim}")
    seeds = seed + np.arange(episodes)
    hits = np.zeros(episodes, dtype=int)
    rets = np.zeros(episodes)
    for i, s in enumerate(seeds):
        rng = None if deterministic else np.random.default_rng([seed, i])
        hits[i], rets[i] = run_episode(env, policy, int(s), deterministic=deterministic, rng=rng)
    succ = hits > SUCCESS_STEPS
    return EvalResult(success_rate=float(succ.mean()), successes=succ, success_steps=hits,
                      returns=rets, seeds=seeds)
