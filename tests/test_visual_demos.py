"""Visual human demonstrations: DexYCB and DexMV readers, joint order, frames and bad input."""

from __future__ import annotations

import dataclasses
import os
import pickle
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.lib import format as npy_format
from scipy.spatial.transform import Rotation

from herd_core.demos import visual
from herd_core.demos.visual import (
    FINGER_CHAINS,
    KNUCKLES,
    PARENTS,
    TIPS,
    WRIST,
    YCB_OBJECTS,
    VisualDemo,
    load_visual_demo,
    parse_simple_yaml,
    read_dexmv,
    read_dexycb,
)
from herd_core.safe_pickle import UnsafePickleError

SERIALS = ("836212060125", "839512060362")
YCB_IDS = (2, 5, 10)  # cracker box, mustard bottle (grasped), banana
GRASP = 1
FRAMES = 5
DEXMV_SAMPLE = Path("dexmv_sim/examples/retargeting_source/relocate_mustard_example_seq")

META = """\
extrinsics: '20200702_151821'
mano_calib:
- 20200709-weiy
mano_sides:
- right
num_frames: {num_frames}
pcnn_init: 20200709_141754
serials:
{serials}
ycb_grasp_ind: {grasp}
ycb_ids:
{ids}
"""


def _pose(rng: np.random.Generator, scale: float = 0.3) -> np.ndarray:
    """A random (3, 4) [R | t] with an exact rotation (before float32 rounding)."""
    rotation = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
    return np.hstack([rotation, rng.normal(scale=scale, size=(3, 1))])


def _write_dexycb(root: Path, *, num_frames: int = FRAMES, ycb_ids: tuple[Any, ...] = YCB_IDS,
                  grasp: int = GRASP, seed: int = 0) -> dict[str, dict[str, np.ndarray]]:
    """A small sequence in DexYCB's layout; returns each camera's float32 joints and poses."""
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    (root / "meta.yml").write_text(META.format(
        num_frames=num_frames, grasp=grasp, serials="".join(f"- '{s}'\n" for s in SERIALS),
        ids="".join(f"- {i}\n" for i in ycb_ids)))
    world = np.array([[_pose(rng) for _ in ycb_ids] for _ in range(num_frames)])
    quat_t = np.concatenate([Rotation.from_matrix(world[..., :3].reshape(-1, 3, 3)).as_quat()
                             .reshape(num_frames, len(ycb_ids), 4), world[..., 3]], axis=-1)
    np.savez(root / "pose.npz", pose_y=quat_t.astype(np.float32),
             pose_m=rng.normal(size=(num_frames, 1, 51)).astype(np.float32))
    written: dict[str, dict[str, np.ndarray]] = {}
    for serial in SERIALS:
        (root / serial).mkdir()
        joints = (rng.normal(scale=0.05, size=(num_frames, 1, 21, 3))
                  + [0.0, 0.0, 0.8]).astype(np.float32)
        poses = np.array([[_pose(rng) for _ in ycb_ids] for _ in range(num_frames)],
                         dtype=np.float32)
        for i in range(num_frames):
            np.savez_compressed(root / serial / f"labels_{i:06d}.npz", joint_3d=joints[i],
                                pose_y=poses[i], pose_m=np.zeros((1, 51), np.float32),
                                joint_2d=np.zeros((1, 21, 2), np.float32),
                                seg=np.zeros((4, 4), np.uint8))
        written[serial] = {"joints": joints[:, 0], "poses": poses}
    return written


def _edit_label(root: Path, frame: int, serial: str = SERIALS[0],
                **changes: Callable[[np.ndarray], np.ndarray]) -> None:
    path = root / serial / f"labels_{frame:06d}.npz"
    with np.load(path) as label:
        arrays = {key: label[key] for key in label.files}
    for key, change in changes.items():
        arrays[key] = change(arrays[key])
    np.savez(path, **arrays)


def _set(index: Any, value: float) -> Callable[[np.ndarray], np.ndarray]:
    def change(array: np.ndarray) -> np.ndarray:
        array = array.copy()
        array[index] = value
        return array
    return change


# ----------------------------------------------------------------------------------- DexYCB


def test_dexycb_round_trip_default_camera(tmp_path: Path) -> None:
    written = _write_dexycb(tmp_path / "seq")
    demo = read_dexycb(tmp_path / "seq")
    assert isinstance(demo, VisualDemo)
    assert demo.length == FRAMES and demo.first_frame == 0
    assert demo.object_name == "006_mustard_bottle"
    assert demo.fps == 30.0
    assert SERIALS[0] in demo.frame and "metres" in demo.frame
    assert demo.source == str(tmp_path / "seq")
    assert demo.hand_joints.dtype == np.float64 and demo.object_poses.dtype == np.float64
    expected = written[SERIALS[0]]
    np.testing.assert_array_equal(demo.hand_joints, expected["joints"].astype(np.float64))
    np.testing.assert_array_equal(demo.object_poses[:, :3], expected["poses"][:, GRASP])
    np.testing.assert_array_equal(demo.object_poses[:, 3], np.tile([0.0, 0, 0, 1], (FRAMES, 1)))


def test_dexycb_other_camera_and_object(tmp_path: Path) -> None:
    written = _write_dexycb(tmp_path / "seq")
    demo = read_dexycb(tmp_path / "seq", serial=SERIALS[1], object_index=0)
    assert demo.object_name == "003_cracker_box" and SERIALS[1] in demo.frame
    np.testing.assert_array_equal(demo.hand_joints, written[SERIALS[1]]["joints"])
    np.testing.assert_array_equal(demo.object_poses[:, :3], written[SERIALS[1]]["poses"][:, 0])
    assert load_visual_demo(tmp_path / "seq", serial=SERIALS[1]).object_name == \
        "006_mustard_bottle"


def test_dexycb_without_pyyaml(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _write_dexycb(tmp_path / "seq")
    with_yaml = read_dexycb(tmp_path / "seq")
    monkeypatch.setattr(visual, "_yaml_safe_load", lambda: None)
    without = read_dexycb(tmp_path / "seq")
    np.testing.assert_array_equal(without.hand_joints, with_yaml.hand_joints)
    assert without.object_name == with_yaml.object_name


def test_simple_yaml_parser() -> None:
    meta = parse_simple_yaml(META.format(num_frames=72, grasp=2, serials="- '0123'\n- 45\n",
                                         ids="- 1\n- 21\n") + "flow: [1, 2.5, 'x']\nempty: []\n")
    assert meta["num_frames"] == 72 and meta["ycb_grasp_ind"] == 2
    assert meta["serials"] == ["0123", 45] and meta["ycb_ids"] == [1, 21]
    assert meta["extrinsics"] == "20200702_151821" and meta["mano_sides"] == ["right"]
    assert meta["flow"] == [1, 2.5, "x"] and meta["empty"] == []
    for bad in ("a:\n  b: 1\n", "- 1\n", "just text\n", "k: {a: 1}\n"):
        with pytest.raises(ValueError):
            parse_simple_yaml(bad)


def test_dexycb_trim_missing_hand(tmp_path: Path) -> None:
    root = tmp_path / "seq"
    written = _write_dexycb(root)
    for frame in (0, FRAMES - 1):
        _edit_label(root, frame, joint_3d=lambda a: np.full_like(a, -1.0))
    with pytest.raises(ValueError, match=r"no hand annotation \(joint_3d is -1\) in "
                                         r"frame\(s\) 0, 4"):
        read_dexycb(root)
    demo = read_dexycb(root, trim_missing=True)
    assert demo.length == FRAMES - 2 and demo.first_frame == 1
    np.testing.assert_array_equal(demo.hand_joints, written[SERIALS[0]]["joints"][1:-1])
    _edit_label(root, 2, joint_3d=lambda a: np.full_like(a, -1.0))
    with pytest.raises(ValueError, match=r"no hand annotation.*frame\(s\) 2"):
        read_dexycb(root, trim_missing=True)


def _remove(name: str) -> Callable[[Path], None]:
    return lambda root: (root / SERIALS[0] / name).unlink()


def _meta(old: str, new: str) -> Callable[[Path], None]:
    def edit(root: Path) -> None:
        text = (root / "meta.yml").read_text()
        assert old in text
        (root / "meta.yml").write_text(text.replace(old, new))
    return edit


def _negate_row(pose_y: np.ndarray) -> np.ndarray:
    pose_y = pose_y.copy()
    pose_y[GRASP, 0] *= -1.0  # orthonormal, but a reflection
    return pose_y


def _pickled_label(root: Path) -> None:
    path = root / SERIALS[0] / "labels_000001.npz"
    np.savez(path, joint_3d=np.array([{"a": 1}], dtype=object),
             pose_y=np.zeros((3, 3, 4), np.float32))


DEXYCB_BAD: dict[str, tuple[Callable[[Path], None], str]] = {
    "missing label file": (_remove("labels_000002.npz"), r"missing label file.*frame\(s\) 2"),
    "label beyond num_frames": (_meta("num_frames: 5", "num_frames: 4"),
                                r"labels? file\(s\) for frame\(s\) 4 beyond num_frames=4"),
    "label of -1": (lambda r: _edit_label(r, 3, joint_3d=lambda a: np.full_like(a, -1.0)),
                    r"no hand annotation \(joint_3d is -1\) in frame\(s\) 3.*labels_000003"),
    "one joint -1": (lambda r: _edit_label(r, 3, joint_3d=_set((0, 7), -1.0)),
                     r"labels_000003.npz: hand joint\(s\) \[7\] are -1"),
    "NaN joint": (lambda r: _edit_label(r, 1, joint_3d=_set((0, 4, 2), np.nan)),
                  r"labels_000001.npz: NaN or inf in hand joint\(s\) \[4\]"),
    "inf pose": (lambda r: _edit_label(r, 2, pose_y=_set((GRASP, 0, 3), np.inf)),
                 r"labels_000002.npz: pose_y\[1\] is not a rigid transform: .*NaN or inf"),
    "joint shape": (lambda r: _edit_label(r, 0, joint_3d=lambda a: a[0]),
                    r"labels_000000.npz: joint_3d has shape \(21, 3\), expected \(1, 21, 3\)"),
    "pose count": (lambda r: _edit_label(r, 0, pose_y=lambda a: a[:2]),
                   r"labels_000000.npz: pose_y has shape \(2, 3, 4\), expected \(3, 3, 4\)"),
    "not a rotation": (lambda r: _edit_label(r, 4, pose_y=lambda a: a * 1.1),
                       r"labels_000004.npz: pose_y\[1\] is not a rigid transform: .*not a "
                       r"rotation"),
    "reflection": (lambda r: _edit_label(r, 4, pose_y=_negate_row),
                   r"labels_000004.npz: pose_y\[1\] .*not a rotation \(det -1"),
    "object pose all zero": (lambda r: _edit_label(r, 1, pose_y=_set(GRASP, 0.0)),
                             r"labels_000001.npz: no pose for object 1"),
    "unknown object id": (_meta("- 10\n", "- 22\n"), r"meta.yml: ycb_ids\[2\]: unknown YCB object "
                                                      r"id 22"),
    "grasp index out of range": (_meta("ycb_grasp_ind: 1", "ycb_grasp_ind: 3"),
                                 r"ycb_grasp_ind 3 is not an index"),
    "empty sequence": (_meta("num_frames: 5", "num_frames: 0"), r"num_frames must be a positive"),
    "no serials": (_meta("serials:\n- '836212060125'\n- '839512060362'\n", "serials: []\n"),
                   r"serials must be a non-empty list"),
    "camera folder missing": (lambda r: shutil.rmtree(r / SERIALS[0]),
                              r"camera folder 836212060125/ is missing"),
    "pickled label": (_pickled_label, r"labels_000001.npz: not a readable numeric .npz"),
    "meta not yaml": (lambda r: (r / "meta.yml").write_text("- a\n- b\n"),
                      r"meta.yml: expected a mapping"),
}


def test_dexycb_other_objects_are_not_read(tmp_path: Path) -> None:
    root = tmp_path / "seq"
    _write_dexycb(root)
    _edit_label(root, 2, pose_y=_set((0, 1, 1), np.nan))  # only the grasped object matters
    assert read_dexycb(root).length == FRAMES
    with pytest.raises(ValueError, match=r"labels_000002.npz: pose_y\[0\] .*NaN or inf"):
        read_dexycb(root, object_index=0)


def test_dexycb_unknown_serial(tmp_path: Path) -> None:
    _write_dexycb(tmp_path / "seq")
    with pytest.raises(ValueError, match=r"camera '123' is not one of the serials"):
        read_dexycb(tmp_path / "seq", serial="123")


def test_bad_paths(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no such file or directory"):
        load_visual_demo(tmp_path / "absent")
    (tmp_path / "file.npz").write_bytes(b"")
    with pytest.raises(ValueError, match="expected a demonstration folder, got a file"):
        load_visual_demo(tmp_path / "file.npz")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="neither a DexYCB sequence .* nor a DexMV capture"):
        load_visual_demo(tmp_path / "empty")
    with pytest.raises(ValueError, match="meta.yml is missing"):
        read_dexycb(tmp_path / "empty")
    with pytest.raises(ValueError, match="hand_pose/ is missing"):
        read_dexmv(tmp_path / "empty")


def test_ycb_table() -> None:
    assert len(YCB_OBJECTS) == 21 and sorted(YCB_OBJECTS) == list(range(1, 22))
    assert YCB_OBJECTS[5] == "006_mustard_bottle" and YCB_OBJECTS[10] == "011_banana"
    assert YCB_OBJECTS[1] == "002_master_chef_can" and YCB_OBJECTS[21] == "061_foam_brick"
    assert visual.ycb_name("5") == visual.ycb_name("5.0") == visual.ycb_name(np.int64(5))
    for bad in (0, 22, "x", True, 5.0):
        with pytest.raises(ValueError, match="unknown YCB object id"):
            visual.ycb_name(bad)


# ------------------------------------------------------------------------------------ DexMV


def _write_dexmv(root: Path, frames: int = 4, *, object_frames: int | None = None,
                 seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """A small capture in DexMV's layout (object poses as pickled dicts, as DexMV saves them)."""
    rng = np.random.default_rng(seed)
    (root / "hand_pose").mkdir(parents=True)
    (root / "object_pose").mkdir()
    joints = rng.normal(scale=0.05, size=(frames, 21, 3)).astype(np.float32)
    poses = np.array([_pose(rng) for _ in range(object_frames or frames)])
    for i in range(frames):
        np.save(root / "hand_pose" / f"joints_{i + 1}.npy", joints[i])
        np.save(root / "hand_pose" / f"mano_{i + 1}.npy", np.zeros(61, np.float32))
    for i, pose in enumerate(poses):
        _save_object_pose(root, i + 1, {"5": pose})
    return joints, poses


def _save_object_pose(root: Path, frame: int, value: Any) -> None:
    holder = np.empty((), dtype=object)
    holder[()] = value
    np.save(root / "object_pose" / f"{frame}.npy", holder)  # our own data: writing is safe


def test_dexmv_round_trip(tmp_path: Path) -> None:
    joints, poses = _write_dexmv(tmp_path / "seq", object_frames=5)  # one extra, as the sample
    demo = read_dexmv(tmp_path / "seq", hand_cam_to_object_cam=None)
    assert demo.length == 4 and demo.first_frame == 1 and demo.fps == 30.0
    assert demo.object_name == "006_mustard_bottle" and "DexMV" in demo.frame
    np.testing.assert_array_equal(demo.hand_joints, joints.astype(np.float64))
    np.testing.assert_array_equal(demo.object_poses[:, :3], poses[:4])
    # The default calibration moves the object (only) from the object camera to the hand camera.
    calibrated = load_visual_demo(tmp_path / "seq")
    calibration = np.linalg.inv(visual._proper_transform(
        visual.DEXMV_EXAMPLE_HAND_CAM_TO_OBJECT_CAM, "calibration"))
    np.testing.assert_array_equal(calibrated.hand_joints, demo.hand_joints)
    np.testing.assert_allclose(calibrated.object_poses, calibration @ demo.object_poses,
                               atol=1e-12)
    assert "hand_cam_to_object_cam" in calibrated.frame


def _gap(root: Path) -> None:
    (root / "hand_pose" / "joints_3.npy").unlink()


def _shift(root: Path) -> None:
    (root / "hand_pose" / "joints_1.npy").rename(root / "hand_pose" / "joints_5.npy")


def _file(path: str, value: Any) -> Callable[[Path], None]:
    def write(root: Path) -> None:
        if path.startswith("object_pose"):
            _save_object_pose(root, int(Path(path).stem), value)
        else:
            np.save(root / path, value)
    return write


ROTATION = Rotation.from_euler("xyz", [0.1, 0.2, 0.3]).as_matrix()
POSE = np.hstack([ROTATION, [[0.1], [0.2], [0.9]]])
DEXMV_BAD: dict[str, tuple[Callable[[Path], None], str]] = {
    "gap": (_gap, r"hand_pose: gap in the frame numbering: missing joints_3.npy"),
    "not from 1": (_shift, r"hand_pose: frames start at 2"),
    "duplicate frame": (_file("hand_pose/joints_01.npy", np.zeros((21, 3), np.float32)),
                        r"frame 1 appears twice"),
    "no object pose": (lambda r: (r / "object_pose" / "2.npy").unlink(),
                       r"object_pose: no object pose for frame\(s\) 2"),
    "empty object pose": (_file("object_pose/2.npy", {"5": np.zeros(0)}),
                          r"2.npy: no object pose for this frame"),
    "object pose None": (_file("object_pose/2.npy", {"5": None}), r"2.npy: no object pose"),
    "NaN joint": (_file("hand_pose/joints_2.npy", np.full((21, 3), np.nan, np.float32)),
                  r"joints_2.npy: NaN or inf in hand joint"),
    "inf pose": (_file("object_pose/3.npy", {"5": POSE * [[1, 1, 1, np.inf]]}),
                 r"3.npy: object pose is not a rigid transform: .*NaN or inf"),
    "joint shape": (_file("hand_pose/joints_2.npy", np.zeros((16, 3), np.float32)),
                    r"joints_2.npy: hand joints have shape \(16, 3\)"),
    "pose shape": (_file("object_pose/1.npy", {"5": np.zeros((3, 3))}),
                   r"1.npy: object pose has shape \(3, 3\)"),
    "unknown object": (_file("object_pose/1.npy", {"99": POSE}), r"unknown YCB object id '99'"),
    "object changes": (_file("object_pose/1.npy", {"10": POSE}), r"the object changes"),
    "two objects": (_file("object_pose/1.npy", {"5": POSE, "10": POSE}),
                    r"1.npy: poses for several objects"),
    "not a dict": (_file("object_pose/1.npy", [POSE]), r"1.npy: expected a dict"),
    "not a rotation": (_file("object_pose/2.npy", {"5": POSE * [[1.05], [1], [1]]}),
                       r"2.npy: object pose is not a rigid transform: .*not a rotation"),
    "bare pose without id": (_file("object_pose/2.npy", POSE), r"2.npy: holds a bare pose"),
    "not npy": (lambda r: (r / "object_pose" / "2.npy").write_bytes(b"hello"),
                r"2.npy: not a readable .npy file"),
}


BAD_INPUT = [("dexycb", case) for case in DEXYCB_BAD] + [("dexmv", case) for case in DEXMV_BAD]


@pytest.mark.parametrize(("layout", "case"), BAD_INPUT)
def test_bad_input(tmp_path: Path, layout: str, case: str) -> None:
    """A valid sequence of either layout, broken one way: a ValueError naming what is wrong."""
    root = tmp_path / "seq"
    (_write_dexycb if layout == "dexycb" else _write_dexmv)(root)
    breaker, message = (DEXYCB_BAD if layout == "dexycb" else DEXMV_BAD)[case]
    breaker(root)
    with pytest.raises(ValueError, match=message):
        load_visual_demo(root)


def test_dexmv_empty_and_choices(tmp_path: Path) -> None:
    root = tmp_path / "seq"
    (root / "hand_pose").mkdir(parents=True)
    (root / "object_pose").mkdir()
    with pytest.raises(ValueError, match="empty sequence"):
        read_dexmv(root)
    root = tmp_path / "seq2"
    _write_dexmv(root, frames=2)
    _save_object_pose(root, 1, {"5": POSE, "10": POSE})
    assert read_dexmv(root, object_id=5).object_name == "006_mustard_bottle"
    _save_object_pose(root, 2, POSE)  # DexMV's older layout: the bare [R | t]
    np.testing.assert_array_equal(read_dexmv(root, object_id=5, hand_cam_to_object_cam=None)
                                  .object_poses[1, :3], POSE)


class _RunsShell:
    """Pickles to os.system(command), the classic malicious pickle."""

    def __init__(self, command: str) -> None:
        self.command = command

    def __reduce__(self) -> tuple[Any, tuple[str]]:
        return os.system, (self.command,)


@pytest.mark.parametrize("nested", [False, True])
def test_dexmv_malicious_object_pose_refused(tmp_path: Path, nested: bool) -> None:
    root = tmp_path / "seq"
    _write_dexmv(root, frames=2)
    marker = tmp_path / "pwned"
    evil = _RunsShell(f"touch {marker}")
    if nested:  # hidden inside the dict DexMV's files hold
        holder = np.empty((), dtype=object)
        holder[()] = {"5": evil}
        payload = pickle.dumps(holder, protocol=3)
    else:
        payload = pickle.dumps(evil, protocol=3)
    with open(root / "object_pose" / "2.npy", "wb") as f:
        npy_format.write_array_header_1_0(f, {"descr": "|O", "fortran_order": False,
                                              "shape": ()})
        f.write(payload)
    with pytest.raises(UnsafePickleError, match=r"2.npy: refused to load global posix.system"):
        load_visual_demo(root)
    assert not marker.exists()


def test_dexmv_real_sample(shared_data: Path) -> None:
    seq = shared_data / DEXMV_SAMPLE
    if not seq.is_dir():
        pytest.skip(f"DexMV sample not in the reference data ({seq})")
    demo = load_visual_demo(seq)
    assert demo.length == 122 and demo.first_frame == 1 and demo.fps == 30.0
    assert demo.object_name == "006_mustard_bottle"
    assert demo.hand_joints.shape == (122, 21, 3) and demo.object_poses.shape == (122, 4, 4)
    first = np.load(seq / "hand_pose" / "joints_1.npy", allow_pickle=False)
    np.testing.assert_array_equal(demo.hand_joints[0], first.astype(np.float64))

    # Chain structure: the wrist has five children; every other joint has at most one.
    children = [sum(1 for p in PARENTS if p == j) for j in range(21)]
    assert children[WRIST] == 5 and max(children[1:]) == 1
    assert all(chain[0] == WRIST and chain[-1] == TIPS[f] for f, chain in FINGER_CHAINS.items())
    assert all(KNUCKLES[f] in FINGER_CHAINS[f] for f in TIPS)
    # Bone lengths: rigid over the sequence (< 1 mm spread) and plausible for a hand.
    for finger, chain in FINGER_CHAINS.items():
        lengths = np.linalg.norm(np.diff(demo.hand_joints[:, list(chain)], axis=1), axis=2)
        assert np.all(lengths.std(axis=0) < 1e-3), finger
        assert np.all((lengths[:, 1:] > 0.01) & (lengths[:, 1:] < 0.06)), finger
        assert np.all((lengths[:, 0] > 0.03) & (lengths[:, 0] < 0.11)), finger
    # The thumb's base is much closer to the wrist than the other fingers' (why 1-4 is the thumb).
    base = np.linalg.norm(demo.hand_joints[:, [1, 5, 9, 13, 17]] - demo.hand_joints[:, :1],
                          axis=2).mean(axis=0)
    assert base[0] < 0.05 < base[1:].min()
    # With DexMV's calibration the hand holds the bottle in the second half of the video.
    tips = demo.hand_joints[:, list(TIPS.values())].mean(axis=1)
    reach = np.linalg.norm(tips - demo.object_poses[:, :3, 3], axis=1)
    assert reach[:10].min() > 0.3 and reach[60:].max() < 0.08
    rotations = demo.object_poses[:, :3, :3]
    np.testing.assert_allclose(rotations.transpose(0, 2, 1) @ rotations,
                               np.broadcast_to(np.eye(3), (122, 3, 3)), atol=1e-9)


# ------------------------------------------------------------------------ VisualDemo itself


def _demo(frames: int = 3) -> VisualDemo:
    rng = np.random.default_rng(7)
    poses = np.array([np.vstack([_pose(rng), [0, 0, 0, 1]]) for _ in range(frames)])
    return VisualDemo(hand_joints=rng.normal(size=(frames, 21, 3)), object_poses=poses,
                      object_name="006_mustard_bottle", frame="camera", fps=30.0, source="x")


def test_transformed_applies_to_joints_and_poses() -> None:
    demo = _demo()
    world = np.eye(4)
    world[:3, :3] = Rotation.from_euler("zyx", [0.5, -0.3, 1.2]).as_matrix()
    world[:3, 3] = [1.0, -2.0, 0.5]
    moved = demo.transformed(world, "world")
    assert moved.frame == "world" and demo.frame == "camera"
    assert moved.object_name == demo.object_name and moved.length == demo.length
    for t in range(demo.length):
        for j in range(21):
            point = world @ np.append(demo.hand_joints[t, j], 1.0)
            np.testing.assert_allclose(moved.hand_joints[t, j], point[:3], atol=1e-12)
        np.testing.assert_allclose(moved.object_poses[t], world @ demo.object_poses[t],
                                   atol=1e-12)
    # A tip's position relative to the object is the same in both frames.
    tip_in_object = np.linalg.inv(demo.object_poses[0]) @ np.append(demo.hand_joints[0, 8], 1)
    moved_tip = np.linalg.inv(moved.object_poses[0]) @ np.append(moved.hand_joints[0, 8], 1)
    np.testing.assert_allclose(moved_tip, tip_in_object, atol=1e-12)
    back = moved.transformed(np.linalg.inv(world), "camera")
    np.testing.assert_allclose(back.hand_joints, demo.hand_joints, atol=1e-12)
    np.testing.assert_allclose(back.object_poses, demo.object_poses, atol=1e-12)
    for bad in (np.eye(3), np.diag([2.0, 1, 1, 1]), np.diag([1.0, 1, 1, 2]),
                np.full((4, 4), np.nan)):
        with pytest.raises(ValueError, match="world_from_frame"):
            demo.transformed(bad, "world")


def test_visual_demo_is_immutable_and_checked() -> None:
    demo = _demo()
    assert not demo.hand_joints.flags.writeable and not demo.object_poses.flags.writeable
    with pytest.raises(dataclasses.FrozenInstanceError):
        demo.fps = 10.0  # type: ignore[misc]
    fields = dataclasses.asdict(demo)
    with pytest.raises(ValueError, match="expected \\(3, 4, 4\\)"):
        VisualDemo(**{**fields, "object_poses": demo.object_poses[:2]})
    with pytest.raises(ValueError, match="expected \\(T>=1, 21, 3\\)"):
        VisualDemo(**{**fields, "hand_joints": demo.hand_joints[:, :20]})
    with pytest.raises(ValueError, match="NaN or inf at row"):
        VisualDemo(**{**fields, "hand_joints": demo.hand_joints * np.nan})
    with pytest.raises(ValueError, match="not a rotation"):
        VisualDemo(**{**fields, "object_poses": demo.object_poses * [1, 1, 1.2, 1]})
    with pytest.raises(ValueError, match="fps"):
        VisualDemo(**{**fields, "fps": 0.0})
    # Estimator rotations a little off orthonormal are accepted and made exact.
    skewed = demo.object_poses.copy()
    skewed[:, :3, :3] *= [1.004, 1.0, 0.997]
    fixed = VisualDemo(**{**fields, "object_poses": skewed}).object_poses[:, :3, :3]
    np.testing.assert_allclose(fixed.transpose(0, 2, 1) @ fixed,
                               np.broadcast_to(np.eye(3), (3, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(fixed, demo.object_poses[:, :3, :3], atol=5e-3)
