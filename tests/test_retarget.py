"""Retargeting a visual demonstration to ADROIT: IK, penetration volume, alignment, result files."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import trimesh

from herd_core.demos.retarget import (
    JOINT_NAMES,
    AdroitHand,
    ConvexObject,
    RetargetConfig,
    RetargetResult,
    align,
    fit_posture,
    penetration_volume,
    retarget,
    settle_displacement,
)

SAMPLE = Path("dexmv_sim/examples/retargeting_source/relocate_mustard_example_seq")


@pytest.fixture(scope="module")
def hand() -> AdroitHand:
    return AdroitHand()


def _posture(hand: AdroitHand, seed: int) -> np.ndarray:
    """A random posture inside the ranges, the arm near the middle of the scene."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(hand.lower, hand.upper)
    q[:6] = rng.uniform(-0.1, 0.1, 6) + [0.0, 0.1, 0.1, 0.0, 0.0, 0.0]
    return q


def _box(extents: tuple[float, float, float], cell: float) -> ConvexObject:
    return ConvexObject([trimesh.creation.box(extents=extents)], cell=cell, margin=2 * cell)


def _one_geom(hand: AdroitHand, name: str) -> tuple[AdroitHand, int]:
    """A copy of ``hand`` whose penetration uses one collision geom only."""
    single = AdroitHand()
    g = single.geoms
    i = [single.model.geom(int(k)).name for k in g.geoms].index(name)
    single.geoms = dataclasses.replace(
        g, geoms=g.geoms[[i]], points=g.points[[i]], weights=g.weights[[i]],
        spacing=g.spacing[[i]], radius=g.radius[[i]], volume=g.volume[[i]])
    return single, int(g.geoms[i])


def _geom_pose(hand: AdroitHand, geom: int) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = hand.data.geom_xmat[geom].reshape(3, 3)
    pose[:3, 3] = hand.data.geom_xpos[geom]
    return pose


# -- IK --------------------------------------------------------------------------------------------

def test_ik_recovers_an_adroit_posture_from_its_own_keypoints(hand: AdroitHand) -> None:
    for seed in (0, 1):
        q_true = _posture(hand, seed)
        target = hand.keypoints(q_true)
        q = fit_posture(hand, target)
        assert np.all(q >= hand.lower) and np.all(q <= hand.upper)
        error = np.linalg.norm(hand.keypoints(q) - target, axis=1)
        assert error.mean() < 2e-3, (seed, error)


def test_keypoints_are_tips_and_first_joints(hand: AdroitHand) -> None:
    # knuckles and thumb base hang on the palm (arm + wrist joints only); tips on fingers
    palm = set(hand.blocks[0][0].tolist())
    assert palm == set(range(8))
    assert sorted(hand.human_index.tolist()) == [1, 4, 5, 8, 9, 12, 13, 16, 17, 20]
    assert len(hand.blocks) == 6  # palm + five fingers


# -- penetration -----------------------------------------------------------------------------------

def test_penetration_of_a_geom_inside_outside_and_halfway_into_a_box() -> None:
    single, geom = _one_geom(AdroitHand(), "C_ffdistal")
    single.set(0.5 * (single.lower + single.upper))
    volume = float(single.geoms.volume[0])  # capsule r 7.05 mm, half-length 12 mm: 5.2 cm³
    assert volume == pytest.approx(np.pi * 0.00705 ** 2 * 0.024 + 4 / 3 * np.pi * 0.00705 ** 3)
    pose = _geom_pose(single, geom)  # box frame = capsule frame
    box = _box((0.05, 0.05, 0.08), 0.002)
    assert penetration_volume(single, box, pose) == pytest.approx(volume, rel=0.1)
    away = pose.copy()
    away[:3, 3] += [0.2, 0.0, 0.0]
    assert penetration_volume(single, box, away) == 0.0
    # a box face through the capsule's middle, across its axis: half of it inside
    half = pose.copy()
    half[:3, 3] += pose[:3, 2] * 0.04
    assert penetration_volume(single, box, half) == pytest.approx(volume / 2, rel=0.1)


def test_penetration_of_the_whole_hand_in_a_big_box(hand: AdroitHand) -> None:
    hand.set(np.zeros(len(JOINT_NAMES)))
    pose = np.eye(4)
    pose[:3, 3] = hand.data.geom_xpos[hand.geoms.geoms].mean(0)
    big = _box((0.9, 0.9, 0.9), 0.02)
    assert penetration_volume(hand, big, pose) == pytest.approx(hand.geoms.volume.sum(), rel=0.02)


def test_grid_depth_matches_the_half_space_test() -> None:
    sphere = trimesh.creation.icosphere(subdivisions=1, radius=0.05)
    obj = ConvexObject([trimesh.creation.box(extents=(0.1, 0.06, 0.2)),
                        sphere.apply_translation((0, 0, 0.1))], cell=0.003)
    pts = np.random.default_rng(0).uniform(-0.07, 0.17, (4000, 3)) * [1, 0.6, 1]
    exact, grid = obj.depth(pts), obj.depth_grid(pts)
    near = np.abs(exact) < 0.01
    assert np.abs(exact - grid)[near].max() < 1.5e-3
    assert ((exact > 0) == (grid > 0))[np.abs(exact) > 2e-3].all()


def test_penalty_moves_the_hand_out_of_the_object(hand: AdroitHand) -> None:
    q_true = _posture(hand, 3)
    target = hand.keypoints(q_true)
    hand.set(q_true)
    pose = np.eye(4)  # a 4 cm cube around the middle fingertip
    pose[:3, 3] = target[2]
    cube = _box((0.04, 0.04, 0.04), 0.002)
    off = fit_posture(hand, target, RetargetConfig(penetration_weight=0.0), cube, pose,
                      start=q_true)
    on = fit_posture(hand, target, RetargetConfig(penetration_weight=10.0), cube, pose,
                     start=q_true)
    hand.set(off)
    pen_off = penetration_volume(hand, cube, pose) * 1e6
    hand.set(on)
    pen_on = penetration_volume(hand, cube, pose) * 1e6
    assert pen_off > 2.0            # the fitted finger sits in the cube (cm³)
    assert pen_on < 0.1 * pen_off
    error_on = np.linalg.norm(hand.keypoints(on) - target, axis=1).mean()
    assert error_on < 0.02          # and the hand still follows the keypoints (m)


# -- result files ----------------------------------------------------------------------------------

def _result(length: int = 4) -> RetargetResult:
    rng = np.random.default_rng(0)
    quat = rng.standard_normal((length, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    world = np.eye(4)
    world[:3, 3] = [0.1, -0.2, 0.3]
    return RetargetResult(
        hand_qpos=rng.standard_normal((length, 30)), hand_qvel=rng.standard_normal((length, 30)),
        object_pose=np.c_[rng.standard_normal((length, 3)), quat],
        object_vel=rng.standard_normal((length, 6)), world_from_frame=world,
        keypoint_error_mm=rng.uniform(0, 10, length), penetration_cm3=rng.uniform(0, 1, length),
        penetration_cm3_without_penalty=rng.uniform(0, 9, length),
        keypoint_error_mm_without_penalty=rng.uniform(0, 9, length),
        hand_qpos_without_penalty=rng.standard_normal((length, 30)),
        object_name="006_mustard_bottle", fps=30.0)


def test_save_load_round_trip(tmp_path: Path) -> None:
    result = _result()
    path = result.save(tmp_path / "demo.npz")
    back = RetargetResult.load(path)
    assert back.object_name == "006_mustard_bottle" and back.fps == 30.0
    assert back.joint_names == JOINT_NAMES and back.length == 4
    for field in dataclasses.fields(RetargetResult):
        value = getattr(result, field.name)
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(getattr(back, field.name), value)
    with np.load(path, allow_pickle=False) as f:  # what YcbTask reads
        assert str(f["object_name"]) == "006_mustard_bottle" and f["object_pose"].shape == (4, 7)
    # without its own targets, a demonstration's targets are the unpenalised IK; with them
    # (a refined grasp), those
    assert back.hand_targets is None
    np.testing.assert_array_equal(back.targets, result.hand_qpos_without_penalty)
    targets = np.arange(4 * 30, dtype=float).reshape(4, 30)
    with_targets = dataclasses.replace(result, hand_targets=targets)
    again = RetargetResult.load(with_targets.save(tmp_path / "refined.npz"))
    np.testing.assert_array_equal(again.targets, targets)


def _write(path: Path, **changes: object) -> Path:
    arrays = dict(np.load(_result().save(path.with_name("good.npz")), allow_pickle=False))
    for key, value in changes.items():
        if value is None:
            del arrays[key]
        else:
            arrays[key] = value
    np.savez(path, **arrays)  # type: ignore[arg-type]
    return path


@pytest.mark.parametrize(("changes", "message"), [
    ({"hand_qpos": None}, r"lacks \['hand_qpos'\]"),
    ({"hand_qvel": np.zeros((4, 29))}, r"hand_qvel has shape \(4, 29\), expected \(T, 30\)"),
    ({"object_vel": np.full((4, 6), np.nan)}, "object_vel contains NaN"),
    ({"object_pose": np.zeros((4, 7))}, "quaternions are not unit"),
    ({"world_from_frame": 2 * np.eye(4)}, "not a rigid transform"),
    ({"joint_names": np.array(JOINT_NAMES[::-1])}, "differ from the ADROIT gym order"),
    ({"fps": np.array(-1.0)}, "fps must be a positive number"),
    ({"object_pose": np.array([{"evil": 1}] * 4, dtype=object)}, "Object arrays cannot be"),
    ({"hand_targets": np.zeros((3, 30))}, r"hand_targets has shape \(3, 30\), expected \(T, 30\)"),
    ({"hand_targets": np.full((4, 30), np.inf)}, "hand_targets contains NaN or inf"),
])
def test_bad_files_are_rejected(tmp_path: Path, changes: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        RetargetResult.load(_write(tmp_path / "bad.npz", **changes))


def test_not_an_npz_is_rejected(tmp_path: Path) -> None:
    path = tmp_path / "text.npz"
    path.write_text("hello")
    with pytest.raises(ValueError, match="not a retargeted demonstration"):
        RetargetResult.load(path)
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(_result().save(tmp_path / "whole.npz").read_bytes()[:300])
    with pytest.raises(ValueError, match="truncated.npz"):
        RetargetResult.load(truncated)
    single = tmp_path / "single.npy"
    np.save(single, np.zeros(3))
    with pytest.raises(ValueError, match="not .npz"):
        RetargetResult.load(single)
    with pytest.raises(FileNotFoundError):
        RetargetResult.load(tmp_path / "missing.npz")


def test_config_is_validated() -> None:
    with pytest.raises(ValueError, match="penetration_weight must be >= 0"):
        RetargetConfig(penetration_weight=-1)
    with pytest.raises(ValueError, match="up_axis"):
        RetargetConfig(up_axis="up")
    with pytest.raises(ValueError, match="keypoints"):
        RetargetConfig(keypoints=(("S_fftip", 21),))


# -- the real sample -------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def mustard():
    from herd_core.assets import shared_data_dir

    root = shared_data_dir()
    if root is None or not (root / SAMPLE).is_dir():
        pytest.skip("reference data not found: the DexMV mustard sample (set HERD_DATA_DIR or "
                    "place shared/data beside the repo)")
    from herd_core.demos.visual import load_visual_demo

    return load_visual_demo(root / SAMPLE)


def test_alignment_of_the_mustard_sample(mustard) -> None:
    a = align(mustard)
    assert a.up_axis == "+z" and a.rest_frames > 60  # the bottle stands, then is picked up
    assert a.axis_stability[2] > 0.99 > max(a.axis_stability[:2])
    w = a.world_from_frame
    reach = w[:3, :3] @ (mustard.hand_joints[0, 9] - mustard.hand_joints[0, 0])
    assert reach[1] > 0 and abs(reach[0]) < 1e-9  # points the way ADROIT's hand points (+y)


def test_retarget_first_frames_of_the_mustard_sample(mustard) -> None:
    few = dataclasses.replace(mustard, hand_joints=mustard.hand_joints[:5],
                              object_poses=mustard.object_poses[:5])
    result = retarget(few, RetargetConfig(max_hand_object_gap=None))
    assert result.length == 5 and result.object_name == "006_mustard_bottle"
    # the hand is still far from the bottle: no penetration, a close fit
    assert result.keypoint_error_mm.max() < 5.0  # measured 2.2-2.6 mm
    assert result.penetration_cm3.max() == 0.0
    hand = AdroitHand()
    assert np.all(result.hand_qpos >= hand.lower - 1e-9)
    assert np.all(result.hand_qpos <= hand.upper + 1e-9)
    # the bottle stands on the table: lowest point at z = 0, long axis up, and stays put
    obj = ConvexObject.from_ycb("006_mustard_bottle")
    pose = result.object_pose[0]
    rot = np.zeros(9)
    import mujoco

    mujoco.mju_quat2Mat(rot, pose[3:])
    rot = rot.reshape(3, 3)
    assert (obj.vertices @ rot.T + pose[:3])[:, 2].min() == pytest.approx(0.0, abs=1e-9)
    assert rot[2, 2] > np.cos(np.radians(3))
    assert settle_displacement(result) < 0.01


def test_hand_and_object_in_different_frames_are_refused(mustard) -> None:
    from herd_core.assets import shared_data_dir
    from herd_core.demos.visual import read_dexmv

    root = shared_data_dir()
    assert root is not None
    raw = read_dexmv(root / SAMPLE, hand_cam_to_object_cam=None)  # object camera poses as is
    with pytest.raises(ValueError, match="not in the same frame"):
        retarget(raw)
