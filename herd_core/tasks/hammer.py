"""Hammer: pick up the hammer and drive the nail into the board (``AdroitHandHammer-v1``)."""

from __future__ import annotations

import math

import mujoco
import numpy as np

from herd_core import mujoco_c
from herd_core.compiled import compiled
from herd_core.tasks.base import StepResult, Task, TaskKind, distance3, sparse_reward

NAIL_TOLERANCE = 0.01  # m between the nail head and its goal, as in gymnasium-robotics


class HammerTask(Task):
    name = "hammer"
    xml = "adroit_hammer.xml"
    arm_joints = ("ARRx", "ARRy")
    obs_dim = 46
    kind = TaskKind.HAMMER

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
        self.ids = np.array([self.nail_adr, obj_dof, self.obj_body, self.target_site,
                             self.tool_site, self.goal_site, self.nail_sensor, self.grasp_site])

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
        out = np.empty(self.obs_dim)
        observe(self.ids, data.qpos, data.qvel, data.xpos, data.xquat, data.site_xpos,
                data.sensordata, hand_q, out)
        return out

    def evaluate(self, model, data):
        success, dense = evaluate(self.ids, data.qvel, data.xpos, data.site_xpos)
        return StepResult(success=success, sparse=sparse_reward(success), dense=dense)


_EULER_EPS = float(np.finfo(np.float64).eps) * 4.0


@compiled
def _clip1(x):
    return min(max(x, -1.0), 1.0)


@compiled
def observe(ids, qpos, qvel, xpos, xquat, site_xpos, sensordata, hand_q, out):
    """gym's observation: hand qpos, nail, object velocity (clipped), palm, hammer position
    and orientation (gymnasium-robotics' ``rotations.quat2euler``), nail head, nail force."""
    obj_dof, obj, target = ids[1], ids[2], ids[3]
    n = hand_q.shape[0]
    out[:n] = hand_q
    out[n] = qpos[ids[0]]
    for i in range(6):
        out[n + 1 + i] = _clip1(qvel[obj_dof + i])
    mat = np.empty(9)
    mujoco_c.mju_quat2Mat(mat.ctypes, xquat[obj].ctypes)
    cy = math.hypot(mat[8], mat[5])
    if cy > _EULER_EPS:
        euler = (-math.atan2(mat[5], mat[8]), -math.atan2(-mat[2], cy), -math.atan2(mat[1], mat[0]))
    else:
        euler = (0.0, -math.atan2(-mat[2], cy), -math.atan2(-mat[3], mat[4]))
    for i in range(3):
        out[n + 7 + i] = site_xpos[ids[7], i]
        out[n + 10 + i] = xpos[obj, i]
        out[n + 13 + i] = euler[i]
        out[n + 16 + i] = site_xpos[target, i]
    out[n + 19] = _clip1(sensordata[ids[6]])


@compiled
def evaluate(ids, qvel, xpos, site_xpos):
    """(success, dense reward) as gymnasium-robotics computes them."""
    nail, goal = site_xpos[ids[3]], site_xpos[ids[5]]
    hammer, head, palm = xpos[ids[2]], site_xpos[ids[4]], site_xpos[ids[7]]
    dist = distance3(nail, goal)
    v2 = 0.0
    for i in range(qvel.shape[0]):
        v2 += qvel[i] * qvel[i]
    dense = 0.1 * distance3(palm, hammer)
    dense -= distance3(head, nail)
    dense -= 10.0 * dist
    dense -= 1e-2 * math.sqrt(v2)
    dense += 2.0 * (hammer[2] > 0.04 and head[2] > 0.04)
    dense += 25.0 * (dist < 0.02) + 75.0 * (dist < 0.01)
    return dist < NAIL_TOLERANCE, dense
