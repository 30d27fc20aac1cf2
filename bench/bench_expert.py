"""Cost of learning the door expert: behaviour cloning, and one DAPG iteration split into
sampling, the demo-gradient term, the NPG step and the baseline fit.

    python bench/bench_expert.py [--episodes 200] [--workers 2] [--reps 2]

Needs the door demonstrations (shared data). The machine's speed drifts (performance.md §0):
compare numbers only within one run of this script. One DAPG iteration at the defaults (200
episodes) is what ``herd expert`` repeats ``--iters`` times; multiply to budget a run.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import time
import warnings

import numpy as np
import torch

from herd_core.assets import shared_data_dir
from herd_core.dapg import BCConfig, DAPGWeights, behaviour_clone, demo_arrays, demo_gradient
from herd_core.expert import dapg_rewards, load_demos
from herd_core.rl.baseline import MLPBaseline
from herd_core.rl.gae import batch_targets
from herd_core.rl.npg import NPGConfig, npg_update
from herd_core.sampler import Sampler


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--reps", type=int, default=2)
    args = ap.parse_args()
    warnings.filterwarnings("ignore")
    torch.set_num_threads(1)
    root = shared_data_dir()
    if root is None:
        raise SystemExit("needs the shared data (door demonstrations)")
    demos = load_demos("door", root / "hand_dapg/dapg/demonstrations/door-v0_demos.pickle")
    obs_d, act_d = demo_arrays(demos)
    rows: dict[str, list[float]] = {}

    @contextlib.contextmanager
    def timed(name: str):
        t0 = time.perf_counter()
        yield
        rows.setdefault(name, []).append(time.perf_counter() - t0)

    sample_row = f"sample {args.episodes} episodes"
    with Sampler("door", "sawyer", workers=args.workers, seed=0) as sampler:
        alpha = np.zeros((args.episodes, sampler.alpha_dim))
        for rep in range(args.reps):
            with timed(f"BC (5 epochs, {len(obs_d)} pairs)"):
                policy = behaviour_clone(obs_d, act_d, BCConfig(), seed=rep).policy
            with timed(sample_row):
                batch = sampler.sample(policy, alpha, np.arange(args.episodes) + 1000 * rep,
                                       deterministic=False, reward="dense")
            base = MLPBaseline(39, seed=rep)
            v = base.predict(batch.obs, batch.steps)
            paths, s = [], 0
            for p in batch.paths:
                paths.append({"rewards": dapg_rewards("door", p), "values": v[s:s + p.length],
                              "terminated": False, "last_value": float(v[s + p.length - 1])})
                s += p.length
            adv, ret = batch_targets(paths, 0.995, 0.97)
            w = DAPGWeights().weight(0, (adv - adv.mean()) / (adv.std() + 1e-6))
            with timed("demo gradient"):
                extra = demo_gradient(policy, obs_d, act_d, w, len(adv))
            with timed("NPG step (10 CG iterations)"):
                npg_update(policy, batch.obs, batch.act, adv, NPGConfig(step_size=0.05),
                           extra_grad=extra)
            with timed("baseline fit (2 epochs)"):
                base.fit(batch.obs, batch.steps, ret, seed=0)
            rows.setdefault("env steps/s", []).append(batch.env_steps / rows[sample_row][-1])
    print(f"{'':34s} median of {args.reps}")
    for name, values in rows.items():
        unit = "" if name == "env steps/s" else " s"
        print(f"{name:34s} {statistics.median(values):10.3f}{unit}")


if __name__ == "__main__":
    main()
