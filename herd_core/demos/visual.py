"""Visual human demonstrations: 3D hand joints and the object's 6D pose per video frame.

HERD's visual-demonstration pipeline (paper appendix B) fits the dexterous hand to ten hand
keypoints (the tips and knuckles of the five fingers) frame by frame and places the scanned
object at its estimated pose. Both inputs come from vision models run on a video, so this
module's job is to bring them into one array layout, one joint order and, above all, one
coordinate frame, and to refuse anything that would silently corrupt that.

Joint order (:data:`JOINT_NAMES`) is the common 21-joint MANO convention used by DexYCB
(``_MANO_JOINTS`` in ``dex-ycb-toolkit``) and by manopth: wrist, then four joints per finger
from the palm out, thumb, index, middle, ring, little. The thumb's joint 1 is MANO's
``thumb1`` (at the carpometacarpal joint, deep in the palm, ~4 cm from the wrist; DexYCB
calls it ``thumb_mcp``); joint 2 is the anatomical thumb MCP. :data:`KNUCKLES` uses the
anatomical MCP joint of every finger, thumb included (2, 5, 9, 13, 17): that is where the
ADROIT hand's ``thhub`` and ``ffknuckle``..``lfknuckle`` bodies sit, so the ten keypoints
compare like with like.

**DexMV capture** (``<seq>/hand_pose/joints_{i}.npy`` and ``<seq>/object_pose/{i}.npy``, frames
numbered from 1). The joint files are (21, 3) float32 in metres in the *hand* camera's optical
frame (x right, y down, z forward). Their order was established from the sample, not assumed:
bone lengths are constant to < 0.3 mm over all 122 frames along 0-1-2-3-4, 0-5-6-7-8, ...,
0-17-18-19-20 (so these are the chains, with the wrist the only joint with five children); the
chain whose base is 3.7 cm from the wrist (the others 8-9 cm) is the thumb; the four other
bases lie in a row across the palm 2.1-2.6 cm apart with the thumb base nearest base 5, so 5
is the index and 17 the little finger; the 9 chain is the longest (middle) and the 17 chain the
shortest (little). DexMV's own retargeting script pairs joints 2/6/10/14/18 with the ADROIT
``th/ff/mf/rf/lfmiddle`` bodies and 4/8/.../20 with the tips, which agrees. So the files are
already in :data:`JOINT_NAMES` order and are used unchanged.

Each object file is a pickled 0-d object array holding ``{'<ycb id>': (3, 4) [R | t]}`` (an
older DexMV layout stores the (3, 4) array directly; both are read). It is untrusted input, so
the ``.npy`` header is parsed with numpy's format functions and only the payload is unpickled,
through :func:`herd_core.safe_pickle.restricted_loads` with numpy's array rebuilders and nothing
else; a plain dict of float arrays needs no more. The object poses are estimated in a
*second* camera: DexMV's ``examples/visualize_retargeting.py`` maps them into the hand camera
with a published calibration (:data:`DEXMV_EXAMPLE_HAND_CAM_TO_OBJECT_CAM`). Without it the
fingertips of the sample stay 8-40 cm from the bottle's centre; with it they close to 2-4 cm
during the grasp, so :func:`read_dexmv` applies it by default and reports everything in the hand
camera frame. The sample has 123 object poses for 122 hand frames; as in DexMV's loaders the
hand frames define the sequence and object poses past the last hand frame are ignored. The
files record no frame rate and DexMV does not state one for the sample: 30 fps is assumed (the
usual RealSense video rate; the sample's wrist then moves at a plausible 0.25 m/s on average).

**DexYCB** (``<subject>/<YYYYMMDD_HHMMSS>/``): ``meta.yml`` names the eight camera ``serials``,
``num_frames``, the 1-based ``ycb_ids`` on the table, ``ycb_grasp_ind`` (which of them is
grasped) and ``mano_sides``. Each ``<serial>/labels_{frame:06d}.npz`` holds, in *that* camera's
optical frame and in metres, ``joint_3d`` (1, 21, 3) (all -1 when the hand is not annotated)
and ``pose_y`` (n_objects, 3, 4) object poses ``[R | t]``, plus ``pose_m`` (1, 51) MANO
parameters, ``joint_2d`` and ``seg``. The sequence-level ``pose.npz`` is *not* in a camera frame
(``pose_y`` there is (T, n_objects, 7) quaternion xyzw + translation in the calibration's world
frame), so hand and object are both read from one camera's label files, which share a frame
with no calibration needed. Recorded at 30 fps.

Every reader fails with a ``ValueError`` naming the file (and frame) on missing frames,
non-finite values, wrong shapes, unknown object ids and matrices that are not rotations.
Estimated rotations are not exactly orthonormal (the DexMV sample's by up to 0.7 %), so
"a rotation" means within :data:`ROTATION_TOLERANCE` with det > 0; those accepted are replaced
by the nearest exact rotation, so every :class:`VisualDemo` holds proper rigid transforms.
DexMV's ``mano_{i}.npy`` and ``results_global_{i}.npy`` (MANO parameters and the 16 joints'
global frames, whose origins equal the non-tip joints) are not needed and not read.
"""

from __future__ import annotations

import dataclasses
import io
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.lib import format as npy_format

from herd_core.safe_pickle import numpy_array_globals, restricted_loads

WRIST = 0
THUMB_CMC = 1
"""MANO's ``thumb1`` (DexYCB: ``thumb_mcp``), at the base of the thumb metacarpal."""
TIPS: dict[str, int] = {"th": 4, "ff": 8, "mf": 12, "rf": 16, "lf": 20}
KNUCKLES: dict[str, int] = {"th": 2, "ff": 5, "mf": 9, "rf": 13, "lf": 17}
"""Anatomical MCP joint of each finger (for the thumb the second joint, not :data:`THUMB_CMC`)."""
FINGER_CHAINS: dict[str, tuple[int, ...]] = {
    name: (WRIST, *range(base, base + 4))
    for name, base in (("th", 1), ("ff", 5), ("mf", 9), ("rf", 13), ("lf", 17))}
"""Wrist-to-tip joint indices per finger; consecutive entries are bones."""
PARENTS: tuple[int, ...] = (-1, *(WRIST if (j - 1) % 4 == 0 else j - 1 for j in range(1, 21)))
"""Parent joint of each joint (-1 for the wrist): the tree that :data:`FINGER_CHAINS` spells out."""
JOINT_NAMES: tuple[str, ...] = ("wrist", *(
    f"{finger}_{part}" for finger in ("thumb", "index", "middle", "ring", "little")
    for part in ("mcp", "pip", "dip", "tip")))
"""DexYCB's names; for the thumb they are shifted (``thumb_mcp`` is the CMC, see module doc)."""
NUM_JOINTS = 21

YCB_OBJECTS: dict[int, str] = {
    1: "002_master_chef_can", 2: "003_cracker_box", 3: "004_sugar_box",
    4: "005_tomato_soup_can", 5: "006_mustard_bottle", 6: "007_tuna_fish_can",
    7: "008_pudding_box", 8: "009_gelatin_box", 9: "010_potted_meat_can", 10: "011_banana",
    11: "019_pitcher_base", 12: "021_bleach_cleanser", 13: "024_bowl", 14: "025_mug",
    15: "035_power_drill", 16: "036_wood_block", 17: "037_scissors", 18: "040_large_marker",
    19: "051_large_clamp", 20: "052_extra_large_clamp", 21: "061_foam_brick"}
"""DexYCB's 1-based object ids (``_YCB_CLASSES`` in dex-ycb-toolkit), also used by DexMV."""

DEXMV_EXAMPLE_HAND_CAM_TO_OBJECT_CAM = np.array(
    [[-0.0178, -0.7087, -0.7053, 0.4976], [0.7386, 0.4662, -0.487, 0.3935],
     [0.6739, -0.5296, 0.5151, 0.3154], [0.0, 0.0, 0.0, 1.0]])
"""``hand_cam_to_object_cam`` as published in dexmv-sim ``examples/visualize_retargeting.py``
(maps hand-camera coordinates to object-camera coordinates) for its mustard example capture;
its rotation is orthonormal only to 7e-5 and is projected onto SO(3) before use."""

DEXYCB_FPS = 30.0
DEXMV_FPS = 30.0
ROTATION_TOLERANCE = 1e-2
"""Largest ``|det R - 1|`` and ``max |R^T R - I|`` accepted as a rotation. Pose estimators do
not return exact rotations: the DexMV sample's are off by 0.44-0.71 % (singular values
0.996-1.004, det within 2e-7 of 1), so 1e-3 would reject every frame of it."""
ORTHONORMAL_EXACT = 1e-6
"""Rotations further than this from orthonormal are replaced by the nearest rotation (polar
decomposition), so that quaternion conversions downstream are well defined; float32 rotations
(~1e-7) and exact ones pass through unchanged."""
_MAX_POSE_FILE_BYTES = 1 << 20  # a pose is ~500 bytes; anything near this is not a pose file
_JOINTS_FILE = re.compile(r"joints_(\d+)\.npy")
_OBJECT_FILE = re.compile(r"(\d+)\.npy")
_LABEL_FILE = re.compile(r"labels_(\d{6})\.npz")


@dataclass(frozen=True)
class VisualDemo:
    """One visual demonstration: per-frame hand joints and grasped-object pose in one frame.

    The arrays are float64 copies marked read-only, so a demo can be shared without one user
    changing another's data. Construction checks shapes, finiteness and rotations.
    """

    hand_joints: np.ndarray  # (T, 21, 3) metres, JOINT_NAMES order
    object_poses: np.ndarray  # (T, 4, 4) object -> frame homogeneous transforms
    object_name: str  # YCB name, e.g. "006_mustard_bottle"
    frame: str  # what frame both arrays are in
    fps: float
    source: str  # path the demo was read from
    first_frame: int = 0  # the source's number for row 0 (e.g. 1 for DexMV files)

    def __post_init__(self) -> None:
        joints = _frozen(self.hand_joints)
        poses = _frozen(self.object_poses)
        if joints.ndim != 3 or joints.shape[1:] != (NUM_JOINTS, 3) or joints.shape[0] < 1:
            raise ValueError(f"hand_joints has shape {joints.shape}, expected (T>=1, 21, 3)")
        if poses.shape != (joints.shape[0], 4, 4):
            raise ValueError(f"object_poses has shape {poses.shape}, expected "
                             f"({joints.shape[0]}, 4, 4) to match hand_joints")
        for name, array in (("hand_joints", joints), ("object_poses", poses)):
            bad = np.flatnonzero(~np.isfinite(array).reshape(array.shape[0], -1).all(axis=1))
            if bad.size:
                raise ValueError(f"{name} has NaN or inf at row(s) {bad[:5].tolist()}")
        for t, pose in enumerate(poses):
            problem = _rigid_problem(pose)
            if problem:
                raise ValueError(f"object_poses[{t}] is not a rigid transform: {problem}")
        poses = _frozen(_orthonormalised(poses))
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"fps must be a positive number, got {self.fps!r}")
        object.__setattr__(self, "hand_joints", joints)
        object.__setattr__(self, "object_poses", poses)

    @property
    def length(self) -> int:
        return int(self.hand_joints.shape[0])

    def transformed(self, world_from_frame: np.ndarray, frame: str) -> VisualDemo:
        """The same demo expressed in another frame: ``world_from_frame`` maps this demo's
        frame into it (applied to every joint and left-multiplied onto every object pose)."""
        transform = _proper_transform(world_from_frame, "world_from_frame")
        rotation, translation = transform[:3, :3], transform[:3, 3]
        return dataclasses.replace(
            self, hand_joints=self.hand_joints @ rotation.T + translation,
            object_poses=transform @ self.object_poses, frame=frame)


def ycb_name(object_id: Any, where: str = "object id") -> str:
    """The YCB name of a DexYCB 1-based id (int, or a string like ``'5'`` / ``'5.0'``)."""
    number: int | None = None
    if isinstance(object_id, (int, np.integer)) and not isinstance(object_id, bool):
        number = int(object_id)
    elif isinstance(object_id, str) and re.fullmatch(r"\d+(\.0*)?", object_id.strip()):
        number = int(object_id.strip().split(".")[0])
    if number is None or number not in YCB_OBJECTS:
        raise ValueError(f"{where}: unknown YCB object id {object_id!r} (DexYCB ids are 1..21: "
                         f"1={YCB_OBJECTS[1]} ... 21={YCB_OBJECTS[21]})")
    return YCB_OBJECTS[number]


# ---------------------------------------------------------------------------------------- DexMV


def read_dexmv(seq_dir: str | Path, *,
               hand_cam_to_object_cam: np.ndarray | None = DEXMV_EXAMPLE_HAND_CAM_TO_OBJECT_CAM,
               object_id: int | None = None, fps: float = DEXMV_FPS) -> VisualDemo:
    """Read a DexMV capture folder (``hand_pose/`` and ``object_pose/``) into the hand camera frame.

    ``hand_cam_to_object_cam`` is the calibration that maps hand-camera into object-camera
    coordinates; its inverse brings the object poses to the hand camera. The default is the one
    DexMV publishes for its example capture; pass ``None`` when the object poses are already in
    the hand camera. ``object_id`` picks the object when a pose file holds several.
    """
    root = _existing_dir(seq_dir)
    hand_dir, object_dir = root / "hand_pose", root / "object_pose"
    for folder in (hand_dir, object_dir):
        if not folder.is_dir():
            raise ValueError(f"{root}: not a DexMV capture folder: {folder.name}/ is missing")
    joint_files = _numbered(hand_dir, _JOINTS_FILE)
    if not joint_files:
        raise ValueError(f"{hand_dir}: empty sequence: no joints_<i>.npy files")
    count = _check_contiguous(joint_files, hand_dir, "joints_{}.npy", first=1)
    object_files = _numbered(object_dir, _OBJECT_FILE)
    missing = [i for i in range(1, count + 1) if i not in object_files]
    if missing:
        raise ValueError(f"{object_dir}: no object pose for frame(s) {_spell(missing)} "
                         f"(expected {{i}}.npy for every hand frame 1..{count})")

    object_from_hand = np.eye(4)
    frame = "hand camera optical frame of the DexMV capture (x right, y down, z forward), metres"
    if hand_cam_to_object_cam is not None:
        calibration = _proper_transform(hand_cam_to_object_cam, "hand_cam_to_object_cam")
        object_from_hand = calibration
        frame += "; object poses moved there from the object camera by hand_cam_to_object_cam"
    hand_from_object_cam = np.linalg.inv(object_from_hand)

    joints = np.empty((count, NUM_JOINTS, 3))
    poses = np.empty((count, 4, 4))
    names: set[str] = set()
    for index in range(count):
        number = index + 1
        joints[index] = _joint_array(_plain_npy(joint_files[number]), joint_files[number])
        name, pose = _dexmv_object_pose(object_files[number], object_id)
        names.add(name)
        poses[index] = hand_from_object_cam @ pose
    if len(names) != 1:
        raise ValueError(f"{object_dir}: the object changes within the sequence: {sorted(names)}")
    return VisualDemo(hand_joints=joints, object_poses=poses, object_name=names.pop(),
                      frame=frame, fps=fps, source=str(root), first_frame=1)


def _dexmv_object_pose(path: Path, object_id: int | None) -> tuple[str, np.ndarray]:
    """(YCB name, 4x4 pose in the object camera) from one DexMV ``object_pose/{i}.npy``."""
    value = _untrusted_npy(path)
    if isinstance(value, np.ndarray) and value.dtype == object and value.shape == ():
        value = value.item()
    if isinstance(value, np.ndarray):  # old layout: the pose itself, id unknown
        if value.size < 12:  # how DexMV's own loader marks a frame without a pose
            raise ValueError(f"{path}: no object pose for this frame (array of shape "
                             f"{value.shape})")
        if object_id is None:
            raise ValueError(f"{path}: holds a bare pose array without an object id; pass "
                             "object_id to say which YCB object it is")
        return ycb_name(object_id, f"{path}: object_id"), _pose_matrix(value, path)
    if not isinstance(value, Mapping) or not value:
        raise ValueError(f"{path}: expected a dict {{'<ycb id>': (3, 4) pose}}, got "
                         f"{type(value).__name__}{'' if value else ' (empty)'}")
    by_name = {ycb_name(key, f"{path}: key {key!r}"): pose for key, pose in value.items()}
    for name, pose in by_name.items():
        if pose is None or np.size(pose) == 0:
            raise ValueError(f"{path}: no object pose for this frame ({name} has "
                             f"{'None' if pose is None else 'an empty array'})")
    if object_id is None:
        if len(by_name) != 1:
            raise ValueError(f"{path}: poses for several objects {sorted(by_name)}; pass "
                             "object_id to choose one")
        name = next(iter(by_name))
    else:
        name = ycb_name(object_id, f"{path}: object_id")
        if name not in by_name:
            raise ValueError(f"{path}: no pose for object {name} (has {sorted(by_name)})")
    return name, _pose_matrix(by_name[name], path)


def _untrusted_npy(path: Path) -> Any:
    """The contents of a ``.npy`` file that may hold a pickle, unpickled with numpy-only globals.

    ``np.load(allow_pickle=True)`` would run whatever the pickle names, so the header is parsed
    here and the payload goes to the restricted unpickler; non-object arrays load without pickle.
    """
    size = path.stat().st_size
    if size > _MAX_POSE_FILE_BYTES:
        raise ValueError(f"{path}: {size} bytes is too large for a pose file")
    data = path.read_bytes()
    stream = io.BytesIO(data)
    try:
        version = npy_format.read_magic(stream)
        if version == (1, 0):
            shape, _, dtype = npy_format.read_array_header_1_0(stream)
        elif version == (2, 0):
            shape, _, dtype = npy_format.read_array_header_2_0(stream)
        else:
            raise ValueError(f"unsupported .npy format version {version}")
    except ValueError as e:
        raise ValueError(f"{path}: not a readable .npy file ({e})") from e
    if not dtype.hasobject:
        return _plain_npy(path)
    return restricted_loads(data[stream.tell():], allowed=numpy_array_globals(),
                            source=str(path))


def _plain_npy(path: Path) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise ValueError(f"{path}: not a readable numeric .npy file ({e})") from e


# --------------------------------------------------------------------------------------- DexYCB


def read_dexycb(seq_dir: str | Path, *, serial: str | None = None, object_index: int | None = None,
                trim_missing: bool = False) -> VisualDemo:
    """Read one DexYCB sequence as seen by one camera (``serial``; default the first in meta).

    Hand joints and object poses both come from that camera's ``labels_*.npz``, so both are in
    its optical frame. ``object_index`` indexes ``ycb_ids`` (default ``ycb_grasp_ind``, the
    grasped object). A frame whose hand is not annotated (``joint_3d`` all -1) is an error; with
    ``trim_missing`` such frames at the start and end are dropped instead (not ones in between).
    """
    root = _existing_dir(seq_dir)
    meta_path = root / "meta.yml"
    if not meta_path.is_file():
        raise ValueError(f"{root}: not a DexYCB sequence folder: meta.yml is missing")
    meta = _read_meta(meta_path)
    serials = _meta_serials(meta, meta_path)
    num_frames = meta.get("num_frames")
    if not isinstance(num_frames, int) or isinstance(num_frames, bool) or num_frames < 1:
        raise ValueError(f"{meta_path}: num_frames must be a positive integer, got {num_frames!r}"
                         " (empty sequence?)")
    ycb_ids = meta.get("ycb_ids")
    if not isinstance(ycb_ids, list) or not ycb_ids:
        raise ValueError(f"{meta_path}: ycb_ids must be a non-empty list, got {ycb_ids!r}")
    names = [ycb_name(i, f"{meta_path}: ycb_ids[{k}]") for k, i in enumerate(ycb_ids)]
    choice = meta.get("ycb_grasp_ind") if object_index is None else object_index
    where = "ycb_grasp_ind" if object_index is None else "object_index"
    if not isinstance(choice, int) or isinstance(choice, bool) or not 0 <= choice < len(names):
        raise ValueError(f"{meta_path}: {where} {choice!r} is not an index into ycb_ids "
                         f"{ycb_ids}")
    if serial is None:
        serial = serials[0]
    elif str(serial) not in serials:
        raise ValueError(f"{meta_path}: camera {serial!r} is not one of the serials {serials}")
    camera_dir = root / str(serial)
    if not camera_dir.is_dir():
        raise ValueError(f"{root}: camera folder {serial}/ is missing")

    labels = _numbered(camera_dir, _LABEL_FILE)
    extra = sorted(i for i in labels if i >= num_frames)
    if extra:
        raise ValueError(f"{camera_dir}: label file(s) for frame(s) {_spell(extra)} beyond "
                         f"num_frames={num_frames} in meta.yml")
    missing = [i for i in range(num_frames) if i not in labels]
    if missing:
        raise ValueError(f"{camera_dir}: missing label file(s) for frame(s) {_spell(missing)} "
                         f"(labels_XXXXXX.npz for 0..{num_frames - 1})")

    joints = np.empty((num_frames, NUM_JOINTS, 3))
    poses = np.empty((num_frames, 4, 4))
    has_hand = np.zeros(num_frames, dtype=bool)
    for i in range(num_frames):
        joint, pose = _dexycb_label(labels[i], len(names), choice)
        has_hand[i] = joint is not None
        if joint is not None:
            joints[i] = joint
        poses[i] = pose
    first, stop = 0, num_frames
    if trim_missing and has_hand.any():
        present = np.flatnonzero(has_hand)
        first, stop = int(present[0]), int(present[-1]) + 1
    gaps = [i for i in range(first, stop) if not has_hand[i]]
    if gaps:
        raise ValueError(f"{camera_dir}: no hand annotation (joint_3d is -1) in frame(s) "
                         f"{_spell(gaps)}, e.g. {labels[gaps[0]].name}"
                         + ("" if trim_missing else "; trim_missing=True drops such frames at "
                            "the start and end"))
    return VisualDemo(
        hand_joints=joints[first:stop], object_poses=poses[first:stop],
        object_name=names[choice], fps=DEXYCB_FPS, source=str(root), first_frame=first,
        frame=(f"optical frame of DexYCB camera {serial} (x right, y down, z forward), metres"))


def _dexycb_label(path: Path, num_objects: int, index: int) -> tuple[np.ndarray | None,
                                                                     np.ndarray]:
    """(joints or None when not annotated, 4x4 pose of object ``index``) from one label file."""
    try:
        with np.load(path, allow_pickle=False) as label:
            arrays = {key: label[key] for key in ("joint_3d", "pose_y") if key in label.files}
    except (ValueError, OSError, EOFError) as e:
        raise ValueError(f"{path}: not a readable numeric .npz file ({e})") from e
    for key in ("joint_3d", "pose_y"):
        if key not in arrays:
            raise ValueError(f"{path}: lacks array {key!r}")
    joint_3d, pose_y = arrays["joint_3d"], arrays["pose_y"]
    if joint_3d.shape != (1, NUM_JOINTS, 3):
        raise ValueError(f"{path}: joint_3d has shape {joint_3d.shape}, expected (1, 21, 3)")
    if pose_y.shape != (num_objects, 3, 4):
        raise ValueError(f"{path}: pose_y has shape {pose_y.shape}, expected ({num_objects}, 3, 4)"
                         " (one [R | t] per ycb_ids entry)")
    joints: np.ndarray | None = None
    if not np.all(joint_3d == -1):
        unset = np.flatnonzero(np.all(joint_3d[0] == -1, axis=1))
        if unset.size:
            raise ValueError(f"{path}: hand joint(s) {unset.tolist()} are -1 (not annotated) "
                             "while the others are set")
        joints = _joint_array(joint_3d[0], path)
    pose = pose_y[index]
    if np.isfinite(pose).all() and not pose.any():
        raise ValueError(f"{path}: no pose for object {index} (pose_y[{index}] is all zero)")
    return joints, _pose_matrix(pose, path, f"pose_y[{index}]")


def _meta_serials(meta: Mapping[str, Any], path: Path) -> list[str]:
    serials = meta.get("serials")
    if not isinstance(serials, list) or not serials:
        raise ValueError(f"{path}: serials must be a non-empty list, got {serials!r}")
    if not all(isinstance(s, (str, int)) and not isinstance(s, bool) for s in serials):
        raise ValueError(f"{path}: serials must be camera serial strings, got {serials!r}")
    return [str(s) for s in serials]


def _read_meta(path: Path) -> dict[str, Any]:
    """``meta.yml`` with PyYAML's safe loader when installed, else :func:`parse_simple_yaml`."""
    text = path.read_text(encoding="utf-8", errors="replace")
    load = _yaml_safe_load()
    try:
        meta = load(text) if load is not None else parse_simple_yaml(text)
    except ValueError as e:   # parse_simple_yaml's, which does not know the file
        raise ValueError(f"{path}: {e}") from e
    except Exception as e:  # yaml.YAMLError and friends
        raise ValueError(f"{path}: not valid YAML ({e})") from e
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: expected a mapping of keys, got {type(meta).__name__}")
    return meta


def _yaml_safe_load() -> Callable[[str], Any] | None:
    """PyYAML's ``safe_load`` (no arbitrary tags, so no object construction), or None."""
    try:
        import yaml
    except ImportError:
        return None
    return yaml.safe_load


def parse_simple_yaml(text: str) -> dict[str, Any]:
    """The YAML subset ``meta.yml`` files use: top-level ``key: scalar``, ``key: [a, b]`` and
    ``key:`` followed by ``- item`` lines (scalars: ints, floats, true/false/null, quoted or
    bare strings). Anything else raises ``ValueError``; it exists so PyYAML is optional."""
    result: dict[str, Any] = {}
    current: str | None = None
    for number, raw in enumerate(text.splitlines(), 1):
        line = raw.split(" #")[0].rstrip() if not raw.lstrip().startswith("#") else ""
        if not line.strip() or line.strip() == "---":
            continue
        stripped = line.strip()
        if stripped.startswith("- ") or stripped == "-":
            if current is None:   # a top-level list, as PyYAML would read it
                raise ValueError("expected a mapping of keys, got list")
            if not isinstance(result.get(current), list):
                raise ValueError(f"line {number}: list item outside a list: {raw!r}")
            result[current].append(_yaml_scalar(stripped[1:].strip(), number))
            continue
        if line[0] in " \t":
            raise ValueError(f"line {number}: nested mappings are not supported: {raw!r}")
        key, sep, rest = line.partition(":")
        if not sep or not key.strip():
            raise ValueError(f"line {number}: expected 'key: value': {raw!r}")
        current = key.strip().strip("'\"")
        rest = rest.strip()
        if not rest:
            result[current] = []
        elif rest.startswith("[") and rest.endswith("]"):
            inner = rest[1:-1].strip()
            result[current] = ([_yaml_scalar(item.strip(), number) for item in inner.split(",")]
                               if inner else [])
        else:
            result[current] = _yaml_scalar(rest, number)
    return result


def _yaml_scalar(token: str, number: int) -> Any:
    if len(token) >= 2 and token[0] == token[-1] and token[0] in "'\"":
        return token[1:-1]
    if token[:1] in "[{&*!|>":
        raise ValueError(f"line {number}: unsupported YAML value {token!r}")
    lowered = token.lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    if lowered in ("null", "~", ""):
        return None
    for kind in (int, float):
        try:
            return kind(token)
        except ValueError:
            pass
    return token


# ----------------------------------------------------------------------------------- detection


def load_visual_demo(path: str | Path, **kwargs: Any) -> VisualDemo:
    """Read a DexMV capture folder or a DexYCB sequence folder, whichever ``path`` is.

    Keyword arguments go to :func:`read_dexmv` or :func:`read_dexycb`.
    """
    root = _existing_dir(path)
    if (root / "meta.yml").is_file():
        return read_dexycb(root, **kwargs)
    if (root / "hand_pose").is_dir() or (root / "object_pose").is_dir():
        return read_dexmv(root, **kwargs)
    raise ValueError(f"{root}: neither a DexYCB sequence (meta.yml and <serial>/labels_*.npz) "
                     "nor a DexMV capture (hand_pose/joints_<i>.npy and object_pose/<i>.npy)")


# ------------------------------------------------------------------------------------- helpers


def _existing_dir(path: str | Path) -> Path:
    root = Path(path)
    if not root.exists():
        raise ValueError(f"{root}: no such file or directory")
    if not root.is_dir():
        raise ValueError(f"{root}: expected a demonstration folder, got a file")
    return root


def _numbered(folder: Path, pattern: re.Pattern[str]) -> dict[int, Path]:
    """Files of ``folder`` whose whole name matches ``pattern``, by their frame number."""
    found: dict[int, Path] = {}
    for path in folder.iterdir():
        match = pattern.fullmatch(path.name)
        if match is None:
            continue
        number = int(match.group(1))
        if number in found:
            raise ValueError(f"{folder}: frame {number} appears twice: {found[number].name} and "
                             f"{path.name}")
        found[number] = path
    return found


def _check_contiguous(files: Mapping[int, Path], folder: Path, spelled: str, first: int) -> int:
    """The frame count, after checking that the numbers are exactly first..first+count-1."""
    numbers = sorted(files)
    if numbers[0] != first:
        raise ValueError(f"{folder}: frames start at {numbers[0]} ({spelled.format(numbers[0])}), "
                         f"expected {first}")
    missing = sorted(set(range(first, numbers[-1] + 1)) - set(numbers))
    if missing:
        raise ValueError(f"{folder}: gap in the frame numbering: missing "
                         f"{_spell([spelled.format(i) for i in missing])}")
    return len(numbers)


def _joint_array(value: Any, path: Path) -> np.ndarray:
    array = np.asarray(value)
    if array.shape != (NUM_JOINTS, 3) or not np.issubdtype(array.dtype, np.floating):
        raise ValueError(f"{path}: hand joints have shape {array.shape} dtype {array.dtype}, "
                         "expected (21, 3) floats")
    array = array.astype(np.float64)
    if not np.isfinite(array).all():
        rows = np.flatnonzero(~np.isfinite(array).all(axis=1))
        raise ValueError(f"{path}: NaN or inf in hand joint(s) {rows.tolist()}")
    return array


def _pose_matrix(value: Any, path: Path, what: str = "object pose") -> np.ndarray:
    """A checked 4x4 object pose from a (3, 4) ``[R | t]`` or (4, 4) array."""
    array = np.asarray(value)
    if array.shape not in ((3, 4), (4, 4)) or not np.issubdtype(array.dtype, np.floating):
        raise ValueError(f"{path}: {what} has shape {array.shape} dtype {array.dtype}, expected "
                         "(3, 4) [R | t] floats")
    pose = np.eye(4)
    pose[:array.shape[0]] = array
    problem = _rigid_problem(pose)
    if problem:
        raise ValueError(f"{path}: {what} is not a rigid transform: {problem}")
    return pose


def _rigid_problem(pose: np.ndarray) -> str:
    """Why a 4x4 is not a rigid transform, or ``""``."""
    if not np.isfinite(pose).all():
        return "it has NaN or inf entries"
    if not np.allclose(pose[3], (0.0, 0.0, 0.0, 1.0), rtol=0.0, atol=1e-9):
        return f"its last row is {pose[3].tolist()}, not [0, 0, 0, 1]"
    rotation = pose[:3, :3]
    det = float(np.linalg.det(rotation))
    off = float(np.abs(rotation.T @ rotation - np.eye(3)).max())
    if abs(det - 1.0) > ROTATION_TOLERANCE or off > ROTATION_TOLERANCE:
        return (f"its 3x3 block is not a rotation (det {det:.6g}, |R^T R - I| = {off:.3g}; "
                f"tolerance {ROTATION_TOLERANCE})")
    return ""


def _proper_transform(value: Any, name: str) -> np.ndarray:
    """A checked 4x4 rigid transform with its rotation made orthonormal (published matrices are
    rounded, and the error would compound into every pose)."""
    transform = np.array(value, dtype=np.float64)
    if transform.shape != (4, 4):
        raise ValueError(f"{name} has shape {transform.shape}, expected (4, 4)")
    problem = _rigid_problem(transform)
    if problem:
        raise ValueError(f"{name} is not a rigid transform: {problem}")
    return _orthonormalised(transform)


def _orthonormalised(poses: np.ndarray) -> np.ndarray:
    """``poses`` (..., 4, 4) with every rotation block that is more than
    :data:`ORTHONORMAL_EXACT` from orthonormal replaced by its nearest rotation."""
    out = np.array(poses, dtype=np.float64)
    rotations = out[..., :3, :3]
    gram = np.swapaxes(rotations, -1, -2) @ rotations
    off = np.abs(gram - np.eye(3)).max(axis=(-1, -2))
    needs = off > ORTHONORMAL_EXACT
    if np.any(needs):
        u, _, vt = np.linalg.svd(rotations[needs])
        rotations[needs] = u @ vt  # det > 0 was checked, so this is the nearest rotation
    return out


def _frozen(value: Any) -> np.ndarray:
    array = np.array(value, dtype=np.float64)  # always a copy
    array.setflags(write=False)
    return array


def _spell(items: list[Any], limit: int = 8) -> str:
    text = ", ".join(str(i) for i in items[:limit])
    return text + (f" ... ({len(items)} in all)" if len(items) > limit else "")
