"""How the expert's actions drive every intermediate robot.

The ADROIT policy outputs, per hand actuator, a normalised action a ∈ [-1, 1] that the original
env maps to a joint *position target* ``mid_S + a·rng_S`` in the source robot's ranges. herd
keeps that meaning at every α:

* **Hand joints** get the same absolute target; the evolved robot clips it to the joint's
  current (shrinking) range. At α = 0 this is exactly the original env.
* **Arm** (the ADROIT "elbow" slides/hinges): the target ``q_cmd`` says where the source
  robot's wrist should be, W* = H·T(q_cmd)·W₀, with H the forearm's mount pose in the original
  scene, T the transform of the ADROIT arm joints and W₀ the wrist's offset on the source's
  forearm. ``arm_length`` shortens that offset to W(α); S = W₀·W(α)⁻¹ (a translation along the
  forearm) is what the robot must make up. The hand's own arm joints can still do
  ``q_servo = clip(q_cmd, range(α))``; the robot end effector is asked to do the rest:
  E* = H·T(q_cmd)·S·T(q_servo)⁻¹·M⁻¹ (M: forearm mount on the flange). At α = 0 that is the
  home pose (and the robot is confined there anyway); at α = 1 the hand's arm joints are frozen,
  the forearm has no length, and the robot carries the wrist to exactly where the ADROIT arm
  would have put it. A damped-least-squares step of differential IK turns E* into joint targets
  for the robot's position servos, clipped to the virtual-confinement ranges of the current α.
* **Grasp**: the gripper's synchronised servo joints follow one grasp signal, the mean of the
  flexion actions of the four fingers (FF/MF/RF/LF J2–J0, +1 = flexed = closed), mapped onto
  the servos' current range. At α = 0 that range is a point (frozen); at α = 1 it is the
  gripper's range, so "close the hand" closes the gripper.

The observation keeps the ADROIT layout; its arm entries are the *effective* ADROIT arm
coordinates of the wrist's actual pose (T⁻¹(H⁻¹·X·S⁻¹), X the forearm's pose), so that when the
robot moves the hand the policy still sees its arm where it is. At α = 0 they equal the joint values up to the
virtual confinement's compliance (≈ mm).

The per-step maths (:func:`joint_targets`, :func:`effective_arm_q`, T(q)) is compiled with numba:
written with numpy it cost about 100 µs per env step in call overhead on 3- to 7-element arrays.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from herd_core import mujoco_c
from herd_core.compiled import compiled

# The robot arm controller's cap on one DLS step's joint-space norm (rad per env step). It keeps
# a step in its linear regime and, since the servos are sent to qpos + dq, it also caps the
# servo force the controller asks for (kp·dq): it is the arm's speed limit.
DEFAULT_IK_MAX_STEP = 0.25


def check_ik_max_step(value: float) -> float:
    """``value`` as a float, or ValueError unless it lies in (0, 1]."""
    value = float(value)
    if not (math.isfinite(value) and 0.0 < value <= 1.0):
        raise ValueError(f"ik_max_step must lie in (0, 1] (rad per env step), got {value}")
    return value


GRASP_ACTUATORS = tuple(f"A_{f}J{k}" for f in ("FF", "MF", "RF", "LF") for k in (2, 1, 0))

_SLIDES = {"ARTx": 0, "ARTy": 1, "ARTz": 2}
_HINGES = {"ARRx": 0, "ARRy": 1, "ARRz": 2}
# Which hinge sets coordinates() can invert: none, x-y, x-y-z (r = Rx(a) Ry(b) Rz(c)).
_HINGE_MODES = {(): 0, (0, 1): 2, (0, 1, 2): 3}

@compiled
def arm_matrix(slide: np.ndarray, axis: np.ndarray, q: np.ndarray, out: np.ndarray) -> None:
    """T(q) into ``out`` (4x4): slides add along their axis, hinges rotate about already rotated
    axes (``r @ R_axis(angle)``: two columns of r mix, the third stays)."""
    out[:] = 0.0
    for i in range(4):
        out[i, i] = 1.0
    for k in range(q.shape[0]):
        if slide[k]:
            out[axis[k], 3] += q[k]
            continue
        c, s = math.cos(q[k]), math.sin(q[k])
        i, j = (axis[k] + 1) % 3, (axis[k] + 2) % 3   # R_axis rotates the (i, j) plane
        for row in range(3):
            ri, rj = out[row, i], out[row, j]
            out[row, i] = ri * c + rj * s
            out[row, j] = rj * c - ri * s


@compiled
def arm_coordinates(slide: np.ndarray, axis: np.ndarray, hinge_mode: int, p: np.ndarray,
                    r: np.ndarray, out: np.ndarray) -> None:
    """Joint values whose T is closest to (p, r (3x3)): slides read off p, hinges as intrinsic
    XYZ angles; a and b of r = Rx(a) Ry(b) Rz(c) do not depend on c (hinge_mode 2)."""
    a = b = c = 0.0
    if hinge_mode >= 2:
        a = math.atan2(-r[1, 2], r[2, 2])
        b = math.asin(min(1.0, max(-1.0, r[0, 2])))
    if hinge_mode == 3:
        c = math.atan2(-r[0, 1], r[0, 0])
    for k in range(out.shape[0]):
        if slide[k]:
            out[k] = p[axis[k]]
        else:
            out[k] = a if axis[k] == 0 else (b if axis[k] == 1 else c)


class AdroitArmKinematics:
    """T(q) of the ADROIT arm joints present in a scene: slides first, then intrinsic hinges.

    MuJoCo composes a body's joints in order, each about the axes already rotated by the
    previous ones; the Adroit forearm lists ARTx/y/z (slides, unrotated) then ARRx, ARRy, ARRz.
    """

    def __init__(self, joints: tuple[str, ...]):
        unknown = [j for j in joints if j not in _SLIDES and j not in _HINGES]
        if unknown:
            raise ValueError(f"not ADROIT arm joints: {unknown}")
        hinges = tuple(_HINGES[j] for j in joints if j in _HINGES)
        if hinges not in _HINGE_MODES:
            raise ValueError(f"unsupported ADROIT hinge set {list(hinges)}")
        self.joints = joints
        self.slide = np.array([j in _SLIDES for j in joints], dtype=np.bool_)
        self.axis = np.array([_SLIDES.get(j, _HINGES.get(j, 0)) for j in joints], dtype=np.int64)
        self.hinge_mode = _HINGE_MODES[hinges]

    def matrix(self, q) -> np.ndarray:
        """T(q) as a 4x4 homogeneous transform."""
        out = np.empty((4, 4))
        arm_matrix(self.slide, self.axis, np.ascontiguousarray(q, dtype=np.float64), out)
        return out

    def transform(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = self.matrix(q)
        return t[:3, 3].copy(), t[:3, :3].copy()

    def coordinates(self, p: np.ndarray, r: np.ndarray) -> np.ndarray:
        """Joint values whose T is closest to (p, r)."""
        out = np.empty(len(self.joints))
        arm_coordinates(self.slide, self.axis, self.hinge_mode,
                        np.ascontiguousarray(p, dtype=np.float64),
                        np.ascontiguousarray(r, dtype=np.float64), out)
        return out


def _homogeneous(p: np.ndarray, r: np.ndarray) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = r, p
    return t


def _rigid_inv(t: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    rt = t[:3, :3].T
    out[:3, :3], out[:3, 3] = rt, -rt @ t[:3, 3]
    return out


class ControllerArrays(NamedTuple):
    """What the compiled controller reads: the robot's constants and scratch space.

    ``max_step`` is a 1-element array so that the env can change the speed limit in place."""

    slide: np.ndarray           # (n_arm,) bool, of AdroitArmKinematics
    axis: np.ndarray            # (n_arm,) int64
    hinge_mode: int
    home: np.ndarray            # H (4x4): forearm world pose in the original scene
    home_inv: np.ndarray        # H⁻¹
    mount_inv: np.ndarray       # M⁻¹ (M: forearm pose in the flange frame)
    flange: int                 # flange body id
    forearm: int                # forearm body id
    dofs: np.ndarray            # (n,) dof indices of the robot arm joints
    qadr: np.ndarray            # (n,) qpos indices of the robot arm joints
    joints: np.ndarray          # (n,) joint ids of the robot arm joints
    damping2: float
    max_step: np.ndarray        # (1,) rad per env step, see DEFAULT_IK_MAX_STEP
    jac: np.ndarray             # (6, nv) scratch for mj_jacBody

    @classmethod
    def unused(cls) -> ControllerArrays:
        """The arrays of a model with no robot arm. Its compiled step never calls the
        controller, but numba types the step's context all the same."""
        none = np.zeros(0, dtype=np.int64)
        return cls(slide=np.zeros(0, dtype=np.bool_), axis=none, hinge_mode=0, home=np.eye(4),
                   home_inv=np.eye(4), mount_inv=np.eye(4), flange=0, forearm=0, dofs=none,
                   qadr=none, joints=none, damping2=0.0, max_step=np.zeros(1),
                   jac=np.zeros((6, 0)))


class EndEffectorController:
    """Differential-IK controller of the robot arm that realises the ADROIT arm command.

    The maths runs compiled (:func:`joint_targets`, :func:`effective_arm_q`) on
    :attr:`arrays`; this class builds those arrays and holds the settings."""

    def __init__(self, *, nv: int, arm_kin: AdroitArmKinematics,
                 mount_home: tuple[np.ndarray, np.ndarray],
                 mount_on_flange: tuple[np.ndarray, np.ndarray], flange_body: int,
                 forearm_body: int, arm_dofs: np.ndarray, arm_qpos: np.ndarray,
                 arm_joint_ids: np.ndarray, damping: float = 0.05,
                 max_step: float = DEFAULT_IK_MAX_STEP) -> None:
        self.arm_kin = arm_kin
        self.damping = float(damping)
        home = _homogeneous(*mount_home)
        i64 = lambda a: np.ascontiguousarray(a, dtype=np.int64)  # noqa: E731
        self.arrays = ControllerArrays(
            slide=arm_kin.slide, axis=arm_kin.axis, hinge_mode=arm_kin.hinge_mode,
            home=home, home_inv=_rigid_inv(home),
            mount_inv=_rigid_inv(_homogeneous(*mount_on_flange)),
            flange=int(flange_body), forearm=int(forearm_body), dofs=i64(arm_dofs),
            qadr=i64(arm_qpos), joints=i64(arm_joint_ids), damping2=self.damping ** 2,
            max_step=np.array([check_ik_max_step(max_step)]), jac=np.zeros((6, nv)))

    @property
    def max_step(self) -> float:
        """The cap on one DLS step's joint-space norm (rad per env step)."""
        return float(self.arrays.max_step[0])

    @max_step.setter
    def max_step(self, value: float) -> None:
        self.arrays.max_step[0] = check_ik_max_step(value)

    @property
    def arm_joint_ids(self) -> np.ndarray:
        """Joint ids of the robot arm joints, in the controller's order."""
        return self.arrays.joints.copy()

    @property
    def arm_qpos(self) -> np.ndarray:
        """Their qpos addresses."""
        return self.arrays.qadr.copy()

    @property
    def arm_dofs(self) -> np.ndarray:
        """Their dof indices."""
        return self.arrays.dofs.copy()


@compiled
def _matmul4(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.empty((4, 4))
    for i in range(4):
        for j in range(4):
            s = 0.0
            for k in range(4):
                s += a[i, k] * b[k, j]
            out[i, j] = s
    return out


@compiled
def _rigid_inverse(t: np.ndarray) -> np.ndarray:
    out = np.zeros((4, 4))
    for i in range(3):
        for j in range(3):
            out[i, j] = t[j, i]
    for i in range(3):
        out[i, 3] = -(out[i, 0] * t[0, 3] + out[i, 1] * t[1, 3] + out[i, 2] * t[2, 3])
    out[3, 3] = 1.0
    return out


@compiled
def flange_target(c: ControllerArrays, q_cmd: np.ndarray, q_servo: np.ndarray,
                  wrist_shift: np.ndarray) -> np.ndarray:
    """E* = H·T(q_cmd)·S·T(q_servo)⁻¹·M⁻¹ (see the module docstring) as a 4x4; S is the
    translation by ``wrist_shift`` in the forearm frame."""
    t_cmd = np.empty((4, 4))
    arm_matrix(c.slide, c.axis, q_cmd, t_cmd)
    for i in range(3):
        t_cmd[i, 3] += (t_cmd[i, 0] * wrist_shift[0] + t_cmd[i, 1] * wrist_shift[1]
                        + t_cmd[i, 2] * wrist_shift[2])
    t_servo = np.empty((4, 4))
    arm_matrix(c.slide, c.axis, q_servo, t_servo)
    return _matmul4(_matmul4(_matmul4(c.home, t_cmd), _rigid_inverse(t_servo)), c.mount_inv)


@compiled
def joint_targets(c: ControllerArrays, m_ptr: int, d_ptr: int, qpos: np.ndarray,
                  xpos: np.ndarray, xmat: np.ndarray, ranges: np.ndarray, q_cmd: np.ndarray,
                  q_servo: np.ndarray, wrist_shift: np.ndarray, out: np.ndarray) -> None:
    """One damped-least-squares step from the current arm posture toward E*, clipped to the
    robot joints' ``ranges`` (the model's jnt_range), into ``out``."""
    e = flange_target(c, q_cmd, q_servo, wrist_shift)
    b = c.flange
    err = np.empty(6)
    rel = np.empty(9)     # R* · R_current^T, row-major
    for i in range(3):
        err[i] = e[i, 3] - xpos[b, i]
        for j in range(3):
            rel[3 * i + j] = e[i, 0] * xmat[b, 3 * j] + e[i, 1] * xmat[b, 3 * j + 1] \
                + e[i, 2] * xmat[b, 3 * j + 2]
    quat = np.empty(4)
    mujoco_c.mju_mat2Quat(quat.ctypes, rel.ctypes)
    vel = np.empty(3)
    mujoco_c.mju_quat2Vel(vel.ctypes, quat.ctypes, 1.0)
    err[3:] = vel
    full = c.jac
    mujoco_c.mj_jacBody(m_ptr, d_ptr, full[:3].ctypes, full[3:].ctypes, b)
    n = c.dofs.shape[0]
    jac = np.empty((6, n))
    for i in range(6):
        for k in range(n):
            jac[i, k] = full[i, c.dofs[k]]
    jjt = np.empty((6, 6))
    for i in range(6):
        for j in range(6):
            s = 0.0
            for k in range(n):
                s += jac[i, k] * jac[j, k]
            jjt[i, j] = s
        jjt[i, i] += c.damping2
    mujoco_c.mju_cholFactor(jjt.ctypes, 6, 0.0)
    y = np.empty(6)
    mujoco_c.mju_cholSolve(y.ctypes, jjt.ctypes, err.ctypes, 6)
    dq = np.empty(n)
    norm2 = 0.0
    for k in range(n):
        s = 0.0
        for i in range(6):
            s += jac[i, k] * y[i]
        dq[k] = s
        norm2 += s * s
    norm = math.sqrt(norm2)
    cap = c.max_step[0]
    scale = cap / norm if norm > cap else 1.0
    for k in range(n):
        j = c.joints[k]
        out[k] = min(max(qpos[c.qadr[k]] + dq[k] * scale, ranges[j, 0]), ranges[j, 1])


@compiled
def effective_arm_q(c: ControllerArrays, xpos: np.ndarray, xmat: np.ndarray,
                    wrist_shift: np.ndarray, out: np.ndarray) -> None:
    """T⁻¹(H⁻¹·X·S⁻¹) into ``out``: the ADROIT arm coordinates that put the source robot's
    wrist where the forearm X (S: ``wrist_shift``, see :func:`flange_target`) has it now."""
    f = c.forearm
    h = c.home_inv
    x_r = xmat[f].reshape(3, 3)
    x_p = np.empty(3)
    for i in range(3):
        x_p[i] = xpos[f, i] - (x_r[i, 0] * wrist_shift[0] + x_r[i, 1] * wrist_shift[1]
                               + x_r[i, 2] * wrist_shift[2])
    r = np.empty((3, 3))
    p = np.empty(3)
    for i in range(3):
        for j in range(3):
            r[i, j] = h[i, 0] * x_r[0, j] + h[i, 1] * x_r[1, j] + h[i, 2] * x_r[2, j]
        p[i] = h[i, 0] * x_p[0] + h[i, 1] * x_p[1] + h[i, 2] * x_p[2] + h[i, 3]
    arm_coordinates(c.slide, c.axis, c.hinge_mode, p, r, out)
