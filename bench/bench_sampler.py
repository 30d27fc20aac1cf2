"""Sampler throughput on door -> sawyer, against raw ``mj_step`` on the same model, and the
cost of one NPG iteration split into sampling, update and the rest (checkpoint, bookkeeping).

    python bench/bench_sampler.py [--reps 3] [--episodes 12] [--iters 3]

The machine's speed drifts over minutes (shared/reference/performance.md §0), so every rep
measures all variants back to back and ratios are taken within a rep; the table prints medians
over reps. The raw bound replays the controls of the samplers' own episodes with bare
``mj_step``: a trained policy's contacts make physics slower than random controls do, and the
bound must be the physics of the same work. Actions come from the DAPG door expert when
the shared data is present (realistic contacts), else from a random policy.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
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


def record_controls(env, policy, seeds, sampler_seed: int) -> list[tuple[int, np.ndarray]]:
    """The ``ctrl`` of every physics step of the sampler's own episodes ``seeds`` at α = 0.

    Episode i is rebuilt with the sampler's formula (row-wise mean + std · N(0, 1) from
    ``default_rng([sampler_seed, seed])``), so that the raw bound below is the physics of
    exactly the episodes the sampler is timed on, contacts and all."""
    std = np.exp(policy.log_std)
    out = []
    for seed in seeds:
        rng = np.random.default_rng([sampler_seed, int(seed)])
        env.reset(seed=int(seed))
        env.set_alpha(np.zeros(env.space.dim))
        obs, _ = env.reset(seed=int(seed))
        ctrls = np.empty((HORIZON, env.model.nu))
        for t in range(HORIZON):
            a = policy.mean_rowwise(obs[None])[0]
            a = a + std * rng.standard_normal(a.shape)
            obs, *_ = env.step(a)
            ctrls[t] = env.data.ctrl   # what mj_step saw during that env step
        out.append((int(seed), ctrls))
    return out


def replay_env_steps_per_s(task: str, robot: str, episodes) -> float:
    """Bare ``mj_step(nstep=FRAME_SKIP)`` replaying recorded controls: the physics of the same
    episodes with no Python around it (one core)."""
    from herd_core.env import make_env

    env = make_env(task, robot)
    m, d = env.model, env.data
    elapsed = 0.0
    for seed, ctrls in episodes:
        env.reset(seed=seed)
        env.set_alpha(np.zeros(env.space.dim))
        env.reset(seed=seed)
        t0 = time.perf_counter()
        for ctrl in ctrls:
            d.ctrl[:] = ctrl
            mujoco.mj_step(m, d, nstep=FRAME_SKIP)
        elapsed += time.perf_counter() - t0
    return len(episodes) * HORIZON / elapsed


def _replay_worker(args) -> float:
    task, robot, episodes, barrier = args
    replay_env_steps_per_s(task, robot, episodes[:1])   # build and warm up first
    barrier.wait()
    return replay_env_steps_per_s(task, robot, episodes)


def replay_two_cores(pool, barrier, episodes) -> float:
    """The 2-core bound measured, not assumed: two processes replay at the same time."""
    rates = pool.map(_replay_worker, [(TASK, ROBOT, episodes, barrier)] * 2)
    return float(sum(rates))


def sampler_env_steps_per_s(sampler: Sampler, policy, seeds) -> float:
    alphas = np.zeros((len(seeds), sampler.alpha_dim))
    batch = sampler.sample(policy, alphas, np.asarray(seeds), deterministic=False)
    assert batch.env_steps == len(seeds) * HORIZON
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
    parser.add_argument("--skip-npg", action="store_true", help="only the sampler table")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")

    import torch

    torch.set_num_threads(args.torch_threads)
    from herd_core.env import make_env

    env = make_env(TASK, ROBOT)
    policy, what = _policy(env.observation_space.shape[0], env.action_space.shape[0])
    print(f"{TASK} -> {ROBOT}, alpha = 0, {what}, {args.episodes} episodes x {HORIZON} steps, "
          f"stochastic actions; {args.reps} interleaved reps.\nraw = mj_step alone replaying "
          f"the controls of the very episodes the samplers run; the 2-core raw bound is two "
          f"processes replaying at once")
    keys = ("raw, 1 core", "raw, 2 cores", "sampler, in-process", "sampler, 1 worker",
            "sampler, 2 workers")
    rows: dict[str, list[float]] = {k: [] for k in keys}
    ratios: dict[str, list[float]] = {k: [] for k in keys}
    ctx = mp.get_context("spawn")
    with Sampler(TASK, ROBOT, workers=1) as s1, Sampler(TASK, ROBOT, workers=2) as s2, \
            Sampler(TASK, ROBOT, workers=0) as s0, ctx.Pool(2) as pool:
        barrier = ctx.Manager().Barrier(2)
        sampler_env_steps_per_s(s1, policy, [0, 1])  # warm up the workers
        sampler_env_steps_per_s(s2, policy, [0, 1])
        for rep in range(args.reps):
            seeds = list(range(rep * args.episodes, (rep + 1) * args.episodes))
            episodes = record_controls(env, policy, seeds, s0.seed)
            raw1 = replay_env_steps_per_s(TASK, ROBOT, episodes)
            raw2 = replay_two_cores(pool, barrier, episodes)
            got = {"raw, 1 core": raw1, "raw, 2 cores": raw2,
                   "sampler, in-process": sampler_env_steps_per_s(s0, policy, seeds),
                   "sampler, 1 worker": sampler_env_steps_per_s(s1, policy, seeds),
                   "sampler, 2 workers": sampler_env_steps_per_s(s2, policy, seeds)}
            for k, v in got.items():
                rows[k].append(v)
                ratios[k].append(v / (raw2 if k.endswith(("2 workers", "2 cores")) else raw1))
    print(f"{'':22s} {'env-steps/s (median, min-max)':>30s}  {'of its bound':>12s}")
    for k in keys:
        med = statistics.median(rows[k])
        bound = "raw 2 cores" if k.endswith(("2 workers", "2 cores")) else "raw 1 core"
        print(f"{k:22s} {med:10.0f} ({min(rows[k]):.0f}-{max(rows[k]):.0f})"
              f"{'':6s} {statistics.median(ratios[k]):6.2f} x {bound}")
    twice = [r2 / (2 * r1) for r1, r2 in zip(rows["raw, 1 core"], rows["raw, 2 cores"],
                                               strict=True)]
    print(f"(raw 2 cores = {statistics.median(twice):.2f} x twice raw 1 core)")

    from herd_core.assets import dapg_policy_path

    expert = dapg_policy_path(TASK)
    if args.skip_npg:
        return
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
