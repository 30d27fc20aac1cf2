"""The gymnasium environment of one task on one evolving robot F(α).

``make_env(task, robot, alpha=..., seed=...)`` gives a plain ``gymnasium.Env`` whose
observation and action spaces are those of the original Adroit task for every α (so a DAPG
expert runs unchanged), with ``set_alpha`` switching the robot in place between or during
episodes. Episodes are truncated after 200 steps. ``info["success"]`` is the per-step success
flag of :mod:`herd_core.tasks`; the reward is the sparse one unless ``reward="dense"``.
How actions reach the robot: :mod:`herd_core.control`. An env step runs compiled
(:mod:`herd_core.step_kernel`); :meth:`HerdEnv.rollout` runs a policy's whole episode in one call.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding

from herd_core import step_kernel
from herd_core.assembly.model import EvolvableModel
from herd_core.assembly.source import SOURCE_ROBOT, SourceHandModel
from herd_core.control import (
    DEFAULT_IK_MAX_STEP,
    GRASP_ACTUATORS,
    AdroitArmKinematics,
    ControllerArrays,
    EndEffectorController,
    check_ik_max_step,
)
from herd_core.step_kernel import StepContext
from herd_core.tasks import FRAME_SKIP, HORIZON, make_task
from herd_core.tasks.base import TaskKind, sparse_reward

REWARDS = ("sparse", "dense")


@dataclass(frozen=True)
class ArmTracking:
    """The ADROIT arm's command against where the robot has the wrist, both as ADROIT arm
    coordinates (``task.arm_joints`` order, slides in m, hinges in rad).

    ``asked`` is where the source robot's arm servos would have come to rest for the last
    action (its ranges clip it; ``at_limit`` marks the entries they clipped), ``reached`` the
    effective coordinates of the wrist's pose now, which is what the observation holds. Their
    difference is how far the robot arm lags the ADROIT arm's command: contact, reach or the
    virtual confinement."""

    asked: np.ndarray
    reached: np.ndarray
    at_limit: np.ndarray


class HerdEnv(gym.Env):
    """An Adroit task on the combined hand + robot, evolved to α."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 100}

    def __init__(self, task: str = "door", robot: str = "sawyer", alpha=None,
                 seed: int | None = None, reward: str = "sparse", render_mode: str | None = None,
                 ik_max_step: float = DEFAULT_IK_MAX_STEP):
        if reward not in REWARDS:
            raise ValueError(f"unknown reward {reward!r}; valid: {', '.join(REWARDS)}")
        self._ik_max_step = check_ik_max_step(ik_max_step)
        self.task = make_task(task)
        self.robot = robot
        self.reward_type = reward
        self.render_mode = render_mode
        self.evolvable = SourceHandModel(task) if robot == SOURCE_ROBOT else \
            EvolvableModel(task, robot)
        self.model = self.evolvable.model
        self.data = mujoco.MjData(self.model)
        self.task.bind(self.model)
        self._scene_at_compile = self.task.read_scene(self.model)
        self._bind()
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(self.task.obs_dim,), dtype=np.float64)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(self.task.act_dim,), dtype=np.float32)
        self._np_random, _ = seeding.np_random(seed)
        self._steps = 0
        self._scene: dict[str, np.ndarray] = {}
        self._acted = False   # whether an action has been applied since the reset
        self._renderer = None
        if alpha is not None:
            self.set_alpha(alpha)
        self.reset(seed=seed)

    # -- wiring --------------------------------------------------------------------------------
    def _bind(self) -> None:
        m = self.model
        asm = self.evolvable.assembly
        jid = lambda n: m.joint(n).id  # noqa: E731
        self._hand_qadr = np.array([m.jnt_qposadr[jid(j)] for j in self.task.hand_joints])
        self._hand_dadr = np.array([m.jnt_dofadr[jid(j)] for j in self.task.hand_joints])
        self._hand_act = np.array([m.actuator(a).id for a in self.task.actuators])
        # Actions keep the source robot's meaning: targets in the α = 0 ctrlranges.
        src = np.array([m.actuator_ctrlrange[i] for i in self._hand_act])
        self._act_mid = src.mean(axis=1)
        self._act_rng = 0.5 * (src[:, 1] - src[:, 0])
        # A servo's force is gain·ctrl + bias·q; the source robot's gains convert targets.
        self._servo_gain = m.actuator_gainprm[self._hand_act, 0].copy()
        self._servo_bias = m.actuator_biasprm[self._hand_act, 1].copy()
        n_arm = len(self.task.arm_joints)
        self._arm_slice = slice(0, n_arm)
        self._adroit_arm_jnt = np.array([jid(j) for j in self.task.arm_joints])
        # The robot that carries the forearm at α > 0 is sent to where the source robot's arm
        # servos would rest (gain·ctrl + bias·q = bias force on the joint: 2.5 × ctrl less the
        # sag for ADROIT's arm), so that an action moves the forearm as far at α = 1 as at
        # α = 0; a 1:1 reading of the command moved it 2.5 × less.
        self._arm_dadr = self._hand_dadr[self._arm_slice]
        self._arm_source_range = m.jnt_range[self._adroit_arm_jnt].copy()
        servo_bias = self._servo_bias[self._arm_slice]
        arm_servo = servo_bias != 0
        arm_gain = self._servo_gain[self._arm_slice].copy()
        arm_bias = np.where(arm_servo, servo_bias, 1.0)   # divisor, 1 where no servo
        self._grasp_idx = np.array([self.task.actuators.index(a) for a in GRASP_ACTUATORS])
        self.controller: EndEffectorController | None = None
        self._wrist_shift = np.zeros(3)
        i64 = lambda a: np.ascontiguousarray(a, dtype=np.int64)  # noqa: E731
        robot_act = servo_act = np.zeros(0, dtype=np.int64)
        servo_sign = np.zeros(0)
        if asm is not None:
            robot_jnt = np.array([jid(j) for j in asm.arm.joints])
            robot_act = i64([m.actuator(a).id for a in asm.arm.actuators])
            servo_act = i64([m.actuator(s.actuator).id for s in asm.gripper.servos if s.actuator])
            servo_sign = np.array([s.close_sign for s in asm.gripper.servos if s.actuator], float)
            self._forearm = m.body("forearm").id
            # The arm command and observation are about the wrist, not the forearm: as
            # arm_length closes the wrist offset (0.396 m at α = 0) the wrist would otherwise
            # move 0.12 m toward the elbow at α = 0.3 for the same command; the robot makes up
            # the difference.
            self._wrist = m.body("wrist").id
            self._wrist_source = np.array(
                self.space["arm_length"].binding("body", "wrist", "pos").source)
            self._refresh_wrist_shift()
            self.controller = EndEffectorController(
                nv=m.nv, arm_kin=AdroitArmKinematics(self.task.arm_joints),
                mount_home=asm.mount_home, mount_on_flange=asm.mount_on_flange,
                flange_body=m.body(asm.arm.ee_body).id, forearm_body=self._forearm,
                arm_dofs=np.array([m.jnt_dofadr[j] for j in robot_jnt]),
                arm_qpos=np.array([m.jnt_qposadr[j] for j in robot_jnt]),
                arm_joint_ids=robot_jnt, max_step=self._ik_max_step)
        controller = self.controller.arrays if self.controller is not None else \
            ControllerArrays.unused()
        d = self.data
        self._ctx = StepContext(
            model=m._address, data=d._address, nstep=FRAME_SKIP, qpos=d.qpos, qvel=d.qvel,
            ctrl=d.ctrl, qfrc_bias=d.qfrc_bias, xpos=d.xpos, xmat=d.xmat, xquat=d.xquat,
            site_xpos=d.site_xpos, sensordata=d.sensordata, jnt_range=m.jnt_range,
            ctrlrange=m.actuator_ctrlrange, hand_qadr=i64(self._hand_qadr),
            hand_act=i64(self._hand_act), act_mid=self._act_mid, act_rng=self._act_rng,
            n_arm=n_arm, arm_dadr=i64(self._arm_dadr), arm_servo=arm_servo,
            arm_gain=arm_gain, arm_bias=arm_bias,
            arm_source_range=np.ascontiguousarray(self._arm_source_range),
            arm_joints=i64(self._adroit_arm_jnt), has_robot=asm is not None,
            controller=controller, robot_act=robot_act, servo_act=servo_act,
            servo_sign=servo_sign, grasp_idx=i64(self._grasp_idx),
            wrist_shift=self._wrist_shift, arm_asked=np.zeros(n_arm),
            task_kind=int(self.task.kind), task_ids=i64(getattr(self.task, "ids", ())))
        self._robot_act = robot_act

    @property
    def ik_max_step(self) -> float:
        """The robot arm controller's step limit (rad per env step, ``DEFAULT_IK_MAX_STEP``)."""
        return self._ik_max_step

    @ik_max_step.setter
    def ik_max_step(self, value: float) -> None:
        self._ik_max_step = check_ik_max_step(value)
        if self.controller is not None:
            self.controller.max_step = self._ik_max_step

    @property
    def robot_arm_actuators(self) -> np.ndarray:
        """Actuator ids of the robot arm joints' servos, in the controller's joint order
        (``controller.arm_joint_ids``); none for the ADROIT hand alone."""
        if self.controller is None:
            return np.zeros(0, dtype=int)
        return self._robot_act.copy()

    # -- the robot -------------------------------------------------------------------------------
    @property
    def alpha(self) -> np.ndarray:
        return self.evolvable.alpha.copy()

    @property
    def space(self):
        return self.evolvable.space

    def set_alpha(self, alpha) -> None:
        """Switch to the robot F(α) in place; the simulation state is kept (call reset for a
        fresh episode). Raises ValueError for α of the wrong length, non-finite or outside [0,1]."""
        # mj_setConst reads the whole model, the episode's scene randomisation included; settle
        # on the compiled scene so that a robot does not depend on the episodes run before it.
        self.task.set_scene(self.model, self._scene_at_compile)
        self.evolvable.set_alpha(alpha)
        if self.controller is not None:
            self._refresh_wrist_shift()
        if self._scene:
            self.task.set_scene(self.model, self._scene)
        mujoco.mj_forward(self.model, self.data)

    def _refresh_wrist_shift(self) -> None:
        # How far the wrist has moved along the forearm from the source robot's place; it
        # changes only with α, so it is computed here and not per step.
        self._wrist_shift[:] = self._wrist_source - self.model.body_pos[self._wrist]

    # -- gym API ---------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is not None or self._np_random is None:
            self._np_random, _ = seeding.np_random(seed)
        assert self._np_random is not None
        self.evolvable.reset_data(self.data)
        if options and "scene" in options:
            self._scene = {k: np.asarray(v, float) for k, v in options["scene"].items()}
            self.task.set_scene(self.model, self._scene)
        else:
            self._scene = self.task.randomize(self.model, self._np_random)
        if options and options.get("start") is not None:
            self._set_start(options["start"])
        mujoco.mj_forward(self.model, self.data)
        self._steps = 0
        self._acted = False
        return self._observe(), {"scene": {k: v.copy() for k, v in self._scene.items()}}

    def hand_qpos(self) -> np.ndarray:
        """The hand's joint values now, gym order (the arm joints as the simulator has them)."""
        return self.data.qpos[self._hand_qadr].copy()

    def hand_qvel(self) -> np.ndarray:
        """The hand's joint velocities now, gym order."""
        return self.data.qvel[self._hand_dadr].copy()

    def _arm_rest(self, ctrl: np.ndarray, load: np.ndarray) -> np.ndarray:
        """Where the source robot's arm servos come to rest under ``load``, in its ranges."""
        out = np.empty(len(self.task.arm_joints))
        step_kernel.arm_rest(self._ctx, np.ascontiguousarray(ctrl, dtype=np.float64),
                             np.ascontiguousarray(load, dtype=np.float64), out)
        return out

    def arm_tracking(self) -> ArmTracking:
        """What the last action asked of the ADROIT arm and where the robot has the wrist now
        (:class:`ArmTracking`). Only on an evolved robot: the ADROIT hand alone moves its own
        arm joints (``hand_qpos``)."""
        if self.controller is None:
            raise ValueError("the ADROIT hand alone has no robot arm to track its arm command; "
                             "read its arm joints with hand_qpos()")
        if not self._acted:
            raise ValueError("no action has been applied since the last reset")
        src = self._arm_source_range
        asked = self._ctx.arm_asked.copy()
        return ArmTracking(asked=asked, reached=step_kernel.hand_q(self._ctx)[self._arm_slice],
                           at_limit=(asked <= src[:, 0]) | (asked >= src[:, 1]))

    def action_for_targets(self, q: np.ndarray) -> np.ndarray:
        """The (unclipped) action whose servos come to rest at hand joint values ``q``
        (act_dim,), with the bias forces (gravity) of the simulator's state now.

        A servo rests where gain·ctrl + bias·q balances the bias force on its joint. The two
        matter on the ADROIT arm as gymnasium-robotics ships it: its servos (gain 500, bias
        -200) rest at 2.5 × ctrl without load, and the hand's weight sags the slide that
        carries it by about 9 cm; a 1:1 mapping drove the arm's rotations 0.2 rad off their
        targets within 3 steps. Fingers (gain = -bias) are light and rest at about ctrl."""
        q = np.asarray(q, dtype=np.float64)
        load = self.data.qfrc_bias[self._hand_dadr]
        servo = self._servo_bias != 0
        ctrl = np.where(servo, (load - self._servo_bias * q) / np.where(servo, self._servo_gain, 1), q)
        return (ctrl - self._act_mid) / self._act_rng

    def _set_start(self, start: dict[str, Any]) -> None:
        """Start from a demonstration state: ``hand_qpos``/``hand_qvel`` (gym order) and the
        object's world ``object_pose`` (pos + quat wxyz) / ``object_vel`` (linear, angular).

        Only the source robot (α = 0) carries the hand's arm joints as free joints, so only
        there is a hand state of the demonstration a state of this robot."""
        if np.any(self.evolvable.alpha != 0.0):
            raise ValueError("episodes can start from a demonstration state only at alpha = 0 "
                             "(the ADROIT hand); this env is evolved")
        set_object = getattr(self.task, "set_object_state", None)
        if set_object is None:
            raise ValueError(f"task {self.task.name!r} has no demonstration states to start from")
        missing = [k for k in ("hand_qpos", "object_pose") if k not in start]
        if missing:
            raise ValueError(f"a start state needs {', '.join(missing)} (has {', '.join(start)})")
        n = self.task.act_dim
        sizes = {"hand_qpos": n, "hand_qvel": n, "object_pose": 7, "object_vel": 6}
        values = {}
        for key, size in sizes.items():
            v = np.asarray(start.get(key, np.zeros(size)), dtype=np.float64).reshape(-1)
            if v.shape != (size,) or not np.isfinite(v).all():
                raise ValueError(f"start[{key!r}] must be {size} finite numbers, got shape {v.shape}")
            values[key] = v
        m, d = self.model, self.data
        d.qpos[self._hand_qadr] = values["hand_qpos"]
        d.qvel[self._hand_dadr] = values["hand_qvel"]
        set_object(m, d, values["object_pose"], values["object_vel"])

    def step(self, action):
        a = np.ascontiguousarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (self.task.act_dim,):
            raise ValueError(f"action must have {self.task.act_dim} entries, got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"action must be finite; entry {int(np.argmin(np.isfinite(a)))} "
                             f"is {a[np.argmin(np.isfinite(a))]}")
        if self.task.kind == TaskKind.PYTHON:
            step_kernel.act_and_simulate(self._ctx, a)
            result = self.task.evaluate(self.model, self.data)
            success, dense = bool(result.success), float(result.dense)
            obs = self._observe()
        else:
            obs = np.empty(self.task.obs_dim)
            success, dense = step_kernel.step(self._ctx, a, obs)
        self._acted = True
        self._steps += 1
        sparse = sparse_reward(success)
        truncated = self._steps >= HORIZON
        info = {"success": bool(success), "sparse_reward": sparse, "dense_reward": float(dense)}
        return obs, float(sparse if self.reward_type == "sparse" else dense), False, truncated, info

    def rollout(self, policy, noise: np.ndarray | None, steps: int) -> dict[str, np.ndarray]:
        """Run ``policy`` from the current state for ``steps`` env steps (at most to the
        horizon) in one compiled call: the episode :meth:`step` would give with
        ``policy.act(obs, rng=...)``, whose normal draws are the rows of ``noise`` (None: the
        mean actions). Returns per step ``obs`` (acted on), ``act`` (before clipping),
        ``success``, ``dense``, and ``last_obs``. Tasks of kind PYTHON have no compiled
        episode: ValueError."""
        if self.task.kind == TaskKind.PYTHON:
            raise ValueError(f"task {self.task.name!r} has no compiled episode; use step()")
        steps = max(0, min(int(steps), HORIZON - self._steps))
        stochastic = noise is not None
        noise = np.ascontiguousarray(noise if stochastic else np.zeros((steps, self.task.act_dim)),
                                     dtype=np.float64)
        if noise.shape[0] < steps or noise.shape[1:] != (self.task.act_dim,):
            raise ValueError(f"noise must be ({steps}, {self.task.act_dim}), got {noise.shape}")
        out = {"obs": np.empty((steps, self.task.obs_dim)),
               "act": np.empty((steps, self.task.act_dim)),
               "success": np.zeros(steps, dtype=np.bool_), "dense": np.empty(steps),
               "last_obs": np.empty(self.task.obs_dim)}
        obs0 = self._observe()
        weights, biases, in_shift, in_scale, out_shift, out_scale = policy.compiled_args()
        step_kernel.run_policy(self._ctx, obs0, weights, biases, in_shift, in_scale, out_shift,
                               out_scale, np.exp(policy.log_std), noise, stochastic, out["obs"],
                               out["act"], out["success"], out["dense"], out["last_obs"])
        if steps:
            self._acted = True
        else:
            out["last_obs"][:] = obs0
        self._steps += steps
        return out

    def _observe(self) -> np.ndarray:
        if self.task.kind == TaskKind.PYTHON:
            return self.task.observe(self.model, self.data, step_kernel.hand_q(self._ctx))
        out = np.empty(self.task.obs_dim)
        step_kernel.observe(self._ctx, out)
        return out

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, 480, 640)
        self._renderer.update_scene(self.data)
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def make_env(task: str, robot: str, *, alpha=None, seed: int | None = None,
             reward: str = "sparse", ik_max_step: float = DEFAULT_IK_MAX_STEP) -> HerdEnv:
    """The environment of ``task`` on ``robot`` at α (the source robot when omitted).

    ``robot="adroit"`` is the ADROIT hand alone in gym's scene (no evolution, D = 0).
    ``ik_max_step``: the robot arm controller's step limit (:data:`DEFAULT_IK_MAX_STEP`)."""
    return HerdEnv(task=task, robot=robot, alpha=alpha, seed=seed, reward=reward,
                   ik_max_step=ik_max_step)


def register_envs() -> None:
    """Register ``herd/{Task}{Robot}-v0`` ids with gymnasium (e.g. ``herd/DoorSawyer-v0``)."""
    from herd_core.assembly.build import ROBOTS
    from herd_core.tasks import TASKS

    for task in TASKS:
        for robot in (*ROBOTS, SOURCE_ROBOT):
            env_id = f"herd/{task.capitalize()}{robot.capitalize()}-v0"
            if env_id not in gym.registry:
                gym.register(id=env_id, entry_point="herd_core.env:HerdEnv",
                             kwargs={"task": task, "robot": robot}, max_episode_steps=HORIZON)


register_envs()
