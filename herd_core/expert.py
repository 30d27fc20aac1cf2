"""``herd expert``: learn the source-robot expert from human demonstrations (BC, then DAPG).

``train_expert(config, out_dir)`` is step (1) of the HERD pipeline for sensor-glove data
(paper §3.1, §5.1): the CyberGlove demonstrations of a Hand Manipulation Suite task become a
policy on the ADROIT hand, α = 0 of the chosen assembly (the ADROIT hand exactly), which
``herd transfer --expert RUN/policy.npz`` then carries to the target robot.

Steps (each a metrics line and a committed checkpoint, :mod:`herd_core.runs`):

* ``bc`` (step 0): behaviour cloning on all demo (obs, action) pairs with DAPG's normalisation
  (:func:`herd_core.dapg.behaviour_clone`), then ``eval_episodes`` deterministic evaluation
  episodes; the cloned policy is also kept as ``RUN/bc_policy.npz``.
* ``dapg`` (steps 1..iters): one DAPG iteration k = 0, 1, ...: ``batch_episodes`` stochastic
  episodes at α = 0 with the training ``reward``, GAE advantages from the value baseline, a
  demo-augmented NPG step (:func:`herd_core.dapg.dapg_update`), a baseline fit; every
  ``eval_every``-th iteration an evaluation. With a reverse curriculum (visual
  demonstrations), the iteration whose batch passes a stage also writes
  ``RUN/phases/SSSS.json`` (the stage, its start states, the counters) and ``SSSS.npz``
  (the policy after that iteration).

Reward. DAPG trained with the shaped reward of the original ``-v0`` environments. The tasks'
``dense`` reward is gymnasium-robotics 1.4.2's ``-v1`` one, which differs in one term: the
"get to the handle / object" term is ``+0.1·|palm - object|`` instead of ``-0.1·|palm -
object|`` (it *rewards* keeping the hand away, which matters exactly while the policy has not
opened anything yet and that term is the only signal). ``reward="dapg"`` (default) is the
``-v0`` reward, obtained from the ``-v1`` one as ``dense - 0.2·|palm - object|`` with the
distance read from the next observation (door: palm - handle, obs[35:38]; hammer: palm
obs[33:36] - hammer obs[36:39]; relocate: palm - ball, obs[30:33]). Checked on the door
demonstrations, whose stored rewards are ``-v0``'s: it reproduces them to 0.007 (the velocity
term, not in the observation, is the rest). ``"dense"`` and ``"sparse"`` are the tasks' own.

The run ends after ``iters`` DAPG iterations, or earlier once an evaluation reaches
``stop_success`` (when set). It then writes ``RUN/policy.npz`` (the final policy, not a
"best" one: choosing among evaluations would overfit their seeds) and ``RUN/result.json``.

Defaults are hand_dapg's DAPG configuration (``dapg/examples/dapg.txt``: 200 trajectories per
iteration, 100 iterations, normalised step 0.05, γ = 0.995, GAE λ = 0.97, value function 2
epochs / batch 64 / lr 1e-3, 25 evaluation rollouts) with the DAPG paper's λ₀ = 0.1, λ₁ = 0.95.

Evaluations during training draw their scene seeds from the run's generator (large random
integers), so they never coincide with the protocol's seeds 0..99 of ``herd eval``.

Determinism and resume: as :mod:`herd_core.transfer` (one PCG64 generator seeded with
``seed``, its state in every checkpoint; the sampler's results do not depend on the worker
count; torch deterministic for a fixed thread count). ``iters``, ``stop_success``, ``workers``
and ``envs_per_worker`` may change on resume; anything else, or a changed demo file (its
sha256 is recorded), is refused.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from herd_core.config import JsonConfig
from herd_core.curriculum import DemoStates, ReverseCurriculum
from herd_core.dapg import BCConfig, DAPGWeights, demo_arrays
from herd_core.demos.glove import GloveDemo, load_glove_demos
from herd_core.policy import GaussianMLPPolicy
from herd_core.rl.gae import batch_targets
from herd_core.runs import RunDir, atomic_save_policy, atomic_write_json, rng_from_state, rng_state
from herd_core.sampler import HORIZON, REWARDS, Batch
from herd_core.tasks.ycb import is_ycb_task, parse_ycb_task

KIND = "herd-expert-v1"
RUNTIME_FIELDS = ("iters", "stop_success", "workers", "envs_per_worker")
_SEED_HIGH = 2**31 - 1
_COUNTERS = ("sim_episodes", "env_steps", "train_iters", "evaluations")
EXPERT_REWARDS = ("dapg", *REWARDS)


def _palm_object_distance(task: str, obs: np.ndarray) -> np.ndarray:
    """|palm - object| per row of (T, obs_dim) observations (the -v0 reward's first term)."""
    if task == "door":
        return np.linalg.norm(obs[:, 35:38], axis=1)
    if task == "hammer":
        return np.linalg.norm(obs[:, 33:36] - obs[:, 36:39], axis=1)
    if task == "relocate" or is_ycb_task(task):
        return np.linalg.norm(obs[:, 30:33], axis=1)
    raise ValueError(f"no DAPG reward for task {task!r}")


def dapg_rewards(task: str, path) -> np.ndarray:
    """The -v0 (DAPG) shaped reward of a sampled path (module docstring, "Reward").

    Reward t is computed after action t, i.e. on observation t+1; the last one on ``last_obs``.
    """
    after = np.vstack([path.obs[1:], path.last_obs[None]])
    return np.asarray(path.dense_rewards, dtype=np.float64) - 0.2 * _palm_object_distance(task, after)


@dataclass(frozen=True)
class ExpertConfig(JsonConfig):
    """Everything an expert run depends on. Defaults: hand_dapg's DAPG config, DAPG paper λ."""

    ABSENT: ClassVar[dict[str, Any]] = {"bootstrap_time_limit": True}

    task: str = "door"
    robot: str = "sawyer"            # where the ADROIT hand is trained: "adroit" (gym's scene,
                                     # the hand alone) or the assembly whose α = 0 it is
    demos: str = ""                  # demonstration pickle (Hand Manipulation Suite format)
    visual_demo: str = ""            # or: a visual demonstration (DexYCB / DexMV folder, or
                                     # its retargeted .npz) for a ycb:<object> task
    grip_trials: int = 0             # > 0: refine the retargeted grasp by simulation with this
                                     # many candidates per frame (herd_core.demos.grip)
    seed: int = 0
    # -- behaviour cloning (hand_dapg bc_*) --
    bc_epochs: int = 5
    bc_batch_size: int = 32
    bc_lr: float = 1e-3
    policy_hidden: tuple[int, ...] = (32, 32)
    # -- DAPG --
    iters: int = 100                 # DAPG iterations (rl_num_iter)
    lam0: float = 0.1                # λ₀ (DAPG paper; hand_dapg's example config has 0.01)
    lam1: float = 0.95               # λ₁
    demo_scale: str = "max_advantage"   # w_k's scale: "max_advantage" (paper) or "unit" (mjrl)
    batch_episodes: int = 200        # trajectories per iteration (rl_num_traj)
    horizon: int = HORIZON           # steps per episode; only tests shorten it
    step_size: float = 0.05          # NPG normalised step (rl_step_size)
    gamma: float = 0.995
    gae_lambda: float = 0.97
    bootstrap_time_limit: bool = False   # as TransferConfig's (runs made before it: True)
    value_hidden: tuple[int, ...] = (32, 32)
    reward: str = "dapg"             # "dapg" (-v0 shaped reward), "dense" (-v1), "sparse"
    # -- evaluation (deterministic mean action, success = > 25 success steps) --
    eval_episodes: int = 25          # eval_rollouts
    eval_every: int = 5
    stop_success: float | None = None   # end early once an evaluation reaches this rate
    # -- reverse curriculum (visual demonstrations; herd_core.curriculum) --
    curriculum_stage_frames: int = 10   # demo frames per stage
    curriculum_bridge_stages: int = 3   # demo's first hand pose -> the task's reset pose
    curriculum_advance: float = 0.8     # success rate of a training batch's episodes from the
                                        # current stage that moves a stage back
    curriculum_replay: float = 0.5      # share of a batch replaying the stages already passed
    curriculum_replay_recent: int = 0   # frames after the window that half the replay starts
                                        # from (0: uniform over all passed frames)
    # -- runtime --
    workers: int = 2
    envs_per_worker: int = 4

    def __post_init__(self) -> None:
        object.__setattr__(self, "policy_hidden", tuple(int(h) for h in self.policy_hidden))
        object.__setattr__(self, "value_hidden", tuple(int(h) for h in self.value_hidden))
        self.validate()

    def validate(self) -> None:
        """ValueError for any setting the run cannot use (before anything is simulated)."""
        from herd_core import ROBOTS, TASKS
        from herd_core.assembly.build import SOURCE_ROBOT

        def need(ok: bool, message: str) -> None:
            if not ok:
                raise ValueError(message)

        if self.visual_demo:
            need(is_ycb_task(self.task) and "@" not in self.task,
                 f"a visual demonstration needs a ycb:<object> task, got {self.task!r}")
            parse_ycb_task(self.task)
            need(not self.demos, "give either demos (glove) or visual_demo, not both")
        else:
            need(self.task in TASKS, f"unknown task {self.task!r}; valid: {', '.join(TASKS)}"
                 + (" (a ycb: task learns from --visual-demo)" if is_ycb_task(self.task) else ""))
            need(bool(self.demos), "demos: a demonstration file is required")
        need(self.robot in (*ROBOTS, SOURCE_ROBOT),
             f"unknown robot {self.robot!r}; valid: {', '.join(ROBOTS)}, adroit (the hand alone)")
        need(self.curriculum_stage_frames >= 1, "curriculum_stage_frames must be >= 1")
        need(self.curriculum_bridge_stages >= 0, "curriculum_bridge_stages must be >= 0")
        need(0 < self.curriculum_advance <= 1, "curriculum_advance must lie in (0, 1]")
        need(0 <= self.curriculum_replay < 1, "curriculum_replay must lie in [0, 1)")
        need(self.curriculum_replay_recent >= 0, "curriculum_replay_recent must be >= 0")
        need(self.grip_trials >= 0, "grip_trials must be >= 0")
        need(self.grip_trials == 0 or bool(self.visual_demo),
             "grip_trials refines a visual demonstration's grasp; give visual_demo")
        need(self.reward in EXPERT_REWARDS,
             f"unknown reward {self.reward!r}; valid: {', '.join(EXPERT_REWARDS)}")
        need(self.seed >= 0, f"seed must be >= 0, got {self.seed}")
        need(self.iters >= 0, f"iters must be >= 0, got {self.iters}")
        need(self.batch_episodes >= 1, f"batch_episodes must be >= 1, got {self.batch_episodes}")
        need(1 <= self.horizon <= HORIZON, f"horizon must be in 1..{HORIZON}, got {self.horizon}")
        need(np.isfinite(self.step_size) and self.step_size > 0,
             f"step_size must be > 0, got {self.step_size}")
        need(0 <= self.gamma <= 1 and 0 <= self.gae_lambda <= 1,
             "gamma and gae_lambda must lie in [0, 1]")
        need(len(self.value_hidden) >= 1 and min(self.value_hidden) >= 1, "bad value_hidden")
        need(self.eval_episodes >= 1, f"eval_episodes must be >= 1, got {self.eval_episodes}")
        need(self.eval_every >= 1, f"eval_every must be >= 1, got {self.eval_every}")
        need(self.stop_success is None or 0 < self.stop_success <= 1,
             f"stop_success must lie in (0, 1], got {self.stop_success}")
        need(self.workers >= 0 and self.envs_per_worker >= 1,
             "need workers >= 0 and envs_per_worker >= 1")
        self.bc_config()      # BCConfig / DAPGWeights check their own ranges
        self.dapg_weights()

    def bc_config(self) -> BCConfig:
        return BCConfig(epochs=self.bc_epochs, batch_size=self.bc_batch_size, lr=self.bc_lr,
                        hidden_sizes=self.policy_hidden)

    def dapg_weights(self) -> DAPGWeights:
        return DAPGWeights(lam0=self.lam0, lam1=self.lam1, scale=self.demo_scale)


@dataclass(frozen=True)
class ExpertResult:
    status: str                 # "done" (iters reached), "stop_success" (early stop)
    policy: GaussianMLPPolicy
    success_rate: float | None  # the last evaluation's
    bc_success_rate: float | None
    sim_episodes: int
    env_steps: int
    train_iters: int            # DAPG iterations done
    evaluations: int
    wall_time: float
    run_dir: Path | None


def load_demos(task: str, path: str | Path) -> list[GloveDemo]:
    """The demonstrations of ``task`` at ``path``, with clear errors for a missing file or one
    recorded for another task (its observation/action sizes)."""
    from herd_core.tasks import make_task

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"demonstration file not found: {path}")
    t = make_task(task)
    try:
        return load_glove_demos(path, obs_dim=t.obs_dim, act_dim=t.act_dim)
    except ValueError as e:
        if "(T, obs_dim)" not in str(e) and "(T, act_dim)" not in str(e):
            raise
        # a size mismatch: most likely the demonstrations of another task
        raise ValueError(f"{e} — {task} demonstrations need observations of size {t.obs_dim} "
                         f"and actions of size {t.act_dim}; is this a file of another task?"
                         ) from None


def _sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class _ExpertLoop:
    def __init__(self, cfg: ExpertConfig, sampler, run: RunDir | None,
                 demo_obs: np.ndarray, demo_act: np.ndarray,
                 progress: Callable[[dict], None] | None,
                 curriculum: ReverseCurriculum | None = None) -> None:
        from herd_core.rl.npg import NPGConfig

        self.cfg, self.sampler, self.run, self.progress = cfg, sampler, run, progress
        self.curriculum = curriculum
        self.demo_obs, self.demo_act = demo_obs, demo_act
        self.alpha = np.zeros(sampler.alpha_dim)
        self.npg = NPGConfig(gamma=cfg.gamma, gae_lambda=cfg.gae_lambda, step_size=cfg.step_size,
                             bootstrap_time_limit=cfg.bootstrap_time_limit)
        self.weights = cfg.dapg_weights()
        self.session_start = time.perf_counter()
        self.wall_offset = 0.0

    # state -------------------------------------------------------------------------------
    def fresh(self) -> None:
        self.rng = np.random.default_rng(self.cfg.seed)
        self.policy: GaussianMLPPolicy | None = None
        self.baseline = None
        self.s: dict[str, Any] = dict(stage="bc", k=0, step=0, sim_episodes=0, env_steps=0,
                                      train_iters=0, evaluations=0, last_success_rate=None,
                                      last_eval_k=None, bc_success_rate=None, metrics_bytes=0,
                                      wall_time=0.0, curriculum_stage=0)

    def restore(self, state: dict, policy: GaussianMLPPolicy, baseline: dict) -> None:
        from herd_core.rl.baseline import MLPBaseline

        s = dict(state)
        self.rng = rng_from_state(s.pop("rng"))
        for key in ("format", "policy", "baseline"):
            s.pop(key, None)
        s.setdefault("curriculum_stage", 0)
        self.s = s
        self.policy = policy
        self.baseline = MLPBaseline.from_state_dict(baseline)
        self.wall_offset = float(s["wall_time"])

    def wall(self) -> float:
        return self.wall_offset + time.perf_counter() - self.session_start

    def commit(self, record: dict) -> None:
        s = self.s
        record = {"step": s["step"], **record, **{k: s[k] for k in _COUNTERS},
                  "wall_time": round(self.wall(), 3)}
        s["step"] += 1
        s["wall_time"] = self.wall()
        if self.run is not None:
            s["metrics_bytes"] = self.run.append_metric(record)
            state = dict(s)
            state["rng"] = rng_state(self.rng)
            assert self.policy is not None and self.baseline is not None
            self.run.save_checkpoint(s["step"], state, self.policy, self.baseline.state_dict())
        if self.progress is not None:
            self.progress(record)

    # simulation --------------------------------------------------------------------------
    @property
    def on_task(self) -> bool:
        """Whether episodes start from the task's own initial state (always, without a
        curriculum; at its last stage with one)."""
        c = self.curriculum
        return c is None or c.is_final(int(self.s["curriculum_stage"]))

    def simulate(self, n: int, deterministic: bool, curriculum: bool = False
                 ) -> tuple[Batch, np.ndarray]:
        """``n`` episodes from the task's own initial state or, with ``curriculum``, from
        where the curriculum's current stage starts them; also which episodes are that stage's
        own (all of them without a curriculum)."""
        assert self.policy is not None
        seeds = self.rng.integers(0, _SEED_HIGH, size=n)
        reward = "dense" if self.cfg.reward == "dapg" else self.cfg.reward
        starts, own = None, np.ones(n, dtype=bool)
        if curriculum and self.curriculum is not None:
            starts, own = self.curriculum.starts(int(self.s["curriculum_stage"]), self.rng, n)
        batch = self.sampler.sample(self.policy, np.tile(self.alpha, (n, 1)), seeds,
                                    deterministic, reward, horizon=self.cfg.horizon,
                                    starts=starts)
        self.s["sim_episodes"] += batch.episodes
        self.s["env_steps"] += batch.env_steps
        return batch, own

    def evaluate(self) -> float:
        """Deterministic episodes from the task's real initial state (never a curriculum's)."""
        batch, _ = self.simulate(self.cfg.eval_episodes, deterministic=True)
        self.s["evaluations"] += 1
        self.s["last_success_rate"] = batch.success_rate
        self.s["last_eval_k"] = self.s["k"]   # DAPG iterations behind the evaluated policy
        return batch.success_rate

    # steps -------------------------------------------------------------------------------
    def step_bc(self) -> None:
        from herd_core.dapg import behaviour_clone
        from herd_core.rl.baseline import BaselineConfig, MLPBaseline

        cfg, s = self.cfg, self.s
        t0 = time.perf_counter()
        bc = behaviour_clone(self.demo_obs, self.demo_act, cfg.bc_config(),
                             seed=int(self.rng.integers(_SEED_HIGH)))
        bc_time = time.perf_counter() - t0
        self.policy = bc.policy
        self.policy.meta = {"source": "herd expert (BC)", "task": cfg.task}
        self.baseline = MLPBaseline(self.policy.obs_dim,
                                    BaselineConfig(hidden_sizes=cfg.value_hidden),
                                    seed=int(self.rng.integers(_SEED_HIGH)))
        if self.run is not None:
            atomic_save_policy(self.run.path / "bc_policy.npz", self.policy)
        rate = self.evaluate()
        s["bc_success_rate"] = rate
        s["stage"] = "dapg"
        self.commit({"kind": "bc", "k": None, "success_rate": rate, "bc_mse_before": bc.mse_before,
                     "bc_mse_after": bc.mse_after, "bc_epoch_mse": list(bc.epoch_mse),
                     "bc_updates": bc.updates, "demo_pairs": int(self.demo_obs.shape[0]),
                     "bc_time": round(bc_time, 4)})

    def step_dapg(self) -> None:
        from herd_core.dapg import dapg_update

        cfg, s = self.cfg, self.s
        assert self.policy is not None and self.baseline is not None
        k = int(s["k"])
        batch, own = self.simulate(cfg.batch_episodes, deterministic=False, curriculum=True)
        own_success = float(batch.successes[own].mean())
        t0 = time.perf_counter()
        obs, steps = batch.obs, batch.steps
        # V(s_t) for every row plus V(s_T) after each path's last action (GAE bootstrap of the
        # time-limit truncation), in one call
        last_obs = np.stack([p.last_obs for p in batch.paths])
        last_t = np.array([p.length for p in batch.paths])
        values_all = self.baseline.predict(np.vstack([obs, last_obs]),
                                           np.concatenate([steps, last_t]))
        values, last_values = values_all[:obs.shape[0]], values_all[obs.shape[0]:]
        rewards = [dapg_rewards(cfg.task, p) if cfg.reward == "dapg" else p.rewards
                   for p in batch.paths]
        paths, start = [], 0
        for p, r, lv in zip(batch.paths, rewards, last_values, strict=True):
            paths.append({"rewards": r, "values": values[start:start + p.length],
                          "terminated": p.terminated, "last_value": float(lv)})
            start += p.length
        adv, returns = batch_targets(paths, cfg.gamma, cfg.gae_lambda)
        npg_cfg = dataclasses.replace(self.npg, seed=k)
        self.policy, stats, info = dapg_update(self.policy, obs, batch.act, adv, self.demo_obs,
                                               self.demo_act, k, self.weights, npg_cfg)
        fit = self.baseline.fit(obs, steps, returns, seed=int(self.rng.integers(_SEED_HIGH)))
        update_time = time.perf_counter() - t0
        s["k"] = k + 1
        s["train_iters"] += 1
        rate = None
        stage = int(s["curriculum_stage"])
        trained_on_task = self.on_task
        # On the schedule only (not "also at the last iteration"): a run extended on resume
        # must evaluate exactly where a run with the larger budget from the start did.
        if s["k"] % cfg.eval_every == 0 and trained_on_task:
            rate = self.evaluate()
        curriculum = {}
        if self.curriculum is not None:
            curriculum = {"curriculum_stage": stage,
                          "curriculum_start": self.curriculum.describe(stage),
                          "stage_success_rate": own_success}
            if not trained_on_task and own_success >= cfg.curriculum_advance:
                s["curriculum_stage"] = stage + 1
                self._stage_passed(stage, own_success)
        self.commit({"kind": "dapg", "k": k, "success_rate": rate, **curriculum,
                     "batch_success_rate": batch.success_rate,
                     "batch_return": float(np.mean([r.sum() for r in rewards])),
                     "batch_sparse_return": float(np.mean([p.sparse_rewards.sum()
                                                           for p in batch.paths])),
                     "demo_weight": info.demo_weight, "max_advantage": info.max_advantage,
                     "demo_grad_norm": info.demo_grad_norm, "rl_grad_norm": info.rl_grad_norm,
                     "kl": stats.kl, "grad_norm": stats.grad_norm, "npg_stepped": stats.stepped,
                     "mean_std": float(np.exp(self.policy.log_std).mean()),
                     "vf_mse_before": fit["mse_before"], "vf_mse_after": fit["mse_after"],
                     "sample_time": round(batch.wall_time, 4),
                     "update_time": round(update_time, 4)})

    def _stage_passed(self, stage: int, own_success: float) -> None:
        """Keep the policy after the iteration whose batch passed a curriculum stage
        (``phases/SSSS.npz`` + ``.json``):
        a stage's policy can be replayed from that stage's start states, and a run can be
        forked from any stage it passed, not only from its last checkpoint."""
        if self.run is None or self.curriculum is None:
            return
        s = self.s
        assert self.policy is not None
        self.run.write_phase(stage, {"curriculum_stage": stage,
                                     "curriculum_start": self.curriculum.describe(stage),
                                     "passed_at_k": int(s["k"]) - 1,
                                     "stage_success_rate": own_success,
                                     **{k: s[k] for k in _COUNTERS}}, self.policy)

    def finished(self) -> str | None:
        s, cfg = self.s, self.cfg
        if s["stage"] == "bc":
            return None
        rate = s["last_success_rate"]
        if cfg.stop_success is not None and rate is not None and rate >= cfg.stop_success \
                and self.on_task:
            return "stop_success"
        return "done" if s["k"] >= cfg.iters else None

    def loop(self) -> str:
        while True:
            status = self.finished()
            if status is not None:
                return status
            if self.s["stage"] == "bc":
                self.step_bc()
            elif self.s["stage"] == "dapg":
                self.step_dapg()
            else:
                raise RuntimeError(f"corrupt expert state: unknown stage {self.s['stage']!r}")


def _resolved(cfg: ExpertConfig) -> dict[str, Any]:
    d = cfg.to_json()
    for key in ("demos", "visual_demo"):
        if d[key]:
            d[key] = str(Path(d[key]).resolve())
    return d


def _check_resume(run: RunDir, cfg: ExpertConfig, demos_sha: str) -> None:
    saved = run.config()
    if saved.get("kind") != KIND:
        raise ValueError(f"{run.path} holds a different run (not a herd expert run)")
    run.check_matches(cfg.to_json(), ("task", "robot"))
    asked = _resolved(cfg)
    diff = ExpertConfig.changed_settings(saved, asked, RUNTIME_FIELDS)
    if diff:
        raise ValueError(f"{run.path}: cannot resume with different settings ({', '.join(diff)}); "
                         f"only {', '.join(RUNTIME_FIELDS)} may change")
    if saved.get("demos_sha256") != demos_sha:
        raise ValueError(f"{run.path}: the demonstration file {cfg.demos} changed since the run "
                         "started (sha256 differs); cannot resume")


def _open_run(cfg: ExpertConfig, out_dir, resume: bool, demos_sha: str,
              stack: contextlib.ExitStack, **recorded: Any) -> tuple[RunDir | None, Any]:
    """The run folder (created, or reopened to resume, and locked) and its last checkpoint."""
    if out_dir is None:
        return None, None
    if resume and (Path(out_dir) / "config.json").is_file():
        run_dir = RunDir.open(out_dir)
        _check_resume(run_dir, cfg, demos_sha)
        stack.enter_context(run_dir.lock())
        return run_dir, run_dir.load_checkpoint()
    run_dir = RunDir.create(out_dir, {"kind": KIND, **_resolved(cfg), "demos_sha256": demos_sha,
                                      **recorded})
    stack.enter_context(run_dir.lock())
    return run_dir, None


def train_expert(config: ExpertConfig, out_dir: str | Path | None = None, *,
                 resume: bool = False, progress: Callable[[dict], None] | None = None,
                 sampler_factory: Callable[[ExpertConfig], Any] | None = None) -> ExpertResult:
    """Run (or with ``resume=True`` continue) an expert run; returns once finished.

    ``out_dir=None`` keeps nothing on disk. Every configuration or file error (missing demo
    file, demos of another task, a run folder holding something else) is raised before the
    first episode is simulated.
    """
    with contextlib.ExitStack() as stack:
        return _train(config, out_dir, resume, progress, sampler_factory, stack)


def _train(cfg: ExpertConfig, out_dir, resume, progress, sampler_factory,
           stack: contextlib.ExitStack) -> ExpertResult:
    cfg.validate()
    if cfg.visual_demo:
        return _train_visual(cfg, out_dir, resume, progress, sampler_factory, stack)
    demos = load_demos(cfg.task, cfg.demos)
    demos_sha = _sha256(cfg.demos)
    demo_obs, demo_act = demo_arrays(demos)
    run_dir, checkpoint = _open_run(cfg, out_dir, resume, demos_sha, stack,
                                    demo_count=len(demos), demo_pairs=int(demo_obs.shape[0]))

    return _run_loop(cfg, cfg.task, run_dir, checkpoint, demo_obs, demo_act, None, progress,
                     sampler_factory)


def _run_loop(cfg: ExpertConfig, task_id: str, run_dir: RunDir | None, checkpoint,
              demo_obs: np.ndarray, demo_act: np.ndarray, curriculum: ReverseCurriculum | None,
              progress, sampler_factory) -> ExpertResult:
    if sampler_factory is None:
        from herd_core.sampler import Sampler

        sampler = Sampler(task_id, cfg.robot, workers=cfg.workers, seed=cfg.seed,
                          envs_per_worker=cfg.envs_per_worker)
    else:
        sampler = sampler_factory(cfg)
    try:
        loop = _ExpertLoop(cfg, sampler, run_dir, demo_obs, demo_act, progress, curriculum)
        if checkpoint is not None:
            state, policy, baseline = checkpoint
            assert run_dir is not None
            run_dir.truncate_metrics(int(state["metrics_bytes"]))
            loop.restore(state, policy, baseline)
        else:
            if run_dir is not None:
                run_dir.truncate_metrics(0)
            loop.fresh()
        status = loop.loop()
    finally:
        sampler.close()
    s = loop.s
    assert loop.policy is not None
    policy = loop.policy.copy()
    policy.meta = {"source": "herd expert (BC + DAPG)" if curriculum is None else
                   "herd expert (visual demonstration, reverse curriculum)", "task": cfg.task,
                   "dapg_iterations": int(s["k"])}
    result = ExpertResult(status=status, policy=policy, success_rate=s["last_success_rate"],
                          bc_success_rate=s["bc_success_rate"], sim_episodes=s["sim_episodes"],
                          env_steps=s["env_steps"], train_iters=s["train_iters"],
                          evaluations=s["evaluations"], wall_time=loop.wall(),
                          run_dir=run_dir.path if run_dir else None)
    if run_dir is not None:
        run_dir.write_result({"status": status, "task": cfg.task, "robot": cfg.robot,
                              "success_rate": result.success_rate,
                              "bc_success_rate": result.bc_success_rate,
                              "success_rate_after_iterations": s["last_eval_k"],
                              "eval_episodes": cfg.eval_episodes,
                              "dapg_iterations": result.train_iters,
                              "sim_episodes": result.sim_episodes, "env_steps": result.env_steps,
                              "evaluations": result.evaluations,
                              "curriculum_stage": s.get("curriculum_stage"),
                              "wall_time": result.wall_time}, policy)
    return result


# -- visual demonstrations -------------------------------------------------------------------
RETARGET_FILE = "retarget.npz"
GRIP_FILE = "grip.npz"           # the retargeted demonstration with its grasp refined


def _tree_sha256(path: Path) -> str:
    """sha256 of a file, or of a folder's files (relative names and contents, sorted)."""
    if path.is_file():
        return _sha256(path)
    h = hashlib.sha256()
    for f in sorted(p for p in path.rglob("*") if p.is_file()):
        h.update(str(f.relative_to(path)).encode())
        h.update(_sha256(f).encode())
    return h.hexdigest()


def _read_visual_demo(cfg: ExpertConfig):
    """The run's visual demonstration, read and checked before any run folder is made: a
    retargeted one (.npz, a RetargetResult) or a DexYCB / DexMV sequence (a VisualDemo)."""
    from herd_core.demos.retarget import RetargetResult
    from herd_core.demos.visual import load_visual_demo

    src = Path(cfg.visual_demo)
    if not src.exists():
        raise FileNotFoundError(f"visual demonstration not found: {src}")
    demo = RetargetResult.load(src) if src.is_file() else load_visual_demo(src)
    obj, _ = parse_ycb_task(cfg.task)
    if demo.object_name != obj:
        raise ValueError(f"the visual demonstration {src} shows {demo.object_name}, "
                         f"but the task is {cfg.task}")
    return demo


def _retargeted(demo, folder: Path) -> Path:
    """``folder/retarget.npz`` for the run's visual demonstration: written once, from the
    retargeted demonstration as given or by retargeting the sequence (kept, so that a resumed
    run and ``herd eval`` use the very same states)."""
    from herd_core.demos.retarget import RetargetResult, retarget

    out = folder / RETARGET_FILE
    if out.is_file():
        return out
    result = demo if isinstance(demo, RetargetResult) else retarget(demo)
    tmp = folder / (RETARGET_FILE + ".tmp.npz")
    result.save(tmp)
    tmp.replace(out)
    return out


def _gripped(retarget_path: Path, folder: Path, trials: int) -> Path:
    """``folder/grip.npz`` (and its report, ``grip.json``): the retargeted demonstration with
    its grasp refined by :func:`herd_core.demos.grip.refine_grip`; written once."""
    from herd_core.demos.grip import GripConfig, refine_grip

    out = folder / GRIP_FILE
    if out.is_file():
        return out
    refined, report = refine_grip(retarget_path, GripConfig(trials=trials))
    atomic_write_json(folder / "grip.json", report.to_json())
    tmp = folder / (GRIP_FILE + ".tmp.npz")
    refined.save(tmp)
    tmp.replace(out)
    return out


def visual_demo_inputs(task_id: str, robot: str, retarget_path: str | Path
                       ) -> tuple[DemoStates, np.ndarray, np.ndarray, np.ndarray, int | None]:
    """What a run learns from a retargeted demonstration: its states, the (observation,
    action) pairs for BC and DAPG's demo term, the task's reset hand posture (the
    curriculum's bridge ends there) and the last frame whose state is a success state of the
    task (the curriculum's end; None if no frame is).

    Frame t's observation is the env's own, with the simulator set to the frame's state. Its
    action is the one whose joint targets are frame t + 1's joints of the IK solution *without*
    the penetration penalty: the ADROIT hand's actuators are position servos, so a target is
    where the joint is driven, and without the penalty the fingers are where the human's are,
    inside the object while it is grasped. A servo holding a finger on the object's surface
    exerts no force, so targets on the surface (the penalised states themselves) cannot hold
    anything; targets inside it squeeze, as the human's grasp did. A demonstration whose
    grasp was refined by simulation (:mod:`herd_core.demos.grip`) carries its own targets,
    the ones that held the object there, and those are used instead."""
    from herd_core.demos.retarget import RetargetResult
    from herd_core.env import make_env

    r = RetargetResult.load(retarget_path)
    states = DemoStates(hand_qpos=r.hand_qpos, hand_qvel=r.hand_qvel,
                        object_pose=r.object_pose, object_vel=r.object_vel)
    env = make_env(task_id, robot, seed=0)
    try:
        observed, actions, goals = [], [], []
        for t in range(states.length):   # one reset per frame: its observation and success
            observed.append(env.reset(seed=0, options={"start": states.state(t)})[0])
            if t + 1 < states.length:    # the last frame has no next frame to act toward
                actions.append(env.action_for_targets(r.targets[t + 1]))
            if env.task.evaluate(env.model, env.data).success:
                goals.append(t)
        obs = np.stack(observed[:-1])
        act = np.clip(np.array(actions), -1.0, 1.0)
        env.reset(seed=0)
        reset_hand_q = env.hand_qpos()
    finally:
        env.close()
    return states, obs, act, reset_hand_q, (max(goals) if goals else None)


def _train_visual(cfg: ExpertConfig, out_dir, resume, progress, sampler_factory,
                  stack: contextlib.ExitStack) -> ExpertResult:
    import tempfile

    demo = _read_visual_demo(cfg)
    demos_sha = _tree_sha256(Path(cfg.visual_demo))
    run_dir, checkpoint = _open_run(cfg, out_dir, resume, demos_sha, stack)
    if run_dir is not None:
        folder = run_dir.path
    else:
        folder = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="herd-visual-")))
    retarget_path = _retargeted(demo, folder)
    task_id = f"{cfg.task}@{retarget_path.resolve()}"
    # the object's trajectory, hence the task, is the same in both files
    states_path = (_gripped(retarget_path, folder, cfg.grip_trials) if cfg.grip_trials > 0
                   else retarget_path)
    states, demo_obs, demo_act, reset_hand_q, last_goal = visual_demo_inputs(
        task_id, cfg.robot, states_path)
    curriculum = ReverseCurriculum(states, reset_hand_q,
                                   stage_frames=cfg.curriculum_stage_frames,
                                   bridge_stages=cfg.curriculum_bridge_stages,
                                   replay=cfg.curriculum_replay, end_frame=last_goal,
                                   replay_recent=cfg.curriculum_replay_recent)
    return _run_loop(cfg, task_id, run_dir, checkpoint, demo_obs, demo_act, curriculum,
                     progress, sampler_factory)
