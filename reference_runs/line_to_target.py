"""How far past its own robot a phase's policy still works: evaluated on the straight line
from that phase's robot to the target F(1).

DEPS moves α by ξ = 0.03 per phase (in a 40-dimensional α); this looks further ahead along the
straight line α(t) = α_end + t·(1 − α_end) at the given fractions t of the way, with the policy
that ended the phase (``phases/NNNN.npz``), the same scenes at every t. It writes nothing.

    python reference_runs/line_to_target.py reference_runs/door_sawyer_deps_v4 --phase 262
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from herd_core.env import make_env
from herd_core.evaluation import evaluate, rate_text
from herd_core.mujoco_warnings import route_mujoco_warnings
from herd_core.policy import GaussianMLPPolicy
from herd_core.runs import phase_robot, read_json, run_folder_argument


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("run", type=run_folder_argument, help="a run folder")
    p.add_argument("--phase", type=int, required=True, help="a phase that ended by training")
    p.add_argument("--fractions", default="0,0.1,0.25,0.5,1",
                   help="comma-separated fractions t of the way from the phase's robot to F(1)")
    p.add_argument("--episodes", type=int, default=24, help="episodes per robot")
    p.add_argument("--seed", type=int, default=777, help="scene seed (the same at every t)")
    args = p.parse_args(argv)
    try:
        fractions = [float(x) for x in args.fractions.split(",")]
    except ValueError:
        p.error(f"--fractions must be numbers, got {args.fractions!r}")
    if not all(0.0 <= t <= 1.0 for t in fractions):
        p.error("--fractions must lie in [0, 1]")
    if args.episodes < 1:
        p.error("--episodes must be at least 1")
    route_mujoco_warnings()
    run = args.run
    cfg = run.config()
    record_file = run.phase_file(args.phase)
    policy_file = run.phase_file(args.phase, ".npz")
    if not record_file.is_file() or not policy_file.is_file():
        p.error(f"phase {args.phase} of {run.path} has no record or saved no policy")
    start = phase_robot(read_json(record_file))
    policy = GaussianMLPPolicy.load(policy_file)
    env = make_env(cfg["task"], cfg["robot"], ik_max_step=run.ik_max_step())
    dim = start.size
    for t in fractions:
        alpha = start + t * (1.0 - start)
        result = evaluate(policy, cfg["task"], cfg["robot"], alpha, episodes=args.episodes,
                          seed=args.seed, env=env)
        successes = int(result.successes.sum())
        print(f"t = {t:4.2f} (‖α‖/‖1‖ {np.linalg.norm(alpha) / np.sqrt(dim):.3f}): "
              f"{rate_text(successes, args.episodes)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
