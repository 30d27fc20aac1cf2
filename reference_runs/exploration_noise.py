"""How a policy's sampled success depends on its arm actions' exploration noise: the run's
policy played with sampled actions on the same scenes and the same noise draws, with its log_std
as it is, and with each ADROIT arm action's log_std (then all of them together) set to each of
``--log-std``'s values; with ``--shift``, also every action's log_std (arm and hand) moved by
each of its values, beside the mean actions' success on the same scenes: how much of the
mean's success the sampled policy would keep with less noise (``herd fork --log-std-shift``).

NPG shrinks the arm actions' log_std until mjrl's floor holds it (``TransferConfig.min_log_std``,
−3): whether that floor binds, and how much success the noise it leaves costs, is what the rows
say. Late in a transfer the training batches are sampled, and under the sparse reward their
successes are all the signal NPG has. It uses a run's newest checkpoint on the robot it is
training on, or with ``--phase N`` the policy that ended phase N on that phase's robot, and writes
nothing, so it can run beside the live transfer.

    python reference_runs/exploration_noise.py reference_runs/door_sawyer_deps_v4_step3e-3
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from herd_core.env import make_env
from herd_core.evaluation import run_episode
from herd_core.evolution import alpha_progress
from herd_core.mujoco_warnings import route_mujoco_warnings
from herd_core.policy import GaussianMLPPolicy
from herd_core.runs import phase_robot, run_folder_argument
from herd_core.tasks.base import SUCCESS_STEPS


def _floats(text: str) -> list[float]:
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not values or not all(np.isfinite(values)):
        raise argparse.ArgumentTypeError(f"expected finite numbers, got {text!r}")
    return values


def with_log_std(policy: GaussianMLPPolicy, actions: list[int], value: float) -> GaussianMLPPolicy:
    """A copy of ``policy`` whose ``actions`` have log_std ``value`` (no floor: the point is to
    try values below NPG's)."""
    out = policy.copy()
    out.log_std[actions] = value
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("run", type=run_folder_argument, help="a transfer run folder")
    p.add_argument("--episodes", type=int, default=48, help="scenes per row (default 48)")
    p.add_argument("--seed", type=int, default=6000, help="the first scene's seed")
    p.add_argument("--phase", type=int, help="the policy that ended this phase, on its robot")
    p.add_argument("--log-std", type=_floats, default=[-4.0, -3.5, -2.5],
                   help="values to try, comma-separated, written --log-std=-4,-3 (default -4,-3.5,-2.5)")
    p.add_argument("--shift", type=_floats, default=[],
                   help="also move every action's log_std by each value, comma-separated, "
                   "written --shift=-1,-2")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error("need --episodes >= 1")
    route_mujoco_warnings()
    run = args.run
    cfg = run.config()
    try:
        policy, what, record = run.phase_policy(args.phase)
    except ValueError as e:
        p.error(str(e))
    alpha = phase_robot(record)
    env = make_env(cfg["task"], cfg["robot"], alpha=alpha, ik_max_step=run.ik_max_step())
    arm = list(env.task.arm_joints)
    seeds = args.seed + np.arange(args.episodes)

    def success(pol: GaussianMLPPolicy) -> int:
        # the same scene and the same standard-normal draws for every row, so rows differ by
        # the noise's scale only
        return sum(run_episode(env, pol, int(s), deterministic=False,
                               rng=np.random.default_rng([args.seed, i]))[0] > SUCCESS_STEPS
                   for i, s in enumerate(seeds))

    print(f"{run.path}: {what} on phase {record['phase']}'s robot (‖α‖/‖1‖ "
          f"{alpha_progress(alpha):.3f}), scenes {seeds[0]}–{seeds[-1]}, "
          "sampled actions")
    own = ", ".join(f"{n} {policy.log_std[j]:+.2f}" for j, n in enumerate(arm))
    print(f"  as it is ({own}; floor {policy.min_log_std:+.1f}): "
          f"{success(policy)} of {args.episodes}")
    for value in args.log_std:
        cells = [f"{n} {success(with_log_std(policy, [j], value))}" for j, n in enumerate(arm)]
        every = success(with_log_std(policy, list(range(len(arm))), value))
        print(f"  log_std {value:+.2f}: alone {', '.join(cells)}; all {len(arm)} together "
              f"{every} (of {args.episodes})", flush=True)
    if args.shift:
        mean = sum(run_episode(env, policy, int(s))[0] > SUCCESS_STEPS for s in seeds)
        cells = []
        for shift in args.shift:
            quieter = policy.copy()
            quieter.log_std = quieter.log_std + shift
            cells.append(f"{shift:+g}: {success(quieter)}")
        print(f"  every action's log_std moved by {', '.join(cells)}; mean actions {mean} "
              f"(of {args.episodes})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
