"""The source robot on its own: the ADROIT hand in gymnasium-robotics' scene, no target robot.

``make_env(task, "adroit")`` is the Hand Manipulation Suite environment itself (gym's XML, gym's
actuator gain edits, the task's scene edit) behind the same interface as an evolvable
assembly, with an empty evolution space (D = 0). It is where experts are learnt "on the ADROIT
hand" and the reference that α = 0 of every assembly is checked against: a policy must score
the same on both.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from functools import cache

import mujoco
import numpy as np

from herd_core.assembly.build import SOURCE_ROBOT, gym_gain_edits
from herd_core.assembly.model import evolution_space, settle
from herd_core.assembly.targets import compile_quietly
from herd_core.assets import adroit_asset_dir
from herd_core.evolution import EvolutionSpace
from herd_core.tasks import make_task

__all__ = ["SOURCE_ROBOT", "SourceHandModel", "source_spec"]


def source_spec(task_name: str) -> mujoco.MjSpec:
    """gym's scene of ``task_name`` as gym simulates it, with the task's own scene edit."""
    task = make_task(task_name)
    spec = mujoco.MjSpec.from_file(str(adroit_asset_dir() / task.xml))
    task.edit_scene(spec)
    gym_gain_edits(spec, task)
    return spec


@cache
def _source_model(task_name: str) -> mujoco.MjModel:
    model = compile_quietly(source_spec(task_name))
    settle(model)
    return model


@dataclass
class SourceHandModel:
    """The ADROIT hand model with :class:`~herd_core.assembly.model.EvolvableModel`'s interface."""

    task: str
    robot: str = SOURCE_ROBOT
    assembly: None = None            # no target robot
    space: EvolutionSpace = field(init=False)

    def __post_init__(self) -> None:
        self.space = evolution_space(SOURCE_ROBOT, self.task)
        self.model = copy.copy(_source_model(self.task))
        self.alpha = np.zeros(0)

    def set_alpha(self, alpha) -> np.ndarray:
        a = np.asarray(alpha, dtype=np.float64).reshape(-1)
        if a.shape != (0,):
            raise ValueError(f"the ADROIT hand alone has no evolution parameters (D = 0); got "
                             f"alpha with {a.size} entries")
        return self.alpha

    def reset_data(self, data: mujoco.MjData) -> None:
        mujoco.mj_resetData(self.model, data)


