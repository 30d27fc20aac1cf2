"""Cost of one "follow the run" look at a long run: re-reading the folder against reading only
what changed since the last look (``app.runview.load_run(previous=...)``).

    python bench/bench_run_follow.py [RUN] [--reps 5] [--records 10]

RUN (default: the DEPS reference run) is copied to a temporary folder first, so a transfer
that is writing it is neither disturbed nor read half-way. Each repetition appends
``--records`` copies of the last metrics record and rewrites the last phase file, as a live
transfer does between two looks (every 10 s), then times a full ``load_run`` and an incremental
one back to back (the machine drifts over minutes, so the ratio is taken within a repetition)
and checks that both read the same. Medians over repetitions; nothing is asserted.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from app.runview import load_run
from herd_core.runs import RunDir, read_json

DEFAULT_RUN = Path(__file__).resolve().parents[1] / "reference_runs" / "door_sawyer_deps_v4"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", nargs="?", type=Path, default=DEFAULT_RUN)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--records", type=int, default=10, help="records appended between looks")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / "run"
        shutil.copytree(args.run, copy, ignore=shutil.ignore_patterns("checkpoint", ".lock"))
        run = RunDir(copy)
        last_metric = run.metrics()[-1]
        last_phase = run.phase_files()[-1]
        view = load_run(copy)
        print(f"{args.run}: {len(view.metrics):,} records "
              f"({run.metrics_size() / 1e6:.1f} MB), {len(view)} phases")
        full_s, incr_s = [], []
        for _ in range(args.reps):
            for _ in range(args.records):
                run.append_metric(last_metric)
            run.write_phase(int(last_phase.stem), read_json(last_phase))
            t0 = time.perf_counter()
            full = load_run(copy)
            t1 = time.perf_counter()
            view = load_run(copy, previous=view)
            t2 = time.perf_counter()
            if full.metrics != view.metrics or full.phases != view.phases:
                raise SystemExit("the incremental read differs from the full one")
            full_s.append(t1 - t0)
            incr_s.append(t2 - t1)
    full_ms, incr_ms = 1e3 * statistics.median(full_s), 1e3 * statistics.median(incr_s)
    print(f"full re-read      {full_ms:8.1f} ms per look")
    print(f"only what changed {incr_ms:8.1f} ms per look  ({full_ms / incr_ms:.0f}x less)")


if __name__ == "__main__":
    main()
