"""The ADROIT arm kinematics of the end-effector controller against MuJoCo's own."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from herd_core.control import AdroitArmKinematics

_AXES = {"ARTx": ("slide", "1 0 0"), "ARTy": ("slide", "0 1 0"), "ARTz": ("slide", "0 0 1"),
         "ARRx": ("hinge", "1 0 0"), "ARRy": ("hinge", "0 1 0"), "ARRz": ("hinge", "0 0 1")}


def _arm_model(joints: tuple[str, ...]) -> mujoco.MjModel:
    xml = "".join(f'<joint name="{j}" type="{_AXES[j][0]}" axis="{_AXES[j][1]}"/>' for j in joints)
    return mujoco.MjModel.from_xml_string(
        f'<mujoco><worldbody><body name="forearm">{xml}<geom size="0.1"/></body></worldbody></mujoco>')


@pytest.mark.parametrize("joints", [("ARTx", "ARTy", "ARTz", "ARRx", "ARRy", "ARRz"),
                                    ("ARTz", "ARRx", "ARRy", "ARRz"), ("ARTy", "ARRx", "ARRy")])
def test_transform_and_coordinates_match_mujoco(joints):
    kin = AdroitArmKinematics(joints)
    m = _arm_model(joints)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform(-1.2, 1.2, size=len(joints))
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        p, r = kin.transform(q)
        np.testing.assert_allclose(p, d.xpos[1], atol=1e-12)
        np.testing.assert_allclose(r, d.xmat[1].reshape(3, 3), atol=1e-12)
        np.testing.assert_allclose(kin.coordinates(p, r), q, atol=1e-9)


def test_unknown_joint_is_refused():
    with pytest.raises(ValueError, match="not ADROIT arm joints"):
        AdroitArmKinematics(("ARTx", "elbow"))
