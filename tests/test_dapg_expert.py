"""``herd expert`` end to end on tiny budgets: errors, run folder, checkpoint, resume, other tasks."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from herd_core.cli import main as cli_main
from herd_core.demos.glove import load_glove_demos
from herd_core.expert import ExpertConfig, dapg_rewards, load_demos, train_expert
from herd_core.policy import GaussianMLPPolicy
from herd_core.runs import RunDir
from herd_core.sampler import Trajectory
from herd_core.transfer import load_policy

TIMING = ("wall_time", "sample_time", "update_time", "bc_time")


@pytest.fixture
def door_demos(shared_data: Path) -> Path:
    return shared_data / "hand_dapg" / "dapg" / "demonstrations" / "door-v0_demos.pickle"


def _no_timing(records: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in TIMING} for r in records]


def _tiny(demos: Path, **kw) -> ExpertConfig:
    base = dict(task="door", demos=str(demos), iters=2, batch_episodes=2, horizon=10,
                eval_episodes=2, eval_every=1, bc_epochs=1, workers=0, envs_per_worker=2)
    return ExpertConfig(**(base | kw))


def _synthetic_demos(path: Path, obs_dim: int, act_dim: int, n: int = 3, steps: int = 30) -> Path:
    """A demo file in the Hand Manipulation Suite format (numpy arrays in plain dicts)."""
    rng = np.random.default_rng(0)
    demos = [{"observations": rng.standard_normal((steps, obs_dim)),
              "actions": rng.uniform(-1.2, 1.2, (steps, act_dim)),
              "rewards": rng.standard_normal(steps),
              "init_state_dict": {"qpos": rng.standard_normal(33), "qvel": np.zeros(33)}}
             for _ in range(n)]
    path.write_bytes(pickle.dumps(demos, protocol=2))
    return path


# -- configuration and file errors, before any simulation ----------------------------------------
@pytest.mark.parametrize("changes, match", [
    (dict(lam0=-0.1), "lam0"), (dict(lam1=1.5), "lam1"), (dict(iters=-1), "iters"),
    (dict(batch_episodes=0), "batch_episodes"), (dict(step_size=0.0), "step_size"),
    (dict(reward="shaped"), "reward"), (dict(task="pen"), "task"), (dict(robot="ur5"), "robot"),
    (dict(bc_batch_size=0), "batch_size"), (dict(stop_success=1.5), "stop_success"),
    (dict(demo_scale="max"), "scale"), (dict(demos=""), "demonstration file")])
def test_config_validation(changes, match) -> None:
    with pytest.raises(ValueError, match=match):
        ExpertConfig(**({"demos": "x.pickle"} | changes))


def test_defaults_are_dapgs() -> None:
    cfg = ExpertConfig(demos="x.pickle")
    assert (cfg.lam0, cfg.lam1, cfg.demo_scale) == (0.1, 0.95, "max_advantage")    # DAPG paper
    assert (cfg.bc_epochs, cfg.bc_batch_size, cfg.bc_lr) == (5, 32, 1e-3)        # hand_dapg
    assert (cfg.batch_episodes, cfg.iters, cfg.step_size, cfg.gamma, cfg.gae_lambda) == \
        (200, 100, 0.05, 0.995, 0.97)
    assert cfg.policy_hidden == (32, 32) and cfg.reward == "dapg" and cfg.eval_episodes == 25


def test_cli_errors(tmp_path, door_demos, capsys) -> None:
    out = tmp_path / "o"
    base = ["expert", "--out", str(out), "--no-progress", "--workers", "0"]
    assert cli_main(base + ["--task", "door", "--demos", str(tmp_path / "nope.pickle")]) == 2
    assert "demonstration file not found" in capsys.readouterr().err
    assert cli_main(base + ["--task", "door"]) == 2
    assert "--demos PATH (a glove demonstration file) or --visual-demo PATH" in capsys.readouterr().err
    # door demonstrations offered for hammer: sizes do not match
    assert cli_main(base + ["--task", "hammer", "--demos", str(door_demos)]) == 2
    err = capsys.readouterr().err
    assert "expected (T, obs_dim) = (300, 46)" in err and "another task" in err
    for flag, value, match in (("--lam1", "1.5", "lam1"), ("--iters", "-1", "iters"),
                               ("--task", "pen", "unknown task")):
        args = base + ["--demos", str(door_demos)]
        args += [flag, value] if flag == "--task" else ["--task", "door", flag, value]
        assert cli_main(args) == 2
        assert match in capsys.readouterr().err
    assert not out.exists()           # nothing written by a refused run
    # resuming something that is not an expert run
    (tmp_path / "t").mkdir()
    (tmp_path / "t" / "config.json").write_text(json.dumps({"format": "herd-run-v1",
                                                            "task": "door"}))
    assert cli_main(["expert", "--task", "door", "--out", str(tmp_path / "t"), "--resume"]) == 2
    assert "not a herd expert run" in capsys.readouterr().err


def test_load_demos_errors(tmp_path, door_demos) -> None:
    with pytest.raises(FileNotFoundError, match="demonstration file not found"):
        load_demos("door", tmp_path / "missing.pickle")
    with pytest.raises(ValueError, match="relocate demonstrations need observations of size 39 "
                                         "and actions of size 30"):
        load_demos("relocate", door_demos)


# -- real runs ------------------------------------------------------------------------------------
def test_tiny_cli_run_writes_a_loadable_expert(tmp_path, door_demos, capsys) -> None:
    out = tmp_path / "expert"
    args = ["expert", "--task", "door", "--demos", str(door_demos), "--out", str(out),
            "--iters", "2", "--batch-episodes", "2", "--horizon", "10", "--eval-episodes", "1",
            "--eval-every", "1", "--bc-epochs", "1", "--workers", "0", "--no-progress"]
    assert cli_main(args) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["status"] == "done" and summary["dapg_iterations"] == 2
    # BC eval 1 + 2 iterations x (2 trajectories + 1 evaluation episode)
    assert summary["sim_episodes"] == 1 + 2 * 3 and summary["env_steps"] == 10 * 7
    metrics = RunDir(out).metrics()
    assert [m["kind"] for m in metrics] == ["bc", "dapg", "dapg"]
    assert metrics[0]["bc_mse_after"] < metrics[0]["bc_mse_before"]
    assert metrics[1]["demo_weight"] > metrics[2]["demo_weight"] * 0.95 ** 0.5 > 0
    result = json.loads((out / "result.json").read_text())
    assert result["dapg_iterations"] == 2
    policy = GaussianMLPPolicy.load(out / "policy.npz")
    assert (policy.obs_dim, policy.act_dim, policy.hidden_sizes) == (39, 28, (32, 32))
    assert policy.meta["dapg_iterations"] == 2
    bc = GaussianMLPPolicy.load(out / "bc_policy.npz")
    assert not np.array_equal(bc.weights[0], policy.weights[0])
    np.testing.assert_array_equal(bc.in_scale, policy.in_scale)   # normalisation fixed by BC
    # the project's consumers accept it: herd eval, and a transfer's --expert
    assert cli_main(["eval", "--task", "door", "--robot", "sawyer", "--policy",
                     str(out / "policy.npz"), "--episodes", "1", "--json"]) == 0
    assert len(json.loads(capsys.readouterr().out)["successes"]) == 1
    assert load_policy(out / "policy.npz").act_dim == 28
    assert cli_main(["transfer", "--task", "door", "--robot", "sawyer", "--method", "revolver",
                     "--expert", str(out / "policy.npz"), "--out", str(tmp_path / "tr"),
                     "--workers", "0", "--horizon", "10", "--batch-episodes", "2",
                     "--eval-episodes", "1", "--max-iters", "1", "--no-progress"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["train_iters"] == 1
    # a finished run refuses to be overwritten and refuses a changed setting on resume
    assert cli_main(args) == 2 and "not empty" in capsys.readouterr().err
    assert cli_main(args + ["--resume", "--lam0", "0.5"]) == 2
    assert "different settings (lam0)" in capsys.readouterr().err


def test_resume_equals_uninterrupted(tmp_path, door_demos, monkeypatch) -> None:
    cfg = _tiny(door_demos, iters=3, eval_every=2)
    full = train_expert(cfg, tmp_path / "full")
    ref = _no_timing(RunDir(tmp_path / "full").metrics())
    assert len(ref) == 4 and full.train_iters == 3
    # 1) a budget-limited run, extended on resume
    train_expert(cfg.replace(iters=1), tmp_path / "ext")
    ext = train_expert(cfg, tmp_path / "ext", resume=True)
    assert _no_timing(RunDir(tmp_path / "ext").metrics()) == ref
    # 2) killed between a step's metrics line and its commit (as kill -9 would)
    calls = {"n": 0}
    original = RunDir.save_checkpoint

    def flaky(self, *a, **kw):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt("killed")
        return original(self, *a, **kw)

    monkeypatch.setattr(RunDir, "save_checkpoint", flaky)
    with pytest.raises(KeyboardInterrupt):
        train_expert(cfg, tmp_path / "cut")
    monkeypatch.setattr(RunDir, "save_checkpoint", original)
    assert len(RunDir(tmp_path / "cut").metrics()) == 3      # one uncommitted line
    cut = train_expert(cfg, tmp_path / "cut", resume=True)
    assert _no_timing(RunDir(tmp_path / "cut").metrics()) == ref
    for res in (ext, cut):
        assert (res.sim_episodes, res.env_steps, res.train_iters) == \
            (full.sim_episodes, full.env_steps, full.train_iters)
        for a, b in zip(res.policy.weights + [res.policy.log_std],
                        full.policy.weights + [full.policy.log_std], strict=True):
            np.testing.assert_array_equal(a, b)
    # a changed demonstration file is refused
    changed = tmp_path / "changed.pickle"
    changed.write_bytes(door_demos.read_bytes())
    train_expert(cfg.replace(iters=0, demos=str(changed)), tmp_path / "sha")
    demos = [{"observations": d.observations, "actions": d.actions, "rewards": d.rewards,
              "init_state_dict": d.init_state}
             for d in load_glove_demos(door_demos, obs_dim=39, act_dim=28)]
    demos[0]["actions"] = demos[0]["actions"] * 0.5          # same sizes, other content
    changed.write_bytes(pickle.dumps(demos, protocol=2))
    with pytest.raises(ValueError, match="changed since the run started"):
        train_expert(cfg.replace(iters=1, demos=str(changed)), tmp_path / "sha", resume=True)


def test_other_tasks_by_path(tmp_path) -> None:
    """Hammer (46 -> 26) and relocate (39 -> 30) demonstrations in the same format."""
    hammer = _synthetic_demos(tmp_path / "hammer.pickle", 46, 26)
    relocate = _synthetic_demos(tmp_path / "relocate.pickle", 39, 30)
    assert len(load_demos("hammer", hammer)) == 3 and len(load_demos("relocate", relocate)) == 3
    with pytest.raises(ValueError, match="another task"):
        load_demos("door", relocate)                  # 39 observations, but 30 actions
    res = train_expert(ExpertConfig(task="hammer", demos=str(hammer), iters=1, batch_episodes=1,
                                    horizon=5, eval_episodes=1, bc_epochs=1, workers=0,
                                    envs_per_worker=1), tmp_path / "h")
    assert res.train_iters == 1 and res.policy.act_dim == 26
    assert GaussianMLPPolicy.load(tmp_path / "h" / "policy.npz").obs_dim == 46


def test_dapg_reward_is_the_v0_reward(door_demos) -> None:
    """The door demos store the -v0 reward: dapg_rewards reproduces it from their observations."""
    demos = load_glove_demos(door_demos, obs_dim=39, act_dim=28)
    for d in demos[:5]:
        obs = d.observations
        hinge = obs[1:, 28]
        # -v1 dense reward (herd_core.tasks.door) without its velocity term, on obs t+1
        dist = np.linalg.norm(obs[1:, 35:38], axis=1)
        dense_v1 = 0.1 * dist - 0.1 * (hinge - 1.57) ** 2 + 2.0 * (hinge > 0.2) \
            + 8.0 * (hinge > 1.0) + 10.0 * (hinge > 1.35)
        steps = len(dense_v1)
        path = Trajectory(obs=obs[:steps], act=d.actions[:steps], rewards=dense_v1,
                          sparse_rewards=np.zeros(steps), dense_rewards=dense_v1,
                          success=np.zeros(steps, bool), last_obs=obs[steps],
                          terminated=False, alpha=np.zeros(1), seed=0)
        np.testing.assert_allclose(dapg_rewards("door", path), d.rewards[:steps], atol=0.01)
