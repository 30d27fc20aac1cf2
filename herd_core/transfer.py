"""Policy transfer from the source robot F(0) to the target F(1): DEPS, REvolveR, from scratch.

``run(config, out_dir)`` executes one method as a resumable loop of *steps*; after every step
the run folder (:mod:`herd_core.runs`) holds a metrics line and a committed checkpoint, so a
killed run resumes from its last complete step and finishes exactly as an uninterrupted one.

Methods
-------
``deps`` — Algorithm 1 of the paper as written:

* l ~ S^{D-1}(ξ) at the start (line 3; ``initial_direction="target"`` starts along 1-α);
* ``check`` step (line 5): evaluate the current policy on F(clip(α+l)); success ≥ q means the
  phase is accepted without training, α ← clip(α+l), and the same l is tried again next;
* otherwise a ``jacobian`` step (lines 6-10): n deltas on S^{D-1}(ξ) plus δ₀ = 0, one rollout
  per robot (``jacobian_episodes`` to average more), least-squares J
  (:func:`herd_core.deps.estimate_jacobian`), l = J/‖J‖ + λ(1-α)/‖1-α‖ rescaled to ξ
  (:func:`herd_core.deps.step_direction`, which lands exactly on 1 once ‖1-α‖ ≤ ξ);
  ``jacobian_redraws`` > 0 draws new scenes for the same deltas while all n+1 returns are
  equal (see below);
* ``train`` steps (lines 11-13), e = 0, 1, ...: one NPG iteration on ``batch_episodes``
  robots F(α + β·l), β ~ U(1-λ₁ᵉ, 1) per episode, until the evaluation on F(α+l) reaches q;
  then α ← clip(α+l) (line 15).
* When clip(α+l) = α (l has nothing left to move, e.g. a random initial l whose positive
  entries all reached 1) the check is skipped and a Jacobian is computed: without this the
  loop "while α ≠ 1" would accept the same non-move forever.

``revolver`` — REvolveR: α = a·1, moved by steps of ‖Δα‖₂ = ξ straight towards 1
(``revolver_step="l2"``, the default: the paper's "λ → +∞ reduces to vanilla REvolveR", with
"the same evolution progression step size ξ" as DEPS, appendix C; a ← a + ξ/√D) or by
a ← min(a + ξ, 1) (``"scalar"``: ξ on REvolveR's own scalar, ‖Δα‖₂ = ξ√D, 6.3 times DEPS's
step on the Sawyer). Every phase trains on β-sampled robots between α and the next α until the evaluation
on the next α reaches q; there is no check step (a phase accepted with no training at all lets
the policy drift, prior-implementations.md §7.3).

``scratch`` — a fresh (32, 32) policy trained on F(1) with the sparse or dense reward.

All methods end with a *final phase* at α = 1: a fresh ``final_check`` evaluation (not for
scratch), then training on F(1) until the evaluation reaches ``target_success`` (0.8), then a
``final_confirm`` evaluation of ``final_confirm_episodes`` (96) fresh episodes that must reach
it too, or training goes on. The final robot is always accepted on an evaluation made on it
(no stale result, §7.2).

A flat Jacobian sample: with deterministic rollouts on common scenes and the sparse return,
every one of the n+1 robots can fail (or succeed) alike on one scene, so that all ρ_i are equal
and J = 0; the step is then λ(1-α) alone. ``jacobian_redraws = k`` simulates the same n+1
robots on up to k further scene sets, only while the returns so far are all equal, and averages
every draw into ρ (a flat draw adds the same constant to every ρ_i, so J keeps its direction).
Every redrawn episode is counted; the default 0 is Algorithm 1 as written.

Robots α + β·l outside [0,1]^D (possible: l is not confined, and J may point outwards) are
clipped into the box, since F is only defined there.

Evaluation protocol
-------------------
An evaluation runs ``eval_episodes`` (24) episodes with the deterministic (mean) policy on one
robot, each scene drawn from fresh seeds, and reports the fraction of successful episodes
(success = more than 25 successful steps). During training it happens after every
``eval_every``-th iteration of a phase and after any iteration whose stochastic training batch
already reaches the phase's threshold (``eval_on_batch_success``). ``eval_deterministic = False``
samples the actions instead, as training does: NPG improves the sampled policy, and late in a
hand-to-robot transfer its mean can get worse while the sampled policy gets better.

Why the end is confirmed: the final phase evaluates every few iterations and stops at the first
evaluation that reaches 0.8, so a policy that succeeds 70 % of the time, which reaches 20 of 24
in about one evaluation out of nine, passes within a few dozen iterations: DEPS's first finished
reference run did, and succeeded in 169 of 240 fresh episodes (reference_runs/FINDINGS.md,
"α = 1"). The confirmation is a second, independent and larger sample, taken only once the
first has passed, so it costs 96 episodes per lucky pass rather than per evaluation.
``final_confirm_episodes = 0`` stops at the first pass, as runs made before the setting did.

Forks
-----
:func:`fork` (``herd fork RUN --out NEW --eval-deterministic false``) branches a stopped run
at its last checkpoint into a new folder under changed settings, to try another protocol from
where a long run has got to without losing or touching it. A fork's counts include its
parent's; its ``fork.json`` names the parent, the step and the changes. A fork of a finished
run opens a new final phase on F(1) (a ``final_check`` under the fork's settings, then training
as needed), so that a run finished under one end criterion can be held to another.

Accounting
----------
``sim_episodes`` and ``env_steps`` count every simulated episode and env step: training
batches, checks, Jacobian rollouts and evaluations. ``train_iters`` counts NPG updates.

Determinism
-----------
One ``numpy`` PCG64 generator seeded with ``seed`` draws everything random (initial l, deltas,
β, episode seeds, baseline shuffling) in a fixed order; its state is in every checkpoint. The
sampler's results do not depend on the number of workers, and torch is deterministic for a
fixed thread count, so a run is reproducible given its seed (and thread count).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Protocol

import numpy as np

from herd_core.config import JsonConfig
from herd_core.control import DEFAULT_IK_MAX_STEP, check_ik_max_step
from herd_core.deps import (
    beta_schedule,
    estimate_jacobian,
    jacobian_returns,
    next_alpha,
    perturbed_alphas,
    sample_sphere,
    step_direction,
)
from herd_core.evolution import alpha_progress
from herd_core.policy import GaussianMLPPolicy
from herd_core.runs import RunDir, placement_text, rng_from_state, rng_state
from herd_core.sampler import HORIZON, REWARDS, Batch

METHODS = ("deps", "revolver", "scratch")
REVOLVER_STEPS = ("scalar", "l2")
INITIAL_DIRECTIONS = ("sphere", "target")
# Fields that change how fast or how long a run goes, not what it computes: they may differ
# on resume (e.g. a larger max_iters to extend a finished budget).
RUNTIME_FIELDS = ("max_iters", "workers", "envs_per_worker")
# Fields a fork (:func:`fork`) keeps: the checkpointed policy, baseline and random state only
# mean something under them. Everything else (the evaluation protocol, q, ξ, λ, the NPG step,
# the batch size, the reward, ...) may change from the fork's first step on.
FORK_FIXED = ("task", "robot", "method", "expert", "seed", "horizon", "policy_hidden",
              "value_hidden", "scratch_init_log_std")
_SEED_HIGH = 2**31 - 1


def reaches(rate: float, threshold: float) -> bool:
    """``rate >= threshold``, compared at the three decimals the paper writes its thresholds
    with: q = 0.667 means 2/3, so 16 of 24 evaluation episodes (0.6667) reach it, while
    19 of 24 (0.792) still do not reach 0.8."""
    return round(float(rate), 3) >= threshold


@dataclass(frozen=True)
class TransferConfig(JsonConfig):
    """Everything a transfer run depends on; defaults are the paper's (table 5)."""

    ABSENT: ClassVar[dict[str, Any]] = {"bootstrap_time_limit": True, "final_confirm_episodes": 0}

    task: str = "door"
    robot: str = "sawyer"
    method: str = "deps"
    expert: str | None = None        # source policy: DAPG pickle or herd .npz (not for scratch)
    seed: int = 0
    # -- evolution (table 5) --
    xi: float = 0.03                 # evolution step ‖l‖₂, also the perturbation radius
    n_perturbations: int = 72        # n: deltas per Jacobian estimate (needs n ≥ D)
    lam: float = 1.0                 # λ: weight of the attraction to the target
    lambda1: float = 0.995           # λ₁: shrink ratio of the β window
    q: float = 0.667                 # success-rate threshold of a phase (and of line 5)
    target_success: float = 0.8      # success rate required on F(1) to finish
    # fresh episodes on F(1) that must reach target_success too once an evaluation has
    # (module docstring, "Evaluation protocol"); 0: the first such evaluation finishes
    final_confirm_episodes: int = 96
    initial_direction: str = "sphere"  # "sphere": line 3 of Algorithm 1; "target": along 1-α
    perturbation_mode: str = "flip"  # deltas leaving the box: "flip" or "clip" (deps.perturbed_alphas)
    jacobian_episodes: int = 1       # episodes per perturbed robot, averaged into ρ_i
    jacobian_deterministic: bool = True  # mean actions in Jacobian rollouts (less noise in ρ)
    jacobian_common_seeds: bool = True   # the same scenes for all n+1 robots (common random numbers)
    jacobian_fit_offset: bool = False    # deps.estimate_jacobian(fit_offset=...)
    jacobian_redraws: int = 0        # scene sets drawn again while all n+1 returns are equal
    revolver_step: str = "l2"        # "l2": ‖Δα‖₂ = ξ along 1 (λ → ∞); "scalar": a += ξ
    # -- policy optimisation (table 5) --
    batch_episodes: int = 12         # trajectories per NPG iteration
    horizon: int = HORIZON           # steps per episode; only tests shorten it
    step_size: float = 1e-4          # NPG normalised step
    gamma: float = 0.995
    gae_lambda: float = 0.97
    # False: the 200-step time limit ends the task, V(s_T) = 0 (herd_core.rl.npg.NPGConfig);
    # runs made before this setting bootstrapped there (ABSENT), which let their value
    # baseline run away late in the transfer (to -15,000 where returns lie in [-20, 1,300]).
    bootstrap_time_limit: bool = False
    policy_hidden: tuple[int, ...] = (32, 32)   # scratch policy
    value_hidden: tuple[int, ...] = (32, 32)    # value baseline
    scratch_init_log_std: float = 0.0
    # NPG keeps log_std at or above this after every update (mjrl's floor, the DAPG experts'
    # own). Raised in a fork, every action's exploration noise is lifted to it at once.
    min_log_std: float = -3.0
    # The robot arm controller's step limit (rad per env step; herd_core.control). It bounds
    # how fast the robot arm may follow the ADROIT arm command once the confinement opens; at
    # α = 0 the confinement holds the arm and it changes nothing.
    ik_max_step: float = DEFAULT_IK_MAX_STEP
    reward: str = "sparse"           # training reward; scratch may use "dense"
    # -- evaluation protocol --
    eval_episodes: int = 24
    eval_every: int = 5
    eval_on_batch_success: bool = True
    eval_deterministic: bool = True  # mean actions in evaluations; False: sampled, as trained
    # -- budget and runtime --
    max_iters: int | None = None     # NPG iterations in total; None: until finished
    workers: int = 2
    envs_per_worker: int = 4

    def __post_init__(self) -> None:
        # tuples survive a JSON round trip as lists; normalise so equality still holds
        object.__setattr__(self, "policy_hidden", tuple(int(h) for h in self.policy_hidden))
        object.__setattr__(self, "value_hidden", tuple(int(h) for h in self.value_hidden))
        self.validate()

    def validate(self, alpha_dim: int | None = None) -> None:
        """ValueError for any setting the loop cannot run; ``alpha_dim`` adds the n ≥ D check."""
        def need(ok: bool, message: str) -> None:
            if not ok:
                raise ValueError(message)

        need(self.method in METHODS, f"unknown method {self.method!r}; valid: {', '.join(METHODS)}")
        need(self.reward in REWARDS, f"unknown reward {self.reward!r}; valid: {', '.join(REWARDS)}")
        need(self.revolver_step in REVOLVER_STEPS,
             f"revolver_step must be one of {REVOLVER_STEPS}, got {self.revolver_step!r}")
        need(self.initial_direction in INITIAL_DIRECTIONS,
             f"initial_direction must be one of {INITIAL_DIRECTIONS}, got {self.initial_direction!r}")
        need(self.perturbation_mode in ("flip", "clip"),
             f"perturbation_mode must be 'flip' or 'clip', got {self.perturbation_mode!r}")
        # ξ < 1/2 keeps a flipped perturbation inside the box (deps.perturbed_alphas)
        need(np.isfinite(self.xi) and 0 < self.xi < 0.5, f"xi must lie in (0, 0.5), got {self.xi}")
        need(0 < self.q <= 1, f"q must lie in (0, 1], got {self.q}")
        need(0 < self.target_success <= 1,
             f"target_success must lie in (0, 1], got {self.target_success}")
        need(self.lam >= 0, f"lam must be >= 0, got {self.lam}")
        need(0 < self.lambda1 < 1, f"lambda1 must lie in (0, 1), got {self.lambda1}")
        need(self.n_perturbations >= 1, f"n_perturbations must be >= 1, got {self.n_perturbations}")
        need(self.jacobian_episodes >= 1, "jacobian_episodes must be >= 1")
        need(self.jacobian_redraws >= 0, f"jacobian_redraws must be >= 0, got {self.jacobian_redraws}")
        need(self.batch_episodes >= 1, f"batch_episodes must be >= 1, got {self.batch_episodes}")
        need(1 <= self.horizon <= HORIZON, f"horizon must be in 1..{HORIZON}, got {self.horizon}")
        need(self.step_size > 0, f"step_size must be > 0, got {self.step_size}")
        need(bool(np.isfinite(self.min_log_std)) and self.min_log_std <= 0,
             f"min_log_std must be a finite number <= 0 (std <= 1), got {self.min_log_std}")
        check_ik_max_step(self.ik_max_step)   # the controller's own rule
        need(0 <= self.gamma <= 1 and 0 <= self.gae_lambda <= 1, "gamma and gae_lambda must lie in [0, 1]")
        need(len(self.policy_hidden) >= 1 and min(self.policy_hidden) >= 1, "bad policy_hidden")
        need(len(self.value_hidden) >= 1 and min(self.value_hidden) >= 1, "bad value_hidden")
        need(self.eval_episodes >= 1, f"eval_episodes must be >= 1, got {self.eval_episodes}")
        need(self.final_confirm_episodes >= 0,
             f"final_confirm_episodes must be >= 0, got {self.final_confirm_episodes}")
        need(self.eval_every >= 1, f"eval_every must be >= 1, got {self.eval_every}")
        need(self.max_iters is None or self.max_iters >= 0, "max_iters must be >= 0 or None")
        need(self.workers >= 0 and self.envs_per_worker >= 1, "need workers >= 0, envs_per_worker >= 1")
        need(self.seed >= 0, f"seed must be >= 0, got {self.seed}")
        need(self.method == "scratch" or self.expert is not None,
             f"method {self.method!r} needs an expert policy (expert=PATH)")
        if alpha_dim is not None and self.method == "deps":
            need(self.n_perturbations >= alpha_dim,
                 f"n_perturbations = {self.n_perturbations} < D = {alpha_dim}: the least-squares "
                 f"Jacobian needs at least as many perturbations as evolution parameters")


@dataclass(frozen=True)
class TransferResult:
    status: str               # "done" (target_success reached on F(1)) or "max_iters"
    alpha: np.ndarray
    policy: GaussianMLPPolicy
    success_rate: float | None  # the last evaluation's success rate
    sim_episodes: int
    env_steps: int
    train_iters: int
    evaluations: int
    phases: int               # phases finished (the final one included once done)
    steps: int                # loop steps (= metrics.jsonl lines)
    wall_time: float
    run_dir: Path | None


class SamplerLike(Protocol):
    """What the loop needs from a sampler (:class:`herd_core.sampler.Sampler`, or a fake)."""

    @property
    def obs_dim(self) -> int: ...

    @property
    def act_dim(self) -> int: ...

    @property
    def alpha_dim(self) -> int: ...

    def sample(self, policy: GaussianMLPPolicy, alphas: np.ndarray, seeds: np.ndarray,
               deterministic: bool = False, reward: str = "sparse", *,
               horizon: int = HORIZON) -> Batch: ...

    def close(self) -> None: ...


class _SamplerOnDemand:
    """Starts the real sampler at the first episode asked of it.

    Resuming a finished (or out-of-budget) run simulates nothing, so it should not pay for
    starting worker processes (about 1.7 s) only to stop them again.
    """

    def __init__(self, make: Callable[[], SamplerLike], alpha_dim: int, obs_dim: int,
                 act_dim: int) -> None:
        self._make, self._sampler = make, None
        self.alpha_dim, self.obs_dim, self.act_dim = alpha_dim, obs_dim, act_dim

    @property
    def started(self) -> bool:
        return self._sampler is not None

    def sample(self, policy: GaussianMLPPolicy, alphas: np.ndarray, seeds: np.ndarray,
               deterministic: bool = False, reward: str = "sparse", *,
               horizon: int = HORIZON) -> Batch:
        if self._sampler is None:
            sampler = self._make()
            got = (sampler.alpha_dim, sampler.obs_dim, sampler.act_dim)
            want = (self.alpha_dim, self.obs_dim, self.act_dim)
            if got != want:
                sampler.close()
                raise ValueError(f"sampler has (D, obs, act) = {got}, the task and evolution "
                                 f"space need {want}")
            self._sampler = sampler
        return self._sampler.sample(policy, alphas, seeds, deterministic, reward,
                                    horizon=horizon)

    def close(self) -> None:
        if self._sampler is not None:
            self._sampler.close()


def load_policy(path: str | Path) -> GaussianMLPPolicy:
    """A herd ``.npz`` policy, or a DAPG pickle (restricted unpickler, no code runs)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"policy file not found: {path}")
    if path.suffix == ".npz":
        return GaussianMLPPolicy.load(path)
    from herd_core.dapg_pickle import load_dapg_policy

    return load_dapg_policy(path)


def alpha_dim(task: str, robot: str) -> int:
    """D of (task, robot), from the evolution space; builds the assembly, simulates nothing."""
    from herd_core.assembly.model import evolution_space

    return int(evolution_space(robot, task).dim)


# -- the loop ------------------------------------------------------------------------------------
class _Loop:
    """One run's state and step functions; ``state`` is exactly what a checkpoint holds."""

    def __init__(self, cfg: TransferConfig, sampler: SamplerLike, run: RunDir | None,
                 progress: Callable[[dict], None] | None) -> None:
        from herd_core.rl.npg import NPGConfig  # torch, needed only once training starts

        self.cfg, self.sampler, self.run, self.progress = cfg, sampler, run, progress
        self.D = sampler.alpha_dim
        self.npg_base = NPGConfig(gamma=cfg.gamma, gae_lambda=cfg.gae_lambda,
                                  step_size=cfg.step_size,
                                  bootstrap_time_limit=cfg.bootstrap_time_limit)
        self.session_start = time.perf_counter()
        self.wall_offset = 0.0

    # state ---------------------------------------------------------------------------------
    def fresh(self, policy: GaussianMLPPolicy) -> None:
        from herd_core.rl.baseline import BaselineConfig, MLPBaseline

        cfg = self.cfg
        self.rng = np.random.default_rng(cfg.seed)
        self.policy = policy
        self.baseline = MLPBaseline(policy.obs_dim, BaselineConfig(hidden_sizes=cfg.value_hidden),
                                    seed=int(self.rng.integers(_SEED_HIGH)))
        ones = np.ones(self.D)
        if cfg.method == "scratch":
            alpha, stage = ones.copy(), "final_train"
        else:
            alpha, stage = np.zeros(self.D), "phase_start"
        if cfg.method == "deps" and cfg.initial_direction == "sphere":
            direction = sample_sphere(self.rng, 1, self.D, cfg.xi)[0]      # line 3
        else:
            direction = ones / np.linalg.norm(ones) * cfg.xi
        self.s: dict[str, Any] = dict(
            stage=stage, phase=0, e=0, step=0, alpha=alpha, l=direction,
            target=ones.copy() if cfg.method == "scratch" else None,
            sim_episodes=0, env_steps=0, train_iters=0, evaluations=0,
            last_success_rate=None, metrics_bytes=0, wall_time=0.0,
            phase_start_counts=None, phase_record=None)

    def restore(self, state: dict, policy: GaussianMLPPolicy, baseline: dict) -> None:
        from herd_core.rl.baseline import MLPBaseline

        s = dict(state)
        self.rng = rng_from_state(s.pop("rng"))
        for k in ("format", "policy", "baseline"):
            s.pop(k, None)
        for k in ("alpha", "l", "target"):
            if s.get(k) is not None:
                s[k] = np.asarray(s[k], dtype=np.float64)
        self.s = s
        self.policy = policy
        self.baseline = MLPBaseline.from_state_dict(baseline)
        self.wall_offset = float(s["wall_time"])

    def wall(self) -> float:
        return self.wall_offset + time.perf_counter() - self.session_start

    def commit(self, record: dict) -> None:
        """Finish a step: metrics line, then checkpoint (the commit), then progress."""
        s = self.s
        record = {"step": s["step"], **record,
                  "sim_episodes": s["sim_episodes"], "env_steps": s["env_steps"],
                  "train_iters": s["train_iters"], "evaluations": s["evaluations"],
                  "wall_time": round(wall := self.wall(), 3)}
        s["step"] += 1
        s["wall_time"] = wall
        if self.run is not None:
            s["metrics_bytes"] = self.run.append_metric(record)
            state = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in s.items()}
            state["rng"] = rng_state(self.rng)
            self.run.save_checkpoint(s["step"], state, self.policy, self.baseline.state_dict())
        if self.progress is not None:
            self.progress(record)

    # simulation ----------------------------------------------------------------------------
    def seeds(self, n: int) -> np.ndarray:
        return self.rng.integers(0, _SEED_HIGH, size=n)

    def simulate(self, alphas: np.ndarray, seeds: np.ndarray, deterministic: bool) -> Batch:
        batch = self.sampler.sample(self.policy, alphas, seeds, deterministic, self.cfg.reward,
                                    horizon=self.cfg.horizon)
        self.s["sim_episodes"] += batch.episodes
        self.s["env_steps"] += batch.env_steps
        return batch

    def evaluate(self, alpha: np.ndarray, episodes: int | None = None) -> float:
        n = self.cfg.eval_episodes if episodes is None else episodes
        batch = self.simulate(np.tile(alpha, (n, 1)), self.seeds(n),
                              deterministic=self.cfg.eval_deterministic)
        self.s["evaluations"] += 1
        self.s["last_success_rate"] = batch.success_rate
        return batch.success_rate

    def base_record(self, kind: str) -> dict:
        a = self.s["alpha"]
        return {"kind": kind, "phase": self.s["phase"], "e": self.s["e"], "alpha": a.tolist(),
                "alpha_progress": alpha_progress(a),
                "alpha_mean": float(a.mean()), "success_rate": None,
                "batch_success_rate": None}

    # phases --------------------------------------------------------------------------------
    def open_phase(self, target: np.ndarray, counts: dict | None = None, **info: Any) -> None:
        """Start training towards ``target``; ``counts``: the counters when the phase began
        (before its check and Jacobian), so that the phase's cost includes them."""
        s = self.s
        s["target"] = target
        s["e"] = 0
        s["phase_start_counts"] = counts or {k: s[k] for k in ("sim_episodes", "env_steps",
                                                                "train_iters")}
        s["phase_record"] = {"phase": s["phase"], "method": self.cfg.method,
                             "alpha_start": s["alpha"].tolist(), "l": s["l"].tolist(),
                             "target": target.tolist(), "status": "training", **info}
        if self.run is not None:
            self.run.write_phase(s["phase"], s["phase_record"])

    def close_phase(self, **info: Any) -> None:
        s = self.s
        rec = dict(s["phase_record"] or {"phase": s["phase"], "method": self.cfg.method,
                                         "alpha_start": s["alpha"].tolist()})
        start = s["phase_start_counts"] or {k: s[k] for k in ("sim_episodes", "env_steps",
                                                              "train_iters")}
        rec.update(info)
        rec.update(status="done", alpha_end=s["target"].tolist(),
                   **{f"{k}_used": s[k] - start[k] for k in ("sim_episodes", "env_steps",
                                                             "train_iters")})
        if self.run is not None:
            self.run.write_phase(s["phase"], rec, self.policy)
        s["alpha"] = s["target"].copy()
        s["phase"] += 1
        s["e"] = 0
        s["phase_record"] = s["phase_start_counts"] = None
        s["stage"] = "final_start" if np.all(s["alpha"] == 1.0) else "phase_start"

    # steps ---------------------------------------------------------------------------------
    def step_phase_start(self) -> None:
        cfg, s = self.cfg, self.s
        alpha = s["alpha"]
        if cfg.method == "revolver":
            if cfg.revolver_step == "scalar":
                step = np.minimum(alpha + cfg.xi, 1.0) - alpha
            else:
                step = step_direction(np.zeros(self.D), alpha, np.inf, cfg.xi)
            s["l"] = step
            self.open_phase(next_alpha(alpha, step))
            s["stage"] = "train"
            return                       # opening a phase simulates nothing: no record
        target = next_alpha(alpha, s["l"])
        if np.array_equal(target, alpha):
            s["stage"] = "jacobian"      # l cannot move α any more (see module docstring)
            return
        counts = {k: s[k] for k in ("sim_episodes", "env_steps", "train_iters")}
        rate = self.evaluate(target)     # line 5
        record = self.base_record("check") | {"success_rate": rate, "threshold": cfg.q,
                                              "check_target": target.tolist()}
        if reaches(rate, cfg.q):
            s["phase_start_counts"] = counts
            s["phase_record"] = {"phase": s["phase"], "method": cfg.method,
                                 "alpha_start": alpha.tolist(), "l": s["l"].tolist(),
                                 "target": target.tolist(), "skipped": True,
                                 "check_success_rate": rate}
            s["target"] = target
            self.close_phase()
        else:
            s["stage"] = "jacobian"
            s["check_success_rate"] = rate
            s["check_counts"] = counts
        self.commit(record)

    def step_jacobian(self) -> None:
        cfg, s = self.cfg, self.s
        alpha = s["alpha"]
        counts = s.pop("check_counts", None) or {k: s[k] for k in ("sim_episodes", "env_steps",
                                                                   "train_iters")}
        deltas = sample_sphere(self.rng, cfg.n_perturbations, self.D, cfg.xi)
        mode = "clip" if cfg.perturbation_mode == "clip" else "flip"
        robots, used = perturbed_alphas(alpha, deltas, mode)
        robots = np.vstack([alpha[None], robots])        # δ₀ = 0 first
        rho, batches = jacobian_returns(
            lambda a, seeds: self.simulate(a, seeds, cfg.jacobian_deterministic), self.seeds,
            robots, cfg.jacobian_episodes, cfg.jacobian_redraws, cfg.jacobian_common_seeds)
        draws = len(batches)
        successes = sum(int(b.successes.sum()) for b in batches)
        J = estimate_jacobian(used, rho[1:], float(rho[0]), fit_offset=cfg.jacobian_fit_offset)
        s["l"] = step_direction(J, alpha, cfg.lam, cfg.xi)
        check = s.pop("check_success_rate", None)
        redrawn = {"jacobian_draws": draws} if cfg.jacobian_redraws else {}
        self.open_phase(next_alpha(alpha, s["l"]), counts, J=J.tolist(), jacobian_rho=rho.tolist(),
                        jacobian_deltas=used.tolist(), check_success_rate=check, skipped=False,
                        **redrawn)
        s["stage"] = "train"
        self.commit(self.base_record("jacobian") | redrawn | {
            "batch_success_rate": successes / sum(b.episodes for b in batches), "jacobian_rho0": float(rho[0]),
            "jacobian_rho_mean": float(rho.mean()), "J_norm": float(np.linalg.norm(J)),
            "l": s["l"].tolist()})

    def step_final_start(self) -> None:
        s = self.s
        s["l"] = np.zeros(self.D)
        self.open_phase(np.ones(self.D), final=True)   # counts its check's episodes too
        rate = self.evaluate(s["target"])
        record = self.base_record("final_check") | {"success_rate": rate,
                                                    "threshold": self.cfg.target_success}
        s["phase_record"]["check_success_rate"] = rate
        if reaches(rate, self.cfg.target_success):
            self.final_reached(rate)
        else:
            s["stage"] = "final_train"
        self.commit(record)

    def final_reached(self, rate: float) -> None:
        """An evaluation on F(1) reached target_success: confirm it, or finish."""
        if self.cfg.final_confirm_episodes:
            self.s["stage"] = "final_confirm"
        else:
            self.finish(rate)

    def finish(self, rate: float) -> None:
        s = self.s
        if s["e"] == 0:
            s["phase_record"]["skipped"] = True    # accepted with no training on F(1)
        self.close_phase(final_success_rate=rate)
        s["stage"] = "done"

    def step_final_confirm(self) -> None:
        cfg, s = self.cfg, self.s
        n = cfg.final_confirm_episodes
        rate = self.evaluate(s["target"], n)
        s["phase_record"].setdefault("confirm_success_rates", []).append(rate)
        record = self.base_record("final_confirm") | {"success_rate": rate, "episodes": n,
                                                      "threshold": cfg.target_success}
        if reaches(rate, cfg.target_success):
            self.finish(rate)
        else:
            s["stage"] = "final_train"
        self.commit(record)

    def step_train(self, final: bool) -> None:
        from herd_core.rl.iteration import npg_iteration

        cfg, s = self.cfg, self.s
        n = cfg.batch_episodes
        if final:
            if s["phase_record"] is None:
                s["l"] = np.zeros(self.D)
                self.open_phase(np.ones(self.D), final=True)
            robots = np.ones((n, self.D))
            threshold = cfg.target_success
        else:
            beta = beta_schedule(self.rng, s["e"], cfg.lambda1, size=n)
            robots = np.clip(s["alpha"] + beta[:, None] * s["l"], 0.0, 1.0)
            threshold = cfg.q
        batch = self.simulate(robots, self.seeds(n), deterministic=False)
        t0 = time.perf_counter()
        npg_cfg = dataclasses.replace(self.npg_base, seed=s["train_iters"])
        update = npg_iteration(self.policy, self.baseline, batch, npg_cfg,
                               fit_seed=int(self.rng.integers(_SEED_HIGH)))
        self.policy, stats, fit = update.policy, update.stats, update.fit
        update_time = time.perf_counter() - t0
        s["e"] += 1
        s["train_iters"] += 1
        rate = None
        if s["e"] % cfg.eval_every == 0 or (cfg.eval_on_batch_success
                                            and reaches(batch.success_rate, threshold)):
            rate = self.evaluate(s["target"])
        record = self.base_record("final_train" if final else "train") | {
            "success_rate": rate, "batch_success_rate": batch.success_rate,
            "batch_return": float(batch.returns.mean()), "threshold": threshold,
            "kl": stats.kl, "grad_norm": stats.grad_norm, "npg_stepped": stats.stepped,
            "vf_mse_before": fit["mse_before"], "vf_mse_after": fit["mse_after"],
            "sample_time": round(batch.wall_time, 4), "update_time": round(update_time, 4)}
        if rate is not None and reaches(rate, threshold):
            if final:
                self.final_reached(rate)
            else:
                self.close_phase(success_rate=rate)
        self.commit(record)

    def result(self, status: str) -> TransferResult:
        s = self.s
        return TransferResult(status=status, alpha=s["alpha"].copy(), policy=self.policy,
                              success_rate=s["last_success_rate"],
                              sim_episodes=s["sim_episodes"], env_steps=s["env_steps"],
                              train_iters=s["train_iters"], evaluations=s["evaluations"],
                              # the last committed step's time: resuming a finished run
                              # must not count its start-up as run time
                              phases=s["phase"], steps=s["step"], wall_time=float(s["wall_time"]),
                              run_dir=self.run.path if self.run else None)

    def loop(self) -> TransferResult:
        cfg = self.cfg
        while True:
            stage = self.s["stage"]
            if stage == "done":
                return self.result("done")
            # Stopping leaves the state as it is, so a resume with a larger budget continues
            # exactly as a run that had the larger budget from the start.
            if cfg.max_iters is not None and self.s["train_iters"] >= cfg.max_iters:
                return self.result("max_iters")
            if stage == "phase_start":
                self.step_phase_start()
            elif stage == "jacobian":
                self.step_jacobian()
            elif stage == "train":
                self.step_train(final=False)
            elif stage == "final_start":
                if cfg.method == "scratch":
                    self.s["stage"] = "final_train"
                else:
                    self.step_final_start()
            elif stage == "final_train":
                self.step_train(final=True)
            elif stage == "final_confirm":
                self.step_final_confirm()
            else:
                raise RuntimeError(f"corrupt loop state: unknown stage {stage!r}")


def _resolved(cfg: TransferConfig) -> dict[str, Any]:
    """The config as config.json stores it: the expert path made absolute."""
    d = cfg.to_json()
    if d["expert"] is not None:
        d["expert"] = str(Path(d["expert"]).resolve())
    return d


def _check_resume(run: RunDir, cfg: TransferConfig) -> None:
    asked = _resolved(cfg)
    run.check_matches(asked, ("task", "robot", "method"))
    moved = run.placement_change()
    if moved:
        raise ValueError(f"{moved}: its policy and phases belong to the robots it recorded. "
                         "Resume it with the herd that made it, branch it onto these robots "
                         "(herd fork, which records the move), or start a new run")
    saved = run.config()
    saved.pop("alpha_dim", None)
    diff = TransferConfig.changed_settings(saved, asked, RUNTIME_FIELDS)
    if diff:
        raise ValueError(f"{run.path}: cannot resume with different settings ({', '.join(diff)}); "
                         f"only {', '.join(RUNTIME_FIELDS)} may change")


def with_log_std_floor(policy: GaussianMLPPolicy, floor: float) -> GaussianMLPPolicy:
    """``policy`` with NPG's clamp at ``floor``, its log_std lifted to it where below. A
    policy that already has that floor is returned as it is (the DAPG expert stays the
    expert bit for bit)."""
    if policy.min_log_std == floor:
        return policy
    policy.min_log_std = float(floor)
    policy.log_std = np.maximum(policy.log_std, floor)
    return policy


def fork(parent: str | Path, out: str | Path, *, log_std_shift: float = 0.0,
         **changes: Any) -> RunDir:
    """Branch the stopped run ``parent`` at its last checkpoint into the new folder ``out``,
    with ``changes`` to its settings (``eval_deterministic=False``, ``q=0.6``, ...): resuming
    ``out`` goes on from the parent's last step under the new settings, and the parent is only
    read, so both can go on side by side. A finished parent's fork starts a new final phase
    on F(1) (``final_start``: a fresh final check under the fork's settings, then training
    until they are met); fork.json records it as ``stage`` done → final_start.

    The fork keeps the parent's history (metrics up to the checkpoint, every phase, the
    checkpoint), so its counts of episodes, iterations and run time include what the parent
    spent to get there; ``out/fork.json`` says from where, at which step, and what changed.
    Settings in :data:`FORK_FIXED` cannot change; every other value is checked as a new run's
    would be, before anything is written. A new ``reward`` changes the returns that NPG, the
    value baseline and DEPS's Jacobian see from the fork's first step on; the baseline carries
    over and refits to them, and success (evaluations, phase ends) is counted as before.

    ``log_std_shift`` (≤ 0) is not a setting but a one-time change of the policy the fork
    starts from: every action's log_std moves by it, down to the fork's ``min_log_std``. Under
    the sparse reward a training batch of the policy's sampled actions may hold no success at
    all while its mean actions pass the evaluations (reference_runs/FINDINGS.md, "Why the
    training batches see few successes early"); NPG then has
    no signal to shrink the noise by itself. fork.json records it as ``log_std_shift``."""
    log_std_shift = float(log_std_shift)
    if not (math.isfinite(log_std_shift) and log_std_shift <= 0.0):
        raise ValueError(f"log_std_shift must be a finite number <= 0, got {log_std_shift}")
    src = RunDir.read_only(parent)
    saved = src.config()
    alpha_dim_saved = saved.pop("alpha_dim", None)
    names = {f.name for f in dataclasses.fields(TransferConfig)}
    unknown = sorted(set(changes) - names)
    if unknown:
        raise ValueError(f"unknown settings: {', '.join(unknown)}")
    fixed = sorted(set(changes) & set(FORK_FIXED))
    if fixed:
        raise ValueError(f"a fork keeps {', '.join(fixed)} (the checkpoint's policy and random "
                         "state depend on them); start a new run to change them")
    base = TransferConfig.from_json(saved)
    cfg = base.replace(**changes)          # validates every value
    cfg.validate(alpha_dim_saved)
    new_json = cfg.to_json()
    old_json = base.to_json()
    changed = {k: (old_json[k], new_json[k]) for k in changes if old_json[k] != new_json[k]}
    config = {**saved, **{k: new_json[k] for k in changed}}
    if alpha_dim_saved is not None:
        config["alpha_dim"] = alpha_dim_saved
    # the fork runs on this herd's robots: a parent made on others gets the move recorded
    from herd_core.assembly.placement import base_pose_record

    moved = src.placement_moved()
    if moved is not None:
        changed["placement"] = (placement_text(moved[0]), placement_text(moved[1]))
    def quieter(policy: GaussianMLPPolicy) -> GaussianMLPPolicy:
        policy.log_std = np.maximum(policy.log_std + log_std_shift, cfg.min_log_std)
        return policy

    if log_std_shift != 0.0:
        changed["log_std_shift"] = (0.0, log_std_shift)
    def reopen(state: dict[str, Any]) -> dict[str, Any]:
        if state.get("stage") != "done":
            raise ValueError(f"{src.path} has a result.json but its checkpoint is at stage "
                             f"{state.get('stage')!r}, not 'done': the run folder was modified")
        return {**state, "stage": "final_start"}

    finished = (src.path / "result.json").is_file()
    if finished:
        changed["stage"] = ("done", "final_start")
    return src.branch(out, config, changed, base_pose_record(cfg.task, cfg.robot),
                      quieter if log_std_shift != 0.0 else None, reopen if finished else None)


def run(config: TransferConfig, out_dir: str | Path | None = None, *, resume: bool = False,
        progress: Callable[[dict], None] | None = None,
        sampler_factory: Callable[[TransferConfig], SamplerLike] | None = None
        ) -> TransferResult:
    """Run (or with ``resume=True`` continue) a transfer; returns when finished or out of budget.

    ``out_dir=None`` keeps nothing on disk (no resume). ``sampler_factory`` replaces the real
    :class:`herd_core.sampler.Sampler` (tests). Every configuration or file error is raised
    before the first episode is simulated.
    """
    with contextlib.ExitStack() as stack:
        return _run(config, out_dir, resume, progress, sampler_factory, stack)


def _run(cfg: TransferConfig, out_dir: str | Path | None, resume: bool,
         progress: Callable[[dict], None] | None,
         sampler_factory: Callable[[TransferConfig], SamplerLike] | None,
         stack: contextlib.ExitStack) -> TransferResult:
    cfg.validate()
    run_dir: RunDir | None = None
    checkpoint = None
    if out_dir is not None and resume and (Path(out_dir) / "config.json").is_file():
        run_dir = RunDir.open(out_dir)
        _check_resume(run_dir, cfg)
        stack.enter_context(run_dir.lock())
        checkpoint = run_dir.load_checkpoint()
    D = alpha_dim(cfg.task, cfg.robot)
    cfg.validate(D)
    expert = None
    if checkpoint is None and cfg.method != "scratch":
        expert = load_policy(cfg.expert)   # type: ignore[arg-type]  (validate() ensured a path)
    from herd_core.tasks import make_task

    task = make_task(cfg.task)
    if expert is not None:
        if (expert.obs_dim, expert.act_dim) != (task.obs_dim, task.act_dim):
            raise ValueError(f"expert maps {expert.obs_dim} -> {expert.act_dim} but {cfg.task} "
                             f"needs {task.obs_dim} -> {task.act_dim}")
    if out_dir is not None and run_dir is None:
        from herd_core.assembly.placement import base_pose_record

        run_dir = RunDir.create(out_dir, {**_resolved(cfg), "alpha_dim": D},
                                base_pose_record(cfg.task, cfg.robot))
        stack.enter_context(run_dir.lock())

    if sampler_factory is None:
        from herd_core.sampler import Sampler

        def start() -> SamplerLike:
            return Sampler(cfg.task, cfg.robot, workers=cfg.workers, seed=cfg.seed,
                           envs_per_worker=cfg.envs_per_worker, ik_max_step=cfg.ik_max_step)
    else:
        def start() -> SamplerLike:
            return sampler_factory(cfg)
    sampler = _SamplerOnDemand(start, D, task.obs_dim, task.act_dim)
    try:
        loop = _Loop(cfg, sampler, run_dir, progress)
        if checkpoint is not None:
            state, policy, baseline = checkpoint
            run_dir.truncate_metrics(int(state["metrics_bytes"]))   # type: ignore[union-attr]
            loop.restore(state, with_log_std_floor(policy, cfg.min_log_std), baseline)
        else:
            if run_dir is not None:
                run_dir.truncate_metrics(0)
            if cfg.method == "scratch":
                policy = GaussianMLPPolicy.random(
                    sampler.obs_dim, sampler.act_dim, cfg.policy_hidden,
                    seed=int(np.random.default_rng([cfg.seed, 1]).integers(_SEED_HIGH)),
                    init_log_std=cfg.scratch_init_log_std)
            else:
                assert expert is not None  # loaded above for every method but scratch
                policy = expert
            loop.fresh(with_log_std_floor(policy.copy(), cfg.min_log_std))
        result = loop.loop()
    finally:
        sampler.close()
    if run_dir is not None and result.status == "done":
        run_dir.write_result({
            "status": result.status, "alpha": result.alpha.tolist(),
            "success_rate": result.success_rate, "sim_episodes": result.sim_episodes,
            "env_steps": result.env_steps, "train_iters": result.train_iters,
            "evaluations": result.evaluations, "phases": result.phases, "steps": result.steps,
            "wall_time": result.wall_time}, result.policy)
    return result
