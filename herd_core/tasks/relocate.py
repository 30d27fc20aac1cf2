"""Relocate: pick up the ball and carry it to the target (``AdroitHandRelocate-v1``)."""

from __future__ import annotations

import mujoco
import numpy as np

from herd_core.compiled import compiled
from herd_core.tasks.base import StepResult, Task, TaskKind, distance3, sparse_reward

TARGET_TOLERANCE = 0.1  # m between ball and target, as in gymnasium-robotics


class RelocateTask(Task):
    name = "relocate"
    xml = "adroit_relocate.xml"
    arm_joints = ("ARTx", "ARTy", "ARTz", "ARRx", "ARRy", "ARRz")
    obs_dim = 39
    kind = TaskKind.RELOCATE

    def _bind(self, model: mujoco.MjModel) -> None:
        self.obj_body = self._body("Object")
        self.target_site = self._site("target")
        self.ids = np.array([self.obj_body, self.grasp_site, self.target_site])

    def randomize(self, model, rng):
        obj = model.body_pos[self.obj_body].copy()
        target = model.site_pos[self.target_site].copy()
        obj[0] = rng.uniform(-0.15, 0.15)
        obj[1] = rng.uniform(-0.15, 0.3)
        target[0] = rng.uniform(-0.2, 0.2)
        target[1] = rng.uniform(-0.2, 0.2)
        target[2] = rng.uniform(0.15, 0.35)
        scene = {"obj_pos": obj, "target_pos": target}
        self.set_scene(model, scene)
        return scene

    def set_scene(self, model, scene):
        model.body_pos[self.obj_body] = scene["obj_pos"]
        model.site_pos[self.target_site] = scene["target_pos"]

    def read_scene(self, model):
        return {"obj_pos": model.body_pos[self.obj_body].copy(),
                "target_pos": model.site_pos[self.target_site].copy()}

    def focus_pos(self, data):
        return data.xpos[self.obj_body]

    def observe(self, model, data, hand_q):
        out = np.empty(self.obs_dim)
        observe(self.ids, data.xpos, data.site_xpos, hand_q, out)
        return out

    def positions(self, data) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """Object, palm, target positions and the object's distance to the target."""
        obj = data.xpos[self.obj_body]
        target = data.site_xpos[self.target_site]
        return obj, data.site_xpos[self.grasp_site], target, float(np.linalg.norm(obj - target))

    def evaluate(self, model, data):
        success, dense = evaluate(self.ids, data.xpos, data.site_xpos)
        return StepResult(success=success, sparse=sparse_reward(success), dense=dense)


@compiled
def observe(ids, xpos, site_xpos, hand_q, out):
    """gym's observation: hand qpos, palm - object, palm - target, object - target."""
    obj, palm, target = ids[0], ids[1], ids[2]
    n = hand_q.shape[0]
    out[:n] = hand_q
    for i in range(3):
        out[n + i] = site_xpos[palm, i] - xpos[obj, i]
        out[n + 3 + i] = site_xpos[palm, i] - site_xpos[target, i]
        out[n + 6 + i] = xpos[obj, i] - site_xpos[target, i]


@compiled
def evaluate(ids, xpos, site_xpos):
    """(success, dense reward) as gymnasium-robotics computes them."""
    obj, palm, target = xpos[ids[0]], site_xpos[ids[1]], site_xpos[ids[2]]
    dist = distance3(obj, target)
    dense = 0.1 * distance3(palm, obj)
    if obj[2] > 0.04:
        dense += 1.0 - 0.5 * distance3(palm, target) - 0.5 * dist
    dense += 10.0 * (dist < 0.1) + 20.0 * (dist < 0.05)
    return dist < TARGET_TOLERANCE, dense
