"""Copy a stopped transfer run into this folder so that it outlives the machine it ran on.

    python reference_runs/snapshot.py RUN [--expert PATH] [--into DIR]

The copy is a normal run folder (``herd status``, ``herd compare``, ``herd transfer --resume``
and the explorer's ``--run`` all read it), minus the ``.lock`` file and minus every
``phases/NNNN.npz`` that is bit-identical to the source expert: those phases were accepted
without training, their policy *is* the third-party DAPG expert, and third-party files are
never part of this repository (the explorer replays the run's expert file for them,
``app.runview.RunView.phase_policy``). Everything else in a run is herd's own output.

A fork names its parent by the path it ran beside (``fork.json``); where the parent, or a
parent's parent, is kept in the same folder, the copy names that copy instead. A fork whose
parent is kept here is kept as a fork that reads its history from it (``inherits``, see
``herd_core.runs``), not as a second copy of that history: a fork made before forks shared
their history is cut down to its own part once its first lines and finished phases are
checked to be byte for byte the kept parent's (forks of a long run are tens of MB each
otherwise). A fork whose parent is not kept here gets its whole history copied in.

It refuses a run that a transfer is still writing (its metrics would run past the commit
point), and a run whose resumable checkpoint is still the expert itself.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import numpy as np

from herd_core.assets import dapg_policy_path
from herd_core.policy import GaussianMLPPolicy
from herd_core.runs import RunDir, atomic_write_bytes, atomic_write_json, lock_holder, read_json
from herd_core.transfer import load_policy

HERE = Path(__file__).resolve().parent


def same_policy(a: GaussianMLPPolicy, b: GaussianMLPPolicy) -> bool:
    return (len(a.weights) == len(b.weights)
            and all(np.array_equal(x, y) for x, y in zip(a.weights, b.weights, strict=True))
            and all(np.array_equal(x, y) for x, y in zip(a.biases, b.biases, strict=True))
            and np.array_equal(a.log_std, b.log_std))


def snapshot(run: Path, dest: Path, expert: GaussianMLPPolicy) -> tuple[int, int]:
    """Copy the run folder ``run`` to ``dest`` (replacing it); returns (phase policies kept,
    left out)."""
    pid = lock_holder(run)
    if pid is not None:
        raise SystemExit(f"{run}: a transfer (pid {pid}) is still writing it; stop it first")
    state = read_json(run / "checkpoint" / "state.json")
    if same_policy(GaussianMLPPolicy.load(run / "checkpoint" / state["policy"]), expert):
        raise SystemExit(f"{run}: its checkpoint is still the untrained expert; nothing of "
                         "herd's own to keep")
    tmp = dest.with_name(dest.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(run, tmp, ignore=shutil.ignore_patterns(".lock", "*.tmp*"))
    relink_parents(tmp / "fork.json", dest.parent)
    settle_history(tmp, dest.parent)
    kept = dropped = 0
    for f in sorted((tmp / "phases").glob("*.npz")):
        if same_policy(GaussianMLPPolicy.load(f), expert):
            f.unlink()
            dropped += 1
        else:
            kept += 1
    shutil.rmtree(dest, ignore_errors=True)
    tmp.rename(dest)
    return kept, dropped


def relink_parents(fork_file: Path, into: Path) -> None:
    """A fork names its parent by the path it ran beside; where the parent (or a grandparent)
    is kept in ``into`` under its own name, point the record at that copy instead, so that the
    copies read as one lineage after the machine they ran on is gone."""
    if not fork_file.is_file():
        return
    info = read_json(fork_file)
    level = info
    while level:
        kept = into / Path(level["parent"]).name
        if (kept / "config.json").is_file():
            level["parent"] = str(kept.resolve())
        level = level.get("parent_fork")
    atomic_write_json(fork_file, info)


def settle_history(fork_dir: Path, into: Path) -> None:
    """A kept fork reads its history from its parent only where that parent is kept in
    ``into`` too. A fork that holds a full copy of its history is cut down to its own part
    when its parent is kept there (its first lines and finished phases checked byte for byte
    against the parent's; SystemExit when they differ); a fork that shares its history with a
    parent that is not kept there gets the history copied in, so the copy outlives the
    machine that parent is on."""
    fork_file = fork_dir / "fork.json"
    if not fork_file.is_file():
        return
    info = read_json(fork_file)
    parent = RunDir(info["parent"])
    kept_beside = parent.path.parent.resolve() == into.resolve() and \
        (parent.path / "config.json").is_file()
    if "inherits" in info and not kept_beside:
        _copy_history_in(RunDir(fork_dir), info)
    elif "inherits" not in info and kept_beside:
        _cut_history_down(fork_dir, parent, info)


def _copy_history_in(fork: RunDir, info: dict) -> None:
    whole = fork.metrics_bytes(0, fork.metrics_size())
    for file in fork.phase_files():
        if file.parent != fork.phases_dir:
            for part in (file, file.with_suffix(".npz")):
                if part.is_file():
                    shutil.copyfile(part, fork.phases_dir / part.name)
    atomic_write_bytes(fork.metrics_path, whole)
    atomic_write_json(fork.fork_path, {k: v for k, v in info.items() if k != "inherits"})


def _cut_history_down(fork_dir: Path, parent: RunDir, info: dict) -> None:
    metrics = (fork_dir / "metrics.jsonl").read_bytes()
    shared = len(b"".join(metrics.splitlines(keepends=True)[:int(info["step"])]))
    if parent.metrics_bytes(0, shared) != metrics[:shared]:
        raise SystemExit(f"{fork_dir}: its first {info['step']} metrics lines are not its "
                         f"parent's ({parent.path})")
    first_own = int(info["phase"])
    for file in sorted((fork_dir / "phases").glob("[0-9][0-9][0-9][0-9].*")):
        if int(file.stem) >= first_own:
            continue
        theirs = parent.phase_file(int(file.stem), file.suffix)
        if theirs.is_file() and file.read_bytes() != theirs.read_bytes():
            raise SystemExit(f"{file} differs from its parent's {theirs}")
        if file.suffix == ".json" and not theirs.is_file():
            raise SystemExit(f"{file}: its parent has no {theirs}")
        file.unlink()   # an .npz the parent left out is the expert, left out here too
    atomic_write_bytes(fork_dir / "metrics.jsonl", metrics[shared:])
    atomic_write_json(fork_dir / "fork.json", {**info, "inherits": {"metrics_bytes": shared,
                                                                     "phase": first_own}})


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="copy a stopped transfer run into reference_runs/")
    ap.add_argument("run", type=Path)
    ap.add_argument("--expert", type=Path, default=None,
                    help="the run's source policy (default: the DAPG pickle of its task)")
    ap.add_argument("--into", type=Path, default=HERE, help="where the copy goes (default: here)")
    args = ap.parse_args(argv)
    if not (args.run / "config.json").is_file():
        raise SystemExit(f"{args.run}: not a run folder (no config.json)")
    task = read_json(args.run / "config.json")["task"]
    path = args.expert or dapg_policy_path(task)
    if path is None:
        raise SystemExit(f"no DAPG policy for task {task!r} found; pass --expert")
    dest = args.into / args.run.resolve().name
    kept, dropped = snapshot(args.run, dest, load_policy(path))
    print(f"{dest}: {kept} phase policies kept, {dropped} left out (identical to the expert)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
