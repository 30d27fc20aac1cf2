"""Retarget a visual human demonstration to the ADROIT hand of the Relocate scene (paper, app. B).

The input (:class:`herd_core.demos.visual.VisualDemo`) is per frame the human hand's 21 joints
and the object's 6-D pose in one frame (a camera). The output is a state-only trajectory of the
simulated scene: the 30 ADROIT joint values and the object's world pose per frame, from which
episodes are reset and demonstration actions derived (:mod:`herd_core.expert`).

**Alignment (camera → world).** There are no camera extrinsics, so the world is fixed by the
scene itself, deterministically (:func:`align`):

* *Up* is the object axis that is vertical while the object rests at the start. The rest window
  is the prefix of frames in which the object's origin stays within ``rest_tolerance`` of frame
  0, and the axis is averaged over it because single estimates jitter (the mustard sample's
  frame 0 is 5.6° off the window mean; its yaw jumps by up to 56° between frames). With
  ``up_axis="auto"`` the axis is the one whose direction is most stable over the window (the
  estimate of a resting object wanders about its vertical axis: mustard z 0.997, x/y 0.72),
  signed so that the camera is above the table; near-ties go to the candidate that puts the
  camera highest. For the mustard that is +z, the bottle standing on its base with the camera
  0.87 m above the table looking down 58°. (-y would keep the whole hand above the table, but
  puts the camera 16 cm *under* the table top looking up, and the bottle on its side.)
* *Heading*: the hand's reach direction at frame 0 (wrist → middle knuckle, on the table plane)
  maps to the direction the ADROIT hand points at its zero posture (world +y), so the arm
  reaches the way the human did.
* *Height*: the lowest point of the object's collision pieces at frame 0 is put on the table
  top (z = 0); the object is then stable where it starts (:func:`settle_displacement`).
* *Table position*: the object's start xy is where the demonstrated hand trajectory sits best
  inside the arm's horizontal slide ranges (ARTx, ARTz). A palm-only IK (palm keypoints, arm
  and wrist joints, the horizontal slides unbounded) gives the slide values each frame needs;
  a horizontal shift of the world changes them linearly, and the shift is the least-squares one
  that centres each slide's span in its range, clipped to ``table_xy_bounds``. The vertical
  slide (ARTy) is fixed by the table: the human hand starts below the table top (off its edge),
  lower than ADROIT's forearm slide goes, so at the start ARTy sits at its lower limit 0 and the
  arm pitches down instead (ARRx ≈ 0.68).

**Keypoints** (paper: "the tips and knuckles of the five fingers"): the fingertip sites
``S_*tip`` ↔ human tips 4/8/12/16/20, and each finger's first joint: the knuckle bodies
``ff/mf/rf/lfknuckle`` (MCP centres) ↔ human MCPs 5/9/13/17, and ``thbase`` (THJ4/THJ3, the
thumb's CMC-like base joint) ↔ human joint 1 (MANO ``thumb1``, the CMC). The alternative for the
thumb, its MCP (human 2) ↔ ``thhub`` (:data:`herd_core.demos.visual.KNUCKLES`), was measured on
the sample's grasp (frames 50-90, no penalty): it fits all eleven candidate points worse (mean
10.0 vs 5.8 mm) because with it only three nearly collinear knuckles hold the palm, which then
rolls. The human wrist is not a keypoint: the ADROIT palm is 1.4× longer than a human one.

**IK.** Per frame, ``scipy.optimize.minimize(method="Powell")`` minimises the mean keypoint
distance (mm) + ``penetration_weight`` × penetration volume (cm³) + ``smoothness_weight`` ×
squared step from the previous frame (rad², slides per 10 cm; it settles the joints the
keypoints leave free, e.g. how a curl is shared between a finger's joints, and keeps the
finite-difference velocities sane). Bounds are the joint ranges. Three things make Powell work:

* *Trust box.* scipy's bounded Powell line search is a bounded Brent search over the whole
  feasible segment of a direction, ignoring where it starts, so with bounds = joint ranges a
  warm start does not keep a joint near its previous value (a finger can jump to the other side
  of the object). The bounds are the ranges intersected with a box of ``step_rad``/``step_m``
  around the previous solution; the objective keeps the best point seen.
* *Blocks.* A 30-D Powell sweep is slow to fix a palm that is off, so each solve first fits the
  palm block (arm + wrist to the palm keypoints), then each finger on its own (its joints to its
  tip; found from the kinematics, so other keypoint sets work), then polishes all 30 joints.
* *Continuation.* Where the human hand overlaps the object (the estimated fingertips sit ~1 cm
  inside the bottle, and the ADROIT hand is bigger), pushing a warm start out of the object
  from the outside tends to end in a poor pose. Each frame therefore also solves without the
  penalty (chained on its own; this is the ``*_without_penalty`` output), pushes that solution
  out with ``continuation_fraction`` × the weight and then the full weight, and keeps whichever
  of that and the warm-started penalised solve scores lower (mustard frames 60-80: mean
  keypoint error 16.2 → 12.7 mm, penetration 0.02-0.04 cm³ either way).

Solves also start ``bound_inset`` inside the bounds: from a bound corner (fingers open at 0) a
coordinate sweep may find no single joint to improve and Powell stops at once.

**Penetration.** The paper penalises the intersection volume of hand and object meshes. Here the
object is its convex collision pieces (what the simulator collides with) and the hand its
collision geoms (capsules, boxes). Each geom carries a fixed grid of sample points in its own
frame (spacing ``penetration_grid``, at most ``max_points_per_geom``), each standing for
volume / count. A point is inside a convex piece iff it is behind all its face planes, and
min_f(d_f - n_f·p) is then its depth; a point counts clip(depth / h + 1/2, 0, 1) of its volume
(h its grid spacing: the fraction of its cell inside a plane boundary), which makes the estimate
continuous in the pose (Powell's line searches need that) and unbiased for thin overlaps. For
speed the depth of the union is tabulated once on a 2 mm grid and interpolated trilinearly
(within 0.7 mm of the half-space test near the surface), geoms whose bounding sphere is beyond a
face plane of every piece are skipped, and a geom whose world pose did not change since the
previous evaluation keeps its contribution (most line searches move one joint).

**Object trajectory.** The object poses are smoothed (centred Gaussian, ``object_smoothing``
frames; quaternions averaged in one hemisphere) before anything else: the estimates jitter by
tens of degrees about the bottle's axis between frames, which would make the finite-difference
velocities meaningless (resting bottle: median 9 rad/s raw, 0.9 rad/s smoothed with sigma 4
frames; while carried 0.8 → 0.3 rad/s). Velocities are central differences at the demo's fps
(one-sided at the ends); the object's angular velocity is world-frame, as
:meth:`herd_core.tasks.ycb.YcbTask.set_object_state` takes it.

A demo whose hand and object are not in one frame (object poses from a second camera without
its calibration) is refused: while the object is carried, the hand must be at it.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from herd_core.assets import adroit_asset_dir
from herd_core.demos.visual import VisualDemo
from herd_core.kinematics import is_below
from herd_core.tasks.base import HAND_JOINTS

ARM_JOINTS = ("ARTx", "ARTy", "ARTz", "ARRx", "ARRy", "ARRz")
JOINT_NAMES: tuple[str, ...] = ARM_JOINTS + HAND_JOINTS
"""The 30 ADROIT joints in gym's qpos order (Relocate: arm, wrist, fingers)."""

DEFAULT_KEYPOINTS: tuple[tuple[str, int], ...] = (
    ("S_thtip", 4), ("S_fftip", 8), ("S_mftip", 12), ("S_rftip", 16), ("S_lftip", 20),
    ("thbase", 1), ("ffknuckle", 5), ("mfknuckle", 9), ("rfknuckle", 13), ("lfknuckle", 17),
)
"""(ADROIT site or body name, human joint index): 5 fingertips, then 5 knuckles."""

_SCENE = "adroit_relocate.xml"
_SLIDE_SCALE = 0.1  # m that count like 1 rad in the smoothness term


@dataclass(frozen=True)
class RetargetConfig:
    """Knobs of :func:`retarget`; the defaults are the ones the mustard sample was checked with."""

    penetration_weight: float = 10.0
    """mm of mean keypoint error that 1 cm³ of hand-object penetration costs (0: no penalty)."""
    smoothness_weight: float = 10.0
    """mm per rad² (or per (10 cm)² of slide) of squared step from the previous frame's joints."""
    keypoints: tuple[tuple[str, int], ...] = DEFAULT_KEYPOINTS
    """(ADROIT site or body name, human joint index) pairs; a site is looked up first."""
    max_evaluations: int = 1000
    """Powell's evaluations (maxfev) per frame for the joint polish of all 30 joints."""
    block_evaluations: int = 200
    """Powell's evaluations per block (palm, each finger) before the polish."""
    block_sweeps: int = 1
    """How many times the blocks are solved in turn before the polish."""
    step_rad: float = 0.3
    """Trust box: how far a hinge may move from the previous frame's solution (rad)."""
    step_m: float = 0.05
    """Trust box for the arm slides (m)."""
    xtol: float = 1e-3
    """Powell's line-search tolerance (rad, m)."""
    ftol: float = 1e-8
    """Powell's relative decrease at which a frame stops."""
    bound_inset: float = 0.01
    """Start each solve this fraction of a joint's range inside its bounds (see _Solver)."""
    up_axis: str = "auto"
    """The object axis that is vertical at rest: "auto" or one of "+x", "-x", ..., "-z"."""
    rest_tolerance: float = 0.02
    """m: the rest window is the prefix of frames with the object within this of frame 0."""
    object_smoothing: float = 4.0
    """Gaussian sigma (frames) for the object poses; 0 keeps them as estimated."""
    table_xy_bounds: tuple[float, float, float, float] = (-0.3, 0.3, -0.3, 0.3)
    """(x_min, x_max, y_min, y_max) of the object's start on the table (top is ±0.45 m)."""
    placement_stride: int = 3
    """Every how many frames the palm-only fit of the table placement looks."""
    penetration_grid: float = 0.004
    """m: sample-point spacing inside the hand's collision geoms."""
    max_points_per_geom: int = 128
    """Cap on the points of one geom (large geoms get a coarser grid)."""
    continuation_fraction: float = 0.1
    """The penalty weight (× penetration_weight) of the first push out of the object (0: none)."""
    max_hand_object_gap: float | None = 0.03
    """m: raise if no keypoint comes this close to the object, or if it is mostly farther while
    the object is carried (hand and object not in one frame); None: no check."""

    def __post_init__(self) -> None:
        for name in ("penetration_weight", "smoothness_weight", "rest_tolerance",
                     "object_smoothing", "continuation_fraction", "block_sweeps"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"RetargetConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("step_rad", "step_m", "xtol", "ftol", "penetration_grid"):
            if not getattr(self, name) > 0:
                raise ValueError(f"RetargetConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("max_evaluations", "block_evaluations", "placement_stride",
                     "max_points_per_geom"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"RetargetConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not self.keypoints or any(not 0 <= int(j) < 21 for _, j in self.keypoints):
            raise ValueError("RetargetConfig.keypoints must be (name, human joint 0..20) pairs")
        if self.up_axis != "auto" and self.up_axis not in _AXES:
            raise ValueError(f"RetargetConfig.up_axis must be 'auto' or one of {list(_AXES)}, "
                             f"got {self.up_axis!r}")
        x0, x1, y0, y1 = self.table_xy_bounds
        if not (x0 <= x1 and y0 <= y1):
            raise ValueError(f"RetargetConfig.table_xy_bounds must be (x_min, x_max, y_min, "
                             f"y_max), got {self.table_xy_bounds}")


_AXES = {"+x": (0, 1.0), "-x": (0, -1.0), "+y": (1, 1.0), "-y": (1, -1.0), "+z": (2, 1.0),
         "-z": (2, -1.0)}

_ARRAYS: dict[str, tuple[str, ...]] = {
    # name: shape with "T" for the frame count
    "hand_qpos": ("T", "30"), "hand_qvel": ("T", "30"), "object_pose": ("T", "7"),
    "object_vel": ("T", "6"), "world_from_frame": ("4", "4"), "keypoint_error_mm": ("T",),
    "penetration_cm3": ("T",), "penetration_cm3_without_penalty": ("T",),
    "keypoint_error_mm_without_penalty": ("T",), "hand_qpos_without_penalty": ("T", "30"),
}
_OPTIONAL: dict[str, tuple[str, ...]] = {"hand_targets": ("T", "30")}


@dataclass(frozen=True)
class RetargetResult:
    """A retargeted demonstration: the Relocate scene's states, one per demo frame."""

    hand_qpos: np.ndarray          # (T, 30) gym order, see joint_names
    hand_qvel: np.ndarray          # (T, 30) finite differences at fps
    object_pose: np.ndarray        # (T, 7) world position + quaternion wxyz
    object_vel: np.ndarray         # (T, 6) world linear + angular velocity
    world_from_frame: np.ndarray   # (4, 4) demo frame -> simulation world
    keypoint_error_mm: np.ndarray  # (T,) mean over the keypoints
    penetration_cm3: np.ndarray    # (T,) hand-object penetration volume of the solution
    penetration_cm3_without_penalty: np.ndarray  # (T,) the same IK with penetration_weight 0
    keypoint_error_mm_without_penalty: np.ndarray  # (T,) its keypoint error
    hand_qpos_without_penalty: np.ndarray  # (T, 30) its joints: where the human's fingers are,
    # inside the object while grasping; the position targets that squeeze (herd_core.expert)
    object_name: str
    fps: float
    joint_names: tuple[str, ...] = JOINT_NAMES
    hand_targets: np.ndarray | None = None  # (T, 30) joint targets that hold each frame's
    # grasp, when a step after the IK chose them (herd_core.demos.grip); None: the IK's own

    @property
    def length(self) -> int:
        return int(self.hand_qpos.shape[0])

    @property
    def targets(self) -> np.ndarray:
        """The position targets of each frame's hand: ``hand_targets`` if set, else the
        unpenalised IK solution (the human's fingers, inside the object while grasping)."""
        return self.hand_qpos_without_penalty if self.hand_targets is None else self.hand_targets

    def save(self, path: str | Path) -> Path:
        """Write an ``.npz`` (no pickles); returns the path written."""
        path = Path(path)
        arrays: dict[str, Any] = {k: np.asarray(getattr(self, k), np.float64) for k in _ARRAYS}
        if self.hand_targets is not None:
            arrays["hand_targets"] = np.asarray(self.hand_targets, np.float64)
        np.savez(path, **arrays, object_name=np.array(self.object_name),
                 fps=np.array(float(self.fps)), joint_names=np.array(self.joint_names))
        return path if path.suffix == ".npz" else path.with_name(path.name + ".npz")

    @classmethod
    def load(cls, path: str | Path) -> RetargetResult:
        """Read and validate a file written by :meth:`save` (ValueError naming what is wrong)."""
        path = Path(path)
        broken = (OSError, ValueError, EOFError, zipfile.BadZipFile)
        try:
            npz = np.load(path, allow_pickle=False)
        except broken as e:
            if isinstance(e, FileNotFoundError):
                raise
            raise ValueError(f"{path}: not a retargeted demonstration (.npz): {e}") from e
        if not isinstance(npz, np.lib.npyio.NpzFile):
            raise ValueError(f"{path}: not a retargeted demonstration: a single array, not .npz")
        with npz as f:
            missing = [k for k in (*_ARRAYS, "object_name", "fps", "joint_names")
                       if k not in f.files]
            if missing:
                raise ValueError(f"{path}: not a retargeted demonstration: lacks {missing}")
            try:
                arrays = {k: np.asarray(f[k]) for k in (*_ARRAYS, "object_name", "fps",
                                                         "joint_names", *_OPTIONAL)
                          if k in f.files}
            except broken as e:  # object arrays (they need pickle) or a damaged archive
                raise ValueError(f"{path}: {e}") from e
        return cls._validated(arrays, str(path))

    @classmethod
    def _validated(cls, a: dict[str, np.ndarray], where: str) -> RetargetResult:
        length = a["hand_qpos"].shape[0] if a["hand_qpos"].ndim == 2 else -1
        if length < 1:
            raise ValueError(f"{where}: hand_qpos has shape {a['hand_qpos'].shape}, "
                             "expected (T >= 1, 30)")
        for k, spelled in (*_ARRAYS.items(), *((k, v) for k, v in _OPTIONAL.items() if k in a)):
            if a[k].dtype.kind not in "fiu":
                raise ValueError(f"{where}: {k} has dtype {a[k].dtype}, expected numbers")
            shape = tuple(length if s == "T" else int(s) for s in spelled)
            if a[k].shape != shape:
                raise ValueError(f"{where}: {k} has shape {a[k].shape}, expected "
                                 f"({', '.join(spelled)}) = {shape}")
            if not np.isfinite(a[k]).all():
                raise ValueError(f"{where}: {k} contains NaN or inf")
        quat_norm = np.linalg.norm(a["object_pose"][:, 3:], axis=1)
        if np.abs(quat_norm - 1).max() > 1e-6:
            raise ValueError(f"{where}: object_pose quaternions are not unit "
                             f"(norms {quat_norm.min():.6g}..{quat_norm.max():.6g})")
        w = a["world_from_frame"]
        if not (np.allclose(w[3], [0, 0, 0, 1]) and np.allclose(w[:3, :3] @ w[:3, :3].T,
                                                               np.eye(3), atol=1e-6)):
            raise ValueError(f"{where}: world_from_frame is not a rigid transform")
        names = tuple(str(n) for n in np.atleast_1d(a["joint_names"]))
        if names != JOINT_NAMES:
            raise ValueError(f"{where}: joint_names {names} differ from the ADROIT gym order "
                             f"{JOINT_NAMES}")
        if a["object_name"].shape != () or a["object_name"].dtype.kind != "U":
            raise ValueError(f"{where}: object_name must be a string")
        fps = a["fps"]
        if fps.shape != () or fps.dtype.kind not in "fiu" or not float(fps) > 0:
            raise ValueError(f"{where}: fps must be a positive number, got {fps!r}")
        return cls(**{k: np.array(a[k], np.float64) for k in _ARRAYS},
                   object_name=str(a["object_name"]), fps=float(fps), joint_names=names,
                   hand_targets=(np.array(a["hand_targets"], np.float64)
                                 if "hand_targets" in a else None))


# -- the hand ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class GeomPoints:
    """Sample points of the hand's collision geoms, padded to one count per geom."""

    geoms: np.ndarray    # (G,) geom ids
    points: np.ndarray   # (G, P, 3) in each geom's frame (padding: at the origin)
    weights: np.ndarray  # (G, P) m³ per point (padding: 0)
    spacing: np.ndarray  # (G,) m, grid spacing
    radius: np.ndarray   # (G,) bounding-sphere radius about the geom origin
    volume: np.ndarray   # (G,) exact geom volume, m³


class AdroitHand:
    """ADROIT of the Relocate scene without the ball: keypoints, ranges, collision point sets.

    Owns its MjModel/MjData; :meth:`set` runs ``mj_kinematics`` only.
    """

    def __init__(self, keypoints: Sequence[tuple[str, int]] = DEFAULT_KEYPOINTS,
                 grid: float = 0.004, max_points_per_geom: int = 128) -> None:
        spec = mujoco.MjSpec.from_file(str(adroit_asset_dir() / _SCENE))
        spec.delete(spec.body("Object"))
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        m = self.model
        names = [m.joint(i).name for i in range(m.njnt)]
        if tuple(names) != JOINT_NAMES or m.nq != len(JOINT_NAMES):
            raise RuntimeError(f"{_SCENE}: joints {names} are not the expected gym order")
        self.lower = m.jnt_range[:, 0].copy()
        self.upper = m.jnt_range[:, 1].copy()
        self.is_slide = m.jnt_type == mujoco.mjtJoint.mjJNT_SLIDE
        self.human_index = np.array([int(j) for _, j in keypoints])
        self._kp_site: list[tuple[int, int]] = []   # (keypoint slot, site id)
        self._kp_body: list[tuple[int, int]] = []   # (keypoint slot, body id)
        for k, (name, _) in enumerate(keypoints):
            sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, name)
            bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
            if sid >= 0:
                self._kp_site.append((k, sid))
            elif bid >= 0:
                self._kp_body.append((k, bid))
            else:
                raise ValueError(f"keypoint {name!r} is neither a site nor a body of ADROIT")
        self._site_slots = np.array([k for k, _ in self._kp_site], int)
        self._site_ids = np.array([i for _, i in self._kp_site], int)
        self._body_slots = np.array([k for k, _ in self._kp_body], int)
        self._body_ids = np.array([i for _, i in self._kp_body], int)
        self.n_keypoints = len(keypoints)
        forearm = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "forearm")
        self.forearm = forearm
        self.geoms = self._geom_points(grid, max_points_per_geom)
        self.set(np.zeros(m.nq))
        self.palm_keypoints = self._palm_keypoints()
        self.blocks = self._blocks()

    def _blocks(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(joints, keypoints) blocks for block-coordinate IK: the palm (the joints every
        keypoint depends on, fitted to the palm keypoints), then one block per finger chain."""
        nq = self.model.nq
        q0 = 0.5 * (self.lower + self.upper)
        base = self.keypoints(q0)
        deps = np.zeros((self.n_keypoints, nq), bool)
        for j in range(nq):
            q = q0.copy()
            q[j] += 0.05 * (self.upper[j] - self.lower[j]) + 1e-3
            deps[:, j] = np.linalg.norm(self.keypoints(q) - base, axis=1) > 1e-9
        shared = deps.all(axis=0)
        palm = self.palm_keypoints if len(self.palm_keypoints) >= 3 else np.arange(
            self.n_keypoints)
        blocks = [(np.flatnonzero(shared), palm)]
        extra = deps & ~shared
        groups: list[set[int]] = []
        for k in range(self.n_keypoints):
            joints = set(np.flatnonzero(extra[k]).tolist())
            if not joints:
                continue
            merged = [g for g in groups if g & joints]
            for g in merged:
                groups.remove(g)
                joints |= g
            groups.append(joints)
        for joints in sorted(groups, key=min):
            cols = np.array(sorted(joints))
            blocks.append((cols, np.flatnonzero(extra[:, cols].any(axis=1))))
        return blocks

    # keypoints whose position does not depend on the finger joints (knuckles, thumb base)
    def _palm_keypoints(self) -> np.ndarray:
        q = np.zeros(self.model.nq)
        a = self.keypoints(q)
        q[8:] = 0.5 * (self.lower[8:] + self.upper[8:]) + 0.1
        b = self.keypoints(q)
        return np.flatnonzero(np.linalg.norm(a - b, axis=1) < 1e-9)

    def _geom_points(self, grid: float, cap: int) -> GeomPoints:
        m = self.model
        found = []
        for g in range(m.ngeom):
            body = int(m.geom_bodyid[g])
            if not (m.geom_contype[g] or m.geom_conaffinity[g]) or not self._in_hand(body):
                continue
            pts = _solid_points(int(m.geom_type[g]), m.geom_size[g], grid, cap)
            if pts is None or pts[1] < 1e-8:  # unsupported type; thbase/thhub's 1 mm boxes
                continue
            found.append((g, *pts))
        size = max(len(p) for _, p, _, _ in found)
        points = np.zeros((len(found), size, 3))
        weights = np.zeros((len(found), size))
        for i, (_, p, volume, _) in enumerate(found):
            points[i, :len(p)] = p
            weights[i, :len(p)] = volume / len(p)
        spacing = np.array([s for *_, s in found])
        radius = np.linalg.norm(points, axis=2).max(1) + spacing
        return GeomPoints(np.array([g for g, *_ in found]), points, weights, spacing, radius,
                          np.array([v for _, _, v, _ in found]))

    def _in_hand(self, body: int) -> bool:
        return is_below(self.model, body, self.forearm)

    def set(self, q: np.ndarray) -> None:
        self.data.qpos[:] = q
        mujoco.mj_kinematics(self.model, self.data)

    def keypoints(self, q: np.ndarray | None = None) -> np.ndarray:
        """(K, 3) world positions of the keypoints (after :meth:`set` when q is None)."""
        if q is not None:
            self.set(q)
        out = np.empty((self.n_keypoints, 3))
        if len(self._site_ids):
            out[self._site_slots] = self.data.site_xpos[self._site_ids]
        if len(self._body_ids):
            out[self._body_slots] = self.data.xpos[self._body_ids]
        return out


def _solid_points(gtype: int, size: np.ndarray, grid: float,
                  cap: int) -> tuple[np.ndarray, float, float] | None:
    """A centred grid of points inside a primitive (geom frame), its exact volume, the spacing."""
    G = mujoco.mjtGeom
    r, h = float(size[0]), float(size[1])
    if gtype == G.mjGEOM_CAPSULE:
        half = np.array([r, r, h + r])
        volume = math.pi * r * r * 2 * h + 4 / 3 * math.pi * r ** 3

        def inside(p: np.ndarray) -> np.ndarray:
            z = np.clip(p[:, 2], -h, h)
            return p[:, 0] ** 2 + p[:, 1] ** 2 + (p[:, 2] - z) ** 2 <= r * r
    elif gtype == G.mjGEOM_BOX:
        half = np.asarray(size[:3], float)
        volume = 8 * float(np.prod(half))

        def inside(p: np.ndarray) -> np.ndarray:
            return np.ones(len(p), bool)
    elif gtype in (G.mjGEOM_SPHERE, G.mjGEOM_ELLIPSOID):
        half = np.full(3, r) if gtype == G.mjGEOM_SPHERE else np.asarray(size[:3], float)
        volume = 4 / 3 * math.pi * float(np.prod(half))

        def inside(p: np.ndarray) -> np.ndarray:
            return ((p / half) ** 2).sum(1) <= 1
    elif gtype == G.mjGEOM_CYLINDER:
        half = np.array([r, r, h])
        volume = math.pi * r * r * 2 * h

        def inside(p: np.ndarray) -> np.ndarray:
            return p[:, 0] ** 2 + p[:, 1] ** 2 <= r * r
    else:
        return None
    spacing = max(grid, (volume / cap) ** (1 / 3))
    while True:
        axes = [(np.arange(max(1, math.ceil(2 * a / spacing))) + 0.5) * spacing
                - max(1, math.ceil(2 * a / spacing)) * spacing / 2 for a in half]
        grid_pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        points = grid_pts[inside(grid_pts)]
        if len(points) <= cap or spacing > 1:
            break
        spacing *= 1.05
    if len(points) == 0:
        points = np.zeros((1, 3))
    return points, volume, spacing


# -- the object ----------------------------------------------------------------------------------

class ConvexObject:
    """The object as a union of convex pieces in its own frame.

    :meth:`depth` is the exact half-space test; :meth:`depth_grid` interpolates it from a grid
    precomputed once (``cell`` spacing, ``margin`` beyond the pieces), which is what the IK
    objective uses: a few gathers per point instead of one dot product per face.
    """

    def __init__(self, pieces: Sequence[Any], cell: float = 0.002, margin: float = 0.015) -> None:
        """``pieces``: trimesh meshes (their convex hulls are used, as MuJoCo collides with)."""
        self.planes: list[tuple[np.ndarray, np.ndarray]] = []
        verts = []
        for mesh in pieces:
            hull = mesh.convex_hull
            n = np.asarray(hull.face_normals, float)
            d = np.einsum("ij,ij->i", n, np.asarray(hull.triangles[:, 0], float))
            _, first = np.unique(np.round(np.c_[n, d], 7), axis=0, return_index=True)
            first = np.sort(first)
            self.planes.append((n[first].copy(), d[first].copy()))
            verts.append(np.asarray(hull.vertices, float))
        self.vertices = np.concatenate(verts)
        lo, hi = self.vertices.min(0), self.vertices.max(0)
        self.centre = 0.5 * (lo + hi)
        self.radius = float(np.linalg.norm(self.vertices - self.centre, axis=1).max())
        # the depth grid
        self.cell = float(cell)
        self.origin = lo - margin
        shape = np.ceil((hi - lo + 2 * margin) / cell).astype(int) + 1
        axes = [self.origin[i] + cell * np.arange(shape[i]) for i in range(3)]
        nodes = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        self._grid = self.depth(nodes)
        self._shape = shape
        self._strides = np.array([shape[1] * shape[2], shape[2], 1])
        self._corners = np.array([i * self._strides[0] + j * self._strides[1] + k
                                  for i in (0, 1) for j in (0, 1) for k in (0, 1)])

    @classmethod
    def empty(cls) -> ConvexObject:
        """An object with no volume (a point far away): nothing penetrates it."""
        import trimesh

        far = trimesh.creation.box(extents=(1e-3, 1e-3, 1e-3))
        far.apply_translation((1e3, 1e3, 1e3))
        return cls([far], cell=1e-3, margin=1e-3)

    @classmethod
    def from_ycb(cls, name: str) -> ConvexObject:
        from herd_core.tasks.ycb_objects import load_mesh, object_mesh, ycb_object

        obj = ycb_object(name)
        if obj.collision:
            return cls([load_mesh(obj.path(p)) for p in obj.collision])
        mesh = object_mesh(name)
        return cls([mesh])

    def depth(self, points: np.ndarray) -> np.ndarray:
        """Signed depth (m) of object-frame points: > 0 inside the union, the distance to the
        nearest face of the piece they are in; < 0 outside (a lower bound on the distance)."""
        best = np.full(len(points), -np.inf)
        for start in range(0, len(points), 20000):  # bounded temporaries on big inputs
            chunk = points[start:start + 20000]
            for n, d in self.planes:
                np.maximum(best[start:start + 20000], (d[None, :] - chunk @ n.T).min(axis=1),
                           out=best[start:start + 20000])
        return best

    def depth_grid(self, points: np.ndarray) -> np.ndarray:
        """:meth:`depth` by trilinear interpolation; -inf outside the grid."""
        u = (points - self.origin) / self.cell
        i = np.floor(u)
        ok = ((i >= 0) & (i < self._shape - 1)).all(axis=1)
        out = np.full(len(points), -np.inf)
        if not ok.any():
            return out
        f = u[ok] - i[ok]
        c = self._grid[(i[ok].astype(np.intp) @ self._strides)[:, None] + self._corners]
        fz = f[:, 2:3]
        c = c[:, 0::2] + (c[:, 1::2] - c[:, 0::2]) * fz        # (n, 4): along z
        fy = f[:, 1:2]
        c = c[:, 0::2] + (c[:, 1::2] - c[:, 0::2]) * fy        # (n, 2): along y
        out[ok] = c[:, 0] + (c[:, 1] - c[:, 0]) * f[:, 0]
        return out


class Penetration:
    """Hand-object intersection volume (m³), with a per-geom cache for the IK's line searches.

    Most of Powell's evaluations move one joint, hence a few geoms: a geom whose world pose is
    bit-for-bit the one of the previous call keeps its contribution.
    """

    def __init__(self, hand: AdroitHand, obj: ConvexObject) -> None:
        self.hand, self.obj = hand, obj
        g = hand.geoms
        self._last = np.full((len(g.geoms), 12), np.nan)
        self._contrib = np.zeros(len(g.geoms))
        self._pose = np.full((4, 4), np.nan)
        self._reach = (g.radius + 0.5 * g.spacing)[:, None]

    def __call__(self, obj_pose: np.ndarray) -> float:
        hand, obj, gp = self.hand, self.obj, self.hand.geoms
        if not np.array_equal(obj_pose, self._pose):
            self._pose = obj_pose.copy()
            self._last[:] = np.nan
        rot, pos = obj_pose[:3, :3], obj_pose[:3, 3]
        xpos = hand.data.geom_xpos[gp.geoms]
        xmat = hand.data.geom_xmat[gp.geoms]
        now = np.c_[xpos, xmat]
        changed = np.flatnonzero((now != self._last).any(axis=1))
        if len(changed) == 0:
            return float(self._contrib.sum())
        self._last[changed] = now[changed]
        centres = (xpos[changed] - pos) @ rot  # geom origins, object frame
        # a geom whose bounding sphere is beyond a face plane of a piece misses that piece
        near = np.zeros(len(changed), bool)
        for n, d in obj.planes:
            near |= (centres @ n.T - d).max(axis=1) <= self._reach[changed, 0]
        self._contrib[changed] = 0.0
        hit = changed[near]
        if len(hit):
            local_rot = rot.T @ xmat[hit].reshape(-1, 3, 3)
            pts = np.matmul(gp.points[hit], local_rot.transpose(0, 2, 1)) + centres[near, None]
            depth = obj.depth_grid(pts.reshape(-1, 3)).reshape(pts.shape[:2])
            frac = np.clip(depth / gp.spacing[hit, None] + 0.5, 0.0, 1.0)
            self._contrib[hit] = (frac * gp.weights[hit]).sum(axis=1)
        return float(self._contrib.sum())


def penetration_volume(hand: AdroitHand, obj: ConvexObject, obj_pose: np.ndarray) -> float:
    """Estimated hand-object intersection volume (m³) at the hand's current posture.

    ``obj_pose`` is the object's (4, 4) world pose. See the module docstring for the estimate.
    """
    return Penetration(hand, obj)(np.asarray(obj_pose, float))


# -- small geometry helpers ------------------------------------------------------------------------

def _pose7(pose: np.ndarray) -> np.ndarray:
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(pose[:3, :3]).reshape(-1))
    return np.r_[pose[:3, 3], quat / np.linalg.norm(quat)]


def _matrix(pose7: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, np.asarray(pose7[3:], float))
    out[:3, :3] = rot.reshape(3, 3)
    out[:3, 3] = pose7[:3]
    return out


def smooth_poses(poses: np.ndarray, sigma: float) -> np.ndarray:
    """Centred Gaussian smoothing of (T, 4, 4) rigid poses (sigma in frames; edges renormalised).

    Rotations are averaged as quaternions brought into the hemisphere of the frame being
    smoothed, then normalised (the chordal mean, fine for the small spreads of a window).
    """
    poses = np.asarray(poses, float)
    if sigma <= 0 or len(poses) < 2:
        return poses.copy()
    quat = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # xyzw
    radius = int(math.ceil(3 * sigma))
    out = poses.copy()
    n = len(poses)
    for t in range(n):
        idx = np.arange(max(0, t - radius), min(n, t + radius + 1))
        w = np.exp(-0.5 * ((idx - t) / sigma) ** 2)
        w /= w.sum()
        q = quat[idx] * np.sign(quat[idx] @ quat[t] + 1e-12)[:, None]
        qm = w @ q
        out[t, :3, :3] = Rotation.from_quat(qm / np.linalg.norm(qm)).as_matrix()
        out[t, :3, 3] = w @ poses[idx, :3, 3]
    return out


def _velocities(qpos: np.ndarray, poses: np.ndarray, fps: float) -> tuple[np.ndarray, np.ndarray]:
    """Central differences (one-sided at the ends) of joints and of world poses (lin, ang)."""
    n = len(qpos)
    if n < 2:
        return np.zeros_like(qpos), np.zeros((n, 6))
    qvel = np.gradient(qpos, 1.0 / fps, axis=0)
    lin = np.gradient(poses[:, :3, 3], 1.0 / fps, axis=0)
    ang = np.zeros((n, 3))
    for t in range(n):
        a, b = max(0, t - 1), min(n - 1, t + 1)
        rel = poses[b, :3, :3] @ poses[a, :3, :3].T  # world-frame rotation from a to b
        ang[t] = Rotation.from_matrix(rel).as_rotvec() * fps / (b - a)
    return qvel, np.c_[lin, ang]


# -- alignment -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Alignment:
    """How the demo frame was put into the world (see the module docstring)."""

    world_from_frame: np.ndarray
    up_axis: str                      # object axis taken as vertical, e.g. "+z"
    axis_stability: tuple[float, float, float]  # |mean direction| of object x, y, z at rest
    rest_frames: int
    tilt_deg: float                   # (smoothed) frame 0's up axis vs the rest-window mean
    table_xy: tuple[float, float]     # object's start position on the table
    slide_spans: dict[str, tuple[float, float]]  # palm-fit ARTx/y/z spans after placement


def _rest_window(poses: np.ndarray, tolerance: float) -> int:
    moved = np.linalg.norm(poses[:, :3, 3] - poses[0, :3, 3], axis=1) > tolerance
    return int(np.argmax(moved)) if moved.any() else len(poses)


def _choose_up(raw: np.ndarray, rest: int, up_axis: str,
               obj: ConvexObject) -> tuple[str, np.ndarray, np.ndarray]:
    """(signed object axis, unit up in the frame, stability of x/y/z) from the rest window.

    Stability is the length of an axis's mean direction over the *unsmoothed* rest poses (1 =
    it never moved): a resting object's estimate wanders about its vertical axis. Axes within
    0.01 of the most stable one (short or very clean demos) are told apart by the camera: the
    frame origin is above the table, and of the candidates the one that puts it highest wins.
    """
    means = raw[:rest, :3, :3].mean(axis=0)  # column a: mean direction of object axis a
    stability = np.linalg.norm(means, axis=0)
    first = raw[0]
    if up_axis == "auto":
        points = obj.vertices @ first[:3, :3].T + first[:3, 3]  # the object at frame 0
        best: tuple[float, str] | None = None
        for axis in np.flatnonzero(stability >= stability.max() - 0.01):
            along = points @ (means[:, axis] / np.linalg.norm(means[:, axis]))
            # height of the frame origin above the table top (the object's lowest point)
            for sign, height in ((1.0, -float(along.min())), (-1.0, float(along.max()))):
                name = ("+" if sign > 0 else "-") + "xyz"[axis]
                if best is None or height > best[0]:
                    best = (height, name)
        assert best is not None
        name = best[1]
    else:
        name = up_axis
    axis, sign = _AXES[name]
    up = sign * means[:, axis]
    return name, up / np.linalg.norm(up), stability


def _frame_rotation(up: np.ndarray, reach: np.ndarray, pointing: np.ndarray) -> np.ndarray:
    """world_from_frame rotation: ``up`` -> +z and ``reach`` (horizontal part) -> ``pointing``."""
    reach = reach - (reach @ up) * up
    if np.linalg.norm(reach) < 1e-6:
        raise ValueError("the hand's reach direction at frame 0 is vertical: no heading")
    reach /= np.linalg.norm(reach)
    frame_axes = np.stack([np.cross(reach, up), reach, up])  # rows: a frame basis
    pointing = np.array([pointing[0], pointing[1], 0.0])
    pointing /= np.linalg.norm(pointing)
    world_axes = np.stack([np.cross(pointing, [0.0, 0.0, 1.0]), pointing, [0.0, 0.0, 1.0]])
    return world_axes.T @ frame_axes


# -- IK --------------------------------------------------------------------------------------------

class _Solver:
    """One IK objective: keypoints, penetration, smoothness; remembers the best point."""

    def __init__(self, hand: AdroitHand, obj: ConvexObject | None, config: RetargetConfig,
                 weight: float, free: np.ndarray | None = None,
                 keypoint_mask: np.ndarray | None = None) -> None:
        self.hand, self.obj, self.config, self.weight = hand, obj, config, weight
        self.free = np.arange(hand.model.nq) if free is None else free
        self.mask = (np.arange(hand.n_keypoints) if keypoint_mask is None else keypoint_mask)
        self.scale = np.where(hand.is_slide, 1.0 / _SLIDE_SCALE, 1.0)[self.free]
        self.penetration = Penetration(hand, obj) if obj is not None else None

    def solve(self, q_start: np.ndarray, target: np.ndarray, obj_pose: np.ndarray,
              lower: np.ndarray, upper: np.ndarray, maxfev: int,
              q_prev: np.ndarray | None) -> np.ndarray:
        base = q_start.copy()
        smooth_ref = None if q_prev is None else q_prev[self.free]
        target = target[self.mask]
        best = [np.inf, base[self.free].copy()]

        def f(x: np.ndarray) -> float:
            q = base.copy()
            q[self.free] = x
            value = self.cost(q, target, obj_pose, smooth_ref, x)
            if value < best[0]:
                best[0], best[1] = value, x.copy()
            return value

        # A start on a bound corner (fingers open at 0) can be a coordinate-wise minimum where
        # only joints moving together improve: the first sweep then makes no progress and
        # Powell stops. Starting slightly inside avoids that.
        lo, hi = lower[self.free], upper[self.free]
        inset = self.config.bound_inset * (hi - lo)
        x0 = np.clip(base[self.free], np.minimum(lo + inset, hi), np.maximum(hi - inset, lo))
        minimize(f, x0, method="Powell", bounds=list(zip(lower[self.free], upper[self.free],
                                                          strict=True)),
                 options={"maxfev": maxfev, "xtol": self.config.xtol, "ftol": self.config.ftol})
        q = base.copy()
        q[self.free] = best[1]
        return q

    def cost(self, q: np.ndarray, target: np.ndarray, obj_pose: np.ndarray,
             smooth_ref: np.ndarray | None, x: np.ndarray) -> float:
        kp = self.hand.keypoints(q)[self.mask]
        value = 1000.0 * float(np.linalg.norm(kp - target, axis=1).mean())
        if self.weight > 0 and self.penetration is not None:
            value += self.weight * 1e6 * self.penetration(obj_pose)
        if smooth_ref is not None and self.config.smoothness_weight > 0:
            step = (x - smooth_ref) * self.scale
            value += self.config.smoothness_weight * float(step @ step)
        return value


def _trust_box(hand: AdroitHand, q: np.ndarray, config: RetargetConfig,
               factor: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    step = np.where(hand.is_slide, config.step_m, config.step_rad) * factor
    lower = np.maximum(hand.lower, q - step)
    upper = np.minimum(hand.upper, q + step)
    return lower, np.maximum(upper, lower)


def _palm_fit(hand: AdroitHand, targets: np.ndarray, config: RetargetConfig,
              frames: Sequence[int], unbounded: Sequence[int] = ()) -> dict[int, np.ndarray]:
    """Arm + wrist joints fitting the palm keypoints (fingers at zero), warm-started along
    ``frames``; the joints in ``unbounded`` (slides) ignore their ranges."""
    free = np.arange(8)
    solver = _Solver(hand, None, replace(config, smoothness_weight=0.0), 0.0, free=free,
                     keypoint_mask=hand.palm_keypoints)
    lower, upper = hand.lower.copy(), hand.upper.copy()
    lifted = np.asarray(unbounded, int)
    lower[lifted], upper[lifted] = -3.0, 3.0
    q = np.zeros(hand.model.nq)
    q[:3] = _kabsch_slides(hand, targets[frames[0]])
    q = np.clip(q, lower, upper)
    out: dict[int, np.ndarray] = {}
    for i, t in enumerate(frames):
        if i == 0:
            lo, hi, fev = lower, upper, 4000
        else:
            step = np.where(hand.is_slide, 0.2, 2.0 * config.placement_stride * config.step_rad)
            lo, hi, fev = np.maximum(lower, q - step), np.minimum(upper, q + step), 1500
        q = solver.solve(q, targets[t], np.eye(4), lo, hi, fev, None)
        out[t] = q.copy()
    return out


def _kabsch_slides(hand: AdroitHand, target: np.ndarray) -> np.ndarray:
    """Slide values moving the zero-posture palm keypoints' centroid onto the target's."""
    q = np.zeros(hand.model.nq)
    idx = hand.palm_keypoints
    delta = target[idx].mean(0) - hand.keypoints(q)[idx].mean(0)
    axes = np.array([hand.model.jnt_axis[j] for j in range(3)])  # forearm frame
    frame = hand.data.xmat[hand.forearm].reshape(3, 3)
    return np.linalg.lstsq(frame @ axes.T, delta, rcond=None)[0]


def _place_on_table(hand: AdroitHand, hand_world: np.ndarray, config: RetargetConfig,
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The horizontal world shift centring the slide joints' needed spans; the spans (before)
    and the gain (slide change per world xy shift)."""
    frames = list(range(0, len(hand_world), config.placement_stride))
    if frames[-1] != len(hand_world) - 1:
        frames.append(len(hand_world) - 1)
    # d slide / d world shift (x, y): slides run along the forearm's fixed axes
    hand.set(np.zeros(hand.model.nq))
    frame = hand.data.xmat[hand.forearm].reshape(3, 3)
    axes = np.array([hand.model.jnt_axis[j] for j in range(3)])
    gain = (frame @ axes.T).T[:, :2]  # (3 slides, 2 world xy): slide change per world shift
    horizontal = [j for j in range(3) if np.linalg.norm(gain[j]) > 1e-9]
    fits = _palm_fit(hand, hand_world[:, hand.human_index], config, frames, horizontal)
    slides = np.array([fits[t][:3] for t in frames])  # (F, 3)
    rows, rhs = [], []
    for j in horizontal:
        centre = 0.5 * (hand.lower[j] + hand.upper[j])
        mid = 0.5 * (slides[:, j].min() + slides[:, j].max())
        rows.append(gain[j])
        rhs.append(centre - mid)
    shift = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)[0]
    spans = np.stack([slides.min(0), slides.max(0)], axis=1)  # (3, 2)
    return shift, spans, gain


# -- the pipeline ----------------------------------------------------------------------------------

Progress = Callable[[str, int, int], None]
"""progress(stage, frame, frames): called after each solved frame (stage "ik")."""


def align(demo: VisualDemo, config: RetargetConfig = RetargetConfig(),
          hand: AdroitHand | None = None, obj: ConvexObject | None = None) -> Alignment:
    """The demo-frame → world transform of :func:`retarget` (module docstring, *Alignment*)."""
    hand = hand or AdroitHand(config.keypoints, config.penetration_grid,
                              config.max_points_per_geom)
    obj = obj or ConvexObject.from_ycb(demo.object_name)
    joints = np.asarray(demo.hand_joints, float)
    raw = np.asarray(demo.object_poses, float)
    poses = smooth_poses(raw, config.object_smoothing)
    rest = max(1, _rest_window(poses, config.rest_tolerance))
    up_name, up, stability = _choose_up(raw, rest, config.up_axis, obj)
    axis, sign = _AXES[up_name]
    tilt = math.degrees(math.acos(np.clip(sign * poses[0, :3, axis] @ up, -1.0, 1.0)))
    hand.set(np.zeros(hand.model.nq))
    pointing = hand.data.xmat[hand.forearm].reshape(3, 3)[:, 2]
    rot = _frame_rotation(up, joints[0, 9] - joints[0, 0], pointing)
    world = np.eye(4)
    world[:3, :3] = rot
    first = rot @ poses[0, :3, :3]
    lowest = float((obj.vertices @ first.T)[:, 2].min())
    world[:3, 3] = -rot @ poses[0, :3, 3]
    world[2, 3] -= lowest  # object origin at xy 0, its lowest point at z 0
    hand_world = joints @ rot.T + world[:3, 3]
    shift, spans, gain = _place_on_table(hand, hand_world, config)
    x0, x1, y0, y1 = config.table_xy_bounds
    shift = np.array([np.clip(shift[0], x0, x1), np.clip(shift[1], y0, y1)])
    world[:2, 3] += shift
    spans = spans + (gain @ shift)[:, None]
    return Alignment(world, up_name, (float(stability[0]), float(stability[1]),
                                      float(stability[2])), rest, tilt,
                     (float(shift[0]), float(shift[1])),
                     {JOINT_NAMES[j]: (float(spans[j, 0]), float(spans[j, 1])) for j in range(3)})


def retarget(demo: VisualDemo, config: RetargetConfig = RetargetConfig(),
             progress: Progress | None = None) -> RetargetResult:
    """Retarget ``demo`` to the ADROIT hand of the Relocate scene (deterministic).

    Raises ValueError for malformed demos and, with ``config.max_hand_object_gap``, when the
    hand never comes near the object (the hand and object poses are then not in one frame).
    """
    joints = np.asarray(demo.hand_joints, float)
    raw_poses = np.asarray(demo.object_poses, float)
    if joints.ndim != 3 or joints.shape[1:] != (21, 3) or len(joints) < 1:
        raise ValueError(f"hand_joints has shape {joints.shape}, expected (T, 21, 3)")
    if raw_poses.shape != (len(joints), 4, 4):
        raise ValueError(f"object_poses has shape {raw_poses.shape}, expected "
                         f"({len(joints)}, 4, 4) like hand_joints")
    if not (np.isfinite(joints).all() and np.isfinite(raw_poses).all()):
        raise ValueError("the demonstration contains NaN or inf")
    fps = float(demo.fps)
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {demo.fps}")
    hand = AdroitHand(config.keypoints, config.penetration_grid, config.max_points_per_geom)
    obj = ConvexObject.from_ycb(demo.object_name)
    smoothed = smooth_poses(raw_poses, config.object_smoothing)
    _check_contact(joints[:, hand.human_index], smoothed, obj, config.max_hand_object_gap)
    alignment = align(demo, config, hand, obj)
    world = alignment.world_from_frame
    poses = world @ smoothed
    targets = (joints @ world[:3, :3].T + world[:3, 3])[:, hand.human_index]

    solved = _track(hand, obj, targets, poses, config, progress)
    qvel, obj_vel = _velocities(solved.qpos, poses, fps)
    return RetargetResult(
        hand_qpos=solved.qpos, hand_qvel=qvel,
        object_pose=np.array([_pose7(p) for p in poses]), object_vel=obj_vel,
        world_from_frame=world, keypoint_error_mm=solved.error_mm,
        penetration_cm3=solved.penetration_cm3,
        keypoint_error_mm_without_penalty=solved.free_error_mm,
        penetration_cm3_without_penalty=solved.free_penetration_cm3,
        hand_qpos_without_penalty=solved.free_qpos,
        object_name=str(demo.object_name), fps=fps)


@dataclass(frozen=True)
class _Tracked:
    qpos: np.ndarray
    error_mm: np.ndarray
    penetration_cm3: np.ndarray
    free_error_mm: np.ndarray
    free_penetration_cm3: np.ndarray
    free_qpos: np.ndarray


class _Stages:
    """Block-coordinate then joint Powell solves of one objective (one penalty weight)."""

    def __init__(self, hand: AdroitHand, obj: ConvexObject, config: RetargetConfig,
                 weight: float) -> None:
        self.full = _Solver(hand, obj, config, weight)
        self.blocks = [_Solver(hand, obj, config, weight, free=j, keypoint_mask=k)
                       for j, k in hand.blocks]
        self.config = config

    def solve(self, q: np.ndarray, target: np.ndarray, obj_pose: np.ndarray,
              box: tuple[np.ndarray, np.ndarray], prev: np.ndarray | None,
              scale: int = 1) -> np.ndarray:
        for _ in range(self.config.block_sweeps):
            for block in self.blocks:
                q = block.solve(q, target, obj_pose, *box, scale * self.config.block_evaluations,
                                prev)
        return self.full.solve(q, target, obj_pose, *box, scale * self.config.max_evaluations,
                               prev)

    def cost(self, q: np.ndarray, target: np.ndarray, obj_pose: np.ndarray,
             prev: np.ndarray | None) -> float:
        return self.full.cost(q, target, obj_pose, prev, q)


def fit_posture(hand: AdroitHand, target: np.ndarray, config: RetargetConfig = RetargetConfig(),
                obj: ConvexObject | None = None, obj_pose: np.ndarray | None = None,
                start: np.ndarray | None = None, rounds: int = 3) -> np.ndarray:
    """IK of one frame from scratch: the 30 joint values fitting ``target`` (K, 3), the world
    positions of the human joints matching ``config.keypoints``.

    Starts from ``start`` or the palm fit; with an object (and a penalty weight), first solves
    without the penalty and then pushes the hand out of the object as :func:`retarget` does.
    """
    target = np.asarray(target, float)
    if target.shape != (hand.n_keypoints, 3):
        raise ValueError(f"target has shape {target.shape}, expected ({hand.n_keypoints}, 3)")
    dummy = ConvexObject.empty() if obj is None else obj
    pose = np.eye(4) if obj_pose is None else np.asarray(obj_pose, float)
    targets = target[None]
    if start is None:
        start = _palm_fit(hand, targets, config, [0])[0]
    q = np.clip(np.asarray(start, float), hand.lower, hand.upper)
    box = (hand.lower, hand.upper)
    w = config.penetration_weight if obj is not None else 0.0
    weights = [0.0]
    if w > 0:
        weights += [w * config.continuation_fraction] if config.continuation_fraction > 0 else []
        weights.append(w)
    for weight in weights:
        stages = _Stages(hand, dummy, config, weight)
        value = stages.cost(q, target, pose, None)
        for _ in range(rounds):  # from scratch, one round can stop short of the optimum
            q = stages.solve(q, target, pose, box, None, 4)
            value, last = stages.cost(q, target, pose, None), value
            if value > 0.99 * last:
                break
    return q


def _track(hand: AdroitHand, obj: ConvexObject, targets: np.ndarray, poses: np.ndarray,
           config: RetargetConfig, progress: Progress | None) -> _Tracked:
    """The two warm-started chains: without penalty, and with it (best of two candidates)."""
    w = config.penetration_weight
    free_stages = _Stages(hand, obj, config, 0.0)
    pen_stages = _Stages(hand, obj, config, w)
    ramp_stages = _Stages(hand, obj, config, w * config.continuation_fraction)
    pen = Penetration(hand, obj)

    def measure(q: np.ndarray, t: int) -> tuple[float, float]:
        kp = hand.keypoints(q)
        error = 1000.0 * float(np.linalg.norm(kp - targets[t], axis=1).mean())
        return error, 1e6 * pen(poses[t])

    q_free = q_pen = fit_posture(hand, targets[0], replace(config, penetration_weight=0.0))
    out: dict[str, list[Any]] = {k: [] for k in ("q", "e", "p", "fe", "fp", "fq")}
    for t in range(len(targets)):
        first = t == 0
        scale = 4 if first else 1
        if not first:
            q_free = free_stages.solve(q_free, targets[t], poses[t],
                                       _trust_box(hand, q_free, config), q_free)
        free_error, free_pen = measure(q_free, t)
        if w > 0:
            prev = None if first else q_pen
            # B: push this frame's unpenalised solution out of the object (continuation)
            if free_pen > 0:
                box = _trust_box(hand, q_free, config)
                cand = q_free
                if config.continuation_fraction > 0:
                    cand = ramp_stages.solve(cand, targets[t], poses[t], box, prev, scale)
                cand = pen_stages.solve(cand, targets[t], poses[t], box, prev, scale)
            else:
                cand = q_free
            candidates = [cand]
            if not first:  # A: track the previous penalised solution
                candidates.append(pen_stages.solve(q_pen, targets[t], poses[t],
                                                   _trust_box(hand, q_pen, config), prev))
            costs = [pen_stages.cost(c, targets[t], poses[t], prev) for c in candidates]
            q_pen = candidates[int(np.argmin(costs))]
            error, penetration = measure(q_pen, t)
        else:
            q_pen, error, penetration = q_free, free_error, free_pen
        for key, value in zip(out, (q_pen.copy(), error, penetration, free_error, free_pen,
                                    q_free.copy()), strict=True):
            out[key].append(value)
        if progress is not None:
            progress("ik", t, len(targets))
    return _Tracked(np.array(out["q"]), np.array(out["e"]), np.array(out["p"]),
                    np.array(out["fe"]), np.array(out["fp"]), np.array(out["fq"]))


def _check_contact(targets: np.ndarray, poses: np.ndarray, obj: ConvexObject,
                   gap: float | None) -> None:
    """Refuse demos whose hand and object cannot be in one frame.

    The hand must come within ``gap`` of the object, and while the object is away from its
    start (it is being carried) the closest keypoint must be within ``gap`` in most frames. The
    second test is the one that catches object poses from an uncalibrated second camera: the
    hand may then still cross the misplaced object, but the object moves on its own.
    """
    if gap is None:
        return
    inv_rot = poses[:, :3, :3].transpose(0, 2, 1)
    local = np.einsum("tij,tkj->tki", inv_rot, targets - poses[:, None, :3, 3])
    # outside a convex piece, -depth is at most the distance: lenient, never a false alarm
    closest = -obj.depth(local.reshape(-1, 3)).reshape(local.shape[:2]).max(axis=1)
    carried = np.linalg.norm(poses[:, :3, 3] - poses[0, :3, 3], axis=1) > 0.05
    hint = ("the hand joints and object poses are probably not in the same frame (e.g. object "
            "poses from a second camera whose extrinsics were not applied)")
    if closest.min() > gap:
        raise ValueError(f"the hand never comes within {gap * 100:.0f} cm of the object "
                         f"(closest keypoint {closest.min() * 100:.1f} cm away, frame "
                         f"{int(np.argmin(closest))}): {hint}")
    if carried.sum() >= 3 and np.median(closest[carried]) > gap:
        raise ValueError(f"the object moves {int(carried.sum())} frames away from its start, "
                         f"but the hand is mostly not at it (median closest keypoint "
                         f"{np.median(closest[carried]) * 100:.1f} cm away): {hint}")


# -- checks and report -----------------------------------------------------------------------------

def settle_displacement(result: RetargetResult, seconds: float = 1.0) -> float:
    """How far (m) the object alone moves when dropped at its first pose on the table.

    A MuJoCo scene of the Relocate table top (a box, top at z = 0) and the object's convex
    collision pieces with its mass; nothing else. A start pose that floats or sinks into the
    table, or tilts off its base, moves by more than a few millimetres.
    """
    from herd_core.tasks.ycb_objects import add_object_geoms, ycb_object

    spec = mujoco.MjSpec()
    spec.option.timestep = 0.002
    table = spec.worldbody.add_geom()
    table.type, table.size, table.pos = mujoco.mjtGeom.mjGEOM_BOX, [0.45, 0.45, 0.025], [0, 0,
                                                                                        -0.025]
    body = spec.worldbody.add_body()
    body.name = "object"
    body.pos = result.object_pose[0, :3]
    body.quat = result.object_pose[0, 3:]
    body.add_freejoint()
    add_object_geoms(spec, body, ycb_object(result.object_name))   # as the YCB task has it
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    start = data.xpos[1].copy()
    moved = 0.0
    for _ in range(int(round(seconds / model.opt.timestep))):
        mujoco.mj_step(model, data)
        moved = max(moved, float(np.linalg.norm(data.xpos[1] - start)))
    return moved


def arm_margins(result: RetargetResult) -> dict[str, float]:
    """Smallest distance of each arm joint to its range limits over the trajectory (m or rad)."""
    hand = AdroitHand()
    q = result.hand_qpos[:, :6]
    low = (q - hand.lower[:6]).min(0)
    high = (hand.upper[:6] - q).min(0)
    return {name: float(min(a, b)) for name, a, b in zip(ARM_JOINTS, low, high, strict=True)}


def report(result: RetargetResult, seconds: float | None = None) -> str:
    """A few lines summarising a retarget: keypoint error, penetration, start/end poses."""
    e = result.keypoint_error_mm
    lines = [f"{result.object_name}: {result.length} frames at {result.fps:g} fps"
             + (f", retargeted in {seconds:.1f} s" if seconds is not None else ""),
             f"keypoint error mm: mean {e.mean():.1f}  median {np.median(e):.1f}  "
             f"max {e.max():.1f}",
             f"penetration cm3 with penalty: mean {result.penetration_cm3.mean():.2f}  "
             f"max {result.penetration_cm3.max():.2f}"]
    off, e_off = result.penetration_cm3_without_penalty, result.keypoint_error_mm_without_penalty
    lines.append(f"without penalty: penetration cm3 mean {off.mean():.2f}  max {off.max():.2f}; "
                 f"keypoint error mm mean {e_off.mean():.1f}  max {e_off.max():.1f}")
    p0, p1 = result.object_pose[0], result.object_pose[-1]
    lines.append(f"object start pos {np.round(p0[:3], 3).tolist()} quat "
                 f"{np.round(p0[3:], 3).tolist()}; end pos {np.round(p1[:3], 3).tolist()}")
    lines.append("arm at frame 0: " + "  ".join(
        f"{n} {v:+.3f}" for n, v in zip(ARM_JOINTS, result.hand_qpos[0, :6], strict=True)))
    lines.append("arm margins (min over frames): " + "  ".join(
        f"{n} {v:+.3f}" for n, v in arm_margins(result).items()))
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m herd_core.demos.retarget",
                                     description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--visual-demo", required=True, type=Path,
                        help="folder of a visual demonstration (herd_core.demos.visual)")
    parser.add_argument("--out", required=True, type=Path, help="result file (.npz)")
    parser.add_argument("--penetration-weight", type=float,
                        default=RetargetConfig.penetration_weight)
    parser.add_argument("--frames", type=int, default=None, help="only the first N frames")
    args = parser.parse_args(argv)
    from herd_core.mujoco_warnings import route_mujoco_warnings

    route_mujoco_warnings()
    from herd_core.demos.visual import load_visual_demo

    demo = load_visual_demo(args.visual_demo)
    if args.frames is not None:
        demo = dataclasses.replace(demo, hand_joints=demo.hand_joints[:args.frames],
                                   object_poses=demo.object_poses[:args.frames])
    config = RetargetConfig(penetration_weight=args.penetration_weight,
                            max_hand_object_gap=None if args.frames else
                            RetargetConfig.max_hand_object_gap)
    def progress(stage: str, t: int, frames: int) -> None:
        if (t + 1) % 20 == 0 or t + 1 == frames:
            print(f"  {stage}: frame {t + 1}/{frames}", file=sys.stderr, flush=True)

    tic, cpu = time.perf_counter(), time.process_time()
    result = retarget(demo, config, progress)
    seconds, cpu = time.perf_counter() - tic, time.process_time() - cpu
    path = result.save(args.out)
    a = align(demo, config)
    print(report(result, seconds))
    print(f"(CPU time {cpu:.1f} s)")
    print(f"alignment: up = object {a.up_axis} (|mean axis| x/y/z over the first {a.rest_frames} "
          f"resting frames: {', '.join(f'{v:.3f}' for v in a.axis_stability)}; frame 0 is "
          f"{a.tilt_deg:.1f} deg off), object start at table xy {a.table_xy[0]:+.3f} "
          f"{a.table_xy[1]:+.3f}")
    print("palm-fit slide spans after placement: " + "  ".join(
        f"{n} {lo:+.3f}..{hi:+.3f}" for n, (lo, hi) in a.slide_spans.items()))
    print(f"world_from_frame:\n{np.array2string(result.world_from_frame, precision=4)}")
    print(f"object moves {1000 * settle_displacement(result):.1f} mm in 1 s alone on the table")
    print(f"wrote {path}")
    return 0


__all__ = ["ARM_JOINTS", "DEFAULT_KEYPOINTS", "JOINT_NAMES", "AdroitHand", "Alignment",
           "ConvexObject", "GeomPoints", "Penetration", "RetargetConfig", "RetargetResult",
           "align", "arm_margins", "fit_posture", "main", "penetration_volume", "report",
           "retarget", "settle_displacement", "smooth_poses"]


if __name__ == "__main__":
    raise SystemExit(main())
