"""Which way did a DEPS run's Jacobians pull each evolution parameter?

For every phase with a non-zero J (flat samples, J = 0, carry no direction) this reads J and the
step l from ``phases/NNNN.json`` and prints, per parameter: α now, how often J_i < 0 (the reward
fell as α_i grew), the mean of J_i/‖J‖ (1/√D ≈ 0.16 if J pulled every parameter alike) and the
mean step l_i against the mean step over all parameters. It reads the run; it simulates nothing.

    python reference_runs/parameter_pull.py reference_runs/door_sawyer_deps_v4 --since 210
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from herd_core.assembly.parameters import parameter_names
from herd_core.runs import run_folder_argument


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("run", type=run_folder_argument, help="a deps run folder")
    p.add_argument("--since", type=int, default=0, help="first phase to count")
    p.add_argument("--top", type=int, default=8, help="parameters to print, most held back first")
    args = p.parse_args(argv)
    run = args.run
    cfg = run.config()
    if cfg.get("method") != "deps":
        p.error(f"{run.path} is a {cfg.get('method')} run, not deps")
    names = parameter_names(cfg["robot"])
    J, steps, phases, flat = [], [], [], 0
    for ph in run.phases():
        if ph.get("J") is None or ph["phase"] < args.since:
            continue
        j = np.asarray(ph["J"], dtype=np.float64)
        if not j.any():
            flat += 1
            continue
        J.append(j / np.linalg.norm(j))
        steps.append(np.asarray(ph["l"], dtype=np.float64))
        phases.append(ph["phase"])
    if not J:
        p.error(f"{run.path} has no non-zero Jacobian since phase {args.since}")
    Jn, L = np.array(J), np.array(steps)
    alpha = np.asarray(run.metrics()[-1]["alpha"], dtype=np.float64)
    print(f"{run.path}: {len(J)} non-zero Jacobians in phases {phases[0]}–{phases[-1]} "
          f"({flat} flat ones left out); mean step per parameter {L.mean():+.4f}")
    print(f"{'parameter':<24} {'α now':>6} {'J_i < 0':>9} {'J_i/‖J‖':>8} {'step l_i':>9}")
    pull = Jn.mean(axis=0)
    for i in np.argsort(pull)[:args.top]:
        print(f"{names[i]:<24} {alpha[i]:6.3f} {int((Jn[:, i] < 0).sum()):4d}/{len(J):<4d} "
              f"{pull[i]:+8.3f} {L[:, i].mean():+9.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
