"""Grip refinement of a retargeted demonstration (``herd_core.demos.grip``)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from herd_core.assets import shared_data_dir
from herd_core.demos.grip import GripConfig, grasp_segment, refine_grip
from herd_core.demos.retarget import RetargetResult


def test_grasp_segment_starts_before_lift_off():
    z = np.array([0.08, 0.081, 0.079, 0.085, 0.095, 0.12, 0.2])
    assert grasp_segment(z, lead_frames=2, lift=0.01) == (2, 4)
    assert grasp_segment(z, lead_frames=9, lift=0.01) == (0, 4)
    with pytest.raises(ValueError, match="never rises"):
        grasp_segment(np.full(5, 0.08), lead_frames=2, lift=0.01)


@pytest.mark.parametrize(("field", "value"), [
    ("trials", 0), ("settle_steps", 0), ("ramp_frames", -1), ("first_box", (0.1,)),
    ("step_box", (-0.01, 0.1)), ("lift", 0.0)])
def test_config_is_checked(field, value):
    with pytest.raises(ValueError, match=field):
        GripConfig(**{field: value})


@pytest.mark.skipif(shared_data_dir() is None,
                    reason="the YCB meshes are third-party reference data (../shared/data or "
                    "HERD_DATA_DIR)")
def test_refinement_bookkeeping_where_nothing_grips(lifted_demo):
    path = lifted_demo
    cfg = GripConfig(trials=2, first_trials=3, settle_steps=2, hold_steps=3, lead_frames=2,
                     ramp_frames=1)
    refined, report = refine_grip(path, cfg)
    original = RetargetResult.load(path)
    assert (report.first_frame, report.lift_off) == (2, 4)   # lift-off: 2 cm above the start
    # nothing grips: every frame of the segment keeps the zero correction and says so
    assert report.gripped_steps.tolist() == [-1] * 2 + [0] * 6
    assert not report.correction.any()
    # the approach (one frame here) blends the correction in linearly; it is simulated, so
    # its state is the simulator's, and it ends in a closing of the grasp like the others
    assert report.ramp_weight[1] == 0.5 and np.isnan(report.ramp_weight[[0, *range(2, 8)]]).all()
    assert report.ramp_gripped == 0 and report.ramp_penetration >= 0
    assert np.isnan(report.lag[:2]).all() and np.isinf(report.lag[2:]).all()   # never held
    # the object's poses are the demonstration's up to the first grasp; after it they are the
    # carry's, where nothing lifts the object: it stays on the table (the demo lifts it 2 cm)
    np.testing.assert_array_equal(refined.object_pose[:3], original.object_pose[:3])
    assert report.carried_frames == 0
    np.testing.assert_allclose(refined.object_pose[3:, :3], original.object_pose[:1, :3].repeat(5, 0),
                               atol=0.005)
    # the arm is where it was before the approach, and within its tracking lag and settling
    # sag (1 cm, 0.02 rad) after it
    np.testing.assert_array_equal(refined.hand_qpos[0], original.hand_qpos[0])
    np.testing.assert_array_equal(refined.hand_qvel[0], original.hand_qvel[0])
    assert not refined.hand_qpos[1].tolist() == original.hand_qpos[1].tolist()
    # the simulated states carry the simulator's velocities; the object rests where pinned
    assert not refined.object_vel[1:3].any()
    np.testing.assert_array_equal(refined.object_vel[0], original.object_vel[0])
    np.testing.assert_allclose(refined.hand_qpos[:, :6], original.hand_qpos[:, :6], atol=0.02)
    assert refined.hand_targets is not None and refined.hand_targets.shape == (8, 30)
    # the closure targets close the four fingers fully in the segment, not before it
    ff2 = 9                                                  # FFJ2 in gym order
    assert (refined.hand_targets[2:, ff2] == 1.6).all() and not refined.hand_targets[:2].any()
    assert "gripped after release on 0 of 6 frames" in report.summary()
    saved = json.loads(json.dumps(report.to_json()))
    assert saved["gripped_steps"] == report.gripped_steps.tolist() and saved["lag"][2] is None
    again, _ = refine_grip(path, cfg)
    np.testing.assert_array_equal(again.hand_qpos, refined.hand_qpos)
