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
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from herd_core.kinematics import intrinsic_xyz_angles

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


def _rotate(r: list[list[float]], axis: int, angle: float) -> list[list[float]]:
    """``r @ R_axis(angle)`` on plain floats: two columns of r mix, the third stays.

    This runs on every env step; a numpy 3x3 product costs more in call overhead than the
    twelve multiplications here."""
    c, s = math.cos(angle), math.sin(angle)
    i, j = ((1, 2), (2, 0), (0, 1))[axis]   # R_axis rotates the (i, j) plane
    for row in r:
        ri, rj = row[i], row[j]
        row[i], row[j] = ri * c + rj * s, rj * c - ri * s
    return r


class AdroitArmKinematics:
    """T(q) of the ADROIT arm joints present in a scene: slides first, then intrinsic hinges.

    MuJoCo composes a body's joints in order, each about the axes already rotated by the
    previous ones; the Adroit forearm lists ARTx/y/z (slides, unrotated) then ARRx, ARRy, ARRz.
    """

    def __init__(self, joints: tuple[str, ...]):
        unknown = [j for j in joints if j not in _SLIDES and j not in _HINGES]
        if unknown:
            raise ValueError(f"not ADROIT arm joints: {unknown}")
        self.joints = joints
        self._plan = [(name in _SLIDES, _SLIDES.get(name, _HINGES.get(name, 0))) for name in joints]

    def matrix(self, q) -> np.ndarray:
        """T(q) as a 4x4 homogeneous transform."""
        p = [0.0, 0.0, 0.0]
        r = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
        for (slide, axis), value in zip(self._plan, q.tolist(), strict=True):
            if slide:
                p[axis] += value
            else:
                _rotate(r, axis, value)
        return np.array([[*r[0], p[0]], [*r[1], p[1]], [*r[2], p[2]], [0.0, 0.0, 0.0, 1.0]])

    def transform(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = self.matrix(np.asarray(q, dtype=np.float64))
        return t[:3, 3].copy(), t[:3, :3].copy()

    def coordinates(self, p: np.ndarray, r: np.ndarray) -> np.ndarray:
        """Joint values whose T is closest to (p, r): slides read off p, hinges as XYZ Euler."""
        hinge = [_HINGES[j] for j in self.joints if j in _HINGES]
        angles = np.zeros(3)
        if hinge == [0, 1, 2]:
            angles = intrinsic_xyz_angles(r)
        elif hinge == [0, 1]:   # a and b of r = Rx(a) Ry(b) Rz(c) do not depend on c
            angles[:2] = intrinsic_xyz_angles(r)[:2]
        elif hinge:
            raise ValueError(f"unsupported ADROIT hinge set {hinge}")
        out = []
        for name in self.joints:
            out.append(p[_SLIDES[name]] if name in _SLIDES else angles[_HINGES[name]])
        return np.array(out)


def _homogeneous(p: np.ndarray, r: np.ndarray) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = r, p
    return t


def _rigid_inv(t: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    rt = t[:3, :3].T
    out[:3, :3], out[:3, 3] = rt, -rt @ t[:3, 3]
    return out


def rotation_error(r_target: np.ndarray, r_current: np.ndarray) -> np.ndarray:
    """World-frame rotation vector taking r_current to r_target."""
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, (r_target @ r_current.T).reshape(-1))
    vel = np.zeros(3)
    mujoco.mju_quat2Vel(vel, quat, 1.0)
    return vel


@dataclass
class EndEffectorController:
    """Differential-IK controller of the robot arm that realises the ADROIT arm command."""

    model: mujoco.MjModel
    arm_kin: AdroitArmKinematics
    mount_home: tuple[np.ndarray, np.ndarray]      # H: forearm world pose in the original scene
    mount_on_flange: tuple[np.ndarray, np.ndarray]  # M: forearm pose in the flange frame
    flange_body: int
    arm_dofs: np.ndarray        # dof indices of the robot arm joints
    arm_qpos: np.ndarray        # qpos indices of the robot arm joints
    arm_joint_ids: np.ndarray
    damping: float = 0.05
    max_step: float = DEFAULT_IK_MAX_STEP   # see DEFAULT_IK_MAX_STEP

    def __post_init__(self) -> None:
        nv = self.model.nv
        # One (6, nv) Jacobian whose halves mj_jacBody fills in place (row blocks are contiguous).
        self._jac = np.zeros((6, nv))
        dofs = np.asarray(self.arm_dofs)
        contiguous = dofs.size and np.array_equal(dofs, np.arange(dofs[0], dofs[0] + dofs.size))
        self._dof_cols = slice(int(dofs[0]), int(dofs[0]) + dofs.size) if contiguous else dofs
        self._damp2 = self.damping ** 2
        self._home = _homogeneous(*self.mount_home)
        self._home_inv = _rigid_inv(self._home)
        self._m_inv = _rigid_inv(_homogeneous(*self.mount_on_flange))

    def flange_target(self, q_cmd: np.ndarray, q_servo: np.ndarray,
                      wrist_shift=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
        """E* = H·T(q_cmd)·S·T(q_servo)⁻¹·M⁻¹ (see the module docstring), as (p, R); S is the
        translation by ``wrist_shift`` in the forearm frame."""
        kin = self.arm_kin
        t_cmd = kin.matrix(q_cmd)
        t_cmd[:3, 3] += t_cmd[:3, :3] @ np.asarray(wrist_shift, dtype=np.float64)
        e = self._home @ t_cmd @ _rigid_inv(kin.matrix(q_servo)) @ self._m_inv
        return e[:3, 3], e[:3, :3]

    def joint_targets(self, data: mujoco.MjData, q_cmd: np.ndarray, q_servo: np.ndarray,
                      ranges: np.ndarray, wrist_shift=(0.0, 0.0, 0.0)) -> np.ndarray:
        """One DLS step from the current arm posture toward E*, clipped to ``ranges`` (n, 2)."""
        p_star, r_star = self.flange_target(q_cmd, q_servo, wrist_shift)
        b = self.flange_body
        err = np.empty(6)
        err[:3] = p_star - data.xpos[b]
        err[3:] = rotation_error(r_star, data.xmat[b].reshape(3, 3))
        full = self._jac
        mujoco.mj_jacBody(self.model, data, full[:3], full[3:], b)
        jac = full[:, self._dof_cols]
        jjt = jac @ jac.T
        jjt.flat[::7] += self._damp2
        # MuJoCo's dense Cholesky: a LAPACK call for a 6x6 system costs milliseconds here when
        # OpenBLAS threads contend with the simulation, this costs microseconds.
        mujoco.mju_cholFactor(jjt, 0.0)
        y = np.empty(6)
        mujoco.mju_cholSolve(y, jjt, err)
        dq = jac.T @ y
        norm = math.sqrt(float(dq @ dq))
        if norm > self.max_step:
            dq *= self.max_step / norm
        q = data.qpos[self.arm_qpos] + dq
        return np.minimum(np.maximum(q, ranges[:, 0]), ranges[:, 1])

    def effective_arm_q(self, data: mujoco.MjData, forearm_body: int,
                        wrist_shift=(0.0, 0.0, 0.0)) -> np.ndarray:
        """T⁻¹(H⁻¹·X·S⁻¹): the ADROIT arm coordinates that put the source robot's wrist where
        the forearm X (S: ``wrist_shift``, see :meth:`flange_target`) has it now."""
        h = self._home_inv
        x_r = data.xmat[forearm_body].reshape(3, 3)
        x_p = data.xpos[forearm_body] - x_r @ np.asarray(wrist_shift, dtype=np.float64)
        r = h[:3, :3] @ x_r
        p = h[:3, :3] @ x_p + h[:3, 3]
        return self.arm_kin.coordinates(p, r)
