"""Behaviour cloning and DAPG (Rajeswaran et al., RSS 2018), the source-robot expert's recipe.

HERD §3.1 / §5.1: the expert on the dexterous ADROIT hand is trained with DAPG from the
CyberGlove demonstrations. Two stages, following hand_dapg's ``dapg/examples/job_script.py``
and mjrl's ``algos/behavior_cloning.py`` / ``algos/dapg.py``:

1. **Behaviour cloning** (:func:`behaviour_clone`). The policy's input/output normalisation is
   taken from the demonstrations (``in_shift, in_scale`` = mean/std of the observations,
   ``out_shift, out_scale`` = mean/std of the actions; mjrl ``compute_transformations``), its
   ``log_std`` is set to ``log(out_scale)`` (mjrl ``set_variance_with_data``: explore about as
   widely as the humans varied), then the mean is fitted to the demo actions by minibatch Adam
   on the MSE (job_script: 5 epochs, batch 32, lr 1e-3). The actions are the stored, unclipped
   ones, as in DAPG.

2. **DAPG** (:func:`dapg_update`): an NPG step (:func:`herd_core.rl.npg.npg_update`) whose
   gradient is the policy gradient on the RL batch *plus* a behaviour-cloning term on the
   demonstrations (DAPG paper, eq. 6)::

       g = 1/N Σ_{(s,a) ∈ batch} Â(s,a) ∇ log π(a|s)  +  1/N Σ_{(s,a) ∈ demos} w_k ∇ log π(a|s)
       w_k = λ₀ · λ₁^k · scale

   where Â are the whitened advantages, N the RL batch size (mjrl's ``sample_coef`` trick: both
   sums share the RL batch's normaliser), k the DAPG iteration (0, 1, ...) and ``scale``:

   * ``"max_advantage"`` (default, the paper): max Â over the batch, so the demo weight is
     relative to the best action the policy itself found; λ₀ = 0.1, λ₁ = 0.95 (paper §5).
   * ``"unit"`` (mjrl's code): scale = 1, i.e. relative to advantages of unit spread (mjrl whitens
     the advantages and divides by their std once more); hand_dapg's example config then uses
     λ₀ = 0.01.

   Measured on door (MuJoCo 4, 25 glove demos, 200 episodes per iteration): the paper's
   weighting makes the demo term dominate. The dense reward's success bonuses give the whitened
   advantages a heavy tail (max Â ≈ 12-33 once a few episodes move the door), so w_k ≈ 0.7-2.4
   and |g_demo| ≈ 3-10 |g_RL|; the batch return stayed flat (-56 → -54) over 14 iterations.
   With mjrl's weighting (``scale="unit"``, λ₀ = 0.01) the RL term leads: the return rose
   from -56 to +745 by iteration 50 and +2946 by iteration 150, and the policy reached 86 %
   (100 iterations) and 99 % (150 iterations) over the 100-episode protocol (BC alone: 0 %).
   ``herd expert`` keeps the paper's values as defaults (documented, and what DAPG specifies);
   pass ``--demo-scale unit --lam0 0.01`` for mjrl's.

   The Fisher matrix is that of the RL batch only (as in mjrl), and the step is normalised:
   θ ← θ + sqrt(δ / gᵀF⁻¹g) F⁻¹g with δ = ``step_size`` (0.05 in hand_dapg's DAPG config;
   HERD's transfer uses 1e-4, a much smaller step for fine-tuning across robots).

Everything here is deterministic given its inputs and seeds (float64 torch, numpy generators;
no global RNG), for a fixed torch thread count.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from herd_core.demos.glove import GloveDemo
from herd_core.policy import GaussianMLPPolicy

DEMO_SCALES = ("max_advantage", "unit")
# A demo observation dimension whose std is below this is treated as constant: its scale
# becomes 1 instead of ~0, which DAPG would turn into a 1e8 gain on whatever the dimension does
# in rollouts (only happens with degenerate demo files; the door demos have none).
_CONSTANT_STD = 1e-6


@dataclass(frozen=True)
class BCConfig:
    """Behaviour cloning settings; defaults are hand_dapg's ``dapg.txt`` (bc_* keys)."""

    epochs: int = 5                  # bc_epochs
    batch_size: int = 32             # bc_batch_size
    lr: float = 1e-3                 # bc_learn_rate (Adam)
    hidden_sizes: tuple[int, ...] = (32, 32)   # policy_size
    min_log_std: float = -3.0        # mjrl MLP's clamp

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden_sizes", tuple(int(h) for h in self.hidden_sizes))
        self.validate()

    def validate(self) -> None:
        if not (isinstance(self.epochs, int) and self.epochs >= 0):
            raise ValueError(f"bc epochs must be an integer >= 0, got {self.epochs!r}")
        if not (isinstance(self.batch_size, int) and self.batch_size >= 1):
            raise ValueError(f"bc batch_size must be an integer >= 1, got {self.batch_size!r}")
        if not (np.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"bc lr must be > 0, got {self.lr!r}")
        if not self.hidden_sizes or min(self.hidden_sizes) < 1:
            raise ValueError(f"hidden_sizes must be positive layer widths, got {self.hidden_sizes}")


@dataclass(frozen=True)
class DAPGWeights:
    """The demo term's weight schedule w_k = λ₀ · λ₁^k · scale (module docstring)."""

    lam0: float = 0.1                # λ₀, DAPG paper §5
    lam1: float = 0.95               # λ₁, DAPG paper §5 and hand_dapg's config
    scale: str = "max_advantage"     # "max_advantage" (paper) or "unit" (mjrl code)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.lam0) and self.lam0 >= 0):
            raise ValueError(f"lam0 must be >= 0, got {self.lam0!r}")
        if not (0 <= self.lam1 <= 1):
            raise ValueError(f"lam1 must lie in [0, 1], got {self.lam1!r}")
        if self.scale not in DEMO_SCALES:
            raise ValueError(f"demo weight scale must be one of {DEMO_SCALES}, got {self.scale!r}")

    def weight(self, iteration: int, whitened_adv: np.ndarray) -> float:
        """w_k for DAPG iteration ``iteration`` (k = 0, 1, ...) given the batch's whitened Â."""
        if iteration < 0:
            raise ValueError(f"iteration must be >= 0, got {iteration}")
        if self.lam0 == 0:
            return 0.0
        scale = 1.0
        if self.scale == "max_advantage":
            # The paper's max over the batch; clamped at 0 so that the demo term never turns into
            # *un*-learning the demonstrations (a whitened batch always has max Â > 0 unless all
            # advantages are equal, where the max is 0 and the demo term vanishes too).
            scale = max(float(np.max(whitened_adv)), 0.0)
        return float(self.lam0 * self.lam1 ** iteration * scale)


# -- demonstrations as training data --------------------------------------------------------------
def demo_arrays(demos: Sequence[GloveDemo]) -> tuple[np.ndarray, np.ndarray]:
    """All (observation, action) pairs of the demonstrations, concatenated in file order."""
    if not demos:
        raise ValueError("need at least one demonstration")
    obs = np.concatenate([d.observations for d in demos]).astype(np.float64)
    act = np.concatenate([d.actions for d in demos]).astype(np.float64)
    return obs, act


def demo_transformations(obs: np.ndarray, act: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(in_shift, in_scale, out_shift, out_scale): means and (population) stds, as mjrl's BC.

    A constant dimension gets scale 1 (see ``_CONSTANT_STD``); its shift still centres it.
    """
    in_shift, in_scale = obs.mean(axis=0), obs.std(axis=0)
    out_shift, out_scale = act.mean(axis=0), act.std(axis=0)
    in_scale = np.where(in_scale < _CONSTANT_STD, 1.0, in_scale)
    out_scale = np.where(out_scale < _CONSTANT_STD, 1.0, out_scale)
    return in_shift, in_scale, out_shift, out_scale


def bc_initial_policy(obs: np.ndarray, act: np.ndarray, config: BCConfig, seed: int
                      ) -> GaussianMLPPolicy:
    """The untrained BC starting point: a fresh MLP with the demo normalisation and
    log_std = log(out_scale) (mjrl ``set_variance_with_data``; its +1e-12 kept)."""
    policy = GaussianMLPPolicy.random(obs.shape[1], act.shape[1], config.hidden_sizes, seed=seed)
    in_shift, in_scale, out_shift, out_scale = demo_transformations(obs, act)
    policy.in_shift, policy.in_scale = in_shift, in_scale
    policy.out_shift, policy.out_scale = out_shift, out_scale
    policy.log_std = np.maximum(np.log(out_scale + 1e-12), config.min_log_std)
    policy.min_log_std = config.min_log_std
    return policy


def action_mse(policy: GaussianMLPPolicy, obs: np.ndarray, act: np.ndarray) -> float:
    """Mean over samples and action dimensions of (mean action - demo action)², the BC loss."""
    return float(np.mean((policy.mean(obs) - act) ** 2))


@dataclass(frozen=True)
class BCResult:
    policy: GaussianMLPPolicy
    mse_before: float   # action MSE of the initial (normalised, untrained) policy
    mse_after: float
    epoch_mse: tuple[float, ...]   # after each epoch
    updates: int


def behaviour_clone(obs: np.ndarray, act: np.ndarray, config: BCConfig | None = None, *,
                    seed: int = 0, policy: GaussianMLPPolicy | None = None) -> BCResult:
    """Fit a Gaussian MLP's mean to demo (obs, act) pairs by minibatch Adam on the MSE.

    ``policy`` None starts from :func:`bc_initial_policy`; a given policy is trained as it is
    (its normalisation kept). Each epoch visits every pair once in a seeded random order
    (mjrl draws ``N // batch`` minibatches with replacement instead; same expected work, but
    every pair is seen), the last partial minibatch included. Only the mean's weights are
    trained: the MSE does not involve log_std.
    """
    import torch

    from herd_core.rl.torch_policy import TorchGaussianMLP

    cfg = config or BCConfig()
    obs = np.asarray(obs, dtype=np.float64)
    act = np.asarray(act, dtype=np.float64)
    if obs.ndim != 2 or act.ndim != 2 or obs.shape[0] != act.shape[0] or obs.shape[0] < 1:
        raise ValueError(f"need (N, obs_dim) observations and (N, act_dim) actions, got "
                         f"{obs.shape} and {act.shape}")
    if not (np.isfinite(obs).all() and np.isfinite(act).all()):
        raise ValueError("demonstration observations/actions contain NaN or inf")
    rng = np.random.default_rng([seed, 7])   # own stream: independent of the init's
    start = policy.copy() if policy is not None else bc_initial_policy(
        obs, act, cfg, seed=int(np.random.default_rng([seed, 3]).integers(2**31 - 1)))
    if (start.obs_dim, start.act_dim) != (obs.shape[1], act.shape[1]):
        raise ValueError(f"policy maps {start.obs_dim} -> {start.act_dim}, demos are "
                         f"{obs.shape[1]} -> {act.shape[1]}")
    tp = TorchGaussianMLP.from_policy(start)
    params = [p for p in tp.trainable() if p is not tp.log_std]
    optimiser = torch.optim.Adam(params, lr=cfg.lr)
    obs_t, act_t = torch.as_tensor(obs), torch.as_tensor(act)
    n = obs.shape[0]

    def mse() -> float:
        with torch.no_grad():
            return float(torch.mean((tp(obs_t) - act_t) ** 2))

    before = mse()
    epoch_mse, updates = [], 0
    for _ in range(cfg.epochs):
        order = torch.as_tensor(rng.permutation(n))
        for lo in range(0, n, cfg.batch_size):
            idx = order[lo:lo + cfg.batch_size]
            optimiser.zero_grad(set_to_none=True)
            loss = torch.mean((tp(obs_t[idx]) - act_t[idx]) ** 2)
            loss.backward()
            optimiser.step()
            updates += 1
        epoch_mse.append(mse())
    return BCResult(policy=tp.to_policy(), mse_before=before,
                    mse_after=epoch_mse[-1] if epoch_mse else before,
                    epoch_mse=tuple(epoch_mse), updates=updates)


# -- the DAPG step ---------------------------------------------------------------------------------
def whiten(adv: np.ndarray) -> np.ndarray:
    """(A - mean) / (std + 1e-6), exactly as mjrl and :func:`herd_core.rl.npg.npg_update`."""
    a = np.asarray(adv, dtype=np.float64)
    return (a - a.mean()) / (a.std() + 1e-6)


def demo_gradient(policy: GaussianMLPPolicy, demo_obs: np.ndarray, demo_act: np.ndarray,
                  weight: float, batch_size: int) -> np.ndarray:
    """The DAPG demo term: Σ_demos weight · ∇ log π(a|s) / batch_size (flat, npg order)."""
    from herd_core.rl.npg import policy_gradient

    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    w = np.full(demo_obs.shape[0], float(weight))
    return policy_gradient(policy, demo_obs, demo_act, w, normalizer=float(batch_size))


@dataclass(frozen=True)
class DAPGStepInfo:
    demo_weight: float        # w_k
    max_advantage: float      # max of the whitened advantages
    demo_grad_norm: float
    rl_grad_norm: float       # |g_RL| (the NPG's grad_norm is of the sum)


def dapg_update(policy: GaussianMLPPolicy, obs: np.ndarray, act: np.ndarray, adv: np.ndarray,
                demo_obs: np.ndarray, demo_act: np.ndarray, iteration: int,
                weights: DAPGWeights, npg_config=None):
    """One DAPG step; returns (new policy, NPGStats, DAPGStepInfo). ``policy`` is unchanged.

    ``adv`` are the raw (GAE) advantages: the NPG whitens them as usual (``npg_config``'s
    ``whiten_advantages``), and w_k takes its max on the same whitening done here in numpy
    (equal to rounding). With w_k = 0 the step is exactly :func:`~herd_core.rl.npg.npg_update`.
    """
    from herd_core.rl.npg import NPGConfig, npg_update, policy_gradient

    cfg = npg_config or NPGConfig()
    a = whiten(adv) if cfg.whiten_advantages else np.asarray(adv, dtype=np.float64)
    w = weights.weight(iteration, a)
    n = int(np.shape(obs)[0])
    extra = demo_gradient(policy, demo_obs, demo_act, w, n) if w > 0 else None
    new, stats = npg_update(policy, obs, act, adv, cfg, extra_grad=extra)
    rl_norm = float(np.linalg.norm(policy_gradient(policy, obs, act, a))) if extra is not None \
        else stats.grad_norm
    info = DAPGStepInfo(demo_weight=w, max_advantage=float(np.max(a)),
                        demo_grad_norm=0.0 if extra is None else float(np.linalg.norm(extra)),
                        rl_grad_norm=rl_norm)
    return new, stats, info
