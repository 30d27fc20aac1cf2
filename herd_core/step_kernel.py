"""The env step compiled: action → controller → physics → reward and observation in one call,
and a policy's whole episode in one call.

Why compiled: on door → Sawyer an env step is about 550 µs of ``mj_step``, and the same step
written in numpy cost about 200 µs more, spread over 60–80 calls on 3- to 7-element arrays
(numpy's per-call overhead, not arithmetic). Here the Python cost is one call per env step
(``HerdEnv.step``) or one per episode (:func:`run_policy`, the sampler's path).

One implementation: ``HerdEnv.step``, the sampler and the tasks' own ``observe``/``evaluate``
all run these functions, so an episode is the same bits whether the explorer steps it, an
evaluation runs it step by step or a sampler worker runs it whole.

A task whose ``kind`` is ``TaskKind.PYTHON`` (YCB: its success reads the contacts) has its
observation and reward computed in Python after :func:`act_and_simulate`.

What :class:`StepContext` holds are views of the env's ``MjModel``/``MjData`` (MuJoCo never
moves their buffers) plus the env's constants, so a call reads and writes the live simulation.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from herd_core import mujoco_c
from herd_core.compiled import compiled
from herd_core.control import ControllerArrays, effective_arm_q, joint_targets
from herd_core.policy import mean_row
from herd_core.tasks import door, hammer, relocate
from herd_core.tasks.base import TaskKind

_DOOR, _HAMMER, _RELOCATE = int(TaskKind.DOOR), int(TaskKind.HAMMER), int(TaskKind.RELOCATE)


class StepContext(NamedTuple):
    """Everything an env step reads and writes (see the module docstring)."""

    model: int                  # MjModel._address
    data: int                   # MjData._address
    nstep: int                  # physics steps per env step
    qpos: np.ndarray
    qvel: np.ndarray
    ctrl: np.ndarray
    qfrc_bias: np.ndarray
    xpos: np.ndarray
    xmat: np.ndarray
    xquat: np.ndarray
    site_xpos: np.ndarray
    sensordata: np.ndarray
    jnt_range: np.ndarray       # the model's, which set_alpha changes in place
    ctrlrange: np.ndarray
    hand_qadr: np.ndarray       # qpos addresses of the ADROIT joints, gym order
    hand_act: np.ndarray        # their actuators
    act_mid: np.ndarray         # action a ↦ target act_mid + a · act_rng (source ranges)
    act_rng: np.ndarray
    n_arm: int                  # the first n_arm hand joints are the ADROIT arm
    arm_dadr: np.ndarray
    arm_servo: np.ndarray       # bool: the arm joint has a position servo (bias ≠ 0)
    arm_gain: np.ndarray
    arm_bias: np.ndarray        # 1 where there is no servo
    arm_source_range: np.ndarray  # (n_arm, 2)
    arm_joints: np.ndarray      # joint ids of the ADROIT arm joints
    has_robot: bool             # False: the ADROIT hand alone moves its own arm joints
    controller: ControllerArrays
    robot_act: np.ndarray       # robot arm servos, controller joint order
    servo_act: np.ndarray       # gripper servos following the grasp signal
    servo_sign: np.ndarray
    grasp_idx: np.ndarray       # the flexion actions whose mean is the grasp signal
    wrist_shift: np.ndarray     # (3,) changes with α; the env writes it in place
    arm_asked: np.ndarray       # (n_arm,) out: the last action's ADROIT arm command
    task_kind: int
    task_ids: np.ndarray


@compiled
def arm_rest(c: StepContext, q_cmd: np.ndarray, load: np.ndarray, out: np.ndarray) -> None:
    """Where the source robot's arm servos come to rest under ``load`` for targets ``q_cmd``
    (gain·ctrl + bias·q = load), in the source robot's ranges."""
    src = c.arm_source_range
    for k in range(c.n_arm):
        q = (load[k] - c.arm_gain[k] * q_cmd[k]) / c.arm_bias[k] if c.arm_servo[k] else q_cmd[k]
        out[k] = min(max(q, src[k, 0]), src[k, 1])


@compiled
def _apply_action(c: StepContext, a: np.ndarray) -> None:
    q_cmd = c.act_mid + a * c.act_rng
    for k in range(a.shape[0]):
        c.ctrl[c.hand_act[k]] = q_cmd[k]     # MuJoCo clamps to each joint's current ctrlrange
    if not c.has_robot:
        return
    n = c.n_arm
    load = np.empty(n)
    for k in range(n):
        load[k] = c.qfrc_bias[c.arm_dadr[k]]
    arm_rest(c, q_cmd, load, c.arm_asked)
    servo = np.empty(n)
    for k in range(n):
        rng = c.jnt_range[c.arm_joints[k]]
        servo[k] = min(max(c.arm_asked[k], rng[0]), rng[1])
    targets = np.empty(c.robot_act.shape[0])
    joint_targets(c.controller, c.model, c.data, c.qpos, c.xpos, c.xmat, c.jnt_range,
                  c.arm_asked, servo, c.wrist_shift, targets)
    for k in range(targets.shape[0]):
        c.ctrl[c.robot_act[k]] = targets[k]
    if c.servo_act.shape[0]:
        grasp = 0.0
        for k in range(c.grasp_idx.shape[0]):
            grasp += a[c.grasp_idx[k]]
        grasp /= c.grasp_idx.shape[0]
        for k in range(c.servo_act.shape[0]):
            lo, hi = c.ctrlrange[c.servo_act[k], 0], c.ctrlrange[c.servo_act[k], 1]
            c.ctrl[c.servo_act[k]] = 0.5 * (lo + hi) + c.servo_sign[k] * grasp * (0.5 * (hi - lo))


@compiled
def act_and_simulate(c: StepContext, action: np.ndarray) -> None:
    """Clip the action to [-1, 1], drive the robot with it and advance the physics one env step."""
    a = np.empty(action.shape[0])
    for k in range(a.shape[0]):
        a[k] = min(max(action[k], -1.0), 1.0)
    _apply_action(c, a)
    for _ in range(c.nstep):
        mujoco_c.mj_step(c.model, c.data)


@compiled
def hand_q(c: StepContext) -> np.ndarray:
    """The hand's joint values as the policy observes them (gym order): the arm entries are the
    effective ADROIT arm coordinates of the wrist's pose when a robot carries the hand."""
    q = np.empty(c.hand_qadr.shape[0])
    for k in range(q.shape[0]):
        q[k] = c.qpos[c.hand_qadr[k]]
    if c.has_robot:
        effective_arm_q(c.controller, c.xpos, c.xmat, c.wrist_shift, q[:c.n_arm])
    return q


@compiled
def observe(c: StepContext, out: np.ndarray) -> None:
    """The task's observation now, into ``out`` (compiled task kinds only)."""
    q = hand_q(c)
    if c.task_kind == _DOOR:
        door.observe(c.task_ids, c.qpos, c.site_xpos, q, out)
    elif c.task_kind == _HAMMER:
        hammer.observe(c.task_ids, c.qpos, c.qvel, c.xpos, c.xquat, c.site_xpos, c.sensordata,
                       q, out)
    elif c.task_kind == _RELOCATE:
        relocate.observe(c.task_ids, c.xpos, c.site_xpos, q, out)


@compiled
def evaluate(c: StepContext) -> tuple[bool, float]:
    """(success flag, dense reward) now (compiled task kinds only)."""
    if c.task_kind == _DOOR:
        return door.evaluate(c.task_ids, c.qpos, c.qvel, c.site_xpos)
    if c.task_kind == _HAMMER:
        return hammer.evaluate(c.task_ids, c.qvel, c.xpos, c.site_xpos)
    return relocate.evaluate(c.task_ids, c.xpos, c.site_xpos)


@compiled
def step(c: StepContext, action: np.ndarray, obs_out: np.ndarray) -> tuple[bool, float]:
    """One env step of a compiled task: returns (success, dense reward), the observation
    after the step into ``obs_out``."""
    act_and_simulate(c, action)
    result = evaluate(c)
    observe(c, obs_out)
    return result


@compiled
def run_policy(c: StepContext, obs0: np.ndarray, weights, biases, in_shift, in_scale,
               out_shift, out_scale, std: np.ndarray, noise: np.ndarray, stochastic: bool,
               obs_out: np.ndarray, act_out: np.ndarray, success_out: np.ndarray,
               dense_out: np.ndarray, last_obs: np.ndarray) -> None:
    """``obs_out.shape[0]`` env steps of a Gaussian MLP policy from observation ``obs0``.

    The action of step t is the policy's mean (:func:`herd_core.policy.mean_row`, as
    ``GaussianMLPPolicy.act``) plus ``std * noise[t]`` when ``stochastic``, recorded before
    the env clips it."""
    obs = obs0.copy()
    for t in range(obs_out.shape[0]):
        a = mean_row(weights, biases, in_shift, in_scale, out_shift, out_scale, obs)
        if stochastic:
            a = a + std * noise[t]
        obs_out[t] = obs
        act_out[t] = a
        nxt = np.empty(obs.shape[0])
        success_out[t], dense_out[t] = step(c, a, nxt)
        obs = nxt
    last_obs[:] = obs
