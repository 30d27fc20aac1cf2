"""A transfer run folder as the explorer shows it (read through ``herd_core.runs.RunDir``).

Pure data: which robot each phase ended on, the α path per parameter group, the success
curve over simulated episodes, each phase's Jacobian and policy file. No viser here.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from herd_core.runs import RunDir, read_json


@dataclass(frozen=True)
class RunView:
    path: Path
    config: dict[str, Any]
    phases: tuple[dict[str, Any], ...]
    metrics: tuple[dict[str, Any], ...]
    result: dict[str, Any] | None
    # where the parsed records end in metrics.jsonl, and the bytes just before: a later
    # load_run(previous=...) parses only what follows, if those bytes are still there
    metrics_end: int = 0
    metrics_tail: bytes = b""
    # (name, inode, mtime, size) of each phase file: one that did not change is not re-read
    # (phase files are replaced atomically, so a rewrite has a new inode)
    phase_stamps: tuple[tuple[str, int, int, int], ...] = ()
    fork: dict[str, Any] | None = None    # fork.json: the run this one branched from
    # RunDir.placement_moved(): (where its base stood, where this herd's stands) when they differ
    placement_moved: tuple[dict[str, Any], dict[str, Any]] | None = None

    # -- phases --------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.phases)

    def phase_alpha(self, i: int) -> np.ndarray:
        """The robot of phase ``i``: where it ended (or its target while still training)."""
        from herd_core.runs import phase_robot

        try:
            return phase_robot(self.phases[i])
        except ValueError as e:
            raise ValueError(f"{self.path}: {e}") from None

    def phase_jacobian(self, i: int) -> np.ndarray | None:
        j = self.phases[i].get("J")
        return None if j is None else np.asarray(j, dtype=np.float64)

    def phase_jacobian_note(self, i: int) -> str:
        """What a reader needs to read phase ``i``'s J: a flat sample explains J = 0."""
        rec = self.phases[i]
        rho = rec.get("jacobian_rho")
        draws = int(rec.get("jacobian_draws") or 1)
        sets = f" on {draws} scene sets" if draws > 1 else ""
        if rho is not None and len(rho) and np.ptp(np.asarray(rho, dtype=np.float64)) == 0:
            return (f"J = 0: all {len(rho)} rollouts{sets} returned {rho[0]:g}, so the step went "
                    f"straight at the target (TransferConfig.jacobian_redraws draws new scenes)")
        if draws > 1:
            return f"J from {draws} scene sets (the first gave every robot the same return)"
        return ""

    def phase_untrained(self, i: int) -> bool:
        """No NPG iteration ran up to the end of phase ``i``: its policy is the source's."""
        return all(int(p.get("train_iters_used") or 0) == 0 for p in self.phases[:i + 1])

    def phase_policy(self, i: int) -> Path | None:
        """The policy that finished phase ``i``: ``phases/NNNN.npz`` if it was written, else,
        for a phase before any training, the run's expert file if it is on this machine (a
        run kept in ``reference_runs/`` leaves those files out: they are the third-party
        expert itself)."""
        index = int(self.phases[i].get("phase", i))
        p = RunDir(self.path).phase_file(index, ".npz")   # a fork's early phases: its parent's
        if p.is_file():
            return p
        expert = self.config.get("expert")
        if not expert or not self.phase_untrained(i):
            return None
        if Path(expert).is_file():
            return Path(expert)
        # the run began on another machine: the same DAPG file in this one's data folder
        from herd_core.assets import dapg_policy_path

        local = dapg_policy_path(str(self.config.get("task", "")))
        return local if local is not None and local.name == Path(expert).name else None

    # -- curves --------------------------------------------------------------------------------
    def alpha_path(self, groups: dict[str, tuple[str, ...]], names: tuple[str, ...]
                   ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """x = 0..P (the start, then the end of each phase) and the mean α of each group."""
        if not self.phases:
            return np.zeros(0), {g: np.zeros(0) for g in groups}
        first = self.phases[0].get("alpha_start")
        points = [np.asarray(first, dtype=np.float64) if first is not None
                  else np.zeros(len(names))]
        points += [self.phase_alpha(i) for i in range(len(self.phases))]
        a = np.vstack(points)
        index = {n: k for k, n in enumerate(names)}
        return (np.arange(a.shape[0], dtype=np.float64),
                {g: a[:, [index[n] for n in members]].mean(axis=1)
                 for g, members in groups.items()})

    def success_curve(self) -> tuple[np.ndarray, np.ndarray]:
        """(cumulative simulated episodes, success rate) of every evaluation in metrics."""
        rows = [(float(m.get("sim_episodes", 0)), float(m["success_rate"]))
                for m in self.metrics if m.get("success_rate") is not None]
        if not rows:
            return np.zeros(0), np.zeros(0)
        x, y = zip(*rows, strict=True)
        return np.asarray(x), np.asarray(y)

    # -- text ------------------------------------------------------------------------------------
    def markdown(self) -> str:
        c = self.config
        episodes = self.metrics[-1].get("sim_episodes", 0) if self.metrics else 0
        iters = self.metrics[-1].get("train_iters", 0) if self.metrics else 0
        from herd_core.runs import lock_holder, run_state

        status = run_state(lock_holder(self.path), started=True, finished=bool(self.result))
        text = (f"**run** `{self.path.name}`: {c.get('method', '?')} on {c.get('task', '?')} / "
                f"{c.get('robot', '?')}, {len(self.phases)} phases, {episodes} episodes, "
                f"{iters} NPG iterations, {status}")
        if self.fork is not None:
            from herd_core.runs import fork_changes_text

            f = self.fork
            text += (f"; forked from `{Path(str(f.get('parent'))).name}` in phase {f.get('phase')}"
                     f" ({fork_changes_text(f)})")
        if self.placement_moved is not None:
            from herd_core.runs import placement_text

            was, now = self.placement_moved
            text += (f"; **made on other robots**: its base stood at {placement_text(was)}, "
                     f"this herd's at {placement_text(now)}, so what it plays here is not "
                     "what it trained on")
        return text

    def _count(self, rate: float) -> str:
        """" (16 of 24, 95 % interval 47–82 %)" for a rate of the run's evaluations."""
        from herd_core.evaluation import logged_rate_text

        count = logged_rate_text(rate, self.config.get("eval_episodes"))
        return f" ({count})" if count else ""

    def phase_markdown(self, i: int) -> str:
        rec = self.phases[i]
        a = self.phase_alpha(i)
        rate = rec.get("success_rate", rec.get("check_success_rate"))
        parts = [f"**phase {rec.get('phase', i)}**: mean α = {a.mean():.3f}",
                 "skipped (the policy already passed the check)" if rec.get("skipped") else
                 f"{rec.get('train_iters_used', '?')} iterations",
                 f"{rec.get('sim_episodes_used', '?')} episodes",
                 f"success {rate:.0%}{self._count(rate)}" if isinstance(rate, int | float) else "",
                 "policy saved" if self.phase_policy(i) else "no policy file"]
        return ", ".join(p for p in parts if p)


def load_run(path: str | Path, previous: RunView | None = None) -> RunView:
    """Read a run folder without writing to it (a run may still be going on).

    With ``previous`` (an earlier load of the same folder) only the metrics records appended
    since are parsed, unless the file no longer holds what ``previous`` read (a resume cuts
    metrics.jsonl back to its last checkpoint and writes new records); then all are. Phase
    files are re-read only when they changed."""
    run = RunDir.read_only(Path(path).expanduser())
    prev = previous if previous is not None and previous.path == run.path else None
    result_path = run.path / "result.json"
    metrics: tuple[dict[str, Any], ...] = ()
    end, tail = 0, b""
    start = 0
    if prev is not None and prev.metrics_end and _holds(run, prev.metrics_end, prev.metrics_tail):
        metrics, start = prev.metrics, prev.metrics_end
    new, end = run.metrics_from(start)
    metrics += tuple(new)
    tail = _bytes_before(run, end)
    # a DEPS phase file holds its 73 perturbations: hundreds of them are megabytes of JSON
    known = dict(zip(prev.phase_stamps, prev.phases, strict=True)) if prev is not None else {}
    phases, stamps = [], []
    for file in run.phase_files():
        st = file.stat()
        stamp = (file.name, st.st_ino, st.st_mtime_ns, st.st_size)
        phases.append(known[stamp] if stamp in known else read_json(file))
        stamps.append(stamp)
    config = run.config()
    return RunView(path=run.path, config=config, phases=tuple(phases),
                   metrics=metrics, metrics_end=end, metrics_tail=tail, phase_stamps=tuple(stamps),
                   result=read_json(result_path) if result_path.is_file() else None,
                   fork=run.fork_info(),
                   placement_moved=run.placement_moved() if "alpha_dim" in config else None)


_TAIL_BYTES = 256   # part of the last record, its wall time included: differs after a resume


def _bytes_before(run: RunDir, end: int) -> bytes:
    return run.metrics_bytes(max(0, end - _TAIL_BYTES), end)


def _holds(run: RunDir, end: int, tail: bytes) -> bool:
    """Whether the run's metrics still have ``tail`` just before byte ``end``."""
    return run.metrics_size() >= end and _bytes_before(run, end) == tail
