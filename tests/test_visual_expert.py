"""``herd expert --visual-demo``: reverse-curriculum runs on a small synthetic retargeted demo."""

from __future__ import annotations

import json

import numpy as np
import pytest

from herd_core.assets import shared_data_dir
from herd_core.expert import ExpertConfig, train_expert

pytestmark = pytest.mark.skipif(
    shared_data_dir() is None,
    reason="the YCB meshes are third-party reference data (../shared/data or HERD_DATA_DIR)")

MUSTARD = "ycb:006_mustard_bottle"


def _synthetic_demo(path, obj="006_mustard_bottle", frames=12):
    """The hand sliding forward while the bottle stands still out of its reach: the target is
    where the bottle already is, so every episode succeeds (the curriculum must walk back)."""
    from herd_core.demos.retarget import RetargetResult

    q = np.zeros((frames, 30))
    q[:, 1] = np.linspace(0.0, 0.1, frames)
    pose = np.zeros((frames, 7))
    pose[:, 3] = 1.0
    pose[:, :3] = [0.3, 0.25, 0.0849]
    zeros = np.zeros(frames)
    RetargetResult(hand_qpos=q, hand_qvel=np.zeros((frames, 30)), object_pose=pose,
                   object_vel=np.zeros((frames, 6)), world_from_frame=np.eye(4),
                   keypoint_error_mm=zeros, penetration_cm3=zeros,
                   penetration_cm3_without_penalty=zeros,
                   keypoint_error_mm_without_penalty=zeros, hand_qpos_without_penalty=q,
                   object_name=obj,
                   fps=30.0).save(path)
    return path


def _cfg(demo, **kw) -> ExpertConfig:
    base = dict(task=MUSTARD, robot="adroit", visual_demo=str(demo), iters=4, batch_episodes=3,
                horizon=30, eval_episodes=2, eval_every=1, workers=0, reward="sparse",
                curriculum_stage_frames=4, curriculum_bridge_stages=1,
                curriculum_advance=0.01, bc_epochs=1)
    base.update(kw)
    return ExpertConfig(**base)


@pytest.fixture
def _no_hold(monkeypatch):
    """Success without the hold condition: the synthetic bottle stands at its target out of
    the hand's reach, so that these tests exercise the curriculum's bookkeeping."""
    from herd_core.tasks.ycb import YcbTask

    monkeypatch.setattr(YcbTask, "held", lambda self, data: True)


@pytest.mark.usefixtures("_no_hold")
def test_run_keeps_its_states_and_walks_back(tmp_path):
    demo = _synthetic_demo(tmp_path / "demo.npz")
    res = train_expert(_cfg(demo, iters=6), tmp_path / "run")
    assert (tmp_path / "run" / "retarget.npz").is_file()
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    dapg = [r for r in lines if r["kind"] == "dapg"]
    # 3 demo stages of 4 frames, 1 bridge, then the task's reset; one successful batch each
    assert [r["curriculum_stage"] for r in dapg] == [0, 1, 2, 3, 4, 4]
    assert [r["curriculum_start"] for r in dapg[:3]] == [
        "demo frames 8-11 of 12", "demo frames 4-7 of 12", "demo frames 0-3 of 12"]
    assert all(r["batch_success_rate"] == 1.0 for r in dapg)
    # evaluations only from the task's own reset, i.e. once the curriculum got there
    assert [r["success_rate"] is not None for r in dapg] == [False] * 4 + [True] * 2
    assert res.success_rate == 1.0 and res.train_iters == 6
    # each passed stage keeps the policy after the iteration that passed it
    from herd_core.policy import GaussianMLPPolicy
    from herd_core.runs import RunDir

    phases = RunDir.open(tmp_path / "run").phases()
    assert [p["curriculum_stage"] for p in phases] == [0, 1, 2, 3]
    assert [p["passed_at_k"] for p in phases] == [0, 1, 2, 3]
    assert [p["sim_episodes"] for p in phases] == [dapg[k]["sim_episodes"] for k in range(4)]
    passed = GaussianMLPPolicy.load(tmp_path / "run" / "phases" / "0002.npz")
    assert passed.obs_dim == res.policy.obs_dim


@pytest.mark.usefixtures("_no_hold")
def test_resume_reproduces_the_uninterrupted_run(tmp_path):
    demo = _synthetic_demo(tmp_path / "demo.npz")
    full = train_expert(_cfg(demo), tmp_path / "full")
    train_expert(_cfg(demo, iters=2), tmp_path / "cut")
    resumed = train_expert(_cfg(demo), tmp_path / "cut", resume=True)
    for a, b in zip(full.policy.weights, resumed.policy.weights, strict=True):
        np.testing.assert_array_equal(a, b)
    assert full.sim_episodes == resumed.sim_episodes


@pytest.mark.usefixtures("_no_hold")
def test_resume_a_run_from_before_a_setting_existed(tmp_path):
    demo = _synthetic_demo(tmp_path / "demo.npz")
    full = train_expert(_cfg(demo), tmp_path / "full")
    train_expert(_cfg(demo, iters=2), tmp_path / "old")
    config = tmp_path / "old" / "config.json"
    saved = json.loads(config.read_text())
    del saved["curriculum_replay_recent"]          # as a run started before it was added
    config.write_text(json.dumps(saved))
    with pytest.raises(ValueError, match="curriculum_replay_recent"):
        train_expert(_cfg(demo, curriculum_replay_recent=3), tmp_path / "old", resume=True)
    resumed = train_expert(_cfg(demo), tmp_path / "old", resume=True)
    for a, b in zip(full.policy.weights, resumed.policy.weights, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.usefixtures("_no_hold")
def test_run_with_grip_refinement_keeps_the_refined_states(tmp_path, lifted_demo):
    from herd_core.demos.retarget import RetargetResult

    demo = lifted_demo
    train_expert(_cfg(demo, iters=1, grip_trials=1), tmp_path / "run")
    refined = RetargetResult.load(tmp_path / "run" / "grip.npz")
    report = json.loads((tmp_path / "run" / "grip.json").read_text())
    assert refined.hand_targets is not None and report["first_frame"] == 0  # 5 frames lead
    assert len(report["gripped_steps"]) == refined.length == 8
    assert report["ramp_weight"] == [None] * 8                # the segment starts at frame 0
    # a demonstration without a lift has no grasp to refine: refused, with the reason
    flat = _synthetic_demo(tmp_path / "flat.npz")
    with pytest.raises(ValueError, match="never rises"):
        train_expert(_cfg(flat, grip_trials=1), tmp_path / "flat")
    with pytest.raises(ValueError, match="grip_trials"):
        ExpertConfig(task="door", demos="x.pickle", grip_trials=1)


def test_bad_visual_inputs(tmp_path):
    demo = _synthetic_demo(tmp_path / "demo.npz")
    with pytest.raises(ValueError, match="ycb:<object>"):
        _cfg(demo, task="door")
    with pytest.raises(ValueError, match="not both"):
        _cfg(demo, demos="x.pickle")
    with pytest.raises(ValueError, match="--visual-demo"):
        ExpertConfig(task=MUSTARD, demos="x.pickle")
    with pytest.raises(FileNotFoundError):
        train_expert(_cfg(tmp_path / "missing.npz"), tmp_path / "a")
    banana = _synthetic_demo(tmp_path / "banana.npz", obj="011_banana")
    with pytest.raises(ValueError, match="011_banana"):
        train_expert(_cfg(banana), tmp_path / "b")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a retargeted"):
        train_expert(_cfg(tmp_path / "junk.npz"), tmp_path / "c")
