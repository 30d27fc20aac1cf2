"""``herd sweep``: one evolution parameter at a time, on the evaluation protocol."""

from __future__ import annotations

import json

import numpy as np
import pytest

import herd_core
from herd_core.assets import dapg_policy_path
from herd_core.cli import main as cli_main
from herd_core.evaluation import evaluate, sweep_parameters

needs_expert = pytest.mark.skipif(
    dapg_policy_path("door") is None,
    reason="the DAPG door expert is third-party reference data (../shared/data or HERD_DATA_DIR)")


@needs_expert
def test_sweep_rows_are_the_evaluations_of_their_robots():
    policy = herd_core.load_dapg_policy(dapg_policy_path("door"))
    names = ("elbow_joint_range", "ff_shape")
    res = sweep_parameters(policy, "door", "sawyer", np.zeros(40), 0.5, parameters=names,
                           episodes=2, workers=0)
    space = herd_core.evolution_space("sawyer")
    assert res.names == names and res.success_steps.shape == (3, 2)
    for row, name in enumerate((None, *names)):
        alpha = np.zeros(40)
        if name is not None:
            alpha[space.names.index(name)] = 0.5
        ref = evaluate(policy, "door", "sawyer", alpha, episodes=2, seed=0)
        np.testing.assert_array_equal(res.success_steps[row], ref.success_steps)
    assert res.base_success == 1.0
    assert res.table().splitlines()[1].split()[0] == "elbow_joint_range"  # most harmful first


@needs_expert
def test_sweep_cli_json_and_bad_input(tmp_path, capsys):
    args = ["sweep", "--task", "door", "--robot", "sawyer", "--policy",
            str(dapg_policy_path("door")), "--episodes", "1", "--workers", "0"]
    assert cli_main([*args, "--parameters", "arm_length", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["success"]) == {"arm_length"} and out["value"] == 0.3
    for extra, message in ((["--parameters", "elbow"], "unknown evolution parameters"),
                           (["--value", "1.5"], "value must lie in"),
                           (["--base", "2"], "alpha must be"),
                           (["--episodes", "0"], "episodes must be")):
        assert cli_main([*args, *extra]) == 2
        assert message in capsys.readouterr().err
