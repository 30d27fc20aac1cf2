"""The decorator of herd's numba-compiled functions, and the care its on-disk cache needs.

``@compiled`` is ``numba.njit(cache=True)``: compiled once into ``__pycache__`` and loaded by
later processes (sampler workers) in milliseconds instead of compiled again (about 17 s).

numba keys each cached function by its own file's time stamp only, so a function that calls
into another module (the step kernel inlines the tasks' observations and rewards) would keep
the old code after only that module changed (seen: a caller kept returning the old result).
So herd keys them all together: importing this module hashes the sources of every module with
compiled functions, and when the hash differs from the one recorded next to the cache, drops
every cached function of herd before anything is compiled or loaded.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numba

_ROOT = Path(__file__).parent
# Every module with @compiled functions (tests/test_step_kernel.py checks this list).
COMPILED_SOURCES = ("compiled.py", "control.py", "mujoco_c.py", "policy.py", "step_kernel.py",
                    "tasks/base.py", "tasks/door.py", "tasks/hammer.py", "tasks/relocate.py")

compiled = numba.njit(cache=True)


def _drop_stale_cache() -> None:
    digest = hashlib.sha256(b"".join((_ROOT / f).read_bytes() for f in COMPILED_SOURCES))
    stamp = _ROOT / "__pycache__" / "compiled-sources.sha256"
    try:
        if stamp.read_text() == digest.hexdigest():
            return
    except OSError:
        pass
    try:
        for folder in {(_ROOT / f).parent / "__pycache__" for f in COMPILED_SOURCES}:
            for cached in folder.glob("*.nb[ic]"):
                cached.unlink(missing_ok=True)
        stamp.parent.mkdir(exist_ok=True)
        tmp = stamp.with_name(f"{stamp.name}.{os.getpid()}.tmp")
        tmp.write_text(digest.hexdigest())
        tmp.replace(stamp)
    except OSError:
        # A read-only install: numba caches under the user's cache folder instead, and an
        # upgrade rewrites every source file, which invalidates every cached function anyway.
        pass


_drop_stale_cache()
