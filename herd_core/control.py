"""How the expert's actions drive every intermediate robot.

The ADROIT policy outputs, per hand actuator, a normalised action a ∈ [-1, 1] that the original
env maps to a joint *position target* ``mid_S + a·rng_S`` in the source robot's ranges. herd
keeps that meaning at every α:

* **Hand joints** get the same absolute target; the evolved robot clips it to the joint's
  current (shrinking) range. At α = 0 this is exactly the original env.
* **Arm** (the ADROIT "elbow" slides/hinges): the target ``q_cmd`` says where the forearm should
  be, X* = H·T(q_cmd), with H the forearm's mount pose in the original scene and T the
  transform of the ADROIT arm joints. The hand's own arm joints can still do
  ``q_servo = clip(q_cmd, range(α))``; the robot end effector is asked to do the rest:
  E* = H·T(q_cmd)·T(q_servo)⁻¹·M⁻¹ (M: forearm mount on the flange). At α = 0 that is the
  home pose (and the robot is confined there anyway); at α = 1 the hand's arm joints are frozen
  and the robot carries the forearm to exactly where the ADROIT arm would have put it. A
  damped-least-squares step of differential IK turns E* into joint targets for the robot's
  position servos, clipped to the virtual-confinement ranges of the current α.
* **Grasp**: the gripper's synchronised servo joints follow one grasp signal, the mean of the
  flexion actions of the four fingers (FF/MF/RF/LF J2–J0, +1 = flexed = closed), mapped onto
  the servos' current range. At α = 0 that range is a point (frozen); at α = 1 it is the
  gripper's range, so "close the hand" closes the gripper.

The observation keeps the ADROIT layout; its arm entries are the *effective* ADROIT arm
coordinates of the forearm's actual pose (T⁻¹(H⁻¹·X)), so that when the robot moves the forearm
the policy still sees its arm where it is. At α = 0 they equal the joint values up to the
virtual confinement's compliance (≈ mm).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from herd_core.kinematics import intrinsic_xyz_angles

GRASP_ACTUATORS = tuple(f"A_{f}J{k}" for f in ("FF", "MF", "RF", "LF") for k in (2, 1, 0))

_SLIDES = {"ARTx": 0, "ARTy": 1, "ARTz": 2}
_HINGES = {"ARRx": 0, "ARRy": 1, "ARRz": 2}


def _axis_rot(axis: int, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    if axis == 0:
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == 1:
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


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

    def transform(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = np.zeros(3)
        r = np.eye(3)
        for name, value in zip(self.joints, q, strict=True):
            if name in _SLIDES:
                p[_SLIDES[name]] += value
            else:
                r = r @ _axis_rot(_HINGES[name], value)
        return p, r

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


def _pose_inv(p: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return -r.T @ p, r.T


def _pose_mul(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]):
    return a[0] + a[1] @ b[0], a[1] @ b[1]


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
    max_step: float = 0.25      # rad per env step: keeps one DLS step in its linear regime

    def __post_init__(self) -> None:
        self._jacp = np.zeros((3, self.model.nv))
        self._jacr = np.zeros((3, self.model.nv))
        self._m_inv = _pose_inv(*self.mount_on_flange)

    def flange_target(self, q_cmd: np.ndarray, q_servo: np.ndarray):
        """E* = H·T(q_cmd)·T(q_servo)⁻¹·M⁻¹ (see the module docstring)."""
        desired = _pose_mul(self.mount_home, self.arm_kin.transform(q_cmd))
        held = _pose_inv(*self.arm_kin.transform(q_servo))
        return _pose_mul(_pose_mul(desired, held), self._m_inv)

    def joint_targets(self, data: mujoco.MjData, q_cmd: np.ndarray, q_servo: np.ndarray,
                      ranges: np.ndarray) -> np.ndarray:
        """One DLS step from the current arm posture toward E*, clipped to ``ranges`` (n, 2)."""
        p_star, r_star = self.flange_target(q_cmd, q_servo)
        b = self.flange_body
        p, r = data.xpos[b], data.xmat[b].reshape(3, 3)
        err = np.concatenate([p_star - p, rotation_error(r_star, r)])
        mujoco.mj_jacBody(self.model, data, self._jacp, self._jacr, b)
        jac = np.vstack([self._jacp[:, self.arm_dofs], self._jacr[:, self.arm_dofs]])
        jjt = jac @ jac.T + (self.damping ** 2) * np.eye(6)
        # MuJoCo's dense Cholesky: a LAPACK call for a 6x6 system costs milliseconds here when
        # OpenBLAS threads contend with the simulation, this costs microseconds.
        mujoco.mju_cholFactor(jjt, 0.0)
        y = np.empty(6)
        mujoco.mju_cholSolve(y, jjt, err)
        dq = jac.T @ y
        norm = np.linalg.norm(dq)
        if norm > self.max_step:
            dq *= self.max_step / norm
        q = data.qpos[self.arm_qpos] + dq
        return np.clip(q, ranges[:, 0], ranges[:, 1])

    def effective_arm_q(self, data: mujoco.MjData, forearm_body: int) -> np.ndarray:
        """T⁻¹(H⁻¹·X): the ADROIT arm coordinates of the forearm's actual world pose."""
        x = (data.xpos[forearm_body].copy(), data.xmat[forearm_body].reshape(3, 3).copy())
        p, r = _pose_mul(_pose_inv(*self.mount_home), x)
        return self.arm_kin.coordinates(p, r)
