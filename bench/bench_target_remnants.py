"""What cutting the ADROIT remnants from the target robot saves: env steps/s at α = 1 with the
cut (herd's target robot) against the same robot with the remnants' collisions restored.

    python bench/bench_target_remnants.py [--robot sawyer] [--reps 5] [--steps 200]

``TargetRemnants`` (herd_core/evolution.py) clears the contype/conaffinity of the ε-sized
ADROIT geoms at α = 1 only. Both variants replay the same seeded actions from the same reset
in one process, interleaved rep by rep, so the ratio is taken side by side on a noisy machine.
It also prints how far apart the gripper's path ends up, to show that the cut removes cost,
not behaviour.
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="sawyer")
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--steps", type=int, default=200)
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    from herd_core.env import make_env
    from herd_core.evolution import RemnantWriter

    env = make_env("door", args.robot)
    m, d = env.model, env.data
    # restores the source robot's collision flags: what the target would have without the cut
    remnants = RemnantWriter(env.space.remnants, m)
    actions = 0.5 * np.random.default_rng(0).uniform(-1, 1, (args.steps, env.task.act_dim))

    def episode(cut: bool) -> tuple[float, float, float, np.ndarray]:
        env.reset(seed=0)
        env.set_alpha(np.ones(env.space.dim))   # the target robot: remnants cut
        if not cut:
            remnants.apply(np.zeros(env.space.dim))
        env.reset(seed=0)
        ncon = nefc = 0
        path = np.empty((args.steps, 3))
        t0 = time.perf_counter()
        for t, a in enumerate(actions):
            env.step(a)
            ncon += d.ncon
            nefc += d.nefc
            path[t] = d.site_xpos[env.task.grasp_site]
        rate = args.steps / (time.perf_counter() - t0)
        return rate, ncon / args.steps, nefc / args.steps, path

    rows = {True: [], False: []}
    for _ in range(args.reps):
        for cut in (True, False):
            rows[cut].append(episode(cut))
    ratio = statistics.median(c[0] / u[0] for c, u in zip(rows[True], rows[False], strict=True))
    print(f"door -> {args.robot} at alpha = 1, {args.steps} seeded random-action steps, "
          f"{args.reps} interleaved reps")
    for cut, label in ((True, "remnants cut (herd)"), (False, "remnants colliding")):
        rate, ncon, nefc, _ = rows[cut][-1]
        print(f"  {label:22s} {statistics.median(r[0] for r in rows[cut]):8.0f} env-steps/s"
              f"   contacts {ncon:5.1f}   constraint rows {nefc:6.1f}")
    gap = np.abs(rows[True][-1][3] - rows[False][-1][3]).max()
    print(f"  speed-up {ratio:.2f} x; the gripper's paths differ by at most {gap:.1e} m")


if __name__ == "__main__":
    main()
