"""Where the explorer and the recordings first look: at the hand and what the task is about.

The view is from in front of the hand, to one side and above, on the side away from the
robot arm's base: from the base's side, or close in, the arm's links fill the frame (the
door recordings once looked at the palm from 0.47 m and showed mostly Sawyer links and
the back of the door frame).
"""

from __future__ import annotations

import numpy as np

from herd_core.assembly.build import ROBOT_BASE

# From the look-at point toward the camera, in the Adroit scenes' frame (the hand reaches
# along +y toward the task, the robot bases sit at -y); mirrored in x when the robot's base
# is on the +x side (Sawyer in the hammer scene).
VIEW_DIRECTION = np.array([0.85, -0.25, 0.40])
MIN_DISTANCE = 0.9      # m: the hand, the task and the robot's last links all in view
SPAN_FACTOR = 2.2       # distance per metre between the palm and the task's focus
BASE_SIDE_MARGIN = 0.4  # m: a base this far to +x of the hand puts its arm in the +x view


def robot_base_pos(env) -> np.ndarray | None:
    """World position of the robot arm's base, None for the ADROIT hand alone."""
    if env.evolvable.assembly is None:
        return None
    return np.asarray(env.data.xpos[env.model.body(ROBOT_BASE).id], dtype=np.float64)


def task_view(env) -> tuple[np.ndarray, np.ndarray]:
    """(camera position, look-at point) for a :class:`herd_core.env.HerdEnv` as it is now:
    looking at the middle between the palm and the task's focus, far enough to see both."""
    palm = np.asarray(env.task.palm_pos(env.data), dtype=np.float64)
    focus = np.asarray(env.task.focus_pos(env.data), dtype=np.float64)
    look_at = 0.5 * (palm + focus)
    distance = max(MIN_DISTANCE, SPAN_FACTOR * float(np.linalg.norm(focus - palm)))
    direction = VIEW_DIRECTION / np.linalg.norm(VIEW_DIRECTION)
    base = robot_base_pos(env)
    if base is not None and base[0] > look_at[0] + BASE_SIDE_MARGIN:
        direction = direction * np.array([-1.0, 1.0, 1.0])
    return look_at + distance * direction, look_at


def aim_initial_camera(server, env) -> np.ndarray:
    """Set ``server.initial_camera`` (new clients, "reset view", recordings) to
    :func:`task_view`; returns the look-at point."""
    position, look_at = task_view(env)
    server.initial_camera.look_at = tuple(look_at)
    server.initial_camera.position = tuple(position)
    return look_at
