"""How far a run's value baseline is from the returns it should predict: the run's last
checkpoint (policy and baseline) plays episodes with sampled actions, as training does, on the
robot it is training on, and V(s_t, t) is set beside the Monte-Carlo discounted return of
each step, the finite-horizon value that the time limit ends (``TransferConfig.bootstrap_time_limit``
false).

A baseline fitted to targets bootstrapped at the time limit (runs made before that setting)
is only pinned to its own extrapolation V(s, T), which no sample fits; the rows show where it
went (late in the DEPS forks: −15,000 at the end of failing episodes, whose returns lie in
[−20, 1,300]). ``vf_mse_before`` in metrics.jsonl cannot show it: it measures the fit to
those same bootstrapped targets. Writes nothing, so it can run beside the live transfer.

    python reference_runs/value_baseline.py reference_runs/door_sawyer_deps_v4_step3e-3_logstd-5
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from herd_core.mujoco_warnings import route_mujoco_warnings
from herd_core.rl.baseline import MLPBaseline
from herd_core.rl.gae import discounted_returns
from herd_core.runs import RunDir, phase_robot, read_json, run_folder_argument
from herd_core.sampler import HORIZON, Sampler


def value_rows(run: RunDir, episodes: int, seed: int, horizon: int = HORIZON,
               workers: int = 0) -> list[str]:
    """The report's lines (see the module docstring)."""
    checkpoint = run.load_checkpoint()
    if checkpoint is None:
        raise SystemExit(f"{run.path} has no checkpoint yet")
    _, policy, baseline_state = checkpoint
    baseline = MLPBaseline.from_state_dict(baseline_state)
    cfg = run.config()
    files = run.phase_files()
    if not files:
        raise SystemExit(f"{run.path} has no phase yet")
    alpha = phase_robot(read_json(files[-1]))
    gamma = float(cfg.get("gamma", 0.995))
    with Sampler(str(cfg["task"]), str(cfg["robot"]), workers=workers, seed=seed,
                 ik_max_step=run.ik_max_step()) as sampler:
        batch = sampler.sample(policy, np.repeat(alpha[None], episodes, axis=0),
                               seed + np.arange(episodes), horizon=horizon)
    v_all, mc_all, t_all, v_end = [], [], [], []
    for path in batch.paths:
        t = np.arange(path.length)
        v_all.append(baseline.predict(path.obs, t))
        mc_all.append(discounted_returns(path.sparse_rewards, gamma))
        t_all.append(t)
        v_end.append(float(baseline.predict(path.last_obs[None], np.array([path.length]))[0]))
    v, mc, t = np.concatenate(v_all), np.concatenate(mc_all), np.concatenate(t_all)
    late = t >= max(0, horizon - 10)

    def rms(mask: np.ndarray) -> float:
        return float(np.sqrt(np.mean((v[mask] - mc[mask]) ** 2)))

    succ = sum(p.succeeded for p in batch.paths)
    return [
        f"{run.path}: the last checkpoint's baseline on {episodes} sampled episodes of the "
        f"newest phase's robot ({succ} succeeded), bootstrap_time_limit "
        f"{cfg.get('bootstrap_time_limit', True)}",
        f"  Monte-Carlo returns: {mc.min():.1f} to {mc.max():.1f}",
        f"  V: {v.min():.1f} to {v.max():.1f}; V(s_T, T) {min(v_end):.1f} to {max(v_end):.1f}",
        f"  RMS(V − return): all steps {rms(np.ones_like(late)):.1f}, the last 10 steps "
        f"{rms(late):.1f}" + (f", the rest {rms(~late):.1f}" if (~late).any() else ""),
    ]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("run", type=run_folder_argument, help="a transfer run folder")
    p.add_argument("--episodes", type=int, default=24, help="default 24")
    p.add_argument("--seed", type=int, default=900, help="the first scene's seed")
    p.add_argument("--horizon", type=int, default=HORIZON, help=argparse.SUPPRESS)  # tests
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error("need --episodes >= 1")
    route_mujoco_warnings()
    print("\n".join(value_rows(args.run, args.episodes, args.seed, args.horizon)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
