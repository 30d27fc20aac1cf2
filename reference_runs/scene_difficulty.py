"""Whether a door policy's failures are luck or the scene: each scene played several times
with sampled actions (and once with the mean), the scenes counted by how often they succeed,
beside what that count would be if every scene were alike, and where the door of the scenes
that never succeed stands, and how the mean actions drive the arm in the nearer and the
further half of the door positions.

A 24-episode evaluation that stays near 0.3 for thousands of iterations (``herd status``) can
mean a policy that succeeds 3 times in 10 on every scene, or one that always succeeds on some
scenes and never on others. Only the second points at the robot (a door position the current
robot cannot reach or work) rather than at the evaluation's noise. It uses a run's newest
checkpoint on the robot it is training on, or with ``--phase N`` the policy that ended phase N
on that phase's robot (``--on-phase B``: on phase B's robot instead), and writes nothing, so
it can run beside the live transfer.

For the two halves it also reports, from the mean-action episodes, whether the handle turned,
how often the ADROIT arm command sat at the end of its range, how far each arm coordinate was
asked to go, where the palm ended up against the handle, and how far the robot's wrist lagged
the command (:meth:`herd_core.env.HerdEnv.arm_tracking`): whether the policy stops asking
for the next stage of the task or asks and the robot does not follow.

    python reference_runs/scene_difficulty.py reference_runs/door_sawyer_deps_v4_stochastic
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable

import numpy as np

from herd_core.env import HerdEnv, make_env
from herd_core.evaluation import run_episode
from herd_core.evolution import alpha_progress
from herd_core.mujoco_warnings import route_mujoco_warnings
from herd_core.runs import phase_robot, read_json, run_folder_argument
from herd_core.tasks.base import SUCCESS_STEPS
from herd_core.tasks.door import HANDLE_TURNED


def alike_counts(rate: float, scenes: int, repeats: int) -> list[float]:
    """Expected number of scenes with k = 0..repeats successes if every scene succeeded with
    the same probability ``rate`` (binomial)."""
    return [scenes * math.comb(repeats, k) * rate ** k * (1 - rate) ** (repeats - k)
            for k in range(repeats + 1)]


def arm_trace() -> tuple[list, dict, Callable[[HerdEnv], None]]:
    """An ``on_step`` callback for :func:`run_episode` and what it gathers: per step the arm's
    command against the wrist (:class:`herd_core.env.ArmTracking`), and the furthest latch turn
    and the last palm − handle offset of the episode."""
    steps: list = []
    far = {"latch": 0.0, "gap": np.zeros(3)}

    def watch(env: HerdEnv) -> None:
        steps.append(env.arm_tracking())
        far["latch"] = max(far["latch"], float(env.data.qpos[env.task.latch_adr]))
        far["gap"] = env.data.site_xpos[env.task.grasp_site] - env.data.site_xpos[env.task.handle_site]

    return steps, far, watch


def arm_summary(joints: tuple[str, ...], episodes: list[tuple[list, dict]]) -> list[str]:
    """Lines on a set of mean-action episodes: handle turned, per arm coordinate the share of
    steps at its range's end, the median (over episodes) of the furthest it was asked to go
    either way, the median lag reached − asked over all steps; the median final palm − handle."""
    asked = np.array([[t.asked for t in steps] for steps, _ in episodes])      # (E, T, J)
    reached = np.array([[t.reached for t in steps] for steps, _ in episodes])
    limit = np.array([[t.at_limit for t in steps] for steps, _ in episodes])
    turned = sum(far["latch"] > HANDLE_TURNED for _, far in episodes)
    gap = np.median(np.array([far["gap"] for _, far in episodes]), axis=0) * 100
    lag = np.median((reached - asked).reshape(-1, len(joints)), axis=0)
    lo, hi = np.median(asked.min(axis=1), axis=0), np.median(asked.max(axis=1), axis=0)
    lines = [f"handle turned in {turned} of {len(episodes)}; palm − handle at the end, median "
             f"({gap[0]:+.1f}, {gap[1]:+.1f}, {gap[2]:+.1f}) cm"]
    for j, name in enumerate(joints):
        lines.append(f"{name}: asked {lo[j]:+.2f} to {hi[j]:+.2f}, at its range's end in "
                     f"{100 * limit[:, :, j].mean():.0f} % of steps, reached − asked "
                     f"{lag[j]:+.3f} (medians)")
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("run", type=run_folder_argument, help="a door run folder")
    p.add_argument("--episodes", type=int, default=48, help="scenes (default 48)")
    p.add_argument("--repeats", type=int, default=4, help="sampled episodes per scene (default 4)")
    p.add_argument("--seed", type=int, default=5000, help="the first scene's seed")
    p.add_argument("--phase", type=int, help="the policy that ended this phase, on its robot")
    p.add_argument("--on-phase", type=int, metavar="B",
                   help="play on phase B's robot instead: whether a failure is the policy's or "
                        "the robot's (a policy that served a scene on its own robot, tried on "
                        "a later one, and the reverse)")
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
    if args.on_phase is not None:
        robot_file = run.phase_file(args.on_phase)
        if not robot_file.is_file():
            p.error(f"--on-phase: phase {args.on_phase} of {run.path} has no record")
        record = read_json(robot_file)
    alpha = phase_robot(record)
    env = make_env("door", cfg["robot"], alpha=alpha, ik_max_step=run.ik_max_step())
    seeds = args.seed + np.arange(args.episodes)
    sampled = np.zeros((args.repeats, args.episodes), dtype=bool)
    mean = np.zeros(args.episodes, dtype=bool)
    doors = np.zeros((args.episodes, 3))
    traces: list[tuple[list, dict]] = []
    for i, s in enumerate(seeds.tolist()):
        steps, far, watch = arm_trace()
        hits, _ = run_episode(env, policy, s, deterministic=True, on_step=watch)
        traces.append((steps, far))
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
          f"{alpha_progress(alpha):.3f}), scenes {seeds[0]}–{seeds[-1]}")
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
    # Under the sparse reward a half whose episodes never succeed gives NPG nothing to follow:
    # how many of its sampled episodes do succeed is how much training signal it has.
    print(f"  sampled actions, nearer half: {int(sampled[:, near].sum())} of "
          f"{sampled[:, near].size} episodes; further half: {int(sampled[:, ~near].sum())} of "
          f"{sampled[:, ~near].size}")
    for half, mask in (("nearer", near), ("further", ~near)):
        lines = arm_summary(env.task.arm_joints, [t for t, m in zip(traces, mask, strict=True) if m])
        print(f"  mean actions, {half} half: {lines[0]}")
        for line in lines[1:]:
            print(f"    {line}")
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
