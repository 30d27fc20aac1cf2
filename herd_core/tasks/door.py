"""Door: undo the latch and swing the door open (gymnasium-robotics ``AdroitHandDoor-v1``)."""

from __future__ import annotations

import math

import mujoco
import numpy as np

from herd_core.tasks.base import StepResult, Task, sparse_reward

OPEN_ANGLE = 1.35  # hinge angle (rad) counted as open, as in gymnasium-robotics
# For reports of how far an episode got: the latch's range is 0–1.8 rad, and past this the hand
# has clearly turned the handle; past DOOR_MOVED the door has started to swing (the dense
# reward's first bonus).
HANDLE_TURNED = 0.5
DOOR_MOVED = 0.2


class DoorTask(Task):
    name = "door"
    xml = "adroit_door.xml"
    arm_joints = ("ARTz", "ARRx", "ARRy", "ARRz")
    obs_dim = 39

    def _bind(self, model: mujoco.MjModel) -> None:
        self.hinge_adr = int(model.jnt_qposadr[self._jnt("door_hinge")])
        self.latch_adr = int(model.jnt_qposadr[self._jnt("latch")])
        self.handle_site = self._site("S_handle")
        self.frame_body = self._body("frame")

    def randomize(self, model, rng):
        # Same draws, same order as gymnasium-robotics' reset_model: x, y, z of the door frame.
        pos = np.array([rng.uniform(-0.3, -0.2), rng.uniform(0.25, 0.35), rng.uniform(0.252, 0.35)])
        scene = {"door_body_pos": pos}
        self.set_scene(model, scene)
        return scene

    def set_scene(self, model, scene):
        model.body_pos[self.frame_body] = scene["door_body_pos"]

    def read_scene(self, model):
        return {"door_body_pos": model.body_pos[self.frame_body].copy()}

    def focus_pos(self, data):
        return data.site_xpos[self.handle_site]

    def observe(self, model, data, hand_q):
        hinge = data.qpos[self.hinge_adr]
        palm = data.site_xpos[self.grasp_site]
        handle = data.site_xpos[self.handle_site]
        return np.concatenate([
            hand_q[1:],                       # gym drops ARTz: qpos[1:-2]
            [data.qpos[self.latch_adr], hinge],
            palm, handle, palm - handle,
            [1.0 if hinge > 1.0 else -1.0],
        ])

    def evaluate(self, model, data):
        hinge = float(data.qpos[self.hinge_adr])
        success = hinge >= OPEN_ANGLE
        gap = data.site_xpos[self.grasp_site] - data.site_xpos[self.handle_site]
        qvel = data.qvel
        # gymnasium-robotics 1.4.2's dense reward, term for term (sign of the distance included);
        # few numpy calls, since each one runs cold right after mj_step.
        dense = 0.1 * math.sqrt(float(gap @ gap))
        dense += -0.1 * (hinge - 1.57) ** 2
        dense += -1e-5 * float(qvel @ qvel)
        dense += 2.0 * (hinge > 0.2) + 8.0 * (hinge > 1.0) + 10.0 * (hinge > 1.35)
        return StepResult(success=success, sparse=sparse_reward(success), dense=dense)
