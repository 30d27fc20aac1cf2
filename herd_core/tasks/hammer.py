"""Hammer: pick up the hammer and drive the nail into the board (``AdroitHandHammer-v1``)."""

from __future__ import annotations

import mujoco
import numpy as np

from herd_core.tasks.base import StepResult, Task, sparse_reward

NAIL_TOLERANCE = 0.01  # m between the nail head and its goal, as in gymnasium-robotics


def quat2euler(quat: np.ndarray) -> np.ndarray:
    """The hammer's orientation as gymnasium-robotics observes it (its ``rotations.quat2euler``).

    Written out here because importing gymnasium_robotics prints a warning on every process.
    """
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, dtype=np.float64))
    m = mat.reshape(3, 3)
    cy = np.hypot(m[2, 2], m[1, 2])
    if cy > np.finfo(np.float64).eps * 4.0:
        return np.array([-np.arctan2(m[1, 2], m[2, 2]), -np.arctan2(-m[0, 2], cy),
                         -np.arctan2(m[0, 1], m[0, 0])])
    return np.array([0.0, -np.arctan2(-m[0, 2], cy), -np.arctan2(-m[1, 0], m[1, 1])])


class HammerTask(Task):
    name = "hammer"
    xml = "adroit_hammer.xml"
    arm_joints = ("ARRx", "ARRy")
    obs_dim = 46

    def _bind(self, model: mujoco.MjModel) -> None:
        self.nail_adr = int(model.jnt_qposadr[self._jnt("nail_dir")])
        obj_dof = int(model.jnt_dofadr[self._jnt("OBJTx")])
        self.obj_dofs = np.arange(obj_dof, obj_dof + 6)
        self.obj_body = self._body("Object")
        self.board_body = self._body("nail_board")
        self.target_site = self._site("S_target")
        self.tool_site = self._site("tool")
        self.goal_site = self._site("nail_goal")
        sensor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, "S_nail")
        self.nail_sensor = int(model.sensor_adr[sensor])

    def randomize(self, model, rng):
        pos = model.body_pos[self.board_body].copy()
        pos[2] = rng.uniform(0.1, 0.25)
        scene = {"board_pos": pos}
        self.set_scene(model, scene)
        return scene

    def set_scene(self, model, scene):
        model.body_pos[self.board_body] = scene["board_pos"]

    def read_scene(self, model):
        return {"board_pos": model.body_pos[self.board_body].copy()}

    def focus_pos(self, data):
        return data.site_xpos[self.target_site]   # the nail

    def observe(self, model, data, hand_q):
        return np.concatenate([
            hand_q, [data.qpos[self.nail_adr]],
            np.clip(data.qvel[self.obj_dofs], -1.0, 1.0),
            data.site_xpos[self.grasp_site],
            data.xpos[self.obj_body],
            quat2euler(data.xquat[self.obj_body]),
            data.site_xpos[self.target_site],
            [np.clip(data.sensordata[self.nail_sensor], -1.0, 1.0)],
        ])

    def evaluate(self, model, data):
        nail = data.site_xpos[self.target_site]
        goal = data.site_xpos[self.goal_site]
        dist = float(np.linalg.norm(nail - goal))
        success = dist < NAIL_TOLERANCE
        hammer = data.xpos[self.obj_body]
        head = data.site_xpos[self.tool_site]
        palm = data.site_xpos[self.grasp_site]
        dense = 0.1 * float(np.linalg.norm(palm - hammer))
        dense -= float(np.linalg.norm(head - nail))
        dense -= 10.0 * dist
        dense -= 1e-2 * float(np.linalg.norm(data.qvel))
        dense += 2.0 * (hammer[2] > 0.04 and head[2] > 0.04)
        dense += 25.0 * (dist < 0.02) + 75.0 * (dist < 0.01)
        return StepResult(success=success, sparse=sparse_reward(success), dense=dense)
