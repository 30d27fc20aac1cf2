"""Replay a DEPS run's flat Jacobian samples on new scenes: how many draws make them informative?

A phase's Jacobian sample is *flat* when all n+1 robots returned the same (deterministic rollouts
on one common scene, sparse return): J = 0 and the phase stepped straight at the target. This
re-simulates, for each such phase, its own n+1 robots with the policy it started from (the
previous phase's ``phases/NNNN.npz``) on freshly drawn common scenes, one scene set at a time,
until the returns differ: the rule of ``TransferConfig.jacobian_redraws``. It writes nothing.

    python reference_runs/redraw_flat_jacobians.py reference_runs/door_sawyer_deps_v4 --phases 205,213
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from herd_core.deps import estimate_jacobian, jacobian_returns
from herd_core.mujoco_warnings import route_mujoco_warnings
from herd_core.policy import GaussianMLPPolicy
from herd_core.runs import run_folder_argument
from herd_core.sampler import Sampler


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("run", type=run_folder_argument, help="a deps run folder")
    p.add_argument("--phases", help="comma-separated phase numbers (default: every flat one)")
    p.add_argument("--max-draws", type=int, default=8, help="scene sets per phase at most")
    p.add_argument("--seed", type=int, default=1000, help="scene seeds (phase p uses seed + p)")
    p.add_argument("--workers", type=int, default=0, help="sampler processes (0: in-process)")
    args = p.parse_args(argv)
    route_mujoco_warnings()
    run = args.run
    cfg = run.config()
    if cfg.get("method") != "deps":
        p.error(f"{run.path} is a {cfg.get('method')} run, not deps")
    phases = {rec["phase"]: rec for rec in run.phases() if rec.get("jacobian_rho") is not None}
    if args.phases:
        chosen = [int(x) for x in args.phases.split(",")]
        missing = [c for c in chosen if c not in phases]
        if missing:
            p.error(f"no Jacobian in phase(s) {missing}")
    else:
        chosen = [k for k, rec in phases.items() if np.ptp(rec["jacobian_rho"]) == 0]
    k = int(cfg.get("jacobian_episodes", 1))
    with Sampler(cfg["task"], cfg["robot"], workers=args.workers,
                 ik_max_step=run.ik_max_step()) as sampler:
        for phase in chosen:
            rec = phases[phase]
            policy_file = run.phase_file(phase - 1, ".npz")
            if not policy_file.is_file():
                print(f"phase {phase}: no policy file {policy_file.name} (an untrained phase)",
                      file=sys.stderr)
                continue
            policy = GaussianMLPPolicy.load(policy_file)
            alpha, used = np.asarray(rec["alpha_start"]), np.asarray(rec["jacobian_deltas"])
            robots = np.vstack([alpha[None], alpha + used])
            rng = np.random.default_rng(args.seed + phase)
            rho, batches = jacobian_returns(
                lambda a, seeds, policy=policy: sampler.sample(
                    policy, a, seeds, deterministic=bool(cfg.get("jacobian_deterministic", True)),
                    reward=cfg.get("reward", "sparse")),
                lambda n, rng=rng: rng.integers(0, 2**31 - 1, size=n), robots, k,
                args.max_draws - 1)
            draws = []
            for b in batches:
                r = b.returns.reshape(len(robots), k).mean(axis=1)
                draws.append({"spread": round(float(np.ptp(r)), 3), "distinct": len(np.unique(r)),
                              "success_rate": round(b.success_rate, 3)})
            J = estimate_jacobian(used, rho[1:], float(rho[0]))
            print(json.dumps({"phase": phase, "recorded_spread": float(np.ptp(rec["jacobian_rho"])),
                              "draws": draws, "J_norm": round(float(np.linalg.norm(J)), 3)}),
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
