"""The Hand Manipulation Suite tasks: observation, sparse reward, success, reset randomisation."""

from __future__ import annotations

from herd_core.tasks.base import FRAME_SKIP, HORIZON, SUCCESS_STEPS, Task, episode_success
from herd_core.tasks.door import DoorTask
from herd_core.tasks.hammer import HammerTask
from herd_core.tasks.relocate import RelocateTask
from herd_core.tasks.ycb import YcbTask, is_ycb_task

TASKS: dict[str, type[Task]] = {"door": DoorTask, "hammer": HammerTask, "relocate": RelocateTask}


def make_task(name: str) -> Task:
    """A fresh task object; unknown names raise a ValueError listing the valid ones.

    ``ycb:<object>[@<retarget.npz>]`` names a YCB grasp-and-move task (:mod:`herd_core.tasks.ycb`).
    """
    if is_ycb_task(name):
        return YcbTask(name)
    try:
        return TASKS[name]()
    except (KeyError, TypeError):
        raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(TASKS)}, "
                         "ycb:<object>[@<retarget.npz>]") from None


__all__ = ["FRAME_SKIP", "HORIZON", "SUCCESS_STEPS", "TASKS", "Task", "YcbTask", "episode_success",
           "is_ycb_task", "make_task"]
