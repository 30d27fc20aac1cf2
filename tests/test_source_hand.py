"""The ADROIT hand alone (``robot="adroit"``): gym's scene, D = 0, the reference for α = 0."""

from __future__ import annotations

import numpy as np
import pytest

from herd_core.assets import dapg_policy_path
from herd_core.env import make_env

TASKS = ("door", "hammer", "relocate")


@pytest.mark.parametrize("task", TASKS)
def test_reset_matches_alpha0_of_each_assembly(task):
    hand = make_env(task, "adroit", seed=0)
    assert hand.space.dim == 0 and hand.alpha.shape == (0,)
    for robot in ("sawyer", "jaco"):
        env = make_env(task, robot, seed=0)
        for seed in (0, 7):
            a, info_a = hand.reset(seed=seed)
            b, info_b = env.reset(seed=seed)
            # same scene randomisation, same observation (the arm entries of the assembly are
            # the forearm pose read back as ADROIT arm coordinates: equal to ~1e-13)
            for key in info_a["scene"]:
                np.testing.assert_array_equal(info_a["scene"][key], info_b["scene"][key])
            np.testing.assert_allclose(a, b, atol=1e-9)


def test_bad_alpha_and_robot():
    hand = make_env("door", "adroit")
    hand.set_alpha([])
    with pytest.raises(ValueError, match="D = 0"):
        hand.set_alpha([0.0])
    with pytest.raises(ValueError, match="adroit"):
        make_env("door", "kuka")


@pytest.mark.parametrize("task", TASKS)
def test_dapg_experts_on_the_hand_alone(task):
    path = dapg_policy_path(task)
    if path is None:
        pytest.skip("the DAPG expert pickles are third-party reference data (../shared/data)")
    from herd_core import evaluate, load_dapg_policy

    result = evaluate(load_dapg_policy(path), task, "adroit", episodes=20)
    assert result.success_rate == 1.0
