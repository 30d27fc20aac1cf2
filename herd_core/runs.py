"""The run folder of one transfer: what was asked, what happened, and enough to continue.

Layout (everything JSON or ``.npz`` read with ``allow_pickle=False``; nothing is pickled)::

    RUN/
      config.json          the resolved TransferConfig (every field, defaults included) plus
                           {"format": "herd-run-v1", "alpha_dim": D}; written once
      metrics.jsonl        one JSON object per loop step, appended (see below)
      phases/NNNN.json     phase NNNN: alpha_start, l, target, J and the Jacobian returns (DEPS),
                           check/skip outcome, and once finished alpha_end and its cost
      phases/NNNN.npz      the policy that finished phase NNNN (GaussianMLPPolicy.save format)
      checkpoint/state.json          the commit point: loop state, counters, RNG state,
                                     metrics_bytes, and the names of the two files below
      checkpoint/policy-SSSSSSS.npz  policy after step SSSSSSS
      checkpoint/baseline-SSSSSSS.npz  value baseline (weights + Adam state, MLPBaseline.state_dict)
      policy.npz, result.json        the final policy and outcome, once the run is finished
      placement.json       where the robot's base stood ({"base": [x, y, z], "yaw": rad},
                           herd_core.assembly.placement), written once; runs made before
                           herd wrote it stood it at placement.FIRST_BASE_POSE (or BASE_POSE
                           where that has no entry). A run resumes only on the robots it
                           recorded (:meth:`RunDir.placement_change`)
      fork.json                      only in a fork (``herd fork``): the run it branched from,
                                     at which step, the settings it changed and, in
                                     ``inherits``, the part of its history it reads from there
      .lock                          flock()-ed by the process running the transfer

A metrics record holds at least: ``step`` (0, 1, ...), ``kind`` (``check``: line 5 of
Algorithm 1, ``jacobian``, ``train``: one NPG iteration, ``final_check``: the first evaluation
on F(1), ``final_train``: an NPG iteration on F(1), ``final_confirm``: the fresh evaluation
of ``final_confirm_episodes`` that must confirm a passing one, its count in ``episodes``),
``phase``, ``e`` (iteration in the phase),
``alpha`` (list, α when the step began), ``alpha_progress`` (‖α‖/‖1‖), ``alpha_mean``,
``success_rate`` (this step's evaluation, with mean actions unless ``eval_deterministic`` is
false, or null when it evaluated nothing),
``batch_success_rate``, ``sim_episodes``, ``env_steps``, ``train_iters``, ``evaluations``
(cumulative counts) and ``wall_time`` (seconds, cumulative over resumes). ``train`` records
add the NPG statistics and the iteration's ``sample_time`` / ``update_time``. With
``jacobian_redraws`` > 0, ``jacobian`` records and their phase files add ``jacobian_draws``
(scene sets simulated; every one is in the counts).

Forks share their parent's history instead of copying it. ``fork.json``'s ``inherits``
``{"metrics_bytes": N, "phase": P}`` says that the fork's metrics stream is the parent's first
N bytes followed by the fork's own metrics.jsonl, and that phases before P are the parent's
files (finished phases never change; P, in progress at the fork, is the fork's own copy).
Every offset (``metrics_bytes`` in ``state.json``, :meth:`RunDir.metrics_from`) counts in that
whole stream, so a fork reads, resumes and forks again exactly as a copy would. The parent is
found at the path fork.json names or, when that is gone (a clone, a copied folder), beside
the fork under the same name. Forks made before ``inherits`` hold a full copy.

:func:`run_status` (what ``herd status`` prints) reads where a run stands without writing to
it: running (a transfer holds ``.lock``), stopped (killed or out of budget; resumable),
finished (``result.json``: α = 1 and the target success rate reached) or not started.

Crash safety. Every file is written to a temporary name in the same folder, fsynced and
``os.replace``-d into place, so a reader sees the old or the new version, never a torn one.
A step appends its metrics line (fsynced), then writes the checkpoint files, and finally
replaces ``state.json``, which records the byte length of metrics.jsonl it covers. Resuming
truncates metrics.jsonl to that length: a line appended by a step that was killed before its
commit is dropped and rewritten, identically, when the step runs again (the RNG state is part
of the commit), so the file stays exactly what an uninterrupted run writes.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import tempfile
import time
import zipfile
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from herd_core.policy import GaussianMLPPolicy

FORMAT = "herd-run-v1"
STATE_FORMAT = "herd-run-state-v1"
FORK_FORMAT = "herd-fork-v1"


# -- atomic files --------------------------------------------------------------------------------
def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # some filesystems do not open folders; the rename is still atomic
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via temp file + fsync + os.replace (+ fsync of the folder)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def atomic_write_json(path: str | Path, obj: Any) -> None:
    # allow_nan=False: a NaN in a record is a bug upstream, better found here than by a reader
    atomic_write_bytes(path, (json.dumps(obj, indent=1, allow_nan=False) + "\n").encode())


def atomic_save_npz(path: str | Path, arrays: Mapping[str, np.ndarray]) -> None:
    import io

    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def atomic_save_policy(path: str | Path, policy: GaussianMLPPolicy) -> None:
    """``policy.save`` (the project's format), made durable: save to a temp name, fsync, rename."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.partial")
    policy.save(tmp)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def load_npz(path: str | Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    # a cut-short .npz still starts with the zip magic: numpy then raises BadZipFile/EOFError
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise ValueError(f"{path}: not a readable .npz file ({e})") from e


def read_json(path: str | Path) -> Any:
    """A JSON file's content; a corrupt file is a ValueError that names it."""
    with open(path, encoding="utf-8") as f:
        try:
            return json.load(f)
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not valid JSON ({e}); the file is damaged") from e


# -- the run folder ---------------------------------------------------------------------------------
class RunDir:
    """One run folder. :meth:`create` starts a new one, :meth:`open` an existing one."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._inherited: tuple[RunDir, int, int] | None = None
        self._inherited_read = False   # fork.json is read once, on first use

    # paths
    @property
    def config_path(self) -> Path:
        return self.path / "config.json"

    @property
    def metrics_path(self) -> Path:
        return self.path / "metrics.jsonl"

    @property
    def phases_dir(self) -> Path:
        return self.path / "phases"

    @property
    def checkpoint_dir(self) -> Path:
        return self.path / "checkpoint"

    @property
    def state_path(self) -> Path:
        return self.checkpoint_dir / "state.json"

    @property
    def placement_path(self) -> Path:
        return self.path / "placement.json"

    @property
    def fork_path(self) -> Path:
        return self.path / "fork.json"

    # lifecycle
    @classmethod
    def create(cls, path: str | Path, config: Mapping[str, Any],
               placement: Mapping[str, Any] | None = None) -> RunDir:
        """A new run folder holding ``config`` and ``placement`` (where its robot base stands,
        ``placement.base_pose_record``); refuses a folder that already holds a run."""
        run = cls(path)
        if run.path.exists() and any(run.path.iterdir()):
            raise FileExistsError(f"{run.path} is not empty; resume it or choose another folder")
        run.path.mkdir(parents=True, exist_ok=True)
        run.phases_dir.mkdir(exist_ok=True)
        run.checkpoint_dir.mkdir(exist_ok=True)
        # before config.json, which makes the folder a run: no run without its placement
        run.write_placement(placement)
        atomic_write_json(run.config_path, {"format": FORMAT, **config})
        run.metrics_path.touch()
        return run

    @classmethod
    def read_only(cls, path: str | Path) -> RunDir:
        """An existing run folder, checked, for readers (the explorer): nothing is written,
        so a run may be read while it is still going on."""
        run = cls(path)
        if not run.config_path.is_file():
            raise FileNotFoundError(f"{run.path} is not a herd run folder (no config.json)")
        cfg = read_json(run.config_path)
        if cfg.get("format") != FORMAT:
            raise ValueError(f"{run.config_path}: not a herd run (format {cfg.get('format')!r})")
        return run

    @classmethod
    def open(cls, path: str | Path) -> RunDir:
        """An existing run folder, to be resumed under :meth:`lock` (sub-folders made)."""
        run = cls.read_only(path)
        run.phases_dir.mkdir(exist_ok=True)
        run.checkpoint_dir.mkdir(exist_ok=True)
        run.metrics_path.touch()
        return run

    @contextlib.contextmanager
    def lock(self) -> Iterator[None]:
        """Exclusive use of the folder while a run writes it (a second writer would interleave
        steps). An OS lock: released by the kernel when the holder dies, even by kill -9.

        Once it holds the lock it removes the temp files of writes a kill interrupted (the
        files they were replacing are intact). Only here: before the lock is held they may be
        the live writes of the run that holds it."""
        import fcntl

        fd = os.open(self.path / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise RuntimeError(f"{self.path} is in use by another running transfer") from None
            self._remove_interrupted_writes()
            yield
        finally:
            os.close(fd)

    def _remove_interrupted_writes(self) -> None:
        for folder in (self.path, self.phases_dir, self.checkpoint_dir):
            for pattern in (".*.tmp", ".*.partial", ".*.partial.tmp"):
                for junk in folder.glob(pattern):
                    junk.unlink(missing_ok=True)

    def config(self) -> dict[str, Any]:
        cfg = dict(read_json(self.config_path))
        cfg.pop("format", None)
        return cfg

    def write_placement(self, record: Mapping[str, Any] | None) -> None:
        """Record where the run's robot base stands (``placement.base_pose_record``)."""
        if record is not None:
            atomic_write_json(self.placement_path, dict(record))

    def placement(self) -> dict[str, Any] | None:
        """Where this run's robot base stood: as recorded, or for a run made before herd
        recorded it, the first search's (``placement.FIRST_BASE_POSE``); None for the hand alone."""
        if self.placement_path.is_file():
            return _placement_record(self.placement_path)
        from herd_core.assembly.placement import FIRST_BASE_POSE, base_pose_record
        from herd_core.tasks import make_task

        cfg = self.config()
        task, robot = str(cfg.get("task")), str(cfg.get("robot"))
        first = FIRST_BASE_POSE.get((make_task(task).scene_key, robot))
        return base_pose_record(task, robot, first)

    def placement_moved(self) -> tuple[dict[str, Any], dict[str, Any]] | None:
        """(where this run's robot base stood, where this herd stands it) when they differ."""
        from herd_core.assembly.placement import base_pose_record

        cfg = self.config()
        was, now = self.placement(), base_pose_record(str(cfg.get("task")), str(cfg.get("robot")))
        if was is None or now is None or _same_placement(was, now):
            return None
        return was, now

    def placement_change(self) -> str | None:
        """None when this run's robots stand where this herd builds them; else what moved."""
        moved = self.placement_moved()
        if moved is None:
            return None
        return (f"{self.path} was made with the {self.config().get('robot')} base at "
                f"{placement_text(moved[0])}; this herd stands it at {placement_text(moved[1])} "
                "(herd_core.assembly.placement)")

    def ik_max_step(self) -> float:
        """The robot arm controller's step limit this run simulates with
        (:func:`config_ik_max_step`)."""
        return config_ik_max_step(self.config())

    def check_matches(self, expected: Mapping[str, Any], keys: tuple[str, ...]) -> None:
        """Raise ValueError naming every ``keys`` entry where this run differs from ``expected``."""
        saved = self.config()
        diff = [f"{k}: run has {saved.get(k)!r}, asked for {expected.get(k)!r}"
                for k in keys if saved.get(k) != expected.get(k)]
        if diff:
            raise ValueError(f"{self.path} holds a different run; " + "; ".join(diff))

    # history shared with a parent (forks)
    def inherited(self) -> tuple[RunDir, int, int] | None:
        """(parent, metrics bytes, first own phase) of a fork that reads its history from its
        parent (see the module docstring), or None for a run that holds all of its own."""
        if not self._inherited_read:
            info = self.fork_info() or {}
            share = info.get("inherits")
            if share is not None:
                self._inherited = (self._find_parent(str(info["parent"])),
                                   int(share["metrics_bytes"]), int(share["phase"]))
            self._inherited_read = True
        return self._inherited

    def _find_parent(self, recorded: str) -> RunDir:
        for candidate in (Path(recorded), self.path.parent / Path(recorded).name):
            if (candidate / "config.json").is_file():
                return RunDir(candidate)
        raise FileNotFoundError(
            f"{self.path} is a fork that reads its history up to its fork step from its parent "
            f"{recorded}, which is not there (nor beside the fork as {Path(recorded).name}/)")

    def _own_offset(self) -> int:
        """Where this folder's own metrics.jsonl starts in the run's metrics stream."""
        share = self.inherited()
        return 0 if share is None else share[1]

    # metrics
    def metrics_size(self) -> int:
        """The length in bytes of the run's metrics stream (a fork's inherited part included)."""
        own = self.metrics_path.stat().st_size if self.metrics_path.is_file() else 0
        return self._own_offset() + own

    def metrics_bytes(self, start: int, end: int) -> bytes:
        """Bytes ``start``..``end`` of the run's metrics stream (fewer where it is shorter)."""
        share = self.inherited()
        out = b""
        offset = 0
        if share is not None:
            parent, offset, _ = share
            if start < offset:
                out = parent.metrics_bytes(start, min(end, offset))
        if end > offset and self.metrics_path.is_file():
            with open(self.metrics_path, "rb") as f:
                f.seek(max(0, start - offset))
                out += f.read(end - max(start, offset))
        return out

    def append_metric(self, record: Mapping[str, Any]) -> int:
        """Append one JSON line, fsynced; returns the metrics stream's new length in bytes."""
        line = json.dumps(record, allow_nan=False, separators=(",", ":")) + "\n"
        with open(self.metrics_path, "ab") as f:
            f.write(line.encode())
            f.flush()
            os.fsync(f.fileno())
            return self._own_offset() + f.tell()

    def truncate_metrics(self, nbytes: int) -> None:
        """Cut the metrics back to the ``nbytes`` a checkpoint covers (drops uncommitted lines)."""
        size, own = self.metrics_size(), nbytes - self._own_offset()
        if size < nbytes or own < 0:
            raise ValueError(f"{self.metrics_path} has {size} bytes but the checkpoint covers "
                             f"{nbytes}: the run folder was modified")
        if size > nbytes:
            with open(self.metrics_path, "r+b") as f:
                f.truncate(own)
                f.flush()
                os.fsync(f.fileno())

    def metrics(self) -> list[dict[str, Any]]:
        """Every complete record (a torn last line, from a kill mid-write, is skipped)."""
        return self.metrics_from(0)[0]

    def metrics_from(self, offset: int, end: int | None = None
                     ) -> tuple[list[dict[str, Any]], int]:
        """The complete records from byte ``offset`` on (a line start), up to byte ``end`` if
        given, and the byte offset just past the last of them: a reader that follows a live
        run parses only what is new (a long run's metrics.jsonl reaches tens of MB, seconds of
        parsing)."""
        out: list[dict[str, Any]] = []
        share = self.inherited()
        own_start = 0
        if share is not None:
            parent, own_start, _ = share
            if offset < own_start:
                stop = own_start if end is None else min(end, own_start)
                out, offset = parent.metrics_from(offset, stop)
                if offset < stop:
                    raise ValueError(f"{parent.metrics_path} ends before the {own_start} bytes "
                                     f"that the fork {self.path} inherits from it")
        if (end is not None and offset >= end) or not self.metrics_path.is_file():
            return out, offset
        with open(self.metrics_path, "rb") as f:
            f.seek(offset - own_start)
            for raw in f:
                if not raw.endswith(b"\n") or (end is not None and offset + len(raw) > end):
                    break
                out.append(json.loads(raw))
                offset += len(raw)
        return out, offset

    # phases
    def write_phase(self, index: int, record: Mapping[str, Any],
                    policy: GaussianMLPPolicy | None = None) -> None:
        atomic_write_json(self.phases_dir / f"{index:04d}.json", dict(record))
        if policy is not None:
            atomic_save_policy(self.phases_dir / f"{index:04d}.npz", policy)

    def phase_files(self) -> list[Path]:
        """The phase records' files, in phase order (a fork's first ones its parent's)."""
        own = sorted(self.phases_dir.glob("[0-9][0-9][0-9][0-9].json"))
        share = self.inherited()
        if share is None:
            return own
        parent, _, first_own = share
        return [p for p in parent.phase_files() if int(p.stem) < first_own] + \
            [p for p in own if int(p.stem) >= first_own]

    def phase_file(self, index: int, suffix: str = ".json") -> Path:
        """Where phase ``index``'s record (``.json``) or policy (``.npz``) is, or would be."""
        share = self.inherited()
        if share is not None and index < share[2]:
            return share[0].phase_file(index, suffix)
        return self.phases_dir / f"{index:04d}{suffix}"

    def phases(self) -> list[dict[str, Any]]:
        return [read_json(p) for p in self.phase_files()]

    # checkpoints
    def save_checkpoint(self, step: int, state: Mapping[str, Any], policy: GaussianMLPPolicy,
                        baseline_state: Mapping[str, np.ndarray]) -> None:
        """Write policy and baseline, then commit ``state.json`` naming them; prune old files."""
        pol_name, base_name = f"policy-{step:07d}.npz", f"baseline-{step:07d}.npz"
        atomic_save_policy(self.checkpoint_dir / pol_name, policy)
        atomic_save_npz(self.checkpoint_dir / base_name, baseline_state)
        atomic_write_json(self.state_path, {"format": STATE_FORMAT, "policy": pol_name,
                                            "baseline": base_name, **state})
        for old in self.checkpoint_dir.glob("*.npz"):
            if old.name not in (pol_name, base_name):
                old.unlink(missing_ok=True)

    def load_checkpoint(self) -> tuple[dict[str, Any], GaussianMLPPolicy,
                                       dict[str, np.ndarray]] | None:
        """(state, policy, baseline state) of the last commit, or None before the first one."""
        if not self.state_path.is_file():
            return None
        state = read_json(self.state_path)
        if state.get("format") != STATE_FORMAT:
            raise ValueError(f"{self.state_path}: not a herd checkpoint "
                             f"(format {state.get('format')!r})")
        policy = GaussianMLPPolicy.load(self.checkpoint_dir / state["policy"])
        baseline = load_npz(self.checkpoint_dir / state["baseline"])
        return state, policy, baseline

    def latest_policy(self) -> tuple[GaussianMLPPolicy, str]:
        """The run's newest policy and what it is: the final ``policy.npz`` of a finished run,
        else the last checkpoint's. Safe beside a live transfer, which replaces state.json and
        then deletes the checkpoint it superseded: a file gone between the two reads is read
        again from the new state.json."""
        final = self.path / "policy.npz"
        if (self.path / "result.json").is_file() and final.is_file():
            return GaussianMLPPolicy.load(final), "the final policy (policy.npz)"
        for _ in range(5):
            if not self.state_path.is_file():
                raise FileNotFoundError(f"{self.path} has no checkpoint yet")
            state = read_json(self.state_path)
            file = self.checkpoint_dir / state["policy"]
            try:
                policy = GaussianMLPPolicy.load(file)
            except ValueError:
                if file.exists():
                    raise           # there and unreadable: not a race
                time.sleep(0.2)
                continue
            return policy, (f"the last checkpoint ({state['policy']}, after "
                            f"{state.get('train_iters')} NPG iterations)")
        raise FileNotFoundError(f"{self.checkpoint_dir}: the checkpoint kept changing; try again")

    def phase_policy(self, phase: int | None = None
                     ) -> tuple[GaussianMLPPolicy, str, dict[str, Any]]:
        """(policy, what it is, phase record) to replay: the newest policy (:meth:`latest_policy`)
        with the newest phase's record, or with ``phase`` the policy that ended that phase and
        its record. ValueError when there is no such phase or it saved no policy."""
        if phase is None:
            files = self.phase_files()
            if not files:
                raise ValueError(f"{self.path} has no phase yet")
            policy, what = self.latest_policy()
            return policy, what, read_json(files[-1])
        record_file = self.phase_file(phase)
        policy_file = self.phase_file(phase, ".npz")
        if not record_file.is_file() or not policy_file.is_file():
            raise ValueError(f"phase {phase} of {self.path} has no record or saved no policy")
        return (GaussianMLPPolicy.load(policy_file), f"the policy that ended phase {phase}",
                read_json(record_file))

    def write_result(self, result: Mapping[str, Any], policy: GaussianMLPPolicy) -> None:
        atomic_save_policy(self.path / "policy.npz", policy)
        atomic_write_json(self.path / "result.json", dict(result))

    # forks
    def fork_info(self) -> dict[str, Any] | None:
        """fork.json of a run made by :meth:`branch`, or None for a run started from scratch."""
        return read_json(self.fork_path) if self.fork_path.is_file() else None

    def branch(self, dest: str | Path, config: Mapping[str, Any],
               changed: Mapping[str, tuple[Any, Any]],
               placement: Mapping[str, Any] | None = None,
               edit_policy: Callable[[GaussianMLPPolicy], GaussianMLPPolicy] | None = None,
               edit_state: Callable[[dict[str, Any]], dict[str, Any]] | None = None
               ) -> RunDir:
        """Branch this stopped (or finished) run, as its last checkpoint left it, into the new
        folder ``dest`` with ``config`` (without "format") as its config.json, and record the
        fork there. ``edit_policy`` (the checkpoint's policy → the fork's first policy) and
        ``edit_state`` (its state.json → the fork's) change where the fork starts from;
        ``changed`` must say how. A finished run's result.json and policy.npz stay behind.

        The fork shares what cannot change: the metrics up to the checkpoint's
        ``metrics_bytes`` (lines a kill left uncommitted stay behind) and the finished phases
        are read from this run (``inherits`` in fork.json, see the module docstring); the phase
        in progress and the checkpoint's files are copied, since the fork rewrites them. The
        fork is assembled under a temporary name and renamed into place, so a failed fork
        leaves no half-made run behind."""
        import shutil

        pid = lock_holder(self.path)
        if pid is not None:
            raise ValueError(f"{self.path}: a transfer (pid {pid}) is still writing it; stop it "
                             "first")
        # read, not just copied: a corrupt checkpoint fails here, naming its file, rather than
        # at the fork's first --resume
        checkpoint = self.load_checkpoint()
        if checkpoint is None:
            raise ValueError(f"{self.path} has no checkpoint yet: nothing to branch from")
        state = checkpoint[0]
        target = Path(dest)
        if target.exists() and (not target.is_dir() or any(target.iterdir())):
            raise FileExistsError(f"{target} already exists; a fork needs a new folder")
        tmp = target.with_name(f".{target.name}.fork-tmp")
        if tmp.exists():
            shutil.rmtree(tmp)
        new = RunDir(tmp)
        try:
            new.phases_dir.mkdir(parents=True)
            new.checkpoint_dir.mkdir()
            atomic_write_json(new.config_path, {"format": FORMAT, **config})
            new.write_placement(placement if placement is not None else self.placement())
            shared, first_own = int(state["metrics_bytes"]), int(state["phase"])
            if self.metrics_size() < shared:
                raise ValueError(f"{self.metrics_path} is shorter than its checkpoint says: "
                                 "the run folder was modified")
            new.metrics_path.touch()
            for file in self.phase_files():
                index = int(file.stem)
                if index >= first_own:
                    for part in (file, self.phase_file(index, ".npz")):
                        if part.is_file():
                            shutil.copyfile(part, new.phases_dir / part.name)
            for name in (state["policy"], state["baseline"]):
                shutil.copyfile(self.checkpoint_dir / name, new.checkpoint_dir / name)
            if edit_policy is not None:
                edit_policy(checkpoint[1]).save(new.checkpoint_dir / state["policy"])
            if edit_state is None:
                shutil.copyfile(self.state_path, new.state_path)
            else:
                atomic_write_json(new.state_path, edit_state(read_json(self.state_path)))
            atomic_write_json(new.fork_path, {
                "format": FORK_FORMAT, "parent": str(self.path.resolve()),
                "step": state["step"], "phase": state["phase"],
                "train_iters": state.get("train_iters"), "sim_episodes": state.get("sim_episodes"),
                "changed": {k: [old, new_value] for k, (old, new_value) in changed.items()},
                "inherits": {"metrics_bytes": shared, "phase": first_own},
                "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                # a fork of a fork: the records before the parent's own fork step were
                # written under the grandparent's settings
                "parent_fork": self.fork_info()})
            if target.exists():
                target.rmdir()
            os.replace(tmp, target)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return RunDir(target)


def _placement_record(path: Path) -> dict[str, Any]:
    """A placement.json, checked: ValueError naming the file for anything but
    {"base": [x, y, z], "yaw": rad} of finite numbers."""
    try:
        record = read_json(path)
        base = [float(v) for v in record["base"]]
        yaw = float(record["yaw"])
        if len(base) != 3 or not all(math.isfinite(v) for v in (*base, yaw)):
            raise ValueError
    except (OSError, ValueError, TypeError, KeyError) as e:
        raise ValueError(f"{path}: not a placement record ({{\"base\": [x, y, z], \"yaw\": "
                         f"rad}}, finite numbers): {str(e) or 'a NaN, an inf or not 3 coordinates'}") from None
    return {"base": base, "yaw": yaw}


def placement_text(record: Mapping[str, Any]) -> str:
    """"(0.8, -0.8, 0.112) m, yaw 180°": a placement record for people."""
    return (f"({', '.join(f'{v:g}' for v in record['base'])}) m, "
            f"yaw {math.degrees(float(record['yaw'])):.0f}°")


def _same_placement(a: Mapping[str, Any], b: Mapping[str, Any]) -> bool:
    return bool(np.allclose(a["base"], b["base"], rtol=0, atol=1e-9)
                and abs(float(a["yaw"]) - float(b["yaw"])) <= 1e-9)


def fork_changes_text(fork: Mapping[str, Any]) -> str:
    """"eval_deterministic True → False, q 0.667 → 0.5": what a fork.json changed."""
    changes = ", ".join(f"{k} {old} → {new}" for k, (old, new) in fork.get("changed", {}).items())
    return changes or "no settings changed"


def config_ik_max_step(config: Mapping[str, Any]) -> float:
    """A run config's robot arm step limit (``TransferConfig.ik_max_step``; runs made before
    that setting have the default). Whatever replays a run's robots must use it: the limit is
    part of the robot's dynamics once the confinement opens."""
    from herd_core.control import DEFAULT_IK_MAX_STEP, check_ik_max_step

    return check_ik_max_step(config.get("ik_max_step", DEFAULT_IK_MAX_STEP))


def run_folder_argument(text: str) -> RunDir:
    """argparse ``type=`` for a run folder that a command only reads: a path that is not a run
    is a usage error with the reason, not a traceback."""
    try:
        return RunDir.read_only(text)
    except (FileNotFoundError, ValueError) as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def phase_robot(record: Mapping[str, Any]) -> np.ndarray:
    """The robot of a phase record: where it ended, or its target while it is still training."""
    for key in ("alpha_end", "target", "alpha_start"):
        if record.get(key) is not None:
            return np.asarray(record[key], dtype=np.float64)
    raise ValueError(f"phase {record.get('phase', '?')} records no α")


def rng_state(rng: np.random.Generator) -> dict[str, Any]:
    """The Generator's bit-generator state as plain JSON (ints stay exact)."""
    return json.loads(json.dumps(rng.bit_generator.state))


def rng_from_state(state: Mapping[str, Any]) -> np.random.Generator:
    name = state.get("bit_generator")
    if name != "PCG64":
        raise ValueError(f"unsupported bit generator {name!r} in checkpoint")
    bg = np.random.PCG64()
    bg.state = dict(state)
    return np.random.Generator(bg)


# -- status of a run, for readers ------------------------------------------------------------------
def lock_holder(path: str | Path) -> int | None:
    """PID of the process that holds the run folder's lock (a transfer writing it), or None.

    Read from ``/proc/locks`` rather than by trying the lock: a probe that takes the lock, even
    for a moment, can make a transfer starting at that moment refuse the folder. Where
    ``/proc/locks`` does not exist (not Linux) this returns None."""
    lock = Path(path) / ".lock"
    try:
        st = lock.stat()
        lines = Path("/proc/locks").read_text().splitlines()
    except OSError:
        return None
    device = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    for line in lines:
        fields = line.split()
        # "1: FLOCK  ADVISORY  WRITE 17742 fe:00:5531099 0 EOF" (blocked waiters carry "->")
        if len(fields) >= 6 and fields[1] == "FLOCK" and fields[5] == device:
            return int(fields[4])
    return None


@dataclass(frozen=True)
class RunStatus:
    """Where a run stands, from its files alone (what ``herd status`` prints)."""

    path: Path
    config: dict[str, Any]
    state: str                      # "running", "finished", "stopped" or "not started"
    pid: int | None                 # the transfer writing the folder, while running
    result: dict[str, Any] | None   # result.json, once the run has finished
    last: dict[str, Any] | None     # the last metrics record
    last_evaluation: dict[str, Any] | None   # the last record that evaluated the policy
    phase: dict[str, Any] | None    # the newest phases/NNNN.json
    phases_done: int
    phase_rows: list[dict[str, Any]]  # phase_table() of every phase
    idle_s: float | None            # seconds since metrics.jsonl was last written
    # per hour of run time over the last hour of it: train_iters, sim_episodes, and (for a
    # transfer) how much ‖1 − α‖ shrank (distance)
    recent: dict[str, float] | None
    metrics: list[dict[str, Any]] = field(default_factory=list, repr=False)   # every record
    trend: dict[str, Any] | None = None   # phase_trend() of the phase in progress
    fork: dict[str, Any] | None = None    # fork.json of a run branched from another
    placement_moved: tuple[dict[str, Any], dict[str, Any]] | None = None   # RunDir's: made on
                                                                          # other robots

    def to_json(self, phases: int = 0) -> dict[str, Any]:
        """The status as plain JSON, with the last ``phases`` rows of the phase table."""
        last = self.last or {}
        keys = ("phase", "kind", "alpha_progress", "alpha_mean", "sim_episodes", "env_steps",
                "train_iters", "evaluations", "wall_time")
        ev = self.last_evaluation
        return {"run": str(self.path), "state": self.state, "pid": self.pid,
                **{k: self.config.get(k) for k in ("task", "robot", "method", "seed")},
                **{k: last.get(k) for k in keys},
                "alpha": last.get("alpha"),
                "success_rate": None if ev is None else ev["success_rate"],
                "success_rate_kind": None if ev is None else ev["kind"],
                "phases_done": self.phases_done, "idle_s": self.idle_s, "recent": self.recent,
                "trend": self.trend, "result": self.result, "fork": self.fork,
                "phase_table": self.phase_rows[-phases:] if phases > 0 else []}


def _cosine(a: np.ndarray, b: np.ndarray) -> float | None:
    n = float(np.linalg.norm(a) * np.linalg.norm(b))
    return float(a @ b) / n if n > 0 else None


def phase_table(phases: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per phase record: where it went, what it cost, and two diagnostics of DEPS.

    ``step_cos`` is the cosine between the step l and the straight line 1 − α; ``jacobian_cos``
    the cosine between this phase's Jacobian and the previous non-zero one. Two Jacobians a
    step ξ apart should point alike; cosines that scatter around 0 (random directions in D
    dimensions scatter by about 1/√D) say the estimates are mostly noise. ``jacobian``: the
    phase estimated one; ``jacobian_zero``: the estimate was exactly 0 (every rollout returned
    the same, so l went straight to 1)."""
    from herd_core.evolution import alpha_progress

    rows, previous_j = [], None
    for p in phases:
        start = np.asarray(p.get("alpha_start", []), dtype=np.float64)
        end = p.get("alpha_end") or p.get("target")
        step = p.get("l")
        j = None if p.get("J") is None else np.asarray(p["J"], dtype=np.float64)
        rows.append({
            "phase": p.get("phase"), "status": p.get("status"), "skipped": bool(p.get("skipped")),
            "progress_start": alpha_progress(start) if start.size else None,
            "progress_end": None if end is None else alpha_progress(end),
            "train_iters": p.get("train_iters_used"), "sim_episodes": p.get("sim_episodes_used"),
            "check_success_rate": p.get("check_success_rate"),
            "success_rate": p.get("success_rate"),
            "step_cos": None if step is None or not start.size else
            _cosine(np.asarray(step, dtype=np.float64), 1.0 - start),
            "jacobian_cos": None if j is None or previous_j is None else _cosine(j, previous_j),
            "jacobian": j is not None, "jacobian_zero": j is not None and not np.any(j)})
        if j is not None and np.any(j):
            previous_j = j
    return rows


TRAINING_KINDS = ("train", "final_train")


def phase_trend(metrics: list[dict[str, Any]], window: int = 500, least: int = 100,
                since_step: int = 0) -> dict[str, Any] | None:
    """How the last phase's training is going: the mean evaluated success and the mean success
    of the training batches over its first and its last ``window`` iterations (half the
    phase each while it is shorter than 2·``window``). None before ``least`` iterations.

    The two can part: NPG improves the sampled policy, an evaluation may use its mean (over
    the 3,800 iterations of phase 264 of ``reference_runs/door_sawyer_deps_v4``, its batches
    rose from 0.36 to 0.48 while its deterministic evaluations fell from 0.36 to 0.28). A
    phase whose evaluations drift down is not getting closer to its check by training on.

    Records before ``since_step`` are left out: a fork's phase in progress may have begun in
    its parent, under other settings (its evaluations, say, with the policy's mean)."""
    if not metrics or metrics[-1].get("kind") not in TRAINING_KINDS:
        return None
    phase, stretch = metrics[-1].get("phase"), []
    for m in reversed(metrics):
        if m.get("kind") == "final_confirm" and m.get("phase") == phase:
            continue    # a confirmation that failed interrupts the final training, not ends it
        if (m.get("phase") != phase or m.get("kind") not in TRAINING_KINDS
                or int(m.get("step", 0)) < since_step):
            break
        stretch.append(m)
    stretch.reverse()
    if len(stretch) < least:
        return None
    w = min(window, len(stretch) // 2)

    def means(part: list[dict[str, Any]]) -> tuple[float | None, float | None]:
        evals = [float(m["success_rate"]) for m in part if m.get("success_rate") is not None]
        batch = [float(m["batch_success_rate"]) for m in part
                 if m.get("batch_success_rate") is not None]
        return (float(np.mean(evals)) if evals else None,
                float(np.mean(batch)) if batch else None)

    (e0, b0), (e1, b1) = means(stretch[:w]), means(stretch[-w:])
    return {"phase": phase, "iterations": len(stretch), "window": w,
            "evaluations_first": e0, "evaluations_last": e1,
            "batches_first": b0, "batches_last": b1}


MILESTONES = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)


def progress_milestones(metrics: list[dict[str, Any]], thresholds=MILESTONES
                        ) -> list[dict[str, Any] | None]:
    """For each threshold t, the first metrics record with ‖α‖/‖1‖ ≥ t, as its counts
    (``sim_episodes``, ``train_iters``, ``wall_time``, ``phase``); None where the run has not
    got there. What it cost a run to get how far: comparable across methods and runs."""
    from herd_core.evolution import alpha_progress

    out: list[dict[str, Any] | None] = [None] * len(thresholds)
    todo = sorted(range(len(thresholds)), key=lambda i: thresholds[i])
    for m in metrics:
        if not todo:
            break
        if "alpha" not in m:
            raise ValueError("not a transfer run: its metrics have no alpha")
        progress = m.get("alpha_progress")
        progress = alpha_progress(m["alpha"]) if progress is None else float(progress)
        while todo and progress >= thresholds[todo[0]] - 1e-12:
            out[todo.pop(0)] = {k: m.get(k) for k in ("sim_episodes", "train_iters", "wall_time",
                                                      "phase")}
    return out


def run_state(pid: int | None, *, started: bool, finished: bool) -> str:
    """"running" (``pid`` holds the lock), "not started", "finished" (result.json: written
    only when α = 1 and the success rate reached the target) or "stopped" (killed, or out of
    its --max-iters budget: resumable)."""
    if pid is not None:
        return "running"
    if not started:
        return "not started"
    return "finished" if finished else "stopped"


def run_status(path: str | Path, recent_s: float = 3600.0) -> RunStatus:
    """Read ``path`` (nothing is written; the run may be going on) into a :class:`RunStatus`.
    ``recent`` rates are over the last ``recent_s`` seconds of the run's own ``wall_time``
    (which does not count the time a run was stopped)."""
    run = RunDir.read_only(path)
    metrics = run.metrics() if run.metrics_path.is_file() else []
    phases = run.phases()
    result_path = run.path / "result.json"
    result = read_json(result_path) if result_path.is_file() else None
    last = metrics[-1] if metrics else None
    pid = lock_holder(run.path)
    state = run_state(pid, started=last is not None, finished=result is not None)
    evaluation = next((m for m in reversed(metrics) if m.get("success_rate") is not None), None)
    recent = None
    if last is not None:
        first = next(m for m in metrics if m["wall_time"] >= last["wall_time"] - recent_s)
        dt = float(last["wall_time"]) - float(first["wall_time"])
        if dt > 0:
            recent = {key: 3600.0 * (last[key] - first[key]) / dt
                      for key in ("train_iters", "sim_episodes")}
            if "alpha" in first and "alpha" in last:   # a transfer (not a herd expert run)
                gone = (np.linalg.norm(1.0 - np.asarray(first["alpha"], dtype=np.float64))
                        - np.linalg.norm(1.0 - np.asarray(last["alpha"], dtype=np.float64)))
                recent["distance"] = 3600.0 * float(gone) / dt
    fork = run.fork_info()
    idle = None
    if run.metrics_path.is_file() and last is not None:
        idle = max(0.0, time.time() - run.metrics_path.stat().st_mtime)
    return RunStatus(path=run.path, config=run.config(), state=state, pid=pid, result=result,
                     last=last, last_evaluation=evaluation, phase=phases[-1] if phases else None,
                     phases_done=sum(p.get("status") == "done" for p in phases),
                     phase_rows=phase_table(phases), idle_s=idle,
                     recent=recent, metrics=metrics, fork=fork,
                     placement_moved=run.placement_moved() if "alpha_dim" in run.config()
                     else None,
                     trend=phase_trend(metrics, since_step=int(fork["step"]) if fork else 0))
