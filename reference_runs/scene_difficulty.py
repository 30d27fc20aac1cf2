"""Whether a door policy's failures are luck or the scene: each scene played several times
with sampled actions (and once with the mean), the scenes counted by how often they succeed,
beside what that count would be if every scene were alike, and where the door of the scenes
that never succeed stands.

A 24-episode evaluation that stays near 0.3 for thousands of iterations (``herd status``) can
mean a policy that succeeds 3 times in 10 on every scene, or one that always succeeds on some
scenes and never on others. Only the second points at the robot (a door position the current
robot cannot reach or work) rather than at the evaluation's noise. It uses a run's newest
checkpoint on the robot it is training on, or with ``--phase N`` the policy that ended phase N
on that phase's robot, and writes nothing, so it can run beside the live transfer.

    python reference_runs/scene_difficulty.py reference_runs/door_sawyer_deps_v4_stochastic
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from herd_core.env import make_env
from herd_core.evaluation import run_episode
from herd_core.mujoco_warnings import route_mujoco_warnings
from herd_core.runs import phase_robot, run_folder_argument
from herd_core.tasks.base import SUCCESS_STEPS


def alike_counts(rate: float, scenes: int, repeats: int) -> list[float]:
    """Expected number of scenes with k = 0..repeats successes if every scene succeeded with
    the same probability ``rate`` (binomial)."""
    return [scenes * math.comb(repeats, k) * rate ** k * (1 - rate) ** (repeats - k)
            for k in range(repeats + 1)]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("run", type=run_folder_argument, help="a door run folder")
    p.add_argument("--episodes", type=int, default=48, help="scenes (default 48)")
    p.add_argument("--repeats", type=int, default=4, help="sampled episodes per scene (default 4)")
    p.add_argument("--seed", type=int, default=5000, help="the first scene's seed")
    p.add_argument("--phase", type=int, help="the policy that ended this phase, on its robot")
    args = p.parse_args(argv)
    if args.episodes < 2 or args.repeats < 1:
        p.error("need --episodes >= 2 and --repeats >= 1")
    route_mujoco_warnings()
    run = args.run
    cfg = run.config()
    if cfg.get("task") != "door":
        p.error(f"{run.path} is a {cfg.get('task')} run; this reads the door's position")
    try:
        policy, what, record = run.phase_policy(args.phase)
    except ValueError as e:
        p.error(str(e))
    alpha = phase_robot(record)
    env = make_env("door", cfg["robot"], alpha=alpha)
    seeds = args.seed + np.arange(args.episodes)
    sampled = np.zeros((args.repeats, args.episodes), dtype=bool)
    mean = np.zeros(args.episodes, dtype=bool)
    doors = np.zeros((args.episodes, 3))
    for i, s in enumerate(seeds.tolist()):
        hits, _ = run_episode(env, policy, s, deterministic=True)
        mean[i] = hits > SUCCESS_STEPS
        doors[i] = env.task.read_scene(env.model)["door_body_pos"]
        for r in range(args.repeats):
            hits, _ = run_episode(env, policy, s, deterministic=False,
                                  rng=np.random.default_rng([args.seed, i, r]))
            sampled[r, i] = hits > SUCCESS_STEPS
    per_scene = sampled.sum(axis=0)
    rate = float(sampled.mean())
    observed = np.bincount(per_scene, minlength=args.repeats + 1)
    print(f"{run.path}: {what} on phase {record['phase']}'s robot (‖α‖/‖1‖ "
          f"{np.linalg.norm(alpha) / np.sqrt(alpha.size):.3f}), scenes {seeds[0]}–{seeds[-1]}")
    print(f"  sampled actions: success {rate:.3f} over {sampled.size} episodes; mean actions: "
          f"{int(mean.sum())} of {args.episodes} scenes")
    print(f"  scenes by sampled successes out of {args.repeats}: " + ", ".join(
        f"{k}: {n}" for k, n in enumerate(observed.tolist())))
    print("  if every scene were alike:          " + ", ".join(
        f"{k}: {n:.1f}" for k, n in enumerate(alike_counts(rate, args.episodes, args.repeats))))
    near = doors[:, 1] < np.median(doors[:, 1])
    print(f"  mean actions, the half of the scenes with the door nearer (y < "
          f"{np.median(doors[:, 1]):.3f} m): {int(mean[near].sum())} of {int(near.sum())}; "
          f"the further half: {int(mean[~near].sum())} of {int((~near).sum())}")
    never, always = per_scene == 0, per_scene == args.repeats
    for name, mask in (("never succeed", never), ("succeed at least once", ~never),
                       ("always succeed", always)):
        if mask.any():
            x, y, z = doors[mask].mean(axis=0)
            print(f"  {int(mask.sum()):>3} scenes that {name}: door frame at x {x:+.3f}, "
                  f"y {y:.3f}, z {z:.3f} m (mean); mean actions succeed in "
                  f"{int(mean[mask].sum())}")
    for k, axis in enumerate("xyz"):
        if np.std(doors[:, k]) > 0 and np.std(per_scene) > 0:
            print(f"  correlation of the door's {axis} with a scene's successes: "
                  f"{np.corrcoef(doors[:, k], per_scene)[0, 1]:+.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
