"""Door: undo the latch and swing the door open (gymnasium-robotics ``AdroitHandDoor-v1``)."""

from __future__ import annotations

import math

import mujoco
import numpy as np

from herd_core.compiled import compiled
from herd_core.tasks.base import StepResult, Task, TaskKind, sparse_reward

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
    kind = TaskKind.DOOR

    def _bind(self, model: mujoco.MjModel) -> None:
        self.hinge_adr = int(model.jnt_qposadr[self._jnt("door_hinge")])
        self.latch_adr = int(model.jnt_qposadr[self._jnt("latch")])
        self.handle_site = self._site("S_handle")
        self.frame_body = self._body("frame")
        self.ids = np.array([self.hinge_adr, self.latch_adr, self.grasp_site, self.handle_site])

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
        out = np.empty(self.obs_dim)
        observe(self.ids, data.qpos, data.site_xpos, hand_q, out)
        return out

    def evaluate(self, model, data):
        success, dense = evaluate(self.ids, data.qpos, data.qvel, data.site_xpos)
        return StepResult(success=success, sparse=sparse_reward(success), dense=dense)


@compiled
def observe(ids, qpos, site_xpos, hand_q, out):
    """gym's observation: hand qpos without ARTz, latch, hinge, palm, handle, palm - handle,
    whether the door is open past 1 rad."""
    hinge, latch, palm, handle = ids[0], ids[1], ids[2], ids[3]
    n = hand_q.shape[0] - 1
    out[:n] = hand_q[1:]                  # gym drops ARTz: qpos[1:-2]
    out[n], out[n + 1] = qpos[latch], qpos[hinge]
    for i in range(3):
        out[n + 2 + i] = site_xpos[palm, i]
        out[n + 5 + i] = site_xpos[handle, i]
        out[n + 8 + i] = site_xpos[palm, i] - site_xpos[handle, i]
    out[n + 11] = 1.0 if qpos[hinge] > 1.0 else -1.0


@compiled
def evaluate(ids, qpos, qvel, site_xpos):
    """(success, dense reward): gymnasium-robotics 1.4.2's dense reward, term for term (sign
    of the distance included)."""
    hinge = qpos[ids[0]]
    gap2 = 0.0
    for i in range(3):
        g = site_xpos[ids[2], i] - site_xpos[ids[3], i]
        gap2 += g * g
    v2 = 0.0
    for i in range(qvel.shape[0]):
        v2 += qvel[i] * qvel[i]
    dense = 0.1 * math.sqrt(gap2)
    dense += -0.1 * (hinge - 1.57) ** 2
    dense += -1e-5 * v2
    dense += 2.0 * (hinge > 0.2) + 8.0 * (hinge > 1.0) + 10.0 * (hinge > 1.35)
    return hinge >= OPEN_ANGLE, dense
