"""Inverse kinematics over an ``MjModel``: damped least squares, then a Gauss-Newton polish.

Everything here is a pure function of its inputs: the solvers work on a private ``MjData`` and
never touch the caller's. Errors are in the world frame: the position error is
``target_pos - pos`` of the body origin (or of a point fixed in the body), the rotation error is
the rotation vector ``w`` with ``exp([w]) R = R_target``, which is what ``mj_jacBody``'s rotational
Jacobian maps joint velocities to.

Used for the target robots' home postures and reachability (``herd_core.assembly.placement``) and,
through :func:`dls_step`, for a differential-IK end-effector controller.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import mujoco
import numpy as np


def is_below(model: mujoco.MjModel, body: int, ancestor: int) -> bool:
    """Whether ``body`` is ``ancestor`` or lies in its subtree of the kinematic tree (never for
    the world body 0, which is nobody's descendant here)."""
    while body > 0:
        if body == ancestor:
            return True
        body = int(model.body_parentid[body])
    return False


def dls_step(J: np.ndarray, err: np.ndarray, damping: float) -> np.ndarray:
    """One damped-least-squares step ``dq = J^T (J J^T + damping^2 I)^-1 err``.

    ``J`` is (m, n), ``err`` (m,). ``damping`` = 0 gives the minimum-norm pseudo-inverse step when
    ``J`` has full row rank; a positive value keeps the step bounded near singularities.
    """
    J = np.asarray(J, dtype=float)
    err = np.asarray(err, dtype=float)
    A = J @ J.T
    A[np.diag_indices_from(A)] += damping * damping
    return J.T @ np.linalg.solve(A, err)


def quat_error(target_quat: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """World-frame rotation vector ``w`` taking orientation ``quat`` to ``target_quat``."""
    local = np.zeros(3)
    # mju_subQuat: quat * exp(local) = target, with ``local`` in the frame of ``quat``.
    mujoco.mju_subQuat(local, np.asarray(target_quat, float), np.asarray(quat, float))
    world = np.zeros(3)
    mujoco.mju_rotVecQuat(world, local, np.asarray(quat, float))
    return world


def quat_to_mat(quat: np.ndarray) -> np.ndarray:
    """The 3x3 rotation matrix of a unit quaternion (w, x, y, z)."""
    r = np.zeros(9)
    mujoco.mju_quat2Mat(r, np.asarray(quat, dtype=np.float64))
    return r.reshape(3, 3)


def intrinsic_xyz_angles(r: np.ndarray) -> np.ndarray:
    """Angles (a, b, c) with ``r = Rx(a) Ry(b) Rz(c)``: the values of three hinges about x, y, z
    listed in that order in one body (MuJoCo composes a body's joints about already rotated
    axes), as the ADROIT arm and the Relocate object have them."""
    # math, not numpy ufuncs: this runs on every env step, on scalars
    (r00, r01, r02), (_, _, r12), (_, _, r22) = np.asarray(r).tolist()
    b = math.asin(min(1.0, max(-1.0, r02)))
    return np.array([math.atan2(-r12, r22), b, math.atan2(-r01, r00)])


def body_pose(
    model: mujoco.MjModel, data: mujoco.MjData, body: int | str, point: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """World position (of ``point`` in the body frame, default its origin) and quaternion of ``body``,
    read from ``data`` as it stands (call ``mj_kinematics`` first)."""
    bid = model.body(body).id
    pos = np.array(data.xpos[bid])
    if point is not None:
        pos = pos + data.xmat[bid].reshape(3, 3) @ np.asarray(point, float)
    return pos, np.array(data.xquat[bid])


def pose_error(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    body: int | str,
    target_pos: np.ndarray,
    target_quat: np.ndarray | None,
    *,
    point: np.ndarray | None = None,
) -> np.ndarray:
    """The 6-vector ``[target_pos - pos, rotvec]`` of ``body`` in ``data`` (kinematics must be current).

    With ``target_quat`` None the rotation part is zero (position-only targets).
    """
    pos, quat = body_pose(model, data, body, point)
    rot = np.zeros(3) if target_quat is None else quat_error(target_quat, quat)
    return np.concatenate([np.asarray(target_pos, float) - pos, rot])


def _joint_addresses(model: mujoco.MjModel, joint_names: Sequence[str]) -> tuple[np.ndarray, ...]:
    ids = [model.joint(n).id for n in joint_names]
    for j, n in zip(ids, joint_names, strict=True):
        if int(model.jnt_type[j]) not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
            raise ValueError(f"joint {n!r} is not a hinge or slide joint")
    qadr = model.jnt_qposadr[ids]
    dadr = model.jnt_dofadr[ids]
    limited = model.jnt_limited[ids].astype(bool)
    lo = np.where(limited, model.jnt_range[ids, 0], -np.inf)
    hi = np.where(limited, model.jnt_range[ids, 1], np.inf)
    return qadr, dadr, lo, hi


def solve_pose_ik(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    joint_names: Sequence[str],
    body_name: str,
    target_pos: np.ndarray,
    target_quat: np.ndarray | None,
    q0: np.ndarray,
    *,
    pos_tol: float = 1e-10,
    rot_tol: float = 1e-10,
    max_iters: int = 200,
    damping: float = 1e-2,
    point: np.ndarray | None = None,
    rot_weight: float = 1.0,
    max_step: float = 0.5,
    rest_q: np.ndarray | None = None,
    rest_gain: float = 0.0,
    polish_iters: int = 20,
) -> tuple[np.ndarray, float, float]:
    """Joint values of ``joint_names`` that put ``body_name`` at the target pose.

    Starts from ``q0`` (clipped into range); all other joints keep their values from ``data``.
    Returns ``(q, pos_err, rot_err)``: the solution, its position error (m, norm) and rotation error
    (rad, angle).

    Method: Levenberg-Marquardt style damped least squares on ``mj_jac`` (the damping adapts: it
    grows when a step does not reduce the weighted error, shrinks when it does), with joint ranges
    enforced by clipping and by dropping joints that sit on a limit and are pushed outward. Then a
    Gauss-Newton polish (undamped least squares on the free joints) drives the error to machine
    precision when the target is reachable. ``rest_q``/``rest_gain`` add a null-space pull toward a
    preferred posture during the damped phase (redundant arms). ``rot_weight`` scales the rotation
    rows (m per rad); ``max_step`` caps the joint step norm (rad or m) per iteration.
    """
    qadr, dadr, lo, hi = _joint_addresses(model, joint_names)
    n = len(qadr)
    d = mujoco.MjData(model)
    d.qpos[:] = data.qpos
    d.mocap_pos[:] = data.mocap_pos
    d.mocap_quat[:] = data.mocap_quat
    bid = model.body(body_name).id
    jacp = np.zeros((3, model.nv))
    jacr = np.zeros((3, model.nv))
    w = np.array([1.0, 1.0, 1.0, rot_weight, rot_weight, rot_weight])

    def evaluate(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d.qpos[qadr] = q
        mujoco.mj_kinematics(model, d)
        mujoco.mj_comPos(model, d)
        err = pose_error(model, d, bid, target_pos, target_quat, point=point)
        if target_quat is None:
            err = err[:3]
        pos_w = d.xpos[bid] if point is None else body_pose(model, d, bid, point)[0]
        mujoco.mj_jac(model, d, jacp, jacr, pos_w, bid)
        J = np.vstack([jacp[:, dadr], jacr[:, dadr]])
        if target_quat is None:
            J = J[:3]
        return err, J

    def converged(err: np.ndarray) -> bool:
        rot = 0.0 if target_quat is None else float(np.linalg.norm(err[3:]))
        return float(np.linalg.norm(err[:3])) <= pos_tol and rot <= rot_tol

    def cost(err: np.ndarray) -> float:
        return float(np.sum((err * w[: len(err)]) ** 2))

    def free_columns(q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        # A joint on a limit that the step pushes further out is held for this step.
        blocked = ((q <= lo + 1e-12) & (dq < 0)) | ((q >= hi - 1e-12) & (dq > 0))
        return ~blocked

    def constrained_step(
        q: np.ndarray, J: np.ndarray, err: np.ndarray, lam: float, pull: float
    ) -> np.ndarray:
        Jw = J * w[: len(err), None]
        ew = err * w[: len(err)]
        free = np.ones(n, dtype=bool)
        dq = np.zeros(n)
        for _ in range(n):
            dq = np.zeros(n)
            if free.any():
                dq[free] = dls_step(Jw[:, free], ew, lam)
            if rest_q is not None and pull > 0.0 and free.any():
                Jf = Jw[:, free]
                null = np.eye(int(free.sum())) - np.linalg.pinv(Jf) @ Jf
                dq[free] += null @ (pull * (np.asarray(rest_q, float)[free] - q[free]))
            still = free & free_columns(q, dq)
            if np.array_equal(still, free):
                break
            free = still
        norm = float(np.linalg.norm(dq))
        if norm > max_step:
            dq *= max_step / norm
        return dq

    q = np.clip(np.asarray(q0, dtype=float).copy(), lo, hi)
    err, J = evaluate(q)
    lam = damping
    pull = rest_gain
    for _ in range(max_iters):
        if converged(err):
            break
        dq = constrained_step(q, J, err, lam, pull)
        q_new = np.clip(q + dq, lo, hi)
        err_new, J_new = evaluate(q_new)
        if cost(err_new) < cost(err):
            q, err, J = q_new, err_new, J_new
            lam = max(lam * 0.5, 1e-6)
            pull = min(pull * 2.0, rest_gain)
        else:
            # Damp harder, and weaken the null-space pull: its second-order effect on the task
            # error is what blocks progress close to the solution.
            lam = min(lam * 4.0, 1e3)
            pull *= 0.25

    # Gauss-Newton polish: least squares on the joints that are free to move.
    for _ in range(polish_iters):
        if converged(err):
            break
        free = (q > lo + 1e-12) & (q < hi - 1e-12)
        if not free.any():
            break
        dq = np.zeros(n)
        dq[free] = np.linalg.lstsq(J[:, free] * w[: len(err), None], err * w[: len(err)],
                                   rcond=None)[0]
        q_new = np.clip(q + dq, lo, hi)
        err_new, J_new = evaluate(q_new)
        if cost(err_new) >= cost(err):
            break
        q, err, J = q_new, err_new, J_new

    pos_err = float(np.linalg.norm(err[:3]))
    rot_err = 0.0 if target_quat is None else float(np.linalg.norm(err[3:]))
    return q, pos_err, rot_err
