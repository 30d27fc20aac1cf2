from __future__ import annotations

from pathlib import Path

import pytest

from herd_core.assets import shared_data_dir
from herd_core.mujoco_warnings import route_mujoco_warnings

# The test session is an entry point like the CLI: no MUJOCO_LOG.TXT in the checkout, and
# MuJoCo's other warnings show in pytest's warning summary.
route_mujoco_warnings()


@pytest.fixture
def shared_data() -> Path:
    """The third-party reference data (../shared/data); skips the test when absent."""
    root = shared_data_dir()
    if root is None:
        pytest.skip("reference data not found: set HERD_DATA_DIR or place shared/data beside the repo")
    return root


@pytest.fixture
def lifted_demo(tmp_path: Path) -> Path:
    """A retargeted demonstration (8 frames) whose bottle rises from frame 4 on, far from the
    hand, which stays at its zero posture: nothing can grip it."""
    import numpy as np

    from herd_core.demos.retarget import RetargetResult

    frames = 8
    q = np.zeros((frames, 30))
    pose = np.zeros((frames, 7))
    pose[:, 3] = 1.0
    pose[:, :3] = [0.3, 0.25, 0.0849]
    pose[4:, 2] += 0.02 * np.arange(1, frames - 3)
    zeros = np.zeros(frames)
    path = tmp_path / "lifted.npz"
    RetargetResult(hand_qpos=q, hand_qvel=np.zeros((frames, 30)), object_pose=pose,
                   object_vel=np.zeros((frames, 6)), world_from_frame=np.eye(4),
                   keypoint_error_mm=zeros, penetration_cm3=zeros,
                   penetration_cm3_without_penalty=zeros,
                   keypoint_error_mm_without_penalty=zeros, hand_qpos_without_penalty=q,
                   object_name="006_mustard_bottle", fps=30.0).save(path)
    return path
