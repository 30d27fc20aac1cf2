"""Seeded evaluation of a policy on one robot F(α): the success-rate protocol used everywhere.

Episode ``i`` of an evaluation with seed ``s`` resets the scene with seed ``s + i`` and, when
stochastic, draws its action noise from ``default_rng([s, i])``; so any episode can be replayed
alone, and results do not depend on how episodes are split across workers.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np

from herd_core.control import DEFAULT_IK_MAX_STEP
from herd_core.env import HerdEnv, make_env
from herd_core.policy import GaussianMLPPolicy
from herd_core.tasks import HORIZON, SUCCESS_STEPS
from herd_core.tasks.base import TaskKind, sparse_reward


def wilson_interval(successes: int, episodes: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a success rate of ``successes`` out of ``episodes``.

    Success rates here come from 10 to 100 episodes, and a transfer's 24-episode test passes on
    the first lucky draw: the interval says how far a rate may be from the policy's true one.
    Wilson's interval keeps its coverage at such sizes and at rates near 0 and 1, where the
    normal approximation p ± z·√(p(1−p)/n) collapses to a point."""
    if episodes < 1:
        raise ValueError("episodes must be at least 1")
    if not 0 <= successes <= episodes:
        raise ValueError(f"successes must be in [0, {episodes}], got {successes}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    n, p = episodes, successes / episodes
    scale = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / scale
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / scale
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == episodes else min(1.0, centre + half)
    return lo, hi


def rate_text(successes: int, episodes: int) -> str:
    """"8 of 24, 95 % interval 18–53 %": a success count with its Wilson interval."""
    lo, hi = wilson_interval(successes, episodes)
    return f"{successes} of {episodes}, 95 % interval {100 * lo:.0f}–{100 * hi:.0f} %"


def logged_rate_text(rate: float, episodes) -> str:
    """:func:`rate_text` of a rate that was logged as a fraction of ``episodes``; "" when the
    number of episodes is not known (older run folders)."""
    if not isinstance(episodes, int) or episodes < 1:
        return ""
    return rate_text(round(rate * episodes), episodes)


@dataclass(frozen=True)
class EvalResult:
    success_rate: float
    successes: np.ndarray       # (episodes,) bool
    success_steps: np.ndarray   # (episodes,) steps on which the task was achieved
    returns: np.ndarray         # (episodes,) sparse return
    seeds: np.ndarray

    @property
    def interval(self) -> tuple[float, float]:
        """95 % Wilson interval of the success rate (see :func:`wilson_interval`)."""
        return wilson_interval(int(self.successes.sum()), len(self.successes))

    def __str__(self) -> str:
        return (f"success {self.success_rate:.0%} "
                f"({rate_text(int(self.successes.sum()), len(self.successes))}; "
                f"mean success steps {self.success_steps.mean():.1f})")


def run_episode(env: HerdEnv, policy, seed: int, *, deterministic: bool = True,
                rng: np.random.Generator | None = None,
                on_step: Callable[[HerdEnv], None] | None = None,
                steps: int = HORIZON) -> tuple[int, float]:
    """One episode; returns (steps with success, sparse return), both counted within the
    task's horizon. ``on_step(env)`` runs after every env step, for callers that watch the
    state (reference_runs/mean_vs_sampled.py); ``steps`` > HORIZON plays on past the time
    limit for such a caller (reference_runs/door_timeline.py), the count unchanged."""
    obs, _ = env.reset(seed=seed)
    hits, ret = 0, 0.0
    for k in range(max(steps, HORIZON)):
        action = policy.act(obs, deterministic=deterministic, rng=rng)
        obs, _, _, truncated, info = env.step(action)
        if k < HORIZON:
            hits += info["success"]
            ret += info["sparse_reward"]
        if on_step is not None:
            on_step(env)
        if truncated and steps <= HORIZON:
            break
    return hits, ret


def evaluate(policy, task: str, robot: str, alpha=None, *, episodes: int = 100, seed: int = 0,
             deterministic: bool = True, env: HerdEnv | None = None,
             ik_max_step: float = DEFAULT_IK_MAX_STEP) -> EvalResult:
    """Success rate of ``policy`` on F(α) over ``episodes`` seeded episodes.

    ``ik_max_step``: the robot arm controller's step limit of the env made here (a run's
    ``TransferConfig.ik_max_step``); a given ``env`` keeps its own."""
    if episodes < 1:
        raise ValueError("episodes must be at least 1")
    env = env or make_env(task, robot, alpha=alpha, ik_max_step=ik_max_step)
    if alpha is not None:
        env.set_alpha(alpha)
    obs_dim, act_dim = env.task.obs_dim, env.task.act_dim
    if getattr(policy, "obs_dim", obs_dim) != obs_dim or getattr(policy, "act_dim", act_dim) != act_dim:
        raise ValueError(f"policy maps {policy.obs_dim} → {policy.act_dim} observations to actions "
                         f"but {task} needs {obs_dim} → {act_dim}")
    seeds = seed + np.arange(episodes)
    hits = np.zeros(episodes, dtype=int)
    rets = np.zeros(episodes)
    whole = isinstance(policy, GaussianMLPPolicy) and env.task.kind != TaskKind.PYTHON
    for i, s in enumerate(seeds):
        rng = None if deterministic else np.random.default_rng([seed, i])
        if not whole:
            hits[i], rets[i] = run_episode(env, policy, int(s), deterministic=deterministic, rng=rng)
            continue
        # run_episode's episode in one compiled call (the same bits: tests/test_step_kernel.py)
        env.reset(seed=int(s))
        noise = None if rng is None else rng.standard_normal((HORIZON, act_dim))
        success = env.rollout(policy, noise, HORIZON)["success"]
        hits[i] = int(success.sum())
        for flag in success:   # summed in step order, as run_episode does
            rets[i] += sparse_reward(bool(flag))
    succ = hits > SUCCESS_STEPS
    return EvalResult(success_rate=float(succ.mean()), successes=succ, success_steps=hits,
                      returns=rets, seeds=seeds)


# Episodes per sampler call in a sweep: enough to keep every worker's lockstep envs busy,
# few enough that progress (and the explorer's cancel) come often.
_SWEEP_CALL_EPISODES = 40


@dataclass(frozen=True)
class SweepResult:
    """Success of one policy when one α component at a time is moved from a base robot."""

    names: tuple[str, ...]      # the parameters moved, one robot each
    base_alpha: np.ndarray      # (D,)
    value: float                # the value each moved component was set to
    base_success: float         # success rate on the base robot itself
    success: np.ndarray         # (len(names),) success rate with that one component moved
    success_steps: np.ndarray   # (1 + len(names), episodes): the base robot's row first
    episodes: int
    deterministic: bool = True  # mean actions; False: sampled, the same noise draws per scene

    def table(self) -> str:
        """The parameters, most harmful first (ties keep the evolution space's order)."""
        order = np.argsort(self.success, kind="stable")
        n = self.episodes
        lines = [f"base robot: success {self.base_success:.0%} "
                 f"({logged_rate_text(self.base_success, n)}); "
                 f"each row moves one component to {self.value:g}"
                 f"{'' if self.deterministic else '; sampled actions'}"]
        for i in order:
            lo, hi = wilson_interval(round(self.success[i] * n), n)
            lines.append(f"  {self.names[i]:24s} {self.success[i]:6.0%}"
                         f"  ({self.success[i] - self.base_success:+.0%})"
                         f"  [{100 * lo:.0f}–{100 * hi:.0f} %]")
        return "\n".join(lines)


def sweep_parameters(policy, task: str, robot: str, base_alpha, value: float, *,
                     parameters=None, episodes: int = 10, seed: int = 0, workers: int = 2,
                     sampler=None, horizon: int = HORIZON,
                     ik_max_step: float = DEFAULT_IK_MAX_STEP, deterministic: bool = True,
                     progress: Callable[[float], None] | None = None) -> SweepResult:
    """One-at-a-time sensitivity: the success rate of ``policy`` on the base robot F(α_base)
    and on each robot that differs from it in one evolution parameter, set to ``value``.

    Episodes follow :func:`evaluate`'s protocol (deterministic, scene seeds ``seed + i``), run
    by the batched sampler: (1 + len(parameters)) × ``episodes`` episodes in all. Where DEPS's
    Jacobian gives the best direction for a small step, this shows which single parameter
    breaks a policy when moved far (for the DAPG door expert on Sawyer, at 0.3: only the
    elbow joint range, see the README).

    ``sampler``: an open :class:`herd_core.sampler.Sampler` of the same task and robot to use
    (the explorer's); else one with ``workers`` processes is started and closed here.
    ``horizon`` < 200 shortens episodes (tests; success needs more than 25 steps).
    ``deterministic`` False plays sampled actions instead, scene i with :func:`evaluate`'s noise
    draws ``[seed, i]`` on every robot, so that a row's drop is the parameter's and not the
    noise's: which parameter makes the policy lose its tolerance of its own exploration noise,
    the noise its training batches are sampled with.
    ``progress`` is called with the fraction of robots done after each sampler call."""
    from herd_core.assembly.model import evolution_space
    from herd_core.sampler import Sampler

    space = evolution_space(robot, task)
    base = space.validate(base_alpha)
    if not (np.isfinite(value) and 0.0 <= value <= 1.0):
        raise ValueError(f"value must lie in [0, 1], got {value}")
    if episodes < 1:
        raise ValueError("episodes must be at least 1")
    names = tuple(space.names if parameters is None else parameters)
    if not names:
        raise ValueError(f"no evolution parameters to sweep ({robot} has D = {space.dim})")
    unknown = [n for n in names if n not in space.names]
    if unknown:
        raise ValueError(f"unknown evolution parameters {unknown} for {robot}; valid: "
                         f"{', '.join(space.names)}")
    robots = [base]
    for name in names:
        a = base.copy()
        a[space.names.index(name)] = value
        robots.append(a)
    if sampler is not None and (sampler.task, sampler.robot) != (task, robot):
        raise ValueError(f"the sampler runs {sampler.task}/{sampler.robot}, not {task}/{robot}")
    if sampler is not None and sampler.ik_max_step != ik_max_step:
        raise ValueError(f"the sampler's ik_max_step is {sampler.ik_max_step}, not {ik_max_step}")
    seeds = seed + np.arange(episodes)
    noise = np.array([[seed, i] for i in range(episodes)])
    with contextlib.ExitStack() as stack:
        if sampler is None:
            sampler = stack.enter_context(Sampler(task, robot, workers=workers, seed=seed,
                                                  ik_max_step=ik_max_step))
        steps = np.zeros((len(robots), episodes), dtype=int)
        per_call = max(1, _SWEEP_CALL_EPISODES // episodes)   # robots per sample() call
        for k in range(0, len(robots), per_call):
            group = robots[k:k + per_call]
            batch = sampler.sample(policy, np.repeat(np.array(group), episodes, axis=0),
                                   np.tile(seeds, len(group)), deterministic=deterministic,
                                   noise_seeds=np.tile(noise, (len(group), 1)), horizon=horizon)
            steps[k:k + len(group)] = np.reshape([p.success_steps for p in batch.paths],
                                                 (len(group), episodes))
            if progress is not None:
                progress((k + len(group)) / len(robots))
    rates = (steps > SUCCESS_STEPS).mean(axis=1)
    return SweepResult(names=names, base_alpha=base, value=float(value),
                       base_success=float(rates[0]), success=rates[1:], success_steps=steps,
                       episodes=episodes, deterministic=deterministic)
