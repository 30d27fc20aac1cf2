"""``herd sweep``: one evolution parameter at a time, on the evaluation protocol."""

from __future__ import annotations

import json

import numpy as np
import pytest

import herd_core
from herd_core.assets import dapg_policy_path
from herd_core.cli import main as cli_main
from herd_core.evaluation import evaluate, rate_text, sweep_parameters, wilson_interval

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
    table = res.table().splitlines()
    assert table[1].split()[0] == "elbow_joint_range"  # most harmful first
    # 2 of 2 on the base robot; every row carries its Wilson interval over 2 episodes
    assert "success 100% (2 of 2, 95 % interval 34–100 %)" in table[0]
    assert all(row.endswith(("[0–66 %]", "[9–91 %]", "[34–100 %]")) for row in table[1:])


@needs_expert
def test_stochastic_sweep_rows_are_the_sampled_evaluations_of_their_robots(capsys):
    # each scene keeps evaluate's noise draws [seed, i] on every robot: a row differs from the
    # base only by its parameter
    policy = herd_core.load_dapg_policy(dapg_policy_path("door"))
    res = sweep_parameters(policy, "door", "sawyer", np.full(40, 0.2), 0.6,
                           parameters=("arm_length",), episodes=3, seed=5, workers=0,
                           deterministic=False)
    space = herd_core.evolution_space("sawyer")
    moved = np.full(40, 0.2)
    moved[space.names.index("arm_length")] = 0.6
    for row, alpha in enumerate((np.full(40, 0.2), moved)):
        ref = evaluate(policy, "door", "sawyer", alpha, episodes=3, seed=5, deterministic=False)
        np.testing.assert_array_equal(res.success_steps[row], ref.success_steps)
    mean = evaluate(policy, "door", "sawyer", moved, episodes=3, seed=5)
    assert not np.array_equal(res.success_steps[1], mean.success_steps)   # noise was played
    assert not res.deterministic and res.table().splitlines()[0].endswith("; sampled actions")
    args = ["sweep", "--task", "door", "--robot", "sawyer", "--policy",
            str(dapg_policy_path("door")), "--episodes", "1", "--workers", "0",
            "--parameters", "arm_length", "--json"]
    assert cli_main([*args, "--stochastic"]) == 0
    assert json.loads(capsys.readouterr().out)["stochastic"] is True
    assert cli_main(args) == 0
    assert json.loads(capsys.readouterr().out)["stochastic"] is False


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


@pytest.mark.parametrize(("successes", "episodes", "expected"), [
    (81, 263, (0.2553, 0.3662)), (15, 148, (0.0624, 0.1605)), (0, 20, (0.0, 0.1611)),
    (1, 29, (0.0061, 0.1718)), (10, 10, (0.7225, 1.0)),
])
def test_wilson_interval_matches_published_values(successes, episodes, expected):
    # the first four: Newcombe (1998), Statistics in Medicine 17:857, table II, method 3 (Wilson
    # score); 10 of 10 mirrors 0 of 10
    assert wilson_interval(successes, episodes) == pytest.approx(expected, abs=1e-4)
    lo, hi = wilson_interval(successes, episodes, confidence=0.99)
    assert lo <= expected[0] and hi >= expected[1]          # wider at higher confidence
    assert rate_text(16, 24) == "16 of 24, 95 % interval 47–82 %"


@pytest.mark.parametrize(("successes", "episodes", "confidence", "message"), [
    (1, 0, 0.95, "episodes must be at least 1"), (5, 4, 0.95, r"successes must be in \[0, 4\]"),
    (-1, 4, 0.95, "successes must be in"), (1, 4, 1.0, r"confidence must be in \(0, 1\)"),
])
def test_wilson_interval_refuses_bad_counts(successes, episodes, confidence, message):
    with pytest.raises(ValueError, match=message):
        wilson_interval(successes, episodes, confidence)
