"""CyberGlove demonstrations of the Hand Manipulation Suite (DAPG's ``<task>-v0_demos.pickle``).

The file is a pickled list of dicts, one per demonstration, with ``observations`` (T, obs),
``actions`` (T, act), ``rewards`` (T,) and ``init_state_dict`` (the simulator state the
recording started from, e.g. ``qpos``/``qvel``/``door_body_pos`` for Door). Only numpy arrays
appear, so it is read with a numpy-only restricted unpickler.

Actions are kept as stored: they are in the environment's normalised action space but were
never clipped (Door spans about -1.28..1.37), so callers clip to [-1, 1] where they need to.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from herd_core.safe_pickle import numpy_array_globals, restricted_load

_KEYS = ("observations", "actions", "rewards", "init_state_dict")


@dataclass
class GloveDemo:
    """One human demonstration: per-step arrays of equal length T and the initial state."""

    observations: np.ndarray  # (T, obs_dim) float64
    actions: np.ndarray  # (T, act_dim) float64, unclipped
    rewards: np.ndarray  # (T,) float64
    init_state: dict[str, np.ndarray]  # e.g. qpos, qvel, door_body_pos

    @property
    def length(self) -> int:
        return int(self.actions.shape[0])


def load_glove_demos(path: str | Path, *, obs_dim: int, act_dim: int) -> list[GloveDemo]:
    """Read a Hand Manipulation Suite demonstration pickle, checking every demo's sizes.

    Raises ``ValueError`` naming the demo and key when the file is not a list of demo dicts
    or a size differs from ``obs_dim``/``act_dim``; :class:`~herd_core.safe_pickle.
    UnsafePickleError` when the file names anything but numpy's array rebuilders.
    """
    path = Path(path)
    for name, size in (("obs_dim", obs_dim), ("act_dim", act_dim)):
        if not isinstance(size, int) or isinstance(size, bool) or size < 1:
            raise ValueError(f"{name} must be a positive int, got {size!r}")
    data = restricted_load(path, allowed=numpy_array_globals())
    if not isinstance(data, list):
        raise ValueError(f"{path}: not a demonstration file: holds a {type(data).__name__}, "
                         "expected a list of demo dicts")
    if not data:
        raise ValueError(f"{path}: the demonstration list is empty")
    return [_demo(entry, f"{path}: demo {i}", obs_dim, act_dim) for i, entry in enumerate(data)]


def _demo(entry: Any, where: str, obs_dim: int, act_dim: int) -> GloveDemo:
    if not isinstance(entry, Mapping):
        raise ValueError(f"{where} is a {type(entry).__name__}, expected a dict with keys "
                         f"{list(_KEYS)}")
    missing = [key for key in _KEYS if key not in entry]
    if missing:
        raise ValueError(f"{where} lacks key(s) {missing} (has {sorted(map(str, entry))})")
    actions = _array(entry["actions"], f"{where}: key 'actions'")
    steps = actions.shape[0] if actions.ndim else 0
    if steps < 1:
        raise ValueError(f"{where}: key 'actions' has shape {actions.shape}, expected at least "
                         "one step")
    return GloveDemo(
        observations=_sized(entry["observations"], f"{where}: key 'observations'",
                            (steps, obs_dim), "(T, obs_dim)"),
        actions=_sized(actions, f"{where}: key 'actions'", (steps, act_dim), "(T, act_dim)"),
        rewards=_sized(entry["rewards"], f"{where}: key 'rewards'", (steps,), "(T,)"),
        init_state=_init_state(entry["init_state_dict"], f"{where}: key 'init_state_dict'"))


def _sized(value: Any, where: str, shape: tuple[int, ...], spelled: str) -> np.ndarray:
    array = _array(value, where)
    if array.shape != shape:
        raise ValueError(f"{where} has shape {array.shape}, expected {spelled} = {shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"{where} contains NaN or inf")
    return array


def _init_state(value: Any, where: str) -> dict[str, np.ndarray]:
    if not isinstance(value, Mapping) or not all(isinstance(k, str) for k in value):
        raise ValueError(f"{where} is a {type(value).__name__}, expected a dict of arrays "
                         "keyed by name")
    return {key: _array(item, f"{where}[{key!r}]") for key, item in value.items()}


def _array(value: Any, where: str) -> np.ndarray:
    # Object arrays would hide arbitrary contents behind an ndarray; demos hold numbers only.
    if isinstance(value, (np.ndarray, np.generic, int, float)) and not isinstance(value, bool):
        array = np.asarray(value)
        if array.dtype.kind in "fiu":
            return np.array(array, dtype=np.float64)
    raise ValueError(f"{where} is {_describe(value)}, expected a numeric array")


def _describe(value: Any) -> str:
    if isinstance(value, np.ndarray):
        return f"an array of dtype {value.dtype}"
    return f"a {type(value).__name__}"
