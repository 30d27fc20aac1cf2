"""One background worker thread for the explorer's long jobs (Jacobian, training, loading).

Why a thread of its own: a Jacobian estimate is n + 1 rollouts of 200 steps, seconds to
minutes; run on the simulation thread it would freeze the replay and every slider, run in a
GUI callback it would block one of viser's pool threads and race with the others. Jobs run
one at a time (the core's sampler is not shared between jobs) and never touch the viewer's
``MjData``: they get plain arrays and a policy copy, and hand their results back through
``on_done``, which the explorer routes to the simulation thread.
"""

from __future__ import annotations

import queue
import threading
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

# report(fraction in [0, 1], text): called by a job as it goes.
Report = Callable[[float, str], None]


class JobCancelled(Exception):
    """Raised inside a job (by ``check()``) once the runner is stopping."""


@dataclass
class _Job:
    name: str
    fn: Callable[[Report, Callable[[], None]], Any]
    on_progress: Callable[[float, str], None]
    on_done: Callable[[Any, BaseException | None], None]


class JobRunner:
    """Runs submitted jobs one at a time on a daemon thread; :meth:`stop` ends it."""

    def __init__(self, name: str = "herd-jobs") -> None:
        self._queue: queue.Queue[_Job | None] = queue.Queue()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._busy: str | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()
        self.completed = 0

    @property
    def busy(self) -> str | None:
        """The name of the queued or running job, or None when idle."""
        with self._lock:
            return self._busy

    @property
    def thread(self) -> threading.Thread:
        return self._thread

    def submit(self, name: str, fn: Callable[[Report, Callable[[], None]], Any], *,
               on_progress: Callable[[float, str], None],
               on_done: Callable[[Any, BaseException | None], None]) -> bool:
        """Queue ``fn(report, check)``; False (nothing queued) while another job is pending.

        ``check()`` raises :class:`JobCancelled` once the runner stops; long jobs call it
        between chunks. ``on_done(result, error)`` runs on the job thread when ``fn`` ends.
        """
        with self._lock:
            if self._busy is not None or self._stop.is_set():
                return False
            self._busy = name
        self._queue.put(_Job(name, fn, on_progress, on_done))
        return True

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        self._queue.put(None)
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout)

    def _check(self) -> None:
        if self._stop.is_set():
            raise JobCancelled("the explorer is shutting down")

    def _run(self) -> None:
        while not self._stop.is_set():
            job = self._queue.get()
            if job is None:
                break
            result: Any = None
            error: BaseException | None = None
            try:
                result = job.fn(job.on_progress, self._check)
            except BaseException as e:  # reported to the page, never kills the thread
                error = e
                if not isinstance(e, JobCancelled):
                    traceback.print_exc()
            with self._lock:
                self._busy = None
            self.completed += 1
            try:
                job.on_done(result, error)
            except Exception:
                traceback.print_exc()
