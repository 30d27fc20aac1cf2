"""Robot switch cost: α applied in place (set_alpha) vs a from-scratch compile, side by side.

    python bench/bench_alpha_switch.py [--task door] [--robot sawyer] [--reps 7]

Each rep times both paths on the same random α vectors, interleaved, so that this VM's speed
drift hits both alike; the ratio is taken per rep and its median printed. No assertions: the
≤ 0.5 ms goal and the ≥ 20× goal are read off the output.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from herd_core.assembly.model import EvolvableModel, compile_model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="door")
    parser.add_argument("--robot", default="sawyer")
    parser.add_argument("--reps", type=int, default=7)
    parser.add_argument("--switches", type=int, default=200, help="in-place switches per rep")
    parser.add_argument("--compiles", type=int, default=5, help="recompiles per rep")
    args = parser.parse_args()

    evolvable = EvolvableModel(args.task, args.robot)
    rng = np.random.default_rng(0)
    compile_model(args.task, args.robot, None)  # warm the caches (robosuite models, spec)
    in_place, recompile, ratios = [], [], []
    for _ in range(args.reps):
        alphas = rng.uniform(0.0, 1.0, size=(args.switches, evolvable.space.dim))
        t0 = time.perf_counter()
        for a in alphas:
            evolvable.set_alpha(a)
        t_in = (time.perf_counter() - t0) / args.switches
        t0 = time.perf_counter()
        for a in alphas[: args.compiles]:
            compile_model(args.task, args.robot, a)
        t_re = (time.perf_counter() - t0) / args.compiles
        in_place.append(t_in)
        recompile.append(t_re)
        ratios.append(t_re / t_in)
    print(f"{args.task}/{args.robot}: D = {evolvable.space.dim}, nv = {evolvable.model.nv}, "
          f"nbody = {evolvable.model.nbody}")
    print(f"set_alpha (writes + mj_setConst): median {1e3 * np.median(in_place):.3f} ms "
          f"[{1e3 * min(in_place):.3f}–{1e3 * max(in_place):.3f}]")
    print(f"compile_model (spec edit + compile + mj_setConst): median {1e3 * np.median(recompile):.1f} ms "
          f"[{1e3 * min(recompile):.1f}–{1e3 * max(recompile):.1f}]")
    print(f"ratio recompile / in place: median {np.median(ratios):.0f}x over {args.reps} interleaved reps")


if __name__ == "__main__":
    main()
