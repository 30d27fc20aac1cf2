"""The transfer loop: config validation, the Algorithm 1 branches (on a synthetic sampler),
tiny real runs on door/sawyer, exact accounting, resume after a kill, and the CLI."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from herd_core.cli import format_phase_rows, format_status, lagging_parameters
from herd_core.cli import main as cli_main
from herd_core.policy import GaussianMLPPolicy
from herd_core.runs import (
    RunDir,
    phase_table,
    phase_trend,
    progress_milestones,
    read_json,
    run_status,
)
from herd_core.sampler import Batch, Trajectory
from herd_core.transfer import TransferConfig, run

D, OBS, ACT = 40, 39, 28  # door / sawyer
TIMING = ("wall_time", "sample_time", "update_time")
REPO = Path(__file__).resolve().parent.parent


class FakeSampler:
    """Synthetic episodes, a pure function of (robot, seed): success with probability 0.75
    (so evaluations pass or fail by chance, deterministically), return growing with sum(α)
    (so the Jacobian points at the target). Counts what it simulates."""

    obs_dim, act_dim, alpha_dim = OBS, ACT, D

    def __init__(self) -> None:
        self.episodes = self.env_steps = 0
        self.closed = False

    def sample(self, policy, alphas, seeds, deterministic=False, reward="sparse", *,
               horizon=200) -> Batch:
        alphas = np.asarray(alphas, dtype=float)
        assert alphas.shape[1] == D and (alphas >= 0).all() and (alphas <= 1).all()
        paths = []
        for a, s in zip(alphas, seeds, strict=True):
            rng = np.random.default_rng([int(s)])
            obs = rng.standard_normal((horizon, OBS))
            act = policy.mean(obs)
            if not deterministic:
                act = act + np.exp(policy.log_std) * np.random.default_rng([1, int(s)]).standard_normal(act.shape)
            hit = rng.uniform() < 0.75
            success = np.zeros(horizon, bool)
            success[:26 if hit else 0] = True
            rew = np.where(success, 10.0, -0.1) + 0.01 * a.sum()
            paths.append(Trajectory(obs=obs, act=act, rewards=rew, sparse_rewards=rew,
                                    dense_rewards=rew, success=success,
                                    last_obs=rng.standard_normal(OBS), terminated=False,
                                    alpha=a, seed=int(s)))
        self.episodes += len(paths)
        self.env_steps += horizon * len(paths)
        return Batch(paths=paths, episodes=len(paths), env_steps=horizon * len(paths))

    def close(self) -> None:
        self.closed = True


@pytest.fixture
def npz_expert(tmp_path) -> Path:
    path = tmp_path / "expert.npz"
    GaussianMLPPolicy.random(OBS, ACT, seed=0, init_log_std=-1.0).save(path)
    return path


@pytest.fixture
def dapg_expert() -> Path:
    from herd_core.assets import dapg_policy_path

    path = dapg_policy_path("door")
    if path is None:
        pytest.skip("DAPG door expert not found (shared data)")
    return path


def _fake_cfg(expert, method="deps", **kw) -> TransferConfig:
    base = dict(method=method, expert=str(expert), xi=0.3, n_perturbations=D, horizon=30,
                batch_episodes=2, eval_episodes=24, eval_every=1, workers=0)
    return TransferConfig(**(base | kw))


def _no_timing(records):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in records]


def _refuse(_cfg):
    raise AssertionError("the sampler must not be started")


# -- validation ---------------------------------------------------------------------------------
@pytest.mark.parametrize("changes, match", [
    (dict(xi=0.0), "xi"), (dict(xi=-0.03), "xi"), (dict(q=0.0), "q must"), (dict(q=1.2), "q must"),
    (dict(method="sideways"), "unknown method"), (dict(lambda1=1.0), "lambda1"),
    (dict(batch_episodes=0), "batch_episodes"), (dict(horizon=201), "horizon"),
    (dict(reward="shaped"), "reward"), (dict(method="deps", expert=None), "expert"),
])
def test_config_validation(changes, match):
    with pytest.raises(ValueError, match=match):
        TransferConfig(**({"expert": "x.npz"} | changes))


def test_defaults_are_the_papers():
    c = TransferConfig(expert="x.npz")
    assert (c.xi, c.n_perturbations, c.lam, c.lambda1, c.q) == (0.03, 72, 1.0, 0.995, 0.667)
    assert (c.batch_episodes, c.horizon, c.step_size, c.gamma, c.gae_lambda) == \
        (12, 200, 1e-4, 0.995, 0.97)
    assert (c.target_success, c.eval_episodes, c.policy_hidden, c.value_hidden) == \
        (0.8, 24, (32, 32), (32, 32))
    assert TransferConfig.from_json(json.loads(json.dumps(c.to_json()))) == c


def test_errors_before_any_simulation(tmp_path, npz_expert):
    with pytest.raises(ValueError, match="n_perturbations = 39 < D = 40"):
        run(_fake_cfg(npz_expert, n_perturbations=39), tmp_path / "a", sampler_factory=_refuse)
    with pytest.raises(FileNotFoundError, match="not found"):
        run(_fake_cfg(tmp_path / "missing.pickle"), tmp_path / "b", sampler_factory=_refuse)
    assert not (tmp_path / "b").exists()
    # n < D is fine for methods that estimate no Jacobian
    run(_fake_cfg(npz_expert, method="revolver", n_perturbations=1, max_iters=0),
        sampler_factory=lambda c: FakeSampler())


def test_a_sampler_for_another_robot_is_refused_at_its_first_episode(npz_expert):
    class OtherRobot(FakeSampler):
        alpha_dim = D + 2

    made: list[FakeSampler] = []

    def factory(_cfg):
        made.append(OtherRobot())
        return made[-1]

    with pytest.raises(ValueError, match=r"sampler has \(D, obs, act\) = \(42, 39, 28\), the task "
                       r"and evolution space need \(40, 39, 28\)"):
        run(_fake_cfg(npz_expert, max_iters=5), sampler_factory=factory)
    assert len(made) == 1 and made[0].closed and made[0].episodes == 0


# -- the algorithm, on the synthetic sampler ----------------------------------------------------
def test_deps_follows_algorithm_1(tmp_path, npz_expert, capsys):
    fake = FakeSampler()
    res = run(_fake_cfg(npz_expert, max_iters=200), tmp_path / "r", sampler_factory=lambda c: fake)
    assert res.status == "done" and fake.closed
    np.testing.assert_array_equal(res.alpha, np.ones(D))
    runs = RunDir(tmp_path / "r")
    metrics, phases = runs.metrics(), runs.phases()
    kinds = [m["kind"] for m in metrics]
    assert kinds[0] == "check"
    assert "jacobian" in kinds and "train" in kinds and kinds[-1] == "final_confirm"
    # the end: an evaluation of 24 reached 0.8, then 96 fresh episodes confirmed it
    assert metrics[-1]["episodes"] == 96 and metrics[-1]["success_rate"] >= 0.8
    assert metrics[-2]["success_rate"] >= 0.8 and phases[-1]["final_success_rate"] == \
        metrics[-1]["success_rate"] == res.success_rate
    skipped = [p for p in phases if p.get("skipped")]
    trained = [p for p in phases if p.get("J") is not None]
    assert skipped and trained, "both branches of line 5 were taken"
    for p in trained:
        # l = J/|J| + λ(1-α)/|1-α|, rescaled to ξ (or the exact landing step on 1)
        a0, step, J = np.array(p["alpha_start"]), np.array(p["l"]), np.array(p["J"])
        if np.linalg.norm(1 - a0) > 0.3:
            d = J / np.linalg.norm(J) + (1 - a0) / np.linalg.norm(1 - a0)
            np.testing.assert_allclose(step, d / np.linalg.norm(d) * 0.3, atol=1e-12)
        np.testing.assert_allclose(p["alpha_end"], np.clip(a0 + step, 0, 1), atol=1e-12)
        assert len(p["jacobian_rho"]) == D + 1 and p["train_iters_used"] >= 1
    for a, b in zip(phases, phases[1:], strict=False):
        assert a["alpha_end"] == b["alpha_start"]
    # exact accounting: the loop's counters are the sampler's
    assert (res.sim_episodes, res.env_steps) == (fake.episodes, fake.env_steps)
    assert metrics[-1]["sim_episodes"] == res.sim_episodes
    assert res.train_iters == sum(k in ("train", "final_train") for k in kinds)
    assert res.steps == len(metrics)
    n_eval = sum(m["success_rate"] is not None for m in metrics)
    assert res.evaluations == n_eval
    result_json = (tmp_path / "r" / "result.json").read_bytes()
    assert json.loads(result_json)["status"] == "done"
    assert json.loads(result_json)["wall_time"] == pytest.approx(metrics[-1]["wall_time"], abs=5e-4)
    # resuming a finished run changes nothing on disk, its run time included, and simulates
    # nothing, so it starts no sampler
    again = run(_fake_cfg(npz_expert, max_iters=200), tmp_path / "r", resume=True,
                sampler_factory=_refuse)
    assert again.wall_time == res.wall_time and again.sim_episodes == res.sim_episodes
    assert (tmp_path / "r" / "result.json").read_bytes() == result_json
    assert GaussianMLPPolicy.load(tmp_path / "r" / "policy.npz").obs_dim == OBS
    st = run_status(tmp_path / "r")
    assert st.state == "finished" and st.pid is None and st.phases_done == res.phases
    assert RunDir(tmp_path / "r").latest_policy()[1] == "the final policy (policy.npz)"
    assert st.last == metrics[-1] and st.result is not None
    text = format_status(st)
    assert "deps on door / sawyer, seed 0: finished (α = 1, success" in text
    assert f"{res.sim_episodes:,} episodes)" in text and "group means: thumb 1.00" in text
    # the whole fake run is within the last hour of run time: ‖1 − α‖ went from √D to 0
    assert st.recent is not None
    hours = (metrics[-1]["wall_time"] - metrics[0]["wall_time"]) / 3600
    assert metrics[0]["alpha"] == [0.0] * D and metrics[-1]["alpha"] == [1.0] * D
    assert st.recent["distance"] * hours == pytest.approx(np.sqrt(D))
    assert "‖1 − α‖ down" in text and "at that pace" not in text
    # the phase table: one row per phase, the cosines of the step and of successive Jacobians
    rows = st.phase_rows
    assert [r["phase"] for r in rows] == [p["phase"] for p in phases]
    with_j = [i for i, p in enumerate(phases) if p.get("J") is not None]
    assert rows[with_j[0]]["jacobian_cos"] is None
    j0, j1 = (np.array(phases[i]["J"]) for i in with_j[:2])
    assert rows[with_j[1]]["jacobian_cos"] == pytest.approx(
        j0 @ j1 / np.linalg.norm(j0) / np.linalg.norm(j1))
    for r, p in zip(rows, phases, strict=True):
        a0, step = np.array(p["alpha_start"]), np.array(p["l"])
        if np.linalg.norm(1 - a0) > 0:
            assert r["step_cos"] == pytest.approx(
                step @ (1 - a0) / np.linalg.norm(step) / np.linalg.norm(1 - a0))
        assert r["skipped"] == bool(p.get("skipped"))
    # herd compare: a finished run reached every milestone; α = 1 on its last training stretch
    milestones = progress_milestones(metrics)
    assert milestones[-1] == {k: next(m for m in metrics if m["alpha_progress"] >= 1 - 1e-12)[k]
                              for k in ("sim_episodes", "train_iters", "wall_time", "phase")}
    assert cli_main(["compare", str(tmp_path / "r")]) == 0
    text = capsys.readouterr().out
    assert "deps, finished" in text and f"{res.sim_episodes:,} episodes" in text
    table = format_status(st, phases=2).splitlines()
    assert "cos(J,J₋₁)" in table[-3] and table[-1].split()[0] == str(phases[-1]["phase"])
    assert len(st.to_json(phases=2)["phase_table"]) == 2


class FlatSceneSampler(FakeSampler):
    """FakeSampler whose even-seeded scenes give every robot the same return (as a scene on
    which every nearby robot fails does), so a common-seed Jacobian sample of them is flat."""

    def sample(self, policy, alphas, seeds, *a, **kw) -> Batch:
        batch = super().sample(policy, alphas, seeds, *a, **kw)
        for p in batch.paths:
            if p.seed % 2 == 0:
                p.rewards = p.sparse_rewards = p.dense_rewards = np.where(p.success, 10.0, -0.1)
        return batch


@pytest.mark.parametrize("redraws", [0, 3])
def test_flat_jacobian_samples_are_drawn_again(tmp_path, npz_expert, redraws):
    fake = FlatSceneSampler()
    res = run(_fake_cfg(npz_expert, max_iters=200, jacobian_redraws=redraws), tmp_path / "r",
              sampler_factory=lambda c: fake)
    assert res.status == "done"
    assert (res.sim_episodes, res.env_steps) == (fake.episodes, fake.env_steps)
    metrics = RunDir(tmp_path / "r").metrics()
    jacobians = [p for p in RunDir(tmp_path / "r").phases() if p.get("J") is not None]
    draws = [p.get("jacobian_draws", 1) for p in jacobians]
    assert [m.get("jacobian_draws", 1) for m in metrics if m["kind"] == "jacobian"] == draws
    # every Jacobian step simulated its D+1 robots once per draw, evaluations 24 episodes,
    # the final confirmations 96
    confirms = sum(m["kind"] == "final_confirm" for m in metrics)
    assert confirms >= 1
    assert res.sim_episodes == (2 * res.train_iters + 24 * (res.evaluations - confirms)
                                + 96 * confirms + (D + 1) * sum(draws))
    flat = [p for p in jacobians if np.ptp(p["jacobian_rho"]) == 0]
    for p, n in zip(jacobians, draws, strict=True):
        J = np.array(p["J"])
        if np.ptp(p["jacobian_rho"]) == 0:
            assert not J.any() and n == redraws + 1     # flat after every allowed draw
        else:                                            # averaging flat draws keeps J's direction
            assert J @ np.ones(D) / np.linalg.norm(J) / np.sqrt(D) == pytest.approx(1)
            assert n == 1 or redraws > 0
    rows = phase_table(RunDir(tmp_path / "r").phases())
    assert sum(r["jacobian_zero"] for r in rows) == len(flat)
    assert sum("J = 0" in line for line in format_phase_rows(rows)) == len(flat)
    assert f"Jacobians: {len(jacobians)} estimated, {len(flat)} of them 0" in \
        format_status(run_status(tmp_path / "r"))
    if redraws == 0:
        assert flat and set(draws) == {1}, "the seeds of this run do give flat samples"
        assert "jacobian_draws" not in metrics[0] | jacobians[0]   # the old records, unchanged
    else:
        assert max(draws) > 1 and len(flat) < sum(n > 1 for n in draws)
    with pytest.raises(ValueError, match="jacobian_redraws"):
        _fake_cfg(npz_expert, jacobian_redraws=-1)


def test_status_of_a_new_run_and_of_other_folders(tmp_path, capsys):
    RunDir.create(tmp_path / "new", {"task": "door", "robot": "sawyer", "method": "deps",
                                     "seed": 0, "alpha_dim": D})
    st = run_status(tmp_path / "new")
    assert (st.state, st.last, st.idle_s, st.recent) == ("not started", None, None, None)
    assert "no step recorded yet" in format_status(st)
    # a herd expert run shares the folder format but has no α
    expert = RunDir.create(tmp_path / "expert", {"kind": "herd-expert-v1", "task": "door",
                                                 "robot": "adroit", "seed": 3})
    for k in range(3):
        expert.append_metric({"step": k, "kind": "dapg", "curriculum_stage": k,
                              "curriculum_start": f"demo frames {9 - k}-{10 - k} of 10",
                              "stage_success_rate": 0.5, "success_rate": 0.25 * k,
                              "sim_episodes": 10 * (k + 1), "env_steps": 2000 * (k + 1),
                              "train_iters": k + 1, "evaluations": k + 1,
                              "wall_time": 60.0 * (k + 1)})
    text = format_status(run_status(tmp_path / "expert"))
    assert "expert on door / adroit, seed 3: stopped" in text
    assert "curriculum stage 2 (episodes start at demo frames 7-8 of 10)" in text
    assert "last evaluation: success 0.500 (dapg" in text and "3 NPG iterations" in text
    assert "per hour of run time: 60 iterations, 600 episodes\n" in text + "\n"
    assert "α" not in text
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "config.json").write_text('{"format": "something-else"}')
    for folder, message in (("other", "not a herd run"), ("absent", "no config.json")):
        assert cli_main(["status", str(tmp_path / "new"), str(tmp_path / folder)]) == 2
        assert message in capsys.readouterr().err


def test_revolver_steps_uniformly(npz_expert, tmp_path):
    fake = FakeSampler()
    res = run(_fake_cfg(npz_expert, method="revolver", revolver_step="scalar", xi=0.25,
                        max_iters=300), None, sampler_factory=lambda c: fake)
    assert res.status == "done"
    assert res.phases == 4 + 1  # a = 0.25, 0.5, 0.75, 1, then the final phase at 1
    assert res.train_iters >= 4
    assert (res.sim_episodes, res.env_steps) == (fake.episodes, fake.env_steps)
    # the default: steps of ‖Δα‖ = ξ along the diagonal, the last one landing on 1
    assert TransferConfig.__dataclass_fields__["revolver_step"].default == "l2"
    res = run(_fake_cfg(npz_expert, method="revolver", xi=0.45, max_iters=600), tmp_path / "l2",
              sampler_factory=lambda c: FakeSampler())
    assert res.status == "done" and res.phases == 15 + 1   # ‖1‖ = √40 = 6.32 = 14.05 ξ
    ends = [np.asarray(p["alpha_end"]) for p in RunDir(tmp_path / "l2").phases()[:15]]
    assert np.allclose([e[0] for e in ends], [*(0.45 * np.arange(1, 15) / np.sqrt(D)), 1.0])
    assert all(np.ptp(e) == 0 for e in ends)


def test_scratch_trains_on_the_target(tmp_path):
    seen = []

    class Spy(FakeSampler):
        def sample(self, policy, alphas, *a, **kw):
            seen.append(np.asarray(alphas))
            return super().sample(policy, alphas, *a, **kw)

    res = run(TransferConfig(method="scratch", horizon=10, batch_episodes=2, eval_every=1,
                             max_iters=5, workers=0), tmp_path / "s", sampler_factory=lambda c: Spy())
    assert res.train_iters >= 1
    assert all((a == 1).all() for a in seen)


def test_resume_equals_uninterrupted(tmp_path, npz_expert, monkeypatch):
    cfg = _fake_cfg(npz_expert, max_iters=12)
    full = run(cfg, tmp_path / "full", sampler_factory=lambda c: FakeSampler())
    ref = _no_timing(RunDir(tmp_path / "full").metrics())
    # 1) a budget-limited run, extended
    run(cfg.replace(max_iters=5), tmp_path / "ext", sampler_factory=lambda c: FakeSampler())
    run(cfg, tmp_path / "ext", resume=True, sampler_factory=lambda c: FakeSampler())
    assert _no_timing(RunDir(tmp_path / "ext").metrics()) == ref
    # 2) a crash between a step's metrics line and its commit: the line is dropped and redone
    calls = {"n": 0}
    original = RunDir.save_checkpoint

    def flaky(self, *a, **kw):
        calls["n"] += 1
        if calls["n"] == 7:
            raise KeyboardInterrupt("killed")
        return original(self, *a, **kw)

    monkeypatch.setattr(RunDir, "save_checkpoint", flaky)
    with pytest.raises(KeyboardInterrupt):
        run(cfg, tmp_path / "crash", sampler_factory=lambda c: FakeSampler())
    monkeypatch.setattr(RunDir, "save_checkpoint", original)
    assert len(RunDir(tmp_path / "crash").metrics()) == 7   # one uncommitted line
    res = run(cfg, tmp_path / "crash", resume=True, sampler_factory=lambda c: FakeSampler())
    assert _no_timing(RunDir(tmp_path / "crash").metrics()) == ref
    assert (res.sim_episodes, res.env_steps, res.train_iters) == \
        (full.sim_episodes, full.env_steps, full.train_iters)


def test_resume_refuses_another_run(tmp_path, npz_expert):
    run(_fake_cfg(npz_expert, max_iters=1), tmp_path / "r", sampler_factory=lambda c: FakeSampler())
    for change in (dict(method="revolver"), dict(task="hammer"), dict(robot="jaco"),
                   dict(seed=5), dict(xi=0.1)):
        with pytest.raises(ValueError, match="different"):
            run(_fake_cfg(npz_expert, max_iters=1).replace(**change), tmp_path / "r",
                resume=True, sampler_factory=_refuse)
    with pytest.raises(FileExistsError):
        run(_fake_cfg(npz_expert), tmp_path / "r", sampler_factory=_refuse)
    # A refused resume must not touch the live run's files: its temp files may be writes in
    # flight (a resume that cleaned up before taking the lock deleted them).
    live = [tmp_path / "r" / ".state.json.tmp", tmp_path / "r" / "checkpoint" / ".p.npz.partial"]
    with RunDir(tmp_path / "r").lock():
        for f in live:
            f.write_text("being written")
        with pytest.raises(RuntimeError, match="in use"):
            run(_fake_cfg(npz_expert, max_iters=2), tmp_path / "r", resume=True,
                sampler_factory=_refuse)
        assert all(f.is_file() for f in live)
    # ... and once nobody holds the folder they are what a kill left behind: the resume
    # removes them before it writes anything
    run(_fake_cfg(npz_expert, max_iters=2), tmp_path / "r", resume=True,
        sampler_factory=lambda c: FakeSampler())
    assert not any(f.exists() for f in live)


# -- real simulation: tiny runs on door / sawyer ------------------------------------------------
def _tiny(expert, method, **kw) -> TransferConfig:
    base = dict(method=method, expert=str(expert), horizon=20, batch_episodes=2,
                n_perturbations=D, eval_episodes=2, max_iters=2, workers=0, envs_per_worker=2)
    return TransferConfig(**(base | kw))


@pytest.mark.parametrize("method", ["revolver", "deps"])
def test_tiny_real_run(tmp_path, dapg_expert, method):
    res = run(_tiny(dapg_expert, method), tmp_path / method)
    metrics = RunDir(tmp_path / method).metrics()
    assert res.status == "max_iters" and res.train_iters == 2
    assert res.env_steps == 20 * res.sim_episodes       # every episode runs the full horizon
    expected = 2 * 2 + 2 * res.evaluations + (D + 1) * sum(m["kind"] == "jacobian" for m in metrics)
    assert res.sim_episodes == expected == metrics[-1]["sim_episodes"]
    cfg = json.loads((tmp_path / method / "config.json").read_text())
    assert cfg["method"] == method and cfg["alpha_dim"] == D and cfg["xi"] == 0.03


_DRIVER = textwrap.dedent("""
    import json, sys, warnings
    warnings.filterwarnings("ignore")
    import torch
    torch.set_num_threads(1)   # same thread count in every process: same floating point
    from herd_core.sampler import Sampler
    from herd_core.transfer import TransferConfig, run

    def factory(cfg):
        s = Sampler(cfg.task, cfg.robot, workers=cfg.workers, seed=cfg.seed, envs_per_worker=2)
        with open(sys.argv[3], "a") as f:
            f.write(" ".join(str(p.pid) for p in s._procs) + "\\n")
        return s

    if __name__ == "__main__":
        cfg = TransferConfig.from_json(json.loads(sys.argv[1]))
        run(cfg, sys.argv[2], resume=True, sampler_factory=factory)
""")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    state = Path(f"/proc/{pid}/stat").read_text().split()[2] if Path(f"/proc/{pid}").exists() else "X"
    return state not in ("Z", "X")


def test_resume_after_sigkill(tmp_path, dapg_expert):
    """Kill -9 a real run mid-way, resume it: metrics.jsonl equals an uninterrupted run's."""
    driver = tmp_path / "driver.py"
    driver.write_text(_DRIVER)
    cfg = _tiny(dapg_expert, "deps", horizon=10, max_iters=6, eval_every=2)
    env = dict(os.environ, PYTHONPATH=str(REPO))

    def launch(out, pids, workers):
        # workers is a runtime setting: the killed run has a worker process (to check that
        # it dies with its parent), the others run in-process, which is quicker to start
        args = [json.dumps(cfg.replace(workers=workers).to_json()), str(out), str(pids)]
        return subprocess.Popen([sys.executable, str(driver), *args], env=env, cwd=tmp_path,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)

    t0 = time.monotonic()
    ref = launch(tmp_path / "ref", tmp_path / "ref.pids", 0)
    victim = launch(tmp_path / "cut", tmp_path / "cut.pids", 1)
    metrics = tmp_path / "cut" / "metrics.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and victim.poll() is None:
        if metrics.exists() and metrics.read_bytes().count(b"\n") >= 3:
            break
        time.sleep(0.005)
    assert victim.poll() is None, "the run finished before it could be killed"
    victim.send_signal(signal.SIGKILL)
    victim.wait()
    assert not (tmp_path / "cut" / "result.json").exists()
    workers = [int(p) for p in (tmp_path / "cut.pids").read_text().split()]
    deadline = time.monotonic() + 15
    while any(_alive(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(_alive(p) for p in workers), "sampler workers outlived their parent"
    t1 = time.monotonic()
    resumed = launch(tmp_path / "cut", tmp_path / "cut.pids", 0)
    assert resumed.wait(180) == 0, resumed.stderr.read().decode()
    assert ref.wait(180) == 0, ref.stderr.read().decode()
    a = _no_timing(RunDir(tmp_path / "ref").metrics())
    b = _no_timing(RunDir(tmp_path / "cut").metrics())
    assert len(a) >= 6 and a == b
    print(f"kill after {t1 - t0:.1f} s, total {time.monotonic() - t0:.1f} s")


# -- CLI ------------------------------------------------------------------------------------------
def test_cli_errors_before_simulating(tmp_path, capsys):
    rc = cli_main(["transfer", "--task", "door", "--robot", "sawyer", "--method", "deps",
                   "--expert", str(tmp_path / "nope.pickle"), "--out", str(tmp_path / "o")])
    assert rc == 2 and "expert policy not found" in capsys.readouterr().err
    rc = cli_main(["transfer", "--task", "door", "--robot", "sawyer", "--method", "revolver",
                   "--out", str(tmp_path / "o")])
    assert rc == 2 and "needs --expert" in capsys.readouterr().err
    rc = cli_main(["transfer", "--task", "door", "--robot", "sawyer", "--method", "scratch",
                   "--q", "1.5", "--out", str(tmp_path / "o")])
    assert rc == 2 and "q must" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_cli_transfer_ctrl_c_is_a_pause(tmp_path, dapg_expert, capsys, monkeypatch):
    """Ctrl-C during a transfer: a one-line note with the command that resumes it, exit 130,
    and the iterations done so far kept."""
    import herd_core.cli as cli

    out = tmp_path / "run"
    calls = []

    def interrupt_on_second_record(self, record):
        calls.append(record["train_iters"])
        if len(calls) == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(cli._Progress, "__call__", interrupt_on_second_record)
    args = ["transfer", "--task", "door", "--robot", "sawyer", "--method", "revolver",
            "--expert", str(dapg_expert), "--out", str(out), "--workers", "0",
            "--horizon", "10", "--batch-episodes", "2", "--eval-episodes", "1", "--no-progress"]
    assert cli_main(args + ["--max-iters", "5"]) == 130
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.strip().splitlines()[-1] == (
        f"interrupted; {out} keeps every complete iteration. Resume with: "
        f"herd transfer --out {out} --resume")
    kept = len(RunDir(out).metrics())
    assert kept >= 1
    monkeypatch.undo()
    assert cli_main(["transfer", "--out", str(out), "--resume", "--workers", "0",
                     "--no-progress"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["train_iters"] == 5

def test_cli_transfer_resume_and_eval(tmp_path, dapg_expert, capsys):
    out = tmp_path / "run"
    args = ["transfer", "--task", "door", "--robot", "sawyer", "--method", "revolver",
            "--expert", str(dapg_expert), "--out", str(out), "--workers", "0",
            "--horizon", "10", "--batch-episodes", "2", "--eval-episodes", "1", "--no-progress"]
    assert cli_main(args + ["--max-iters", "1"]) == 0
    first = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert first["status"] == "max_iters" and first["train_iters"] == 1
    # resume: the run's own settings come back; only the budget changes
    assert cli_main(["transfer", "--task", "door", "--robot", "sawyer", "--method", "revolver",
                     "--out", str(out), "--resume", "--workers", "0", "--max-iters", "2",
                     "--no-progress"]) == 0
    second = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert second["train_iters"] == 2 and len(RunDir(out).metrics()) == 2
    assert cli_main(["transfer", "--task", "door", "--robot", "sawyer", "--method", "deps",
                     "--out", str(out), "--resume"]) == 2
    assert "different run" in capsys.readouterr().err
    # the folder alone is enough to resume: task, robot, method and settings come from the run
    assert cli_main(["transfer", "--out", str(out), "--resume", "--workers", "0",
                     "--max-iters", "3", "--no-progress"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["train_iters"] == 3
    assert cli_main(["transfer", "--out", str(tmp_path / "none"), "--resume"]) == 2
    err = capsys.readouterr().err
    assert "--task, --robot, --method are required" in err and "holds no run" in err
    assert not (tmp_path / "none").exists()
    # herd status: stopped by the budget, then the same folder while a transfer holds its lock
    assert cli_main(["status", str(out)]) == 0
    text = capsys.readouterr().out
    assert "revolver on door / sawyer, seed 0: stopped, last record" in text
    assert "3 NPG iterations" in text and "group means: thumb 0.0" in text
    with RunDir(out).lock():
        assert cli_main(["status", "--json", str(out)]) == 0
    st = json.loads(capsys.readouterr().out)
    assert st["state"] == "running" and st["pid"] == os.getpid() and st["train_iters"] == 3
    assert st["sim_episodes"] == RunDir(out).metrics()[-1]["sim_episodes"]
    assert cli_main(["status", str(tmp_path / "none")]) == 2
    assert "not a herd run folder" in capsys.readouterr().err
    # herd compare: the cost of each milestone reached, "-" for the others
    assert cli_main(["compare", "--at", "0.5,1", str(out)]) == 0
    rows = capsys.readouterr().out.splitlines()
    assert "revolver, stopped" in rows[1] and rows[2].split() == ["0.5", "-"]
    with pytest.raises(SystemExit) as exit_info:
        cli_main(["compare", "--at", "0,0.5", str(out)])
    assert exit_info.value.code == 2 and "in (0, 1]" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        cli_main(["status", "--phases", "-1", str(out)])
    assert exit_info.value.code == 2 and "expected 0 or more" in capsys.readouterr().err
    np.save(tmp_path / "a.npy", np.full(D, 0.5))
    for alpha in ("0", "0.5", str(tmp_path / "a.npy")):
        assert cli_main(["eval", "--task", "door", "--robot", "sawyer", "--policy",
                         str(out / "checkpoint" / next(p.name for p in (out / "checkpoint").glob("policy-*"))),
                         "--alpha", alpha, "--episodes", "1", "--json"]) == 0
        res = json.loads(capsys.readouterr().out)
        assert len(res["successes"]) == 1
        assert res["interval_95"] == ([0.0, pytest.approx(0.7935, abs=1e-4)] if res["success_rate"] == 0
                                      else [pytest.approx(0.2065, abs=1e-4), 1.0])
    assert cli_main(["eval", "--task", "door", "--robot", "sawyer", "--policy",
                     str(dapg_expert), "--alpha", "2", "--episodes", "1"]) == 2
    capsys.readouterr()
    # herd eval --run: the newest checkpoint on the robot the run trains on, as if given by hand
    run = RunDir(out)
    state = json.loads(run.state_path.read_text())
    target = tmp_path / "target.npy"
    np.save(target, np.asarray(run.phases()[-1]["target"]))
    assert cli_main(["eval", "--run", str(out), "--episodes", "2", "--seed", "5"]) == 0
    text = capsys.readouterr().out
    assert f"the last checkpoint ({state['policy']}, after 3 NPG iterations) on phase 0's robot" in text
    assert cli_main(["eval", "--run", str(out), "--episodes", "2", "--seed", "5", "--json"]) == 0
    by_run = json.loads(capsys.readouterr().out)
    assert cli_main(["eval", "--task", "door", "--robot", "sawyer", "--policy",
                     str(run.checkpoint_dir / state["policy"]), "--alpha", str(target),
                     "--episodes", "2", "--seed", "5", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == by_run
    # a phase record as --alpha is that phase's robot (its target while it trains)
    phase_file = sorted((out / "phases").glob("*.json"))[-1]
    assert "alpha_end" not in json.loads(phase_file.read_text())
    assert cli_main(["eval", "--run", str(out), "--alpha", str(phase_file),
                     "--episodes", "2", "--seed", "5", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == by_run
    (tmp_path / "other.json").write_text('{"phase": 3}')
    assert cli_main(["eval", "--run", str(out), "--alpha", str(tmp_path / "other.json"),
                     "--episodes", "1"]) == 2
    assert "holds none of alpha, alpha_end, target, alpha_start" in capsys.readouterr().err
    # unreadable alpha files: one line naming the file
    (tmp_path / "cut.json").write_text('{"alpha": [')
    (tmp_path / "words.json").write_text('["a", 1]')
    (tmp_path / "junk.npy").write_bytes(b"not an array")
    for name, message in (("cut.json", "cut.json: not a readable alpha file"),
                          ("words.json", "words.json: alpha must be a list of numbers"),
                          ("junk.npy", "junk.npy: not a readable alpha file")):
        assert cli_main(["eval", "--run", str(out), "--alpha", str(tmp_path / name),
                         "--episodes", "1"]) == 2
        assert message in capsys.readouterr().err
    assert cli_main(["eval", "--run", str(out), "--alpha", "0.5", "--policy", str(dapg_expert),
                     "--episodes", "1"]) == 0
    assert f"{dapg_expert} on α = 0.5 (‖α‖/‖1‖ 0.500)" in capsys.readouterr().out
    for extra, message in ((["--phase", "0"], "phase 0 saved no policy"),
                           (["--phase", "7"], "has no phase 7 (phases 0 to 0)"),
                           (["--robot", "jaco"], "--robot jaco: the run is door on sawyer"),
                           (["--alpha", "-1"], "alpha must be")):
        assert cli_main(["eval", "--run", str(out), "--episodes", "1", *extra]) == 2
        assert message in capsys.readouterr().err
    for args, message in ((["--task", "door", "--robot", "sawyer"], "--policy required"),
                          (["--task", "door", "--robot", "sawyer", "--policy", str(dapg_expert),
                            "--phase", "0"], "--phase needs --run")):
        assert cli_main(["eval", *args]) == 2
        assert message in capsys.readouterr().err
    # herd sweep --run: the same policy and robot as base, each parameter taken to 1
    sweep = ["--parameters", "arm_length,palm_shape", "--episodes", "1", "--seed", "5",
             "--workers", "0", "--json"]
    assert cli_main(["sweep", "--run", str(out), *sweep]) == 0
    by_run = json.loads(capsys.readouterr().out)
    assert by_run["value"] == 1.0 and set(by_run["success"]) == {"arm_length", "palm_shape"}
    assert cli_main(["sweep", "--task", "door", "--robot", "sawyer", "--policy",
                     str(run.checkpoint_dir / state["policy"]), "--base", str(target),
                     "--value", "1", *sweep]) == 0
    assert json.loads(capsys.readouterr().out) == by_run
    assert cli_main(["sweep", "--run", str(out), *sweep[:-1]]) == 0
    assert "the last checkpoint" in capsys.readouterr().out
    for args, message in ((["--run", str(out), "--robot", "jaco"], "the run is door on sawyer"),
                          (["--run", str(out), "--phase", "7"], "has no phase 7"),
                          (["--task", "door", "--robot", "sawyer"], "--policy required"),
                          (["--task", "door", "--robot", "sawyer", "--policy", str(dapg_expert),
                            "--phase", "0"], "--phase needs --run")):
        assert cli_main(["sweep", *args, "--episodes", "1", "--workers", "0"]) == 2
        assert message in capsys.readouterr().err
    # a checkpoint file gone for good (not just replaced by a newer one) is said so
    run.state_path.write_text(json.dumps({**state, "policy": "policy-9999999.npz"}))
    with pytest.raises(FileNotFoundError, match="the checkpoint kept changing"):
        run.latest_policy()


def test_progress_milestones_are_the_first_records_past_each_value():
    def record(progress, episodes):
        return {"alpha": [progress, progress], "alpha_progress": progress,
                "sim_episodes": episodes, "train_iters": episodes // 10, "wall_time": episodes / 5,
                "phase": episodes // 100}

    metrics = [record(0.0, 10), record(0.25, 20), record(0.2, 30), record(0.55, 40)]
    got = progress_milestones(metrics, (0.5, 0.1, 0.2, 0.25, 0.9))
    assert [None if g is None else g["sim_episodes"] for g in got] == [40, 20, 20, 20, None]
    # records without alpha_progress (older runs) are measured from alpha
    del metrics[1]["alpha_progress"]
    assert progress_milestones(metrics, (0.25,))[0]["sim_episodes"] == 20
    with pytest.raises(ValueError, match="not a transfer run"):
        progress_milestones([{"sim_episodes": 1, "train_iters": 1, "wall_time": 1.0}], (0.5,))


def test_status_into_a_closed_pipe_stops_quietly(tmp_path):
    """``herd status RUN | head`` : no traceback when the reader has gone."""
    RunDir.create(tmp_path / "new", {"task": "door", "robot": "sawyer", "method": "deps",
                                     "seed": 0, "alpha_dim": D})
    read, write = os.pipe()
    os.close(read)
    proc = subprocess.run([sys.executable, "-m", "herd_core.cli", "status", str(tmp_path / "new")],
                          stdout=write, stderr=subprocess.PIPE, text=True, timeout=120,
                          env=dict(os.environ, PYTHONPATH=str(REPO)))
    os.close(write)
    assert proc.returncode == 1 and proc.stderr == ""


def _reference_runs_script(name: str):
    import importlib.util

    path = REPO / "reference_runs" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"reference_runs_{name}", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module   # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_snapshot_keeps_a_resumable_run_without_the_third_party_expert(tmp_path, dapg_expert,
                                                                     capsys):
    from herd_core.runs import atomic_save_policy
    from herd_core.transfer import load_policy

    snapshot = _reference_runs_script("snapshot")
    out = tmp_path / "run"
    base = ["transfer", "--task", "door", "--robot", "sawyer", "--method", "revolver",
            "--expert", str(dapg_expert), "--out", str(out), "--workers", "0", "--horizon", "10",
            "--batch-episodes", "2", "--eval-episodes", "1", "--no-progress"]
    assert cli_main(base + ["--max-iters", "2"]) == 0
    capsys.readouterr()
    # Phase policies as a long run has them (this tiny one finishes no phase): one trained,
    # one accepted by a DEPS check before any training, i.e. the expert itself.
    trained = load_policy(next((out / "checkpoint").glob("policy-*.npz")))
    atomic_save_policy(out / "phases" / "0098.npz", trained)
    atomic_save_policy(out / "phases" / "0099.npz", load_policy(dapg_expert))
    phases = [out / "phases" / "0098.npz"]
    into = tmp_path / "kept"
    into.mkdir()
    with RunDir(out).lock(), pytest.raises(SystemExit, match="still writing"):
        snapshot.main([str(out), "--expert", str(dapg_expert), "--into", str(into)])
    assert snapshot.main([str(out), "--expert", str(dapg_expert), "--into", str(into)]) == 0
    assert "1 left out" in capsys.readouterr().out
    copy = into / "run"
    assert not (copy / ".lock").exists() and not (copy / "phases" / "0099.npz").exists()
    assert sorted(p.name for p in (copy / "phases").glob("*.npz")) == [p.name for p in phases]
    assert (copy / "metrics.jsonl").read_bytes() == (out / "metrics.jsonl").read_bytes()
    # a fork of it, kept beside the kept parent, names the parent's copy; a parent that is
    # not kept stays named as it was
    from herd_core.transfer import fork

    fork(out, tmp_path / "child", eval_episodes=2)
    assert snapshot.main([str(tmp_path / "child"), "--expert", str(dapg_expert),
                          "--into", str(into)]) == 0
    assert read_json(into / "child" / "fork.json")["parent"] == str(copy.resolve())
    assert read_json(tmp_path / "child" / "fork.json")["parent"] == str(out.resolve())
    assert (into / "child" / "metrics.jsonl").stat().st_size == 0     # shares the copy's
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    assert snapshot.main([str(tmp_path / "child"), "--expert", str(dapg_expert),
                          "--into", str(elsewhere)]) == 0
    alone = read_json(elsewhere / "child" / "fork.json")
    assert alone["parent"] == str(out.resolve())
    # its parent is not kept there: the copy holds its whole history, and reads it alone
    assert "inherits" not in alone
    assert RunDir(elsewhere / "child").metrics() == RunDir(tmp_path / "child").metrics()
    assert [p.parent for p in RunDir(elsewhere / "child").phase_files()] == \
        [elsewhere / "child" / "phases"] * len(RunDir(tmp_path / "child").phase_files())
    # a fork from before forks shared their history holds a full copy of it: kept beside its
    # kept parent, it is cut down to its own part and reads the same
    legacy = tmp_path / "legacy"
    shutil.copytree(tmp_path / "child", legacy)
    child = RunDir(tmp_path / "child")
    (legacy / "metrics.jsonl").write_bytes(child.metrics_bytes(0, child.metrics_size()))
    for file in RunDir(out).phases_dir.iterdir():
        shutil.copyfile(file, legacy / "phases" / file.name)
    info = read_json(legacy / "fork.json")
    del info["inherits"]
    (legacy / "fork.json").write_text(json.dumps(info))
    assert snapshot.main([str(legacy), "--expert", str(dapg_expert), "--into", str(into)]) == 0
    kept = RunDir(into / "legacy")
    assert kept.inherited() is not None and kept.metrics_path.stat().st_size == 0
    assert kept.metrics() == child.metrics()
    assert [p.name for p in kept.phase_files()] == [p.name for p in child.phase_files()]
    (legacy / "metrics.jsonl").write_bytes(b"{}\n" + (legacy / "metrics.jsonl").read_bytes())
    with pytest.raises(SystemExit, match="metrics lines are not its parent's"):
        snapshot.main([str(legacy), "--expert", str(dapg_expert), "--into", str(into)])
    capsys.readouterr()
    # the copy resumes, and goes on exactly as the original does
    for run_dir in (out, copy):
        assert cli_main(["transfer", "--out", str(run_dir), "--resume", "--workers", "0",
                         "--max-iters", "3", "--no-progress"]) == 0
    capsys.readouterr()
    def untimed(run_dir):
        return [{k: v for k, v in r.items() if not k.endswith("_time")}
                for r in RunDir(run_dir).metrics()]

    assert len(untimed(copy)) == 3 and untimed(copy) == untimed(out)
    with pytest.raises(SystemExit, match="not a run folder"):
        snapshot.main([str(tmp_path / "none"), "--into", str(into)])


def test_status_names_the_parameters_left_behind() -> None:
    names = ("a", "b", "c", "d", "e")
    assert lagging_parameters(names, [0.8, 0.5, 0.8, 0.79, 0.6]) == [("b", 0.5), ("e", 0.6)]
    assert lagging_parameters(names, [0.4] * 5) == []       # REvolveR's diagonal
    assert [n for n, _ in lagging_parameters(names, [0.0, 0.0, 0.0, 0.0, 1.0])] == ["a", "b", "c"]


class ModeRecordingSampler(FakeSampler):
    """FakeSampler that notes whether each call of a given size sampled its actions."""

    def __init__(self) -> None:
        super().__init__()
        self.modes: dict[int, set[bool]] = {}

    def sample(self, policy, alphas, seeds, deterministic=False, *a, **kw) -> Batch:
        self.modes.setdefault(len(alphas), set()).add(bool(deterministic))
        return super().sample(policy, alphas, seeds, deterministic, *a, **kw)


@pytest.mark.parametrize("deterministic", [True, False])
def test_evaluations_follow_eval_deterministic(tmp_path, npz_expert, capsys, deterministic):
    fake = ModeRecordingSampler()
    res = run(_fake_cfg(npz_expert, max_iters=20, eval_deterministic=deterministic),
              tmp_path / "r", sampler_factory=lambda c: fake)
    assert res.evaluations > 0
    assert fake.modes[24] == {deterministic}           # every evaluation, mean or sampled
    assert fake.modes[2] == {False}                     # training batches always sample
    kind = "deterministic" if deterministic else "stochastic"
    text = format_status(run_status(tmp_path / "r"))
    assert f"24 {kind} episodes" in text
    # the last rate with its count and its 95 % interval
    assert re.search(r"last evaluation: success (\d\.\d{3}) = (\d+) of 24, 95 % interval "
                     r"\d+–\d+ % \(", text)
    # the CLI flag of the same field; a run without the field in config.json reads True
    assert cli_main(["transfer", "--out", str(tmp_path / "r"), "--resume", "--workers", "0",
                     "--eval-deterministic", str(not deterministic)]) == 2
    assert "eval_deterministic" in capsys.readouterr().err


def test_status_shows_how_the_phase_in_progress_is_going(tmp_path) -> None:
    run_dir = RunDir.create(tmp_path / "r", {"task": "door", "robot": "sawyer", "method": "deps",
                                             "seed": 0, "alpha_dim": D, "eval_episodes": 24,
                                             "q": 0.667})
    records = [{"kind": "check", "phase": 3, "success_rate": 0.5, "batch_success_rate": None}]
    # 300 training iterations of phase 4: evaluations every 10th, batches climbing 0.2 → 0.5
    # while the evaluations fall 0.6 → 0.3
    for e in range(300):
        records.append({"kind": "train", "phase": 4, "e": e,
                        "success_rate": 0.6 - 0.001 * e if e % 10 == 0 else None,
                        "batch_success_rate": 0.2 + 0.001 * e})
    for k, r in enumerate(records):
        run_dir.append_metric(r | {"step": k, "alpha": [0.5] * D, "alpha_progress": 0.5,
                                   "sim_episodes": 12 * k, "env_steps": 2400 * k,
                                   "train_iters": k, "evaluations": k // 10,
                                   "wall_time": 10.0 * k})
    t = run_status(tmp_path / "r").trend
    assert t is not None and (t["phase"], t["iterations"], t["window"]) == (4, 300, 150)
    assert t["evaluations_first"] == pytest.approx(np.mean([0.6 - 0.001 * e
                                                            for e in range(0, 150, 10)]))
    assert t["evaluations_last"] == pytest.approx(np.mean([0.6 - 0.001 * e
                                                           for e in range(150, 300, 10)]))
    assert t["batches_first"] == pytest.approx(0.2 + 0.001 * 74.5)
    assert t["batches_last"] == pytest.approx(0.2 + 0.001 * 224.5)
    text = format_status(run_status(tmp_path / "r"))
    assert ("this phase, its first → last 150 iterations: evaluations (deterministic) "
            "0.53 → 0.38, training batches (sampled) 0.27 → 0.42") in text
    assert run_status(tmp_path / "r").to_json()["trend"] == t
    # the long-window case: 500 of each end once the phase is 1,000 iterations or longer
    rows = records[1:] * 4
    assert phase_trend(records[:1] + rows)["window"] == 500
    # no trend before 100 iterations, nor while the run is between trainings
    assert phase_trend(records[:100]) is None
    assert phase_trend(records + [{"kind": "jacobian", "phase": 5}]) is None


def test_mean_vs_sampled_plays_the_same_scenes_both_ways(tmp_path, capsys):
    script = _reference_runs_script("mean_vs_sampled")
    run_dir = RunDir.create(tmp_path / "r", {"task": "door", "robot": "sawyer", "method": "deps",
                                             "seed": 0, "alpha_dim": D})
    run_dir.write_phase(1, {"phase": 1, "status": "done", "alpha_start": [0.0] * D,
                            "alpha_end": [0.25] * D},
                        GaussianMLPPolicy.random(OBS, ACT, seed=0, init_log_std=-1.0))
    before = sorted((p.name, p.stat().st_mtime_ns) for p in (tmp_path / "r").rglob("*"))
    assert script.main([str(tmp_path / "r"), "--phase", "1", "--episodes", "2",
                        "--per-episode"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "the policy that ended phase 1 on phase 1's robot (‖α‖/‖1‖ 0.250)" in lines[0]
    assert lines[1].strip().startswith("mean actions: success 0 of 2")
    assert lines[5].strip().startswith("sampled actions: success 0 of 2")
    for line in (lines[2], lines[6]):
        assert line.strip().startswith("touched the handle, scenes per part: ")
        assert re.search(r"; the palm in [012]$", line)
    assert [line.split(":")[0].strip() for line in lines[3:5] + lines[7:9]] == \
        ["scene 777", "scene 778"] * 2
    assert all("; touched by " in line for line in lines[3:5] + lines[7:9])
    assert all(re.search(r"; at the latch's peak the arm asked / reached ARTz [+-]\d\.\d\d / "
                         r"[+-]\d\.\d\d, ARRx .*, ARRz [+-]\d\.\d\d / [+-]\d\.\d\d$", line)
               for line in lines[3:5] + lines[7:9])
    # the same scene, played with the mean and with noise, goes differently
    assert lines[3].split(":", 1)[1] != lines[7].split(":", 1)[1]
    assert sorted((p.name, p.stat().st_mtime_ns) for p in (tmp_path / "r").rglob("*")) == before
    # by door half, two phases in turn, a stronger arm: the halves add up to the whole
    run_dir.write_phase(2, {"phase": 2, "status": "done", "alpha_start": [0.25] * D,
                            "alpha_end": [0.3] * D},
                        GaussianMLPPolicy.random(OBS, ACT, seed=1, init_log_std=-1.0))
    assert script.main([str(tmp_path / "r"), "--phase", "1,2", "--episodes", "4", "--by-door",
                        "--torque-scale", "2"]) == 0
    out = capsys.readouterr().out
    heads = [line for line in out.splitlines() if line.startswith(str(tmp_path / "r"))]
    assert len(heads) == 2 and "phase 1's robot" in heads[0] and "phase 2's robot" in heads[1]
    assert all("the robot arm's torque limits × 2" in line for line in heads)
    halves = re.findall(r"nearer doors \((\d)\): success (\d) of \d.*\n.*\n.*further doors "
                        r"\((\d)\): success (\d) of", out)
    assert len(halves) == 4 and all(int(n) + int(f) == 4 for n, _, f, _ in halves)
    with pytest.raises(SystemExit):
        script.main([str(tmp_path / "r"), "--phase", "1,x"])
    assert "phases must be integers separated by commas" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        script.main([str(tmp_path / "r"), "--torque-scale", "0"])
    assert "--torque-scale must be a positive number" in capsys.readouterr().err
    # a folder that is not a run, a run of another task, a phase without a policy
    (tmp_path / "h").mkdir()
    with pytest.raises(SystemExit):
        script.main([str(tmp_path / "h")])
    assert "is not a herd run folder" in capsys.readouterr().err
    RunDir.create(tmp_path / "ham", {"task": "hammer", "robot": "sawyer", "method": "deps",
                                     "seed": 0, "alpha_dim": D})
    with pytest.raises(SystemExit):
        script.main([str(tmp_path / "ham")])
    assert "is a hammer run" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        script.main([str(tmp_path / "r"), "--phase", "1,3"])   # checked before any is played
    err = capsys.readouterr()
    assert "phase 3 of" in err.err and "phase 1's robot" not in err.out
    with pytest.raises(SystemExit):
        script.main([str(tmp_path / "r"), "--phase", "1", "--no-contact", "elbow"])
    assert "--no-contact: no part 'elbow' on this robot; parts: first finger, forearm" in \
        capsys.readouterr().err


def test_mean_vs_sampled_names_what_touches_the_handle(dapg_expert):
    from herd_core.dapg_pickle import load_dapg_policy
    from herd_core.env import make_env

    script = _reference_runs_script("mean_vs_sampled")
    expert = load_dapg_policy(dapg_expert)
    hand = make_env("door", "sawyer")
    # the source robot grasps the handle with its palm and fingers: no gripper part is there yet
    row = script.play(hand, expert, 0, None, script.robot_parts(hand))
    assert row["hits"] > 25
    assert {"palm", "thumb", "first finger"} <= row["touched"]
    assert not any(p.startswith("gripper") for p in row["touched"])
    # what if the palm touched nothing: the same scene goes on without it
    palm = {b for b, part in script.robot_parts(hand).items() if part == "palm"}
    assert script.switch_off_contacts(hand, palm) > 0
    assert "palm" not in script.play(hand, expert, 0, None, script.robot_parts(hand))["touched"]
    # on the target robot the hand has shrunk away: whatever touches it is the gripper's
    target = make_env("door", "sawyer", alpha=np.ones(D))
    touched = script.play(target, expert, 0, None, script.robot_parts(target))["touched"]
    assert touched and all(p.startswith("gripper") for p in touched)
    assert script.touch_counts([{"touched": {"palm", "thumb"}}, {"touched": {"thumb"}}, {"touched": set()}]) \
        == "thumb 2; the palm in 1"
    assert script.touch_counts([{"touched": set()}]) == "nothing; the palm in 0"
    with pytest.raises(ValueError, match="no evolving parts"):
        script.robot_parts(make_env("door", "adroit"))


# -- forks --------------------------------------------------------------------------------------
def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name != ".lock"}


def test_a_fork_goes_on_from_the_parents_checkpoint_under_its_new_settings(tmp_path, npz_expert,
                                                                          capsys):
    from herd_core.transfer import fork

    cfg = _fake_cfg(npz_expert, max_iters=12)
    run(cfg, tmp_path / "full", sampler_factory=lambda c: FakeSampler())
    run(cfg.replace(max_iters=5), tmp_path / "parent", sampler_factory=lambda c: FakeSampler())
    parent = RunDir(tmp_path / "parent")
    with open(parent.metrics_path, "ab") as f:   # a line a kill left uncommitted
        f.write(parent.metrics_path.read_bytes().splitlines(keepends=True)[-1])
    before = _files(parent.path)
    state = json.loads(parent.state_path.read_text())

    # unchanged settings: going on from the fork is going on from the parent
    same = fork(parent.path, tmp_path / "same")
    # it shares the parent's history up to the checkpoint instead of copying it
    assert same.metrics_size() == state["metrics_bytes"] and same.metrics_path.stat().st_size == 0
    assert same.metrics_bytes(0, state["metrics_bytes"]) == \
        parent.metrics_path.read_bytes()[:state["metrics_bytes"]]
    assert [p.parent for p in same.phase_files() if int(p.stem) < state["phase"]] == \
        [parent.phases_dir] * state["phase"]
    assert all(int(p.stem) >= state["phase"] for p in same.phases_dir.iterdir())
    run(cfg, same.path, resume=True, sampler_factory=lambda c: FakeSampler())
    assert _no_timing(same.metrics()) == _no_timing(RunDir(tmp_path / "full").metrics())
    assert [p.name for p in same.phase_files()] == [p.name for p in
                                                    RunDir(tmp_path / "full").phase_files()]
    # a fork of that fork reads through both; resumed, it is still the uninterrupted run
    run(cfg.replace(max_iters=8), same.path, resume=True, sampler_factory=lambda c: FakeSampler())
    after = fork(same.path, tmp_path / "after")
    run(cfg, after.path, resume=True, sampler_factory=lambda c: FakeSampler())
    assert _no_timing(after.metrics()) == _no_timing(RunDir(tmp_path / "full").metrics())
    from app.runview import load_run

    view = load_run(after.path)                  # the explorer reads it whole, and follows it
    assert view.metrics == tuple(after.metrics()) and view.metrics_end == after.metrics_size()
    assert view.phase_policy(0) == parent.phases_dir / "0000.npz"
    assert load_run(after.path, previous=view).metrics == view.metrics

    # another evaluation protocol from the fork's first step on
    info = fork(parent.path, tmp_path / "stoch", eval_deterministic=False, q=0.5).fork_info()
    assert info is not None and info["step"] == state["step"] == len(_no_timing(
        RunDir(tmp_path / "stoch").metrics()))
    assert info["changed"] == {"eval_deterministic": [True, False], "q": [0.667, 0.5]}
    assert info["parent"] == str(parent.path.resolve())
    assert _files(parent.path) == before                   # the parent is only read
    # before it has stepped, its last evaluation is the parent's, under the parent's protocol
    assert "24 deterministic episodes; q = 0.667" in format_status(run_status(tmp_path / "stoch"))
    fake = ModeRecordingSampler()
    run(cfg.replace(eval_deterministic=False, q=0.5), tmp_path / "stoch", resume=True,
        sampler_factory=lambda c: fake)
    assert fake.modes[24] == {False}
    stoch = RunDir(tmp_path / "stoch").metrics()
    assert _no_timing(stoch[:info["step"]]) == _no_timing(parent.metrics()[:info["step"]])
    assert stoch[-1]["train_iters"] == 12
    # its status says where it came from, and labels the parent's last evaluation as the
    # parent made it
    assert cli_main(["status", str(tmp_path / "stoch")]) == 0
    text = capsys.readouterr().out
    assert (f"forked from {parent.path.resolve()} at step {info['step']:,} (phase "
            f"{info['phase']}, 5 iterations): eval_deterministic True → False, q 0.667 → 0.5"
            in text)
    # (its last evaluation is on F(1), which passes at target_success rather than q)
    assert "(final_train, 24 stochastic episodes; target_success = 0.8)" in text
    st = run_status(tmp_path / "same")
    assert "(final_train, 24 deterministic episodes; target_success = 0.8)" in format_status(st)
    assert run_status(parent.path).fork is None
    # a fork of the fork, before it steps: its last evaluation is still the grandparent's
    grand = fork(tmp_path / "stoch", tmp_path / "grand", q=0.6)
    assert grand.fork_info()["parent_fork"]["changed"]["q"] == [0.667, 0.5]   # type: ignore[index]
    assert "(final_train, 24 stochastic episodes; target_success = 0.8)" in \
        format_status(run_status(grand.path))
    # a fork of a fork that has not stepped: its last evaluation is the first run's
    early = fork(fork(parent.path, tmp_path / "mid", q=0.5).path, tmp_path / "early", q=0.6)
    assert "24 deterministic episodes; q = 0.667" in format_status(run_status(early.path))


def test_a_kept_fork_whose_parent_is_not_kept_holds_its_whole_history(tmp_path, npz_expert):
    from herd_core.transfer import fork

    snapshot = _reference_runs_script("snapshot")
    cfg = _fake_cfg(npz_expert, max_iters=4)
    run(cfg, tmp_path / "p", sampler_factory=lambda c: FakeSampler())
    f = fork(tmp_path / "p", tmp_path / "f")
    assert f.inherited() is not None and f.phase_files()
    (tmp_path / "kept").mkdir()
    assert snapshot.main([str(f.path), "--expert", str(npz_expert), "--into",
                          str(tmp_path / "kept")]) == 0
    kept = RunDir(tmp_path / "kept" / "f")
    assert kept.inherited() is None and kept.metrics() == f.metrics()
    assert [p.name for p in kept.phase_files()] == [p.name for p in f.phase_files()]
    assert all(p.parent == kept.phases_dir for p in kept.phase_files())
    shutil.rmtree(tmp_path / "p")                    # the machine it ran on is gone
    run(cfg.replace(max_iters=6), kept.path, resume=True, sampler_factory=lambda c: FakeSampler())
    assert kept.metrics()[-1]["train_iters"] == 6


def test_a_fork_reads_its_parent_beside_it_once_the_folders_move(tmp_path, npz_expert):
    from herd_core.transfer import fork

    cfg = _fake_cfg(npz_expert, max_iters=8)
    run(cfg, tmp_path / "full", sampler_factory=lambda c: FakeSampler())
    run(cfg.replace(max_iters=4), tmp_path / "here" / "p", sampler_factory=lambda c: FakeSampler())
    fork(tmp_path / "here" / "p", tmp_path / "here" / "f")
    shutil.move(tmp_path / "here", tmp_path / "clone")   # fork.json still names here/p
    moved = RunDir(tmp_path / "clone" / "f")
    assert moved.fork_info()["parent"] == str((tmp_path / "here" / "p").resolve())  # type: ignore[index]
    run(cfg, moved.path, resume=True, sampler_factory=lambda c: FakeSampler())
    assert _no_timing(moved.metrics()) == _no_timing(RunDir(tmp_path / "full").metrics())
    shutil.rmtree(tmp_path / "clone" / "p")
    with pytest.raises(FileNotFoundError, match="reads its history up to its fork step from its "
                       "parent .*, which is not there"):
        RunDir(moved.path).metrics()


def test_a_fork_with_a_higher_log_std_floor_lifts_the_exploration_noise_from_its_first_step(
        tmp_path, npz_expert):
    from herd_core.transfer import fork, load_policy, with_log_std_floor

    cfg = _fake_cfg(npz_expert, max_iters=3)
    run(cfg, tmp_path / "p", sampler_factory=lambda c: FakeSampler())
    _, parent_policy, _ = RunDir(tmp_path / "p").load_checkpoint()  # type: ignore[misc]
    assert parent_policy.min_log_std == -3.0 and parent_policy.log_std.max() < -0.5
    info = fork(tmp_path / "p", tmp_path / "f", min_log_std=-0.5).fork_info()
    assert info is not None and info["changed"] == {"min_log_std": [-3.0, -0.5]}
    run(cfg.replace(min_log_std=-0.5, max_iters=5), tmp_path / "f", resume=True,
        sampler_factory=lambda c: FakeSampler())
    _, policy, _ = RunDir(tmp_path / "f").load_checkpoint()  # type: ignore[misc]
    assert policy.min_log_std == -0.5 and policy.log_std.min() >= -0.5
    # the default floor is the expert's own: a run starts from it unchanged
    expert = load_policy(npz_expert)
    before = expert.log_std.copy()
    assert with_log_std_floor(expert, -3.0) is expert
    assert np.array_equal(expert.log_std, before)
    with pytest.raises(ValueError, match="min_log_std must be a finite number <= 0"):
        fork(tmp_path / "p", tmp_path / "g", min_log_std=float("nan"))


def test_a_fork_with_a_log_std_shift_starts_from_the_quieter_policy(tmp_path, npz_expert,
                                                                       capsys):
    from herd_core.transfer import fork

    cfg = _fake_cfg(npz_expert, max_iters=3)
    run(cfg, tmp_path / "p", sampler_factory=lambda c: FakeSampler())
    _, parent_policy, _ = RunDir(tmp_path / "p").load_checkpoint()  # type: ignore[misc]
    # the fake expert's log_std lie about -1: shifted by -1.5 some fall below the fork's floor
    info = fork(tmp_path / "p", tmp_path / "f", log_std_shift=-1.5,
                min_log_std=-2.5).fork_info()
    assert info is not None and info["changed"] == {"min_log_std": [-3.0, -2.5],
                                                    "log_std_shift": [0.0, -1.5]}
    _, policy, _ = RunDir(tmp_path / "f").load_checkpoint()  # type: ignore[misc]
    expected = np.maximum(parent_policy.log_std - 1.5, -2.5)
    np.testing.assert_array_equal(policy.log_std, expected)
    assert (expected == -2.5).any() and (expected > -2.5).any()
    for a, b in zip(policy.weights, parent_policy.weights, strict=True):
        np.testing.assert_array_equal(a, b)       # only the noise changed
    # the parent is only read; the fork goes on from there
    _, again, _ = RunDir(tmp_path / "p").load_checkpoint()  # type: ignore[misc]
    np.testing.assert_array_equal(again.log_std, parent_policy.log_std)
    res = run(cfg.replace(max_iters=5, min_log_std=-2.5), tmp_path / "f", resume=True,
              sampler_factory=lambda c: FakeSampler())
    assert res.train_iters == 5
    assert cli_main(["status", str(tmp_path / "f")]) == 0
    assert "log_std_shift 0.0 → -1.5" in capsys.readouterr().out
    for bad in (0.5, float("nan")):
        with pytest.raises(ValueError, match="log_std_shift must be a finite number <= 0"):
            fork(tmp_path / "p", tmp_path / "g", log_std_shift=bad)
    assert cli_main(["fork", str(tmp_path / "p"), "--out", str(tmp_path / "g"),
                     "--log-std-shift", "1"]) == 2
    assert "log_std_shift must be a finite number <= 0" in capsys.readouterr().err
    assert not (tmp_path / "g").exists()


def test_a_run_records_its_placement_and_resumes_only_on_those_robots(tmp_path, npz_expert,
                                                                      capsys):
    from herd_core.assembly.placement import FIRST_BASE_POSE, base_pose_record
    from herd_core.transfer import fork

    cfg = _fake_cfg(npz_expert, max_iters=2)
    run(cfg, tmp_path / "p", sampler_factory=lambda c: FakeSampler())
    now = base_pose_record("door", "sawyer")
    assert json.loads((tmp_path / "p" / "placement.json").read_text()) == now
    assert RunDir(tmp_path / "p").placement_change() is None
    # a run from before herd recorded it stood on the first search's base
    (tmp_path / "p" / "placement.json").unlink()
    old = RunDir(tmp_path / "p")
    assert old.placement() == base_pose_record("door", "sawyer", FIRST_BASE_POSE[("door", "sawyer")])
    assert ("was made with the sawyer base at (-0.2, -0.7, 0.112) m, yaw 90°; this herd stands "
            "it at (0.8, -0.8, 0.112) m, yaw 180°") in str(old.placement_change())
    before = (tmp_path / "p" / "metrics.jsonl").read_bytes()
    with pytest.raises(ValueError, match="its policy and phases belong to the robots it recorded"):
        run(cfg.replace(max_iters=3), tmp_path / "p", resume=True,
            sampler_factory=lambda c: FakeSampler())
    assert (tmp_path / "p" / "metrics.jsonl").read_bytes() == before
    assert cli_main(["status", str(tmp_path / "p")]) == 0
    assert ("robots: made with the base at (-0.2, -0.7, 0.112) m, yaw 90°; this herd stands it "
            "at (0.8, -0.8, 0.112) m, yaw 180°") in capsys.readouterr().out
    # a fork carries it onto this herd's robots and says so
    info = fork(tmp_path / "p", tmp_path / "f").fork_info()
    assert info is not None and info["changed"] == {
        "placement": ["(-0.2, -0.7, 0.112) m, yaw 90°", "(0.8, -0.8, 0.112) m, yaw 180°"]}
    assert RunDir(tmp_path / "f").placement() == now
    res = run(cfg.replace(max_iters=3), tmp_path / "f", resume=True,
              sampler_factory=lambda c: FakeSampler())
    assert res.train_iters == 3
    assert cli_main(["status", str(tmp_path / "f")]) == 0
    out = capsys.readouterr().out
    assert "placement (-0.2, -0.7, 0.112) m, yaw 90° → (0.8, -0.8, 0.112) m, yaw 180°" in out
    assert "robots:" not in out
    # a damaged placement.json: a clear error naming it, before anything is simulated or cut
    before = (tmp_path / "f" / "metrics.jsonl").read_bytes()
    for bad in ('{"base": [1, 2', '{"yaw": 1}', '{"base": [1, 2, NaN], "yaw": 0}'):
        (tmp_path / "f" / "placement.json").write_text(bad)
        with pytest.raises(ValueError, match="placement.json: not a placement record"):
            run(cfg.replace(max_iters=4), tmp_path / "f", resume=True,
                sampler_factory=lambda c: FakeSampler())
    assert (tmp_path / "f" / "metrics.jsonl").read_bytes() == before


def _fork_and_resume(tmp_path, npz_expert, field: str, value) -> list:
    """Run a parent for 3 iterations, fork it with ``field`` = ``value`` and resume the fork for
    one more: what each sampler was built with, and the fork's recorded change is checked."""
    from herd_core.transfer import fork

    cfg = _fake_cfg(npz_expert, max_iters=3)
    seen = []

    def factory(c):
        seen.append(getattr(c, field))
        return FakeSampler()

    run(cfg, tmp_path / "p", sampler_factory=factory)
    info = fork(tmp_path / "p", tmp_path / "f", **{field: value}).fork_info()
    assert info is not None and info["changed"] == {field: [getattr(cfg, field), value]}
    run(cfg.replace(**{field: value}, max_iters=4), tmp_path / "f", resume=True,
        sampler_factory=factory)
    assert RunDir(tmp_path / "f").config()[field] == value
    assert RunDir(tmp_path / "p").config()[field] == getattr(cfg, field)
    return seen


def test_a_fork_with_another_arm_step_limit_samples_with_it_and_eval_reads_it(tmp_path, npz_expert,
                                                                           capsys):
    assert _fork_and_resume(tmp_path, npz_expert, "ik_max_step", 0.3) == [0.25, 0.3]
    from herd_core.cli import _ik_max_step, build_parser

    def asked(*argv):
        return _ik_max_step(build_parser().parse_args(["eval", *argv]))

    assert asked("--run", str(tmp_path / "f")) == 0.3          # a run's own setting
    assert asked("--run", str(tmp_path / "p")) == 0.25
    assert asked("--run", str(tmp_path / "f"), "--ik-max-step", "0.5") == 0.5
    assert cli_main(["eval", "--run", str(tmp_path / "f"), "--ik-max-step", "2"]) == 2
    assert "ik_max_step must lie in (0, 1]" in capsys.readouterr().err


def test_a_fork_with_another_reward_trains_on_it(tmp_path, npz_expert):
    from herd_core.transfer import fork

    assert _fork_and_resume(tmp_path, npz_expert, "reward", "dense") == ["sparse", "dense"]
    with pytest.raises(ValueError, match="reward"):
        fork(tmp_path / "p", tmp_path / "g", reward="shaped-ish")
    assert not (tmp_path / "g").exists()


class ScriptedFinalSampler(FakeSampler):
    """FakeSampler whose evaluations on F(1) succeed as scripted: one rate per evaluation
    (24 or 96 episodes of the mean policy), in order; training batches as FakeSampler's."""

    def __init__(self, rates: list[float]) -> None:
        super().__init__()
        self.rates = list(rates)

    def sample(self, policy, alphas, seeds, deterministic=False, reward="sparse", *, horizon=200):
        batch = super().sample(policy, alphas, seeds, deterministic, reward, horizon=horizon)
        if deterministic and np.all(alphas == 1.0) and self.rates:
            wins = round(self.rates.pop(0) * len(batch.paths))
            for i, p in enumerate(batch.paths):
                p.success[:] = False
                p.success[:26] = i < wins
        return batch


@pytest.mark.parametrize("confirm", [0, 96])
def test_the_end_on_the_target_is_confirmed_on_fresh_episodes(tmp_path, npz_expert, confirm):
    # final check 0.5; training evaluations 0.5, 0.875 (passes); the confirmation then finds
    # 0.75 of 96, so training goes on; 0.5, 0.833 (passes), confirmed with 0.802 = 77 of 96
    rates = [0.5, 0.5, 0.875, 0.75, 0.5, 20 / 24, 77 / 96]
    cfg = _fake_cfg(npz_expert, method="scratch", eval_every=1, final_confirm_episodes=confirm,
                    eval_on_batch_success=False)
    fake = ScriptedFinalSampler(rates[1:])     # scratch has no final check
    res = run(cfg, tmp_path / "r", sampler_factory=lambda c: fake)
    metrics = RunDir(tmp_path / "r").metrics()
    kinds = [m["kind"] for m in metrics]
    final = RunDir(tmp_path / "r").phases()[-1]
    if confirm == 0:      # the first evaluation that reaches 0.8 ends the run, as before
        assert kinds == ["final_train"] * 2 and res.success_rate == 0.875
        assert "confirm_success_rates" not in final
        return
    assert kinds == ["final_train"] * 2 + ["final_confirm"] + ["final_train"] * 2 + \
        ["final_confirm"]
    assert [m["success_rate"] for m in metrics] == rates[1:]
    assert [m.get("episodes") for m in metrics if m["kind"] == "final_confirm"] == [96, 96]
    assert res.status == "done" and res.train_iters == 4 and res.evaluations == 6
    assert res.sim_episodes == fake.episodes == 4 * 2 + 4 * 24 + 2 * 96
    assert final["confirm_success_rates"] == [0.75, 77 / 96]
    assert final["final_success_rate"] == res.success_rate == 77 / 96
    assert json.loads((tmp_path / "r" / "result.json").read_text())["success_rate"] == 77 / 96
    assert "= 77 of 96" in format_status(run_status(tmp_path / "r"))
    assert "final_confirm, 96 deterministic episodes; target_success = 0.8" in \
        format_status(run_status(tmp_path / "r"))


def test_a_fork_of_a_finished_run_holds_it_to_the_forks_end_criterion(tmp_path, npz_expert,
                                                                      capsys):

    cfg = _fake_cfg(npz_expert, method="scratch", eval_every=1, final_confirm_episodes=0,
                    eval_on_batch_success=False)
    parent = run(cfg, tmp_path / "p", sampler_factory=lambda c: ScriptedFinalSampler([0.875]))
    assert parent.status == "done" and parent.train_iters == 1
    before = {f: (tmp_path / "p" / f).read_bytes() for f in ("result.json", "metrics.jsonl")}
    assert cli_main(["fork", str(tmp_path / "p"), "--out", str(tmp_path / "c"),
                     "--final-confirm-episodes", "96"]) == 0
    out = capsys.readouterr().out
    assert "final_confirm_episodes 0 → 96" in out and "stage done → final_start" in out
    assert not (tmp_path / "c" / "result.json").exists()
    assert run_status(tmp_path / "c").state == "stopped"
    # a new final phase: its check (scratch has none, so training) under the fork's settings
    fake = ScriptedFinalSampler([0.75, 0.875, 0.875])
    res = run(cfg.replace(final_confirm_episodes=96), tmp_path / "c", resume=True,
              sampler_factory=lambda c: fake)
    mine = RunDir(tmp_path / "c").metrics()[len(RunDir(tmp_path / "p").metrics()):]
    assert [m["kind"] for m in mine] == ["final_train", "final_train", "final_confirm"]
    assert [m["success_rate"] for m in mine] == [0.75, 0.875, 0.875]
    phases = RunDir(tmp_path / "c").phases()
    assert [p["phase"] for p in phases] == [0, 1] and phases[1]["confirm_success_rates"] == [0.875]
    assert res.status == "done" and res.train_iters == parent.train_iters + 2 and res.phases == 2
    assert res.sim_episodes == parent.sim_episodes + 2 * (2 + 24) + 96
    assert {f: (tmp_path / "p" / f).read_bytes() for f in before} == before   # parent untouched


def test_a_damaged_checkpoint_is_named_before_anything_is_written(tmp_path, npz_expert):
    from herd_core.transfer import fork

    cfg = _fake_cfg(npz_expert, max_iters=3)
    run(cfg, tmp_path / "p", sampler_factory=lambda c: FakeSampler())
    (tmp_path / "p" / "checkpoint" / "state.json").write_text('{"stage": ')
    before = (tmp_path / "p" / "metrics.jsonl").read_bytes()
    with pytest.raises(ValueError, match=r"checkpoint/state.json: not valid JSON"):
        fork(tmp_path / "p", tmp_path / "f", q=0.5)
    with pytest.raises(ValueError, match=r"checkpoint/state.json: not valid JSON"):
        run(cfg.replace(max_iters=4), tmp_path / "p", resume=True,
            sampler_factory=lambda c: FakeSampler())
    assert not (tmp_path / "f").exists() and not list(tmp_path.glob(".f.*"))
    assert (tmp_path / "p" / "metrics.jsonl").read_bytes() == before


def test_fork_refuses_bad_requests_before_writing(tmp_path, npz_expert, capsys):
    from herd_core.transfer import fork

    run(_fake_cfg(npz_expert, max_iters=3), tmp_path / "p", sampler_factory=lambda c: FakeSampler())
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "x").write_text("mine")
    RunDir.create(tmp_path / "new", {**_fake_cfg(npz_expert).to_json(), "alpha_dim": D})
    cases = [
        (dict(parent=tmp_path / "p", out=tmp_path / "taken"), FileExistsError, "already exists"),
        (dict(parent=tmp_path / "p", out=tmp_path / "a", seed=3), ValueError, "a fork keeps seed"),
        (dict(parent=tmp_path / "p", out=tmp_path / "a", horizon=10), ValueError, "keeps horizon"),
        (dict(parent=tmp_path / "p", out=tmp_path / "a", q=1.5), ValueError, "q must lie"),
        (dict(parent=tmp_path / "p", out=tmp_path / "a", ik_max_step=0.0), ValueError,
         r"ik_max_step must lie in \(0, 1\]"),
        (dict(parent=tmp_path / "p", out=tmp_path / "a", n_perturbations=39), ValueError,
         "n_perturbations = 39 < D = 40"),
        (dict(parent=tmp_path / "p", out=tmp_path / "a", colour=1), ValueError, "unknown settings"),
        (dict(parent=tmp_path / "p", out=tmp_path / "a", final_confirm_episodes=-1), ValueError,
         "final_confirm_episodes must be >= 0"),
        (dict(parent=tmp_path / "new", out=tmp_path / "a"), ValueError, "no checkpoint yet"),
        (dict(parent=tmp_path / "nothing", out=tmp_path / "a"), FileNotFoundError, "no config.json"),
    ]
    for kw, error, match in cases:
        with pytest.raises(error, match=match):
            fork(kw.pop("parent"), kw.pop("out"), **kw)
    with RunDir(tmp_path / "p").lock(), pytest.raises(ValueError, match="still writing it"):
        fork(tmp_path / "p", tmp_path / "a")
    # a checkpoint file cut short: the fork names the file instead of copying it
    for key, message in (("policy", "not a readable herd policy file"),
                         ("baseline", "not a readable .npz file")):
        shutil.rmtree(tmp_path / "cut", ignore_errors=True)
        shutil.copytree(tmp_path / "p", tmp_path / "cut")
        cut = tmp_path / "cut" / "checkpoint" / read_json(RunDir(tmp_path / "cut").state_path)[key]
        cut.write_bytes(cut.read_bytes()[:100])
        with pytest.raises(ValueError, match=f"{cut}: {message}"):
            fork(tmp_path / "cut", tmp_path / "a")
    assert not (tmp_path / "a").exists() and not list(tmp_path.glob(".*fork-tmp"))
    assert (tmp_path / "taken" / "x").read_text() == "mine"
    # the command: one line each way
    assert cli_main(["fork", str(tmp_path / "p"), "--out", str(tmp_path / "a"),
                     "--eval-episodes", "0"]) == 2
    assert "eval_episodes must be >= 1" in capsys.readouterr().err
    assert cli_main(["fork", str(tmp_path / "p"), "--out", str(tmp_path / "a"),
                     "--eval-episodes", "48"]) == 0
    out = capsys.readouterr().out
    assert "eval_episodes 24 → 48" in out and f"herd transfer --out {tmp_path / 'a'} --resume" in out


def test_value_baseline_sets_v_beside_the_monte_carlo_returns(tmp_path, capsys):
    from herd_core.rl.baseline import MLPBaseline

    script = _reference_runs_script("value_baseline")
    run_dir = RunDir.create(tmp_path / "r", {"task": "door", "robot": "sawyer", "method": "deps",
                                             "seed": 0, "alpha_dim": D, "ik_max_step": 0.3})
    with pytest.raises(SystemExit, match="no checkpoint yet"):
        script.main([str(run_dir.path), "--horizon", "5"])
    run_dir.save_checkpoint(3, {"step": 3}, GaussianMLPPolicy.random(OBS, ACT, seed=0),
                            MLPBaseline(OBS, seed=1).state_dict())
    with pytest.raises(SystemExit, match="no phase yet"):
        script.main([str(run_dir.path), "--horizon", "5"])
    run_dir.write_phase(0, {"phase": 0, "alpha_start": [0.0] * D, "target": [0.5] * D})
    rows = script.value_rows(run_dir, episodes=2, seed=0, horizon=5)
    assert "2 sampled episodes" in rows[0] and "bootstrap_time_limit True" in rows[0]
    # sparse rewards of failing steps only: every return is -0.1 times a discounted count
    low, high = (float(x) for x in rows[1].split(": ")[1].split(" to "))
    assert low == -0.5 and high == -0.1          # 5 steps: -0.1 * (1 + ... + 0.995^4) to -0.1
    assert rows[3].startswith("  RMS(V − return): all steps")
    assert script.main([str(run_dir.path), "--horizon", "5", "--episodes", "1"]) == 0
    assert "1 sampled episodes" in capsys.readouterr().out
    assert list(run_dir.path.iterdir()) and not (run_dir.path / "result.json").exists()


def test_exploration_noise_plays_the_same_scenes_at_each_arm_log_std(tmp_path, capsys):
    script = _reference_runs_script("exploration_noise")
    policy = GaussianMLPPolicy.random(OBS, ACT, seed=0, init_log_std=-1.0)
    quiet = script.with_log_std(policy, [1, 2], -4.0)
    assert quiet.log_std[[1, 2]].tolist() == [-4.0, -4.0] and quiet.log_std[0] == -1.0
    assert np.all(policy.log_std == -1.0)                    # a copy: the policy is untouched
    run_dir = RunDir.create(tmp_path / "r", {"task": "door", "robot": "sawyer", "method": "deps",
                                             "seed": 0, "alpha_dim": D})
    run_dir.write_phase(1, {"phase": 1, "status": "training", "alpha_start": [0.0] * D,
                            "target": [0.25] * D})
    run_dir.save_checkpoint(3, {"train_iters": 3, "metrics_bytes": 0}, policy,
                            {"w": np.zeros(1)})
    before = sorted((p.name, p.stat().st_mtime_ns) for p in (tmp_path / "r").rglob("*"))
    assert script.main([str(tmp_path / "r"), "--episodes", "2", "--log-std=-4,-2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "on phase 1's robot (‖α‖/‖1‖ 0.250), scenes 6000–6001, sampled actions" in lines[0]
    assert lines[1].strip() == ("as it is (ARTz -1.00, ARRx -1.00, ARRy -1.00, ARRz -1.00; "
                                "floor -3.0): 0 of 2")
    assert [line.strip() for line in lines[2:]] == [
        f"log_std {v}: alone ARTz 0, ARRx 0, ARRy 0, ARRz 0; all 4 together 0 (of 2)"
        for v in ("-4.00", "-2.00")]
    assert sorted((p.name, p.stat().st_mtime_ns) for p in (tmp_path / "r").rglob("*")) == before
    for bad, message in ((["--log-std", "x"], "comma-separated numbers"),
                         (["--log-std", "nan"], "finite numbers"),
                         (["--episodes", "0"], "--episodes >= 1")):
        with pytest.raises(SystemExit):
            script.main([str(tmp_path / "r"), *bad])
        assert message in capsys.readouterr().err


def test_scene_difficulty_counts_each_scene_over_repeats(tmp_path, capsys):
    script = _reference_runs_script("scene_difficulty")
    assert [round(n, 6) for n in script.alike_counts(0.5, 8, 2)] == [2.0, 4.0, 2.0]
    run_dir = RunDir.create(tmp_path / "r", {"task": "door", "robot": "sawyer", "method": "deps",
                                             "seed": 0, "alpha_dim": D})
    run_dir.write_phase(1, {"phase": 1, "status": "training", "alpha_start": [0.0] * D,
                            "target": [0.25] * D})
    policy = GaussianMLPPolicy.random(OBS, ACT, seed=0, init_log_std=-1.0)
    run_dir.save_checkpoint(3, {"train_iters": 3, "metrics_bytes": 0}, policy,
                            {"w": np.zeros(1)})
    before = sorted((p.name, p.stat().st_mtime_ns) for p in (tmp_path / "r").rglob("*"))
    assert script.main([str(tmp_path / "r"), "--episodes", "2", "--repeats", "2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "on phase 1's robot (‖α‖/‖1‖ 0.250), scenes 5000–5001" in lines[0]
    assert lines[1].strip() == ("sampled actions: success 0.000 over 4 episodes; mean actions: "
                                "0 of 2 scenes")
    assert lines[2].strip() == "scenes by sampled successes out of 2: 0: 2, 1: 0, 2: 0"
    # both scenes never succeed: their doors are two of gymnasium's random positions
    assert re.fullmatch(r"mean actions, the half of the scenes with the door nearer \(y < "
                        r"0\.\d{3} m\): 0 of 1; the further half: 0 of 1", lines[4].strip())
    assert lines[5].strip() == "sampled actions, nearer half: 0 of 2 episodes; further half: 0 of 2"
    # how the mean actions drove the arm, per half: a random policy turns no handle
    for half, at in (("nearer", 6), ("further", 11)):
        assert re.fullmatch(rf"mean actions, {half} half: handle turned in 0 of 1; palm − handle "
                            r"at the end, median \([-+.\d]+, [-+.\d]+, [-+.\d]+\) cm",
                            lines[at].strip())
        assert [line.split(":")[0].strip() for line in lines[at + 1:at + 5]] == \
            ["ARTz", "ARRx", "ARRy", "ARRz"]
        assert all(re.search(r"asked [-+.\d]+ to [-+.\d]+, at its range's end in \d+ % of "
                             r"steps, reached − asked [-+.\d]+ \(medians\)", line)
                   for line in lines[at + 1:at + 5])
    m = re.search(r"2 scenes that never succeed: door frame at x ([-+.\d]+), y ([.\d]+), "
                  r"z ([.\d]+) m", lines[16])
    assert m and -0.3 <= float(m[1]) <= -0.2 and 0.25 <= float(m[2]) <= 0.35
    assert sorted((p.name, p.stat().st_mtime_ns) for p in (tmp_path / "r").rglob("*")) == before
    # the same policy on another phase's robot
    run_dir.write_phase(2, {"phase": 2, "status": "training", "alpha_start": [0.25] * D,
                            "target": [0.5] * D})
    assert script.main([str(tmp_path / "r"), "--episodes", "2", "--repeats", "1",
                        "--on-phase", "1"]) == 0
    assert "on phase 1's robot (‖α‖/‖1‖ 0.250)" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        script.main([str(tmp_path / "r"), "--on-phase", "9"])
    assert "--on-phase: phase 9 of" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        script.main([str(tmp_path / "r"), "--repeats", "0"])
    assert "--repeats >= 1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        script.main([str(tmp_path / "r"), "--phase", "1"])
    assert "phase 1 of" in capsys.readouterr().err


def test_arm_response_lag_finds_a_known_delay():
    script = _reference_runs_script("arm_response")
    t = np.arange(60, dtype=np.float64)
    reference = np.tanh((t - 10) / 4)            # a move, as the arm makes one
    assert script.lag_steps(reference, reference) == 0
    assert script.lag_steps(np.tanh((t - 15) / 4), reference) == 5
    assert script.lag_steps(np.tanh((t - 40) / 4), reference, max_lag=20) == -1   # > max_lag


def test_arm_response_replays_the_source_bit_for_bit_at_alpha_zero(tmp_path, capsys):
    script = _reference_runs_script("arm_response")
    policy_path = tmp_path / "p.npz"
    GaussianMLPPolicy.random(OBS, ACT, seed=0, init_log_std=-1.0).save(policy_path)
    assert script.main(["--policy", str(policy_path), "--alpha", "0", "--alpha", "1",
                        "--ik-max-step", "0.25,1", "--episodes", "1", "--steps", "10"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("door → sawyer: 1 scenes (seeds 800–800)")
    assert re.fullmatch(r"  F\(0\): peak speed ARTz [.\d]+ m/s, ARRx [.\d]+ rad/s, "
                        r"ARRy [.\d]+ rad/s, ARRz [.\d]+ rad/s", lines[1])
    # F(0) replayed open loop is F(0): the same path, so no lag and no deviation
    assert lines[2].strip() == "‖α‖/‖1‖ 0.000 (α from 0.00 to 0.00), arm step limit 0.25:"
    for line in lines[3:7]:
        assert line.strip().endswith("(100% of F(0)'s), lag 0 steps, RMS from F(0)'s path 0.000")
    assert lines[12].strip() == "‖α‖/‖1‖ 1.000 (α from 1.00 to 1.00), arm step limit 0.25:"
    assert len(lines) == 2 + 4 * 5
    for bad, message in ((["--episodes", "0"], "--episodes >= 1"),
                         (["--steps", "1"], "--steps must lie in [2, 200]"),
                         (["--ik-max-step", "2"], "ik_max_step must lie in (0, 1]"),
                         (["--alpha", "1.5"], "alpha must be 40 numbers in [0, 1]"),
                         (["--robot", "ur5"], "invalid choice"),
                         (["--policy", str(tmp_path / "missing.npz")], "policy file not found")):
        with pytest.raises(SystemExit):
            script.main(bad if bad[0] == "--policy" else ["--policy", str(policy_path), *bad])
        assert message in capsys.readouterr().err


def test_run_ik_max_step_is_the_runs_own_or_the_default_for_older_runs(tmp_path):
    from herd_core.control import DEFAULT_IK_MAX_STEP

    base = {"task": "door", "robot": "sawyer", "method": "deps", "seed": 0, "alpha_dim": D}
    assert RunDir.create(tmp_path / "old", base).ik_max_step() == DEFAULT_IK_MAX_STEP
    assert RunDir.create(tmp_path / "new", base | {"ik_max_step": 0.4}).ik_max_step() == 0.4
    with pytest.raises(ValueError, match="ik_max_step must lie in"):
        RunDir.create(tmp_path / "bad", base | {"ik_max_step": 3.0}).ik_max_step()


@pytest.mark.parametrize("name", ["exploration_noise", "scene_difficulty", "mean_vs_sampled"])
def test_reference_scripts_replay_a_run_with_its_own_arm_step_limit(tmp_path, monkeypatch, name):
    """The step limit is part of an evolved robot's dynamics: a script that plays a run's
    robots with the default limit measures another robot than the run trained on."""
    script = _reference_runs_script(name)
    run_dir = RunDir.create(tmp_path / "r", {"task": "door", "robot": "sawyer", "method": "deps",
                                             "seed": 0, "alpha_dim": D, "ik_max_step": 0.4})
    run_dir.write_phase(1, {"phase": 1, "status": "training", "alpha_start": [0.0] * D,
                            "target": [0.25] * D})
    run_dir.save_checkpoint(3, {"train_iters": 3, "metrics_bytes": 0},
                            GaussianMLPPolicy.random(OBS, ACT, seed=0), {"w": np.zeros(1)})
    seen = {}

    class Stop(Exception):
        pass

    def make_env(*args, **kwargs):
        seen.update(kwargs)
        raise Stop

    monkeypatch.setattr(script, "make_env", make_env)
    with pytest.raises(Stop):
        script.main([str(run_dir.path), "--episodes", "2"])
    assert seen["ik_max_step"] == 0.4


def test_door_timeline_sorts_failures_by_the_furthest_stage_they_reached():
    script = _reference_runs_script("door_timeline")
    firsts = np.array([[0, 5, 10, 20],      # a success
                       [3, -1, -1, -1],     # reached the handle only
                       [-1, 4, -1, -1],     # turned it from further than 5 cm
                       [2, 6, 30, 190],     # opened too late to count
                       [-1, -1, -1, -1]])
    success = np.array([True, False, False, False, False])
    lines = script.summary(firsts, success, 400)
    assert lines[0] == "successes within 200 steps: 1 of 5"
    assert re.fullmatch(r"palm within 5 cm of the handle +3 +3 +0 / 2", lines[2])
    assert re.fullmatch(r"door open \(≥ 1\.35 rad\) +2 +2 +20 / 190", lines[5])
    assert lines[6] == ("failures by the furthest stage reached within 400 steps: none 1, "
                        "near the handle 1, handle turned 1, door open, too late for 26 success "
                        "steps by 200 1")


def test_door_timeline_sets_stuck_failures_beside_successes():
    script = _reference_runs_script("door_timeline")
    joints, arm = ["robot0_right_j0", "robot0_right_j1"], ("ARTz", "ARRx")
    row = lambda *v: np.array(v, dtype=float)  # noqa: E731
    # columns: handle, door panel, still, j0 end, j1 end, ARTz end, ARRx end, ARTz lag, ARRx lag,
    # and which part touches the panel: palm, robot arm, thumb
    parts = ["palm", "robot arm", "thumb"]
    stalls = [np.array([row(1, 0, 0, 0, 0, 0, 0, 0.01, 0.1, 0, 0, 0),
                        row(1, 0, 1, 0, 0, 0, 0, 0.03, 0.3, 0, 0, 0)]),
              np.array([row(0, 1, 1, 1, 0, 1, 0, 0.2, 0.5, 0, 1, 0)] * 3
                       + [row(0, 1, 1, 1, 0, 1, 0, 0.2, 0.5, 1, 1, 0)]),
              np.zeros((0, 12)),   # never moved the door
              np.array([row(1, 0, 0, 0, 1, 0, 1, 0.1, 0.1, 0, 0, 1)] * 2)]   # opened too late
    firsts = np.array([[0, 5, 10, 20], [0, 5, 10, -1], [3, -1, -1, -1], [0, 5, 10, 250]])
    success = np.array([True, False, False, False])
    lines = script.stall_summary(stalls, firsts, success, joints, arm, parts)
    assert lines[0].endswith("successes (1 episodes) / stuck failures that moved it and never "
                             "opened it (1)")
    assert lines[1] == "  steps: 2 / 4"
    assert lines[2] == ("  the robot touches the handle: 100% / 0%; the door panel: 0% / 100%; "
                        "the door stands still (< 0.1 rad/s): 50% / 100%")
    assert lines[3] == "  robot arm joint within 0.02 rad of its range's end: j0 0% / 100%, j1 0% / 0%"
    assert lines[4] == "  ADROIT arm command at its range's end: ARTz 0% / 100%, ARRx 0% / 0%"
    assert lines[5] == ("  median |command − wrist| (m for slides, rad for hinges): "
                        "ARTz 0.020 / 0.200, ARRx 0.200 / 0.500")
    # the thumb touched the panel only in the late opener, which is in neither group
    assert lines[6] == "  the door panel touched by: palm 0% / 25%, robot arm 0% / 100%"
    # no stuck failure: a dash, not a division by zero
    lines = script.stall_summary(stalls[:1], firsts[:1], success[:1], joints, arm, parts)
    assert lines[1] == "  steps: 2 / 0" and lines[2].endswith("50% / –")
    assert lines[6] == "  the door panel touched by: nothing"


def test_door_timeline_plays_a_run_past_the_horizon_and_writes_nothing(tmp_path, capsys):
    script = _reference_runs_script("door_timeline")
    run_dir = RunDir.create(tmp_path / "r", {"task": "door", "robot": "sawyer", "method": "deps",
                                             "seed": 0, "alpha_dim": D, "ik_max_step": 0.4})
    run_dir.write_phase(1, {"phase": 1, "status": "training", "alpha_start": [0.0] * D,
                            "target": [0.25] * D})
    run_dir.save_checkpoint(3, {"train_iters": 3, "metrics_bytes": 0},
                            GaussianMLPPolicy.random(OBS, ACT, seed=0, init_log_std=-1.0),
                            {"w": np.zeros(1)})
    before = sorted((p.name, p.stat().st_mtime_ns) for p in (tmp_path / "r").rglob("*"))
    assert script.main([str(run_dir.path), "--episodes", "2", "--steps", "210",
                        "--expert", "none", "--stochastic"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "on phase 1's robot (‖α‖/‖1‖ 0.250), 2 scenes (seeds 777–778), sampled actions, " \
           "210 steps" in lines[0]
    assert lines[1].strip() == "successes within 200 steps: 0 of 2"
    assert [line.strip().split("  ")[0] for line in lines[3:7]] == list(script.STAGES)
    assert sorted((p.name, p.stat().st_mtime_ns) for p in (tmp_path / "r").rglob("*")) == before
    for bad, message in ((["--steps", "199"], "--steps must be at least the task's horizon"),
                         (["--episodes", "0"], "--episodes >= 1"),
                         (["--phase", "1"], "phase 1 of"),
                         (["--alpha", "1.5"], "alpha must be"),
                         (["--ik-max-step", "0"], "ik_max_step must lie in (0, 1]"),
                         (["--expert", str(tmp_path / "missing.pickle")], "not found")):
        with pytest.raises(SystemExit):
            script.main([str(run_dir.path), *bad])
        assert message in capsys.readouterr().err


def test_door_timeline_counts_the_successes_that_evaluate_counts(tmp_path, capsys, shared_data):
    """The DAPG expert on F(0): every stage within the horizon, and the same successes as
    herd eval's evaluate() on the same seeds."""
    from herd_core.dapg_pickle import load_dapg_policy
    from herd_core.evaluation import evaluate

    script = _reference_runs_script("door_timeline")
    expert_path = shared_data / "hand_dapg" / "dapg" / "policies" / "door-v0.pickle"
    expert = load_dapg_policy(expert_path)
    run_dir = RunDir.create(tmp_path / "r", {"task": "door", "robot": "sawyer", "method": "deps",
                                             "seed": 0, "alpha_dim": D})
    run_dir.write_phase(1, {"phase": 1, "status": "training", "alpha_start": [0.0] * D,
                            "target": [0.0] * D})
    run_dir.save_checkpoint(3, {"train_iters": 3, "metrics_bytes": 0}, expert, {"w": np.zeros(1)})
    assert script.main([str(run_dir.path), "--episodes", "2", "--steps", "200",
                        "--expert", str(expert_path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    result = evaluate(expert, "door", "sawyer", np.zeros(D), episodes=2, seed=777)
    assert int(result.successes.sum()) == 2
    assert lines[1].strip() == "successes within 200 steps: 2 of 2"
    for line in lines[3:7]:
        assert re.search(r" 2 +2 +\d+ / –$", line), line
    assert re.fullmatch(r"  robot arm servos at their torque limit, share of the \d+ steps before "
                        r"the door opens: j0 \d+%, j1 \d+%, j2 \d+%, j3 \d+%, j4 \d+%, "
                        r"j5 \d+%, j6 \d+%", lines[7])
    # what holds the door once it moved: both episodes open it, so no stuck failures
    assert lines[8].startswith("  the first 60 steps after the door moved, until it opens: "
                               "successes (2 episodes) / stuck failures that moved it and never "
                               "opened it (0)")
    assert re.fullmatch(r"    steps: \d+ / 0", lines[9])
    assert re.match(r"    the robot touches the handle: \d+% / –", lines[10])
    assert lines[14].startswith("    the door panel touched by: ")
    # the expert beside it, on F(0) too: the same episodes
    assert lines[15] == "the DAPG expert on F(0), the same scenes, mean actions:"
    assert [line.strip() for line in lines[16:22]] == [line.strip() for line in lines[1:7]]


def test_door_sweep_finds_the_first_angle_at_which_the_door_meets_the_robot_arm(capsys):
    import mujoco

    from herd_core.assembly.build import ROBOT_BASE
    from herd_core.env import make_env

    script = _reference_runs_script("door_sweep")
    env = make_env("door", "sawyer")
    # the source robot and the target: the door swings clear of the arm at home
    assert script.door_sweep(env, 777) == script.Sweep(None, ())
    env.set_alpha(np.ones(D))
    assert script.door_sweep(env, 777) == script.Sweep(None, ())
    m, d = env.model, env.data
    # the base moved into the door's way (0.4 m in front of its hinge): the door meets the arm
    m.body_pos[m.body(ROBOT_BASE).id] = [0.0, -0.1, 0.112]
    sweep = script.door_sweep(env, 777)
    assert sweep.angle is not None and sweep.links
    arm = {m.body(name).id for name in env.evolvable.assembly.arm.bodies}

    def touches(angle: float) -> set[str]:
        env.reset(seed=777)
        d.qpos[env.task.hinge_adr] = angle
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        pairs = m.geom_bodyid[d.contact.geom[:d.ncon]].tolist()
        door = m.body("door").id
        return {m.body(b if a == door else a).name for a, b in pairs
                if door in (a, b) and (b if a == door else a) in arm}

    # the first angle on the grid: a touch there, none one step before
    assert touches(sweep.angle) == set(sweep.links)
    assert touches(sweep.angle - script.STEP) == set()
    assert script.main(["--alpha", "0", "--scenes", "2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines == ["door → sawyer at ‖α‖/‖1‖ 0.000, scenes 777–778:",
                     "  robot base at (+0.800, -0.800, +0.112) m, outside the table's footprint",
                     "  the door swings to 1.6 rad without touching the robot arm in all 2 scenes"]
    assert [line.strip() for line in script.report(env, range(777, 779))] == [
        "robot base at (+0.000, -0.100, +0.112) m, inside the table's footprint",
        "the door touches the robot arm (at its home posture) in 2 of 2 scenes, 2 of them short "
        "of the success angle 1.35 rad; first touch at 0.50 / 0.53 / 0.57 rad (min / median / max)",
        "links touched first: robot0_right_l0 2"]
    for bad, message in ((["--scenes", "0"], "--scenes >= 1"), (["--alpha", "2"], "alpha must be")):
        with pytest.raises(SystemExit):
            script.main(bad)
        assert message in capsys.readouterr().err


def test_joint_speed_times_a_turn_and_finds_the_source_robot_arm_confined(capsys):
    script = _reference_runs_script("joint_speed")
    assert script.steps_to_turn(np.full(10, 2.0), 0.1, 0.01) == 5
    assert script.steps_to_turn(np.full(10, 2.0), 1.0, 0.01) == -1
    assert script.main(["--alpha", "0", "--alpha", "1", "--lead", "1"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("door → sawyer at ‖α‖/‖1‖ 0.000: each arm joint alone")
    # at α = 0 the virtual confinement holds every robot joint: no speed at all
    assert all(re.fullmatch(r" +lead 1 rad: 0\.00 / 0\.00 / 0\.00 rad/s, > 100 steps", line)
               for line in lines[2:16:2])
    assert lines[15].startswith("door → sawyer at ‖α‖/‖1‖ 1.000")
    assert "robot0_right_j6: armature 0.714 kg·m², torque limit 9.0 N·m" in lines[-2]
    # robosuite's wrist: a 2 rad roll takes more than half the expert's whole door episode
    m = re.fullmatch(r" +lead 1 rad: [.\d]+ / [.\d]+ / [.\d]+ rad/s, (\d+) steps", lines[-1])
    assert m and 40 < int(m[1]) < 100
    for bad, message in ((["--lead", "0"], "--lead values must lie in (0, 10]"),
                         (["--lead", "x"], "comma-separated numbers"),
                         (["--angle", "-1"], "--angle must lie in"),
                         (["--alpha", "2"], "alpha must be")):
        with pytest.raises(SystemExit):
            script.main(bad)
        assert message in capsys.readouterr().err
