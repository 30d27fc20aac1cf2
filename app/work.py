"""The explorer's background work on the training core: a DEPS Jacobian, k training iterations.

Plain functions and one small class, no viser: :class:`app.explorer.Explorer` runs them on
its job thread (:mod:`app.jobs`) and shows what they return. Rollouts go through the core's
``herd_core.sampler.Sampler`` (its own environments, never the viewer's ``MjData``); the
Jacobian and the step are the core's ``herd_core.deps`` functions, in the order
``herd_core.transfer``'s DEPS loop uses them (δ₀ = 0 first, common scene seeds for every
perturbed robot).

:class:`Trainer` performs one NPG iteration on F(α + β·l) the way ``herd_core.transfer``'s
``train`` step does. The core has no public "train k iterations at this α" entry point yet
(``transfer.run`` runs a whole transfer), so this composes its public pieces (sampler,
``rl.npg.npg_update``, ``rl.baseline.MLPBaseline``, ``rl.gae.batch_targets``,
``deps.beta_schedule``); once the core exposes one, :meth:`Trainer.iterate` should call it.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from app.morph import step_angle
from herd_core.deps import (
    beta_schedule,
    estimate_jacobian,
    jacobian_returns,
    next_alpha,
    perturbed_alphas,
    sample_sphere,
    step_direction,
)
from herd_core.policy import GaussianMLPPolicy
from herd_core.tasks import HORIZON

Report = Callable[[float, str], None]
_SEED_HIGH = 2**31 - 1


def zero_policy(obs_dim: int, act_dim: int) -> GaussianMLPPolicy:
    """A policy whose mean action is 0 everywhere: what the explorer replays without one."""
    return GaussianMLPPolicy(weights=[np.zeros((1, obs_dim)), np.zeros((act_dim, 1))],
                             biases=[np.zeros(1), np.zeros(act_dim)],
                             log_std=np.full(act_dim, -3.0), in_shift=np.zeros(obs_dim),
                             in_scale=np.ones(obs_dim), out_shift=np.zeros(act_dim),
                             out_scale=np.ones(act_dim), meta={"name": "zero actions"})


@dataclass(frozen=True)
class DepsSettings:
    """One Jacobian estimate (defaults: the paper's ξ and λ, fewer episodes than a run)."""

    n_perturbations: int | None = None  # None: D + 8 (least squares needs n >= D)
    radius: float = 0.03                # perturbation radius (the paper uses ξ)
    xi: float = 0.03                    # length of the proposed step l
    lam: float = 1.0                    # weight of the attraction to the target
    episodes: int = 1                   # episodes per robot, averaged into ρ_i
    horizon: int = HORIZON              # steps per episode (tests shorten it)
    reward: str = "dense"               # dense: informative even with zero actions
    deterministic: bool = True          # mean actions: less noise in ρ
    mode: Literal["flip", "clip"] = "flip"  # deps.perturbed_alphas
    redraws: int = 0                    # extra scene sets while the sample is flat (J = 0)

    def n(self, dim: int) -> int:
        return int(self.n_perturbations) if self.n_perturbations is not None else dim + 8


@dataclass(frozen=True)
class JacobianResult:
    alpha: np.ndarray
    J: np.ndarray
    l: np.ndarray  # noqa: E741 (the paper's name)
    straight: np.ndarray          # ξ (1 − α)/‖1 − α‖: the step straight to the target
    angle: float | None           # degrees between l and the straight line
    rho0: float
    rho: np.ndarray               # (n,) mean return of each perturbed robot
    episodes: int
    env_steps: int
    wall_time: float
    draws: int = 1                # common scene sets simulated (> 1: earlier ones were flat)

    @property
    def next_alpha(self) -> np.ndarray:
        return next_alpha(self.alpha, self.l)


def estimate_jacobian_job(sampler, policy: GaussianMLPPolicy, alpha: np.ndarray,
                          settings: DepsSettings, seed: int, report: Report,
                          check: Callable[[], None], chunk: int = 8) -> JacobianResult:
    """n perturbed robots + the current one, rolled out in chunks (progress between them).

    ρ comes from ``herd_core.deps.jacobian_returns``, as in a transfer: with
    ``settings.redraws`` > 0 a flat sample (all n + 1 returns equal) is simulated again on new
    common scenes."""
    t0 = time.perf_counter()
    alpha = np.asarray(alpha, dtype=np.float64)
    dim = alpha.size
    n = settings.n(dim)
    if n < dim:
        raise ValueError(f"{n} perturbations < D = {dim}: the least-squares Jacobian needs "
                         f"at least one per evolution parameter")
    if settings.redraws < 0:
        raise ValueError(f"redraws must be >= 0, got {settings.redraws}")
    rng = np.random.default_rng(seed)
    deltas = sample_sphere(rng, n, dim, settings.radius)
    robots, used = perturbed_alphas(alpha, deltas, settings.mode)
    robots = np.vstack([alpha[None], robots])  # δ₀ = 0 first
    steps = draws = 0

    def simulate(alphas: np.ndarray, seeds: np.ndarray) -> _Returns:
        nonlocal steps, draws
        total, draws = alphas.shape[0], draws + 1
        returns = np.zeros(total)
        label = f"flat: scene set {draws}: " if draws > 1 else ""
        report(0.0, f"{label}0 / {total} episodes")
        for a in range(0, total, chunk):
            check()
            b = min(a + chunk, total)
            batch = sampler.sample(policy, alphas[a:b], seeds[a:b], settings.deterministic,
                                   settings.reward, horizon=settings.horizon)
            returns[a:b] = batch.returns
            steps += batch.env_steps
            report(b / total, f"{label}{b} / {total} episodes")
        return _Returns(returns)

    rho, batches = jacobian_returns(simulate, lambda k: rng.integers(0, _SEED_HIGH, size=k),
                                    robots, settings.episodes, settings.redraws)
    J = estimate_jacobian(used, rho[1:], float(rho[0]))
    l = step_direction(J, alpha, settings.lam, settings.xi)  # noqa: E741
    straight = step_direction(np.zeros(dim), alpha, np.inf, settings.xi)
    return JacobianResult(alpha=alpha, J=J, l=l, straight=straight, angle=step_angle(l, alpha),
                          rho0=float(rho[0]), rho=rho[1:],
                          episodes=robots.shape[0] * int(settings.episodes) * len(batches),
                          env_steps=steps, wall_time=time.perf_counter() - t0,
                          draws=len(batches))


@dataclass(frozen=True)
class _Returns:
    returns: np.ndarray


@dataclass(frozen=True)
class TrainSettings:
    """k NPG iterations at the current robot (defaults from the core's TransferConfig)."""

    iterations: int = 5
    batch_episodes: int = 12
    eval_episodes: int = 8
    horizon: int = HORIZON
    reward: str = "sparse"
    step_size: float = 1e-4
    gamma: float = 0.995
    gae_lambda: float = 0.97
    lambda1: float = 0.995
    bootstrap_time_limit: bool = False   # TransferConfig's default for new runs


@dataclass(frozen=True)
class IterationStats:
    iteration: int
    batch_success: float
    eval_success: float
    batch_return: float
    episodes: int
    eval_episodes: int = 0


class Trainer:
    """A policy being trained by the explorer, with its value baseline and RNG."""

    def __init__(self, policy: GaussianMLPPolicy, seed: int = 0) -> None:
        self.policy = policy.copy()
        self.rng = np.random.default_rng(seed)
        self.baseline = None  # built on first use: torch is imported only when training
        self.iterations = 0

    def iterate(self, sampler, alpha: np.ndarray, settings: TrainSettings,
                l: np.ndarray | None = None) -> IterationStats:  # noqa: E741
        """One NPG iteration on F(clip(α + β·l)) (β per episode; all at α when l is None),
        then a deterministic evaluation on F(α + l) (F(α) without l)."""
        from herd_core.rl.baseline import MLPBaseline
        from herd_core.rl.iteration import npg_iteration
        from herd_core.rl.npg import NPGConfig

        alpha = np.asarray(alpha, dtype=np.float64)
        n = settings.batch_episodes
        if self.baseline is None:
            self.baseline = MLPBaseline(self.policy.obs_dim,
                                        seed=int(self.rng.integers(_SEED_HIGH)))
        if l is None:
            robots = np.tile(alpha, (n, 1))
            target = alpha
        else:
            beta = beta_schedule(self.rng, self.iterations, settings.lambda1, size=n)
            robots = np.clip(alpha + beta[:, None] * l, 0.0, 1.0)
            target = next_alpha(alpha, l)
        batch = sampler.sample(self.policy, robots, self.rng.integers(0, _SEED_HIGH, size=n),
                               False, settings.reward, horizon=settings.horizon)
        cfg = dataclasses.replace(NPGConfig(gamma=settings.gamma, gae_lambda=settings.gae_lambda,
                                            step_size=settings.step_size,
                                            bootstrap_time_limit=settings.bootstrap_time_limit),
                                  seed=self.iterations)
        self.policy = npg_iteration(self.policy, self.baseline, batch, cfg,
                                    fit_seed=int(self.rng.integers(_SEED_HIGH))).policy
        self.iterations += 1
        m = settings.eval_episodes
        ev = sampler.sample(self.policy, np.tile(target, (m, 1)),
                            self.rng.integers(0, _SEED_HIGH, size=m), True, settings.reward,
                            horizon=settings.horizon)
        return IterationStats(iteration=self.iterations, batch_success=batch.success_rate,
                              eval_success=ev.success_rate,
                              batch_return=float(batch.returns.mean()),
                              episodes=batch.episodes + ev.episodes,
                              eval_episodes=ev.episodes)
