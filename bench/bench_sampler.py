"""Sampler throughput on door -> sawyer, against raw ``mj_step`` on the same model, and the
cost of one NPG iteration split into sampling, update and the rest (checkpoint, bookkeeping).

    python bench/bench_sampler.py [--reps 3] [--episodes 12] [--iters 3]

The machine's speed drifts over minutes (shared/reference/performance.md §0), so every rep
measures all variants back to back (raw physics, 1 worker, 2 workers) and ratios are taken
within a rep; the table prints medians over reps. Actions come from the DAPG door expert when
the shared data is present (realistic contacts), else from a random policy.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
import warnings

import mujoco
import numpy as np

from herd_core.policy import GaussianMLPPolicy
from herd_core.sampler import Sampler
from herd_core.tasks import FRAME_SKIP, HORIZON

TASK, ROBOT = "door", "sawyer"


def _policy(obs_dim: int, act_dim: int) -> tuple[GaussianMLPPolicy, str]:
    from herd_core.assets import dapg_policy_path

    path = dapg_policy_path(TASK)
    if path is not None:
        from herd_core.dapg_pickle import load_dapg_policy

        return load_dapg_policy(path), f"DAPG expert ({path.name})"
    return GaussianMLPPolicy.random(obs_dim, act_dim, seed=0), "random policy"


def raw_env_steps_per_s(env, steps: int, seed: int) -> float:
    """Bare ``mj_step(nstep=FRAME_SKIP)`` on the env's own model: the physics ceiling of 1 core.

    Controls are uniform in ctrlrange and held for an env step; reset every 200 env steps.
    """
    m, d = env.model, env.data
    rng = np.random.default_rng(seed)
    lo, hi = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
    ctrls = rng.uniform(lo, hi, size=(steps, m.nu))
    env.reset(seed=seed)
    t0 = time.perf_counter()
    for k in range(steps):
        if k and k % HORIZON == 0:
            mujoco.mj_resetData(m, d)
        d.ctrl[:] = ctrls[k]
        mujoco.mj_step(m, d, nstep=FRAME_SKIP)
    return steps / (time.perf_counter() - t0)


def sampler_env_steps_per_s(sampler: Sampler, policy, n: int, seed: int) -> float:
    alphas = np.zeros((n, sampler.alpha_dim))
    batch = sampler.sample(policy, alphas, np.arange(n) + seed, deterministic=False)
    assert batch.env_steps == n * HORIZON
    return batch.env_steps / batch.wall_time


def npg_iteration_split(expert_path, iters: int) -> list[dict]:
    """Run the real transfer loop (revolver, 2 workers, no evaluations) for ``iters`` NPG
    iterations and read each iteration's sample / update time from its metrics record."""
    from herd_core.transfer import TransferConfig, run

    records: list[dict] = []
    stamps: list[float] = []

    def progress(rec: dict) -> None:
        records.append(rec)
        stamps.append(time.perf_counter())

    cfg = TransferConfig(task=TASK, robot=ROBOT, method="revolver", expert=str(expert_path),
                         max_iters=iters, eval_every=10**6, eval_on_batch_success=False,
                         workers=2)
    with tempfile.TemporaryDirectory() as out:
        run(cfg, f"{out}/run", progress=progress)
    rows, prev = [], None
    for rec, stamp in zip(records, stamps, strict=True):
        if prev is not None:  # the first iteration's wall time includes the sampler start
            rows.append({"iteration": rec["train_iters"], "total": stamp - prev,
                         "sample": rec["sample_time"], "update": rec["update_time"]})
        prev = stamp
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=12, help="episodes per sample() call")
    parser.add_argument("--iters", type=int, default=4, help="NPG iterations to time")
    parser.add_argument("--torch-threads", type=int, default=1,
                        help="threads of the NPG update (the CLI's default is 1)")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")

    import torch

    torch.set_num_threads(args.torch_threads)
    from herd_core.env import make_env

    env = make_env(TASK, ROBOT)
    policy, what = _policy(env.observation_space.shape[0], env.action_space.shape[0])
    print(f"{TASK} -> {ROBOT}, alpha = 0, {what}, {args.episodes} episodes x {HORIZON} steps, "
          f"stochastic actions; {args.reps} interleaved reps")
    rows: dict[str, list[float]] = {"raw mj_step (1 core)": [], "sampler, 1 worker": [],
                                    "sampler, 2 workers": [], "sampler, in-process": []}
    ratios: dict[str, list[float]] = {k: [] for k in rows}
    with Sampler(TASK, ROBOT, workers=1) as s1, Sampler(TASK, ROBOT, workers=2) as s2, \
            Sampler(TASK, ROBOT, workers=0) as s0:
        sampler_env_steps_per_s(s1, policy, 2, 0)  # warm up the workers
        sampler_env_steps_per_s(s2, policy, 2, 0)
        for rep in range(args.reps):
            raw = raw_env_steps_per_s(env, args.episodes * HORIZON, rep)
            got = {"raw mj_step (1 core)": raw,
                   "sampler, 1 worker": sampler_env_steps_per_s(s1, policy, args.episodes, rep),
                   "sampler, 2 workers": sampler_env_steps_per_s(s2, policy, args.episodes, rep),
                   "sampler, in-process": sampler_env_steps_per_s(s0, policy, args.episodes, rep)}
            for k, v in got.items():
                rows[k].append(v)
                ratios[k].append(v / raw)
    print(f"{'':24s} {'env-steps/s (median, min-max)':>32s}  {'x raw':>6s}")
    for k in rows:
        med = statistics.median(rows[k])
        print(f"{k:24s} {med:12.0f} ({min(rows[k]):.0f}-{max(rows[k]):.0f})"
              f"{'':8s} {statistics.median(ratios[k]):6.2f}")

    from herd_core.assets import dapg_policy_path

    expert = dapg_policy_path(TASK)
    if expert is None:
        print("NPG iteration split skipped: no DAPG expert in the shared data")
        return
    split = npg_iteration_split(expert, args.iters + 1)
    print(f"\none NPG iteration (12 x {HORIZON} steps, 2 workers, torch {args.torch_threads} "
          f"thread(s), checkpoint every iteration):")
    for r in split:
        other = r["total"] - r["sample"] - r["update"]
        print(f"  iteration {r['iteration']}: total {r['total']:.3f} s = sample {r['sample']:.3f}"
              f" + update {r['update']:.3f} + other {other:.3f}")
    for key in ("total", "sample", "update"):
        print(f"  median {key}: {statistics.median(r[key] for r in split):.3f} s")


if __name__ == "__main__":
    main()
