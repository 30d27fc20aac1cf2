"""What every Hand Manipulation Suite task defines, independent of the robot carrying the hand.

A task reads the simulation only through names (joints, sites, bodies), so the same code serves
gymnasium-robotics' original scene and every evolved assembly, whose joint order differs.
The hand's joint values come in from outside (``hand_q``, in the original Adroit qpos order):
the environment decides what "the arm joint value" means when the robot carries the hand.

Success (one definition per task, for every robot and every α): a per-step flag equal to
gymnasium-robotics' ``info["success"]``, and an episode succeeds when the flag holds on more
than ``SUCCESS_STEPS`` = 25 of its 200 steps. This is the DAPG / hand_dapg ``evaluate_success``
definition, under which the DAPG experts were trained and measured (100 % on the original
envs); the alternatives in prior code ("any step", "≥ 40", "> 80") differ per task and repo.

Reward (the paper's sparse setting): gymnasium-robotics' ``reward_type="sparse"``, i.e. +10 on
a step where the task is achieved, -0.1 otherwise. The dense (shaped) reward of gymnasium-robotics
is kept for the from-scratch baseline.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from enum import IntEnum

import mujoco
import numpy as np

from herd_core.compiled import compiled

HORIZON = 200
SUCCESS_STEPS = 25
FRAME_SKIP = 5

WRIST_JOINTS = ("WRJ1", "WRJ0")
FINGER_JOINTS = {
    "ff": ("FFJ3", "FFJ2", "FFJ1", "FFJ0"),
    "mf": ("MFJ3", "MFJ2", "MFJ1", "MFJ0"),
    "rf": ("RFJ3", "RFJ2", "RFJ1", "RFJ0"),
    "lf": ("LFJ4", "LFJ3", "LFJ2", "LFJ1", "LFJ0"),
    "th": ("THJ4", "THJ3", "THJ2", "THJ1", "THJ0"),
}
HAND_JOINTS = WRIST_JOINTS + sum(FINGER_JOINTS.values(), ())


def episode_success(success_flags: np.ndarray) -> bool | np.ndarray:
    """Episode success from per-step flags (..., T): more than SUCCESS_STEPS successful steps."""
    return np.sum(success_flags, axis=-1) > SUCCESS_STEPS


@compiled
def distance3(a: np.ndarray, b: np.ndarray) -> float:
    """‖a - b‖ of two points, in compiled observations and rewards."""
    s = 0.0
    for i in range(3):
        s += (a[i] - b[i]) ** 2
    return math.sqrt(s)


def sparse_reward(success: bool) -> float:
    return 10.0 if success else -0.1


def _id(model: mujoco.MjModel, kind: mujoco.mjtObj, name: str) -> int:
    i = mujoco.mj_name2id(model, kind, name)
    if i < 0:
        raise KeyError(f"model has no {kind.name.removeprefix('mjOBJ_').lower()} named {name!r}")
    return i


class TaskKind(IntEnum):
    """Which compiled observation and reward a task has (:mod:`herd_core.step_kernel`);
    ``PYTHON``: none, its methods run in Python after the compiled physics."""

    PYTHON = 0
    DOOR = 1
    HAMMER = 2
    RELOCATE = 3


@dataclass
class StepResult:
    success: bool
    sparse: float
    dense: float


class Task(ABC):
    """One Hand Manipulation Suite task. Subclasses are stateless apart from bound ids."""

    name: str
    xml: str                      # gymnasium-robotics scene file
    arm_joints: tuple[str, ...]   # the ADROIT arm joints present in this scene (gym order)
    obs_dim: int
    kind: TaskKind = TaskKind.PYTHON
    ids: np.ndarray               # what the compiled observation and reward read (bound ids)

    @property
    def hand_joints(self) -> tuple[str, ...]:
        """The ADROIT joints in gym qpos order: arm joints, wrist, fingers."""
        return self.arm_joints + HAND_JOINTS

    @property
    def actuators(self) -> tuple[str, ...]:
        """The ADROIT actuators in gym ctrl order (one per hand joint)."""
        return tuple(f"A_{j}" for j in self.hand_joints)

    @property
    def act_dim(self) -> int:
        return len(self.hand_joints)

    @property
    def scene_key(self) -> str:
        """Which robot placement (base pose, home posture) serves this task's scene."""
        return self.name

    def edit_scene(self, spec: mujoco.MjSpec) -> None:
        """Change gym's scene before it is compiled (default: none; YCB swaps the object)."""
        return None

    def bind(self, model: mujoco.MjModel) -> None:
        """Look up the ids this task reads; call once per compiled model."""
        self._jnt = lambda n: _id(model, mujoco.mjtObj.mjOBJ_JOINT, n)
        self._site = lambda n: _id(model, mujoco.mjtObj.mjOBJ_SITE, n)
        self._body = lambda n: _id(model, mujoco.mjtObj.mjOBJ_BODY, n)
        self.grasp_site = self._site("S_grasp")
        self._bind(model)

    @abstractmethod
    def _bind(self, model: mujoco.MjModel) -> None: ...

    @abstractmethod
    def randomize(self, model: mujoco.MjModel, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """Write the episode's scene randomisation into the model (as gym's ``reset_model``).

        Returns what was written, so that a state can be replayed (``scene`` of a reset).
        """

    @abstractmethod
    def set_scene(self, model: mujoco.MjModel, scene: dict[str, np.ndarray]) -> None:
        """Write a scene randomisation returned by :meth:`randomize` back into the model."""

    @abstractmethod
    def read_scene(self, model: mujoco.MjModel) -> dict[str, np.ndarray]:
        """The scene fields :meth:`randomize` writes, as they are in the model now."""

    @abstractmethod
    def observe(self, model: mujoco.MjModel, data: mujoco.MjData, hand_q: np.ndarray) -> np.ndarray:
        """The original Adroit observation, with the hand's joints given in gym order."""

    @abstractmethod
    def evaluate(self, model: mujoco.MjModel, data: mujoco.MjData) -> StepResult:
        """Success flag and rewards of the current state."""

    def palm_pos(self, data: mujoco.MjData) -> np.ndarray:
        return data.site_xpos[self.grasp_site]

    def focus_pos(self, data: mujoco.MjData) -> np.ndarray:
        """Where the task happens (the handle, the object, the nail): with the palm, what a
        view of an episode must show. Default: the palm."""
        return self.palm_pos(data)
