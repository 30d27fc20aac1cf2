"""Where the model files and the reference data live.

The ADROIT scenes come from gymnasium-robotics, the target robots from robosuite; both are
pip dependencies, so their paths are derived from the installed packages. Third-party data
(DAPG policies, demonstrations, YCB meshes) is never shipped with herd: it is found through
``HERD_DATA_DIR`` or a ``shared/data`` folder next to the checkout.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent


def adroit_asset_dir() -> Path:
    """Folder holding gymnasium-robotics' ``adroit_{door,hammer,relocate}.xml``.

    Located without importing the package (its import prints a reward-version warning).
    """
    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or spec.origin is None:
        raise ModuleNotFoundError("gymnasium-robotics is not installed (pip install gymnasium-robotics)")
    return Path(spec.origin).parent / "envs" / "assets" / "adroit_hand"


def robosuite_asset_dir() -> Path:
    """Folder holding robosuite's ``robots/`` and ``grippers/`` MJCF models."""
    import robosuite

    return Path(robosuite.__file__).parent / "models" / "assets"


def shared_data_dir() -> Path | None:
    """The reference-data folder, or None when this machine has none.

    Looks at ``$HERD_DATA_DIR`` first, then ``../shared/data`` beside the repository.
    """
    env = os.environ.get("HERD_DATA_DIR")
    candidates = [Path(env)] if env else []
    candidates.append(REPO_ROOT.parent / "shared" / "data")
    for path in candidates:
        if path.is_dir():
            return path
    return None


def dapg_policy_path(task: str) -> Path | None:
    """Path of the third-party DAPG expert pickle for ``task``, if the data folder has it."""
    root = shared_data_dir()
    if root is None:
        return None
    path = root / "hand_dapg" / "dapg" / "policies" / f"{task}-v0.pickle"
    return path if path.is_file() else None
