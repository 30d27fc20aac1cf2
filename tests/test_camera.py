"""The first view of the explorer and of the recordings shows the hand and the task."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from app.camera import task_view
from herd_core import make_env
from herd_core.kinematics import is_below

TASKS = ("door", "hammer", "relocate")
ROBOTS = ("sawyer", "jaco")


def _subtree(model: mujoco.MjModel, root: int) -> set[int]:
    return {body for body in range(model.nbody) if is_below(model, body, root)}


def _first_body_hit(model, data, origin: np.ndarray, target: np.ndarray) -> int:
    direction = target - origin
    geom = np.zeros(1, dtype=np.int32)
    dist = mujoco.mj_ray(model, data, origin, direction / np.linalg.norm(direction),
                         None, 1, -1, geom)
    return -1 if dist < 0 else int(model.geom_bodyid[geom[0]])


def _focus_body(env) -> int:
    task, m = env.task, env.model
    if task.name == "door":
        return int(m.site_bodyid[task.handle_site])
    if task.name == "hammer":
        return int(m.site_bodyid[task.target_site])
    return int(task.obj_body)


@pytest.mark.parametrize("task", TASKS)
def test_first_view_sees_the_hand_and_the_task(task: str) -> None:
    """A ray from the camera to the task's focus (handle, nail, ball) reaches it first, and
    one to the palm reaches the hand (or, at α = 1, the gripper that replaced it), on both
    robots at α = 0, 0.5·1 and 1; the arm's links or the scene's furniture in between would
    make the view useless (the palm-centred view it replaced had the nail behind the board
    and the Sawyer's links filling the door recordings)."""
    hidden_hands = []
    for robot in ROBOTS:
        env = make_env(task, robot, seed=0)
        m, d = env.model, env.data
        hand = _subtree(m, m.body("forearm").id)
        focus_bodies = _subtree(m, _focus_body(env))
        for a in (0.0, 0.5, 1.0):
            env.set_alpha(np.full(env.space.dim, a))
            env.reset(seed=0)
            position, look_at = task_view(env)
            palm = np.asarray(env.task.palm_pos(d))
            focus = np.asarray(env.task.focus_pos(d))
            assert np.allclose(look_at, 0.5 * (palm + focus))
            assert np.linalg.norm(position - look_at) >= 0.9
            hit = _first_body_hit(m, d, position, focus)
            assert hit in focus_bodies, (robot, a, m.body(hit).name if hit >= 0 else None)
            if _first_body_hit(m, d, position, d.xpos[m.body("palm").id].copy()) not in hand:
                hidden_hands.append((robot, a))
    # Relocate on Jaco at α = 1: Jaco's third link covers the palm's centre (the gripper
    # itself stays in view); every other case sees the hand.
    allowed = [("jaco", 1.0)] if task == "relocate" else []
    assert hidden_hands == allowed
