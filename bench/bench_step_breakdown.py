"""Where an env step's time goes inside the sampler's loop, against bare ``mj_step`` replaying
the same controls: the ceiling a Python sampler can reach on door -> sawyer.

    python bench/bench_step_breakdown.py [--alpha 0] [--episodes 8]

bench_sampler.py gives the sampler's throughput as a ratio to raw ``mj_step``; this splits the
gap. It runs the in-process sampler (``workers=0``, the workers' own code) with the env's
phases wrapped in timers: action clipping and the controller (``_apply_action``), the physics
(``mj_step``), the task's reward and success (``evaluate``) and the observation (``_observe``);
what is left is the sampler's own loop (policy, noise, recording). Then it replays the recorded
controls with bare ``mj_step`` on the same envs and scenes.

Two numbers matter. ``mj_step in the loop`` against ``mj_step replayed`` is what the Python
between physics steps costs the physics itself (it evicts MuJoCo's data from the caches); no
Python speed-up recovers it, only less Python. ``python per step`` is everything else. A
hot-loop microbenchmark of the same functions reads about half of what they cost here, for the
same reason. The timer wrappers add about 1 µs per phase.
"""

from __future__ import annotations

import argparse
import time
import warnings

import mujoco
import numpy as np

# run as a script: its folder is on sys.path
from bench_sampler import ROBOT, TASK, _policy

import herd_core.env as env_module
from herd_core.sampler import Sampler
from herd_core.tasks import FRAME_SKIP


class _TimedMujoco:
    """The ``mujoco`` module as herd_core.env sees it, with ``mj_step`` timed and its controls
    recorded per MjData."""

    def __init__(self, totals: dict[str, float], controls: dict[int, list[np.ndarray]]):
        self._totals, self._controls = totals, controls

    def __getattr__(self, name):
        return getattr(mujoco, name)

    def mj_step(self, m, d, nstep=1):
        self._controls.setdefault(id(d), []).append(d.ctrl.copy())
        t0 = time.perf_counter()
        mujoco.mj_step(m, d, nstep=nstep)
        self._totals["mj_step"] += time.perf_counter() - t0


def _timed(totals: dict[str, float], key: str, fn):
    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        totals[key] += time.perf_counter() - t0
        return out
    return wrapper


def breakdown(alpha: float, episodes: int, seed0: int) -> dict[str, float]:
    """Seconds per env step of each phase, the loop's total and the bare replay."""
    totals: dict[str, float] = {k: 0.0 for k in ("controller", "mj_step", "evaluate", "observe")}
    controls: dict[int, list[np.ndarray]] = {}
    with Sampler(TASK, ROBOT, workers=0) as sampler:
        policy, _ = _policy(sampler.obs_dim, sampler.act_dim)
        alphas = np.full((episodes, sampler.alpha_dim), alpha)
        sampler.sample(policy, alphas[:1], np.array([seed0 + 10**6]), horizon=10)  # warm up
        envs = sampler._envs   # the in-process sampler's envs: the workers' code, timed here
        for env in envs:
            env._apply_action = _timed(totals, "controller", env._apply_action)
            env._observe = _timed(totals, "observe", env._observe)
            env.task.evaluate = _timed(totals, "evaluate", env.task.evaluate)
        env_module.mujoco = _TimedMujoco(totals, controls)   # type: ignore[assignment]
        try:
            seeds = np.arange(seed0, seed0 + episodes)
            batch = sampler.sample(policy, alphas, seeds)
        finally:
            env_module.mujoco = mujoco
        # Replay: episode i ran on envs[i % len(envs)]; each env's controls are in run order.
        replay = 0.0
        per_env = {id(env.data): iter(controls.get(id(env.data), [])) for env in envs}
        for i, seed in enumerate(seeds):
            env = envs[i % len(envs)]
            env.reset(seed=int(seed))
            env.set_alpha(alphas[i])
            env.reset(seed=int(seed))
            stream = per_env[id(env.data)]
            ctrls = [next(stream) for _ in range(batch.paths[i].length)]
            t0 = time.perf_counter()
            for ctrl in ctrls:
                env.data.ctrl[:] = ctrl
                mujoco.mj_step(env.model, env.data, nstep=FRAME_SKIP)
            replay += time.perf_counter() - t0
    n = batch.env_steps
    out = {k: v / n for k, v in totals.items()}
    out["total"] = batch.wall_time / n
    out["replay"] = replay / n
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description="where an env step's time goes in the sampler")
    parser.add_argument("--alpha", type=float, default=0.0, help="robot a·1 of every episode")
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--reps", type=int, default=3)
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    rows = [breakdown(args.alpha, args.episodes, 1000 * rep) for rep in range(args.reps)]
    med = {k: float(np.median([r[k] for r in rows])) for k in rows[0]}
    python = med["total"] - med["mj_step"]
    print(f"{TASK} -> {ROBOT} at alpha = {args.alpha}·1, in-process sampler, {args.episodes} "
          f"episodes, median of {args.reps} reps, µs per env step ({FRAME_SKIP} physics steps):")
    print(f"  mj_step replayed bare        {med['replay'] * 1e6:7.0f}")
    print(f"  mj_step in the loop          {med['mj_step'] * 1e6:7.0f}  "
          f"({med['mj_step'] / med['replay']:.2f} x replayed)")
    for key in ("controller", "observe", "evaluate"):
        print(f"  {key:28s} {med[key] * 1e6:7.0f}")
    rest = python - med["controller"] - med["observe"] - med["evaluate"]
    print(f"  {'sampler loop':28s} {rest * 1e6:7.0f}  (policy, noise, recording)")
    print(f"  python per step              {python * 1e6:7.0f}")
    print(f"  total                        {med['total'] * 1e6:7.0f}  = "
          f"{med['replay'] / med['total']:.2f} of the replay bound")
    print(f"  with no Python at all, the in-loop physics alone would be "
          f"{med['replay'] / med['mj_step']:.2f} of it")


if __name__ == "__main__":
    main()
