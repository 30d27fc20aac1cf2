"""MuJoCo's C functions, callable from numba-compiled code (:mod:`herd_core.step_kernel`).

The bindings' functions are Python objects, which compiled code cannot call; these are the same
functions of the same ``libmujoco`` the bindings load (one library instance per process, so one
model and data memory), declared to numba as external functions by symbol name. Names, not addresses: compiled code
is cached on disk and reloaded in other processes, where the library lies elsewhere. Models
and data are passed by address (``MjModel._address``, ``MjData._address``), arrays as
``array.ctypes``.

Errors: the bindings turn ``mju_error`` into a Python exception; a call from here cannot, and
MuJoCo's default handler prints the error and ends the process (exit code 1; seen with a forced
``mj_stackAlloc`` overflow). Of the functions here only ``mj_step`` can raise one on a valid
model, when a step needs more stack than ``<size memory>`` gives; a sampler worker that ends
so is reported by the sampler as a dead worker with MuJoCo's message on its stderr, and a
transfer run resumes from its last complete iteration. Warnings (a full contact arena,
instability) go to the usual warning handler and the step goes on.
"""

from __future__ import annotations

import os
from glob import glob

import llvmlite.binding
import mujoco
from numba import types


def _library_path() -> str:
    folder = os.path.dirname(mujoco.__file__)
    version = mujoco.__version__
    # The file the bindings link to carries the version: libmujoco.so.4.2.0 (Linux),
    # libmujoco.4.2.0.dylib (macOS); Windows has mujoco.dll.
    for pattern in (f"libmujoco.so.{version}", f"libmujoco.{version}.dylib", "mujoco.dll",
                    "libmujoco.so*", "libmujoco*.dylib"):
        found = sorted(glob(os.path.join(folder, pattern)))
        if found:
            return found[0]
    raise ImportError(f"no MuJoCo shared library next to the bindings in {folder}")


llvmlite.binding.load_library_permanently(_library_path())
_P, _I, _D = types.voidptr, types.intc, types.float64

mj_step = types.ExternalFunction("mj_step", types.void(_P, _P))
mj_jacBody = types.ExternalFunction("mj_jacBody", types.void(_P, _P, _P, _P, _I))
mju_mat2Quat = types.ExternalFunction("mju_mat2Quat", types.void(_P, _P))
mju_quat2Vel = types.ExternalFunction("mju_quat2Vel", types.void(_P, _P, _D))
mju_quat2Mat = types.ExternalFunction("mju_quat2Mat", types.void(_P, _P))
mju_cholFactor = types.ExternalFunction("mju_cholFactor", _I(_P, _I, _D))
mju_cholSolve = types.ExternalFunction("mju_cholSolve", types.void(_P, _P, _P, _I))
