"""Evaluate again, on new scenes, the policy each phase of a run ended with, on that phase's robot.

A phase ends on the first evaluation (24 deterministic episodes) that reaches the threshold q.
Among many noisy evaluations the first to pass is a lucky one, so the recorded rate overstates
the policy. This re-evaluates every phase that ended by training (``phases/NNNN.npz`` at
``alpha_end``) on ``--episodes`` scenes from ``--seed`` (not the run's seeds) and prints the
recorded rate beside the fresh one. It writes nothing.

    python reference_runs/recheck_phase_ends.py reference_runs/door_sawyer_deps_v4 --phases 230-259
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from herd_core.evaluation import evaluate
from herd_core.mujoco_warnings import route_mujoco_warnings
from herd_core.policy import GaussianMLPPolicy
from herd_core.runs import run_folder_argument


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("run", type=run_folder_argument, help="a run folder")
    p.add_argument("--phases", default="0-999999", help="a range FIRST-LAST (inclusive)")
    p.add_argument("--episodes", type=int, default=48, help="fresh episodes per phase")
    p.add_argument("--seed", type=int, default=777, help="scene seed of every re-evaluation")
    p.add_argument("--stochastic", action="store_true",
                   help="sample actions (as training does; the run's evaluations use the mean)")
    args = p.parse_args(argv)
    try:
        first, last = (int(x) for x in args.phases.split("-"))
    except ValueError:
        p.error(f"--phases must be FIRST-LAST, got {args.phases!r}")
    if args.episodes < 1:
        p.error("--episodes must be at least 1")
    route_mujoco_warnings()
    run = args.run
    cfg = run.config()
    rows = []
    for rec in run.phases():
        policy_file = run.phase_file(rec['phase'], ".npz")
        if (not first <= rec["phase"] <= last or rec.get("status") != "done"
                or rec.get("success_rate") is None or not policy_file.is_file()):
            continue        # running, untrained (check passed) or without its policy
        fresh = evaluate(GaussianMLPPolicy.load(policy_file), cfg["task"], cfg["robot"],
                         np.asarray(rec["alpha_end"]), episodes=args.episodes, seed=args.seed,
                         deterministic=not args.stochastic).success_rate
        rows.append((rec["success_rate"], fresh))
        print(f"phase {rec['phase']:4d}: recorded {rec['success_rate']:.3f}, fresh {fresh:.3f} "
              f"({rec['train_iters_used']} iterations)", flush=True)
    if not rows:
        p.error(f"no phase in {args.phases} ended by training with its policy file")
    recorded, fresh = np.array(rows).T
    print(f"{len(rows)} phases: recorded mean {recorded.mean():.3f}, fresh mean {fresh.mean():.3f} "
          f"({args.episodes} {'stochastic' if args.stochastic else 'deterministic'} episodes "
          f"each, seed {args.seed}); fresh below the recorded rate in "
          f"{int((fresh < recorded).sum())} of {len(rows)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
