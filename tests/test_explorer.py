"""Explorer tests through viser's Python API (server on port 0) and its websocket protocol.

Pure pieces (mesh morph, decimation, bars) run on inline models; the explorer itself runs
the real door / Sawyer env once per module, with the job thread's sampler in-process and
episodes a few steps long, so that a Jacobian or a training iteration takes about a second.
"""

from __future__ import annotations

import json
import re
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import msgspec
import mujoco
import numpy as np
import pytest
import viser
import websockets.sync.client

from app.explorer import Explorer, ExplorerConfig
from app.morph import (
    FieldMap,
    MeshMorph,
    collision_standins,
    rigid_mesh_geoms,
    step_angle,
    summarize,
)
from app.plots import count_bars, signed_bars
from app.scene import decimate_mesh
from app.work import DepsSettings, TrainSettings, estimate_jacobian_job, zero_policy
from herd_core.evolution import EvolutionParameter, EvolutionSpace, FieldBinding
from herd_core.policy import GaussianMLPPolicy

# -- pure pieces on an inline model --------------------------------------------------------------

# A "finger" whose visual mesh rides on a collision capsule that the evolution thins and
# shortens, a "gripper" part whose mesh grows with its box from nothing, and a rigid "arm"
# link with a visual mesh and a group-0 collision capsule (robosuite's layout).
_MORPH_XML = """
<mujoco>
  <asset>
    <!-- an elongated box: its principal frame (MuJoCo's mesh geom frame) is axis-aligned -->
    <mesh name="tet" vertex="-0.01 -0.012 -0.03  0.01 -0.012 -0.03  -0.01 0.012 -0.03
                             0.01 0.012 -0.03  -0.01 -0.012 0.03  0.01 -0.012 0.03
                             -0.01 0.012 0.03  0.01 0.012 0.03"/>
  </asset>
  <worldbody>
    <geom name="table" type="box" size="0.3 0.3 0.02" pos="0 0 -0.1"/>
    <body name="arm" pos="0 0 0.5">
      <joint type="hinge"/>
      <geom name="arm_vis" type="mesh" mesh="tet" group="1" contype="0" conaffinity="0"/>
      <geom name="arm_col" type="capsule" size="0.03 0.1" group="0"/>
      <body name="finger" pos="0 0 0.2">
        <joint type="hinge"/>
        <geom name="V_finger" type="mesh" mesh="tet" group="1" contype="0" conaffinity="0"/>
        <geom name="C_finger" type="capsule" size="0.01 0.02" group="4"/>
      </body>
      <body name="grip" pos="0 0.05 0.2">
        <joint type="slide"/>
        <geom name="grip_vis" type="mesh" mesh="tet" group="1" contype="0" conaffinity="0"/>
        <geom name="grip_col" type="box" size="1e-5 1e-5 2e-5" group="0"/>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def _morph_space() -> EvolutionSpace:
    return EvolutionSpace("toy", [
        EvolutionParameter("finger_length", "finger", "capsule half-length 1 → ε", "m", 0.02,
                           2e-5, bindings=(FieldBinding("geom", "C_finger", "size", (1,),
                                                        (0.02,), (2e-5,)),)),
        EvolutionParameter("finger_shape", "finger", "capsule radius 1 → ε", "m", 0.01, 1e-5,
                           bindings=(FieldBinding("geom", "C_finger", "size", (0,), (0.01,),
                                                  (1e-5,)),)),
        EvolutionParameter("grip_shape", "gripper", "box ε → full", "m", 2e-5, 0.02,
                           bindings=(FieldBinding("geom", "grip_col", "size", (0, 1, 2),
                                                  (1e-5, 1e-5, 2e-5), (0.01, 0.01, 0.02)),)),
    ])


def test_field_map_evaluates_bound_entries_only() -> None:
    model = mujoco.MjModel.from_xml_string(_MORPH_XML)
    fm = FieldMap(_morph_space(), model, "geom_size")
    size = fm.at(np.array([1.0, 0.5, 1.0]), model.geom_size)
    c = model.geom("C_finger").id
    np.testing.assert_allclose(size[c, :2], [0.5 * 0.01 + 0.5 * 1e-5, 2e-5])
    np.testing.assert_allclose(size[model.geom("grip_col").id], [0.01, 0.01, 0.02])
    np.testing.assert_array_equal(size[model.geom("arm_col").id], model.geom_size[
        model.geom("arm_col").id])  # unbound: untouched

    # A log binding interpolates the logarithm, as the core's in-place writer does.
    log_space = EvolutionSpace("toy", [EvolutionParameter(
        "finger_mass", "finger", "mass 1 → 1e-4 on a log scale", "kg", 1.0, 1e-4,
        bindings=(FieldBinding("body", "finger", "mass", (0,), (1.0,), (1e-4,), log=True),))])
    mass = FieldMap(log_space, model, "body_mass").at(np.array([0.5]), model.body_mass)
    assert mass[model.body("finger").id] == pytest.approx(1e-2)


def test_mesh_morph_scales_meshes_with_their_collision_geometry() -> None:
    model = mujoco.MjModel.from_xml_string(_MORPH_XML)
    space = _morph_space()
    morph = MeshMorph(model, space)
    v, g, arm = (model.geom(n).id for n in ("V_finger", "grip_vis", "arm_vis"))
    assert morph.scaled_geoms == {v, g}
    fm = FieldMap(space, model, "geom_size")

    def scale_at(alpha: list[float]) -> np.ndarray:
        model.geom_size[:] = fm.at(np.asarray(alpha), model.geom_size)
        return morph.scale(model)

    s = scale_at([0.0, 0.0, 0.0])
    np.testing.assert_allclose(s[v], 1.0)          # ADROIT's mesh is true at the source
    assert np.all(s[g] < 2e-3)                     # the gripper's does not exist yet
    np.testing.assert_array_equal(s[arm], 1.0)     # rigid
    s = scale_at([1.0, 0.0, 1.0])                  # finger shortened, gripper grown
    np.testing.assert_allclose(s[g], 1.0)
    capsule_axis = np.argmax(s[v] < 0.99)          # only the capsule's axis shrank...
    assert s[v][capsule_axis] == pytest.approx((2e-5 + 0.01) / (0.02 + 0.01), rel=1e-3)
    assert np.sum(s[v] < 0.99) == 1                # ...the thickness stays
    s = scale_at([0.0, 1.0, 0.5])                  # finger thinned, gripper half-way
    assert np.sum(s[v] < 0.01) == 2
    np.testing.assert_allclose(s[g], 0.5, rtol=2e-3)

    assert collision_standins(model) == {model.geom("arm_col").id, model.geom("grip_col").id,
                                         model.geom("C_finger").id}
    assert model.geom("table").id not in collision_standins(model)  # a tree without meshes
    assert rigid_mesh_geoms(model, space, morph.scaled_geoms) == {arm}


def test_mesh_morph_scales_jaco_visuals_with_their_hull() -> None:
    """Jaco's gripper parts collide through mesh hulls that the evolution scales: their
    visual meshes follow the same factor (not the cube root of the mass ratio)."""
    from herd_core import make_env

    env = make_env("door", "jaco")
    morph = MeshMorph(env.model, env.space)
    visual = env.model.geom("gripper0_index_proximal_visual").id
    assert visual in morph.scaled_geoms
    hull = next(h for p in env.space.parameters for h in p.hulls
                if h.geom == "gripper0_index_proximal_collision")
    for a in (0.0, 0.5, 1.0):
        env.set_alpha(np.full(env.space.dim, a))
        s = morph.scale(env.model)[visual]
        np.testing.assert_allclose(s, hull.scale(a), rtol=1e-9)


def test_summary_and_step_angle() -> None:
    space = _morph_space()
    s = summarize(space, np.array([0.2, 0.0, 0.9]), top=2)
    assert s.dim == 3 and s.distance == pytest.approx(np.linalg.norm([0.8, 1.0, 0.1]))
    assert [row[0] for row in s.top] == ["grip_shape", "finger_length"]
    assert "D = 3" in s.markdown() and "grip_shape" in s.markdown()
    assert step_angle(np.ones(3), np.zeros(3)) == pytest.approx(0.0, abs=1e-6)
    assert step_angle(np.array([1.0, -1.0, 0.0]), np.zeros(3)) == pytest.approx(90.0)
    assert step_angle(np.ones(3), np.ones(3)) is None


def test_decimate_mesh_keeps_the_budget() -> None:
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=4)  # 5120 faces
    v, f, _ = decimate_mesh(mesh.vertices, mesh.faces, 400)
    assert 50 < len(f) <= 400
    assert f.max() < len(v)
    assert np.all(np.abs(np.linalg.norm(v, axis=1) - 1.0) < 0.2)  # still a sphere


def test_signed_bars_one_row_per_name() -> None:
    content = signed_bars(["a", "b<c"], np.array([0.5, -1.0]), title="J",
                          reference=np.array([0.1, 0.1]), reference_label="line")
    assert count_bars(content) == 2 and "b&lt;c" in content
    with pytest.raises(ValueError):
        signed_bars(["a"], np.zeros(2), title="x")


# -- the explorer ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def explorer() -> Iterator[Explorer]:
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    config = ExplorerConfig(
        sampler_workers=0, envs_per_worker=1,
        deps=DepsSettings(n_perturbations=None, horizon=3),
        train=TrainSettings(iterations=2, batch_episodes=2, eval_episodes=1, horizon=4),
        run_follow_s=0.1)
    ex = Explorer(server, config, owns_server=True).start()
    yield ex
    ex.stop()


@pytest.fixture
def ex(explorer: Explorer) -> Explorer:
    """The shared explorer, back at the source robot with no policy."""
    explorer.settle()
    explorer.call(lambda: explorer.set_all(0.0))
    explorer.call(lambda: explorer.replay.set_policy(None, "no policy (zero actions)"))
    explorer.settle()
    return explorer


def _node_scale(ex: Explorer, geom: str) -> np.ndarray:
    node = ex.scene.node(ex.env.model.geom(geom).id)
    assert node.index is not None
    return np.array(node.handle.batched_scales[node.index])


def test_slider_changes_the_right_node_and_alpha(ex: Explorer) -> None:
    names = ex.space.names
    i = names.index("ff_proximal_length")
    before = _node_scale(ex, "V_ffproximal")
    other = _node_scale(ex, "V_mfproximal")
    ex.sliders["ff_proximal_length"].value = 0.8  # as a browser event would
    ex.settle()
    assert ex.env.alpha[i] == pytest.approx(0.8)
    assert np.count_nonzero(ex.env.alpha) == 1
    after = _node_scale(ex, "V_ffproximal")
    assert np.min(after) < 0.6 < np.max(after)  # shortened along one axis only
    np.testing.assert_allclose(after, ex.morph.scale(ex.env.model)[
        ex.env.model.geom("V_ffproximal").id], rtol=1e-6)
    np.testing.assert_array_equal(_node_scale(ex, "V_mfproximal"), other)
    assert not np.allclose(before, after)

    # A primitive shape parameter resizes its node to the geom's new size, no mesh re-sent.
    node = ex.scene.node(ex.env.model.geom("V_thbase").id)
    vertices = np.array(node.handle.vertices)
    ex.sliders["th_shape"].value = 0.5
    ex.settle()
    np.testing.assert_allclose(_node_scale(ex, "V_thbase"),
                               ex.env.model.geom_size[ex.env.model.geom("V_thbase").id],
                               rtol=1e-6)
    np.testing.assert_array_equal(node.handle.vertices, vertices)
    assert "ff_proximal_length" in ex.summary_md.content  # most evolved parameter listed


def test_progress_slider_and_buttons_set_every_entry(ex: Explorer) -> None:
    ex.progress_slider.value = 0.35
    ex.settle()
    np.testing.assert_allclose(ex.env.alpha, 0.35)
    assert all(s.value == pytest.approx(0.35) for s in ex.sliders.values())
    assert f"‖1−α‖ = {np.sqrt(ex.space.dim) * 0.65:.3f}" in ex.summary_md.content
    ex.target_button.value = True
    ex.settle()
    np.testing.assert_array_equal(ex.env.alpha, 1.0)
    # At the target the gripper is full size and the ADROIT fingers have vanished.
    np.testing.assert_allclose(_node_scale(ex, "gripper0_r_finger"), 1.0)
    assert np.max(_node_scale(ex, "V_ffdistal")) < 0.01
    ex.source_button.value = True
    ex.settle()
    np.testing.assert_array_equal(ex.env.alpha, 0.0)
    assert ex.progress_slider.value == 0.0


def test_jacobian_button_gives_one_bar_per_parameter(ex: Explorer) -> None:
    ex.progress_slider.value = 0.2
    ex.settle()
    ex.jacobian_button.value = True
    assert ex.wait_for_jobs()
    assert ex.job_bar.value == 100.0
    assert count_bars(ex.jacobian_bars.content) == ex.space.dim
    assert count_bars(ex.step_bars.content) == ex.space.dim
    assert "angle to the straight line" in ex.deps_md.content
    assert not ex.step_button.disabled
    expected = ex._jacobian.next_alpha  # noqa: SLF001 (the step the page proposes)
    ex.step_button.value = True
    ex.settle()
    np.testing.assert_allclose(ex.env.alpha, expected)
    assert np.linalg.norm(ex.env.alpha - 0.2) == pytest.approx(ex.config.deps.xi, rel=1e-6)
    assert ex.step_button.disabled  # the estimate belongs to the old robot


def test_a_flat_jacobian_is_drawn_again_and_explained(ex: Explorer) -> None:
    # Zero actions for 3 steps never open the door: every sparse return is the same.
    ex.reward_dropdown.value = "sparse"
    ex.redraws_number.value = 2
    try:
        ex.jacobian_button.value = True
        assert ex.wait_for_jobs()
        result = ex._jacobian  # noqa: SLF001 (what the page shows)
        assert result is not None and result.draws == 3
        assert not result.J.any()
        assert result.episodes == 3 * (ex.space.dim + 8 + 1)
        assert "J = 0" in ex.deps_md.content and "3 scene sets" in ex.deps_md.content
    finally:
        ex.reward_dropdown.value = "dense"
        ex.redraws_number.value = 0


class _HalfFlatSampler:
    """Returns g·α, except on even scene seeds, where every robot returns -20 (flat)."""

    def __init__(self, g: np.ndarray) -> None:
        self.g = g

    def sample(self, policy, alphas, seeds, deterministic, reward, horizon):  # noqa: ANN001
        returns = np.where(np.asarray(seeds) % 2 == 0, -20.0, np.asarray(alphas) @ self.g)
        return type("B", (), {"returns": returns, "env_steps": 3 * returns.size})()


@pytest.mark.parametrize("redraws", [0, 8])
def test_jacobian_job_redraws_flat_samples(redraws: int) -> None:
    dim = 6
    g = np.linspace(-1.0, 1.0, dim)
    settings = DepsSettings(n_perturbations=12, redraws=redraws)
    policy = zero_policy(3, 2)
    # A seed whose first scene set is flat.
    seed = next(s for s in range(100) if not estimate_jacobian_job(
        _HalfFlatSampler(g), policy, np.full(dim, 0.5), DepsSettings(n_perturbations=12), s,
        lambda f, t: None, lambda: None).J.any())
    reports: list[str] = []
    result = estimate_jacobian_job(_HalfFlatSampler(g), policy, np.full(dim, 0.5), settings,
                                   seed, lambda f, t: reports.append(t), lambda: None, chunk=5)
    assert result.episodes == 13 * result.draws and result.env_steps == 3 * result.episodes
    if redraws == 0:
        assert result.draws == 1 and not result.J.any()
    else:
        assert 1 < result.draws <= 1 + redraws
        assert any(t.startswith("flat: scene set 2") for t in reports)
        cos = result.J @ g / np.linalg.norm(result.J) / np.linalg.norm(g)
        assert cos > 0.999


def test_sweep_button_gives_one_bar_per_parameter(ex: Explorer) -> None:
    ex.sweep_episodes_number.value = 1
    ex.sweep_button.value = True
    assert ex.wait_for_jobs()
    assert ex.job_bar.value == 100.0, ex.sweep_md.content
    assert count_bars(ex.sweep_bars.content) == ex.space.dim
    assert "base robot: success" in ex.sweep_md.content and "95 % interval" in ex.sweep_md.content
    assert "mean actions" in ex.sweep_md.content
    assert not ex.sweep_button.disabled and not ex.jacobian_button.disabled
    # sampled actions, as the Replay tab plays them
    ex.deterministic_box.value = False
    try:
        ex.sweep_button.value = True
        assert ex.wait_for_jobs()
        assert "sampled actions" in ex.sweep_md.content, ex.sweep_md.content
        assert count_bars(ex.sweep_bars.content) == ex.space.dim
    finally:
        ex.deterministic_box.value = True     # the explorer is shared by the module's tests
        ex.settle()


def test_bad_policy_file_shows_an_error_and_keeps_running(ex: Explorer, tmp_path: Path) -> None:
    for name, content in (("bad.npz", b"not a zip"), ("bad.pickle", b"\x80\x04garbage"),
                          ("missing.npz", None)):
        path = tmp_path / name
        if content is not None:
            path.write_bytes(content)
        ex.policy_path.value = str(path)
        ex.load_policy_button.value = True
        ex.settle()
        assert "Policy not loaded" in ex.policy_md.content, name
        assert str(path) in ex.policy_md.content
    steps = ex.viewer.step_count
    time.sleep(0.3)
    assert ex.viewer.running and ex.viewer.step_count > steps
    assert ex.replay.policy is None  # still replaying what it had


def test_policy_with_wrong_observation_size_gets_a_clear_message(ex: Explorer,
                                                                 tmp_path: Path) -> None:
    path = tmp_path / "relocate_like.npz"
    GaussianMLPPolicy.random(30, 28).save(path)  # relocate/hammer-sized observations
    ex.policy_path.value = str(path)
    ex.load_policy_button.value = True
    ex.settle()
    text = ex.policy_md.content
    assert "observations of size 30" in text and f"gives {ex.replay.obs_dim}" in text
    assert "Load a policy trained on this task" in text


def test_good_policy_replays_and_survives_slider_moves(ex: Explorer, tmp_path: Path) -> None:
    path = tmp_path / "good.npz"
    GaussianMLPPolicy.random(ex.replay.obs_dim, ex.replay.act_dim, seed=3).save(path)
    ex.policy_path.value = str(path)
    ex.load_policy_button.value = True
    ex.settle()
    assert "replaying **good.npz**" in ex.policy_md.content
    t0 = ex.call(lambda: ex.replay.t)
    ex.deterministic_box.value = False
    for a in np.linspace(0.0, 0.5, 6):  # the robot changes under the running policy
        ex.progress_slider.value = float(a)
        time.sleep(0.05)
    ex.settle()
    assert ex.call(lambda: ex.replay.t) != t0 and not ex.replay.deterministic
    assert ex.viewer.running and not ex.viewer.paused
    ex.new_episode_button.value = True
    ex.settle()
    assert ex.call(lambda: ex.replay.t) < 20
    ex.deterministic_box.value = True


def test_replay_tally_gives_its_interval(ex: Explorer) -> None:
    from app.replay import EpisodeResult

    def tally() -> str:
        ex.replay.history.clear()
        ex.replay.history.extend(EpisodeResult(s, 30 * (s % 2), bool(s % 2), 0.0)
                                 for s in range(10))
        text = ex.replay.markdown()
        ex.replay.history.clear()
        return text

    # 5 of 10 is Wilson's 0.237-0.763
    assert "last 10 episodes: ❌✅❌✅❌✅❌✅❌✅ (50%: 5 of 10, 95 % interval 24–76 %)" in ex.call(tally)


def test_uploaded_policy_file_is_loaded(ex: Explorer, tmp_path: Path) -> None:
    from types import SimpleNamespace

    path = tmp_path / "up.npz"
    GaussianMLPPolicy.random(ex.replay.obs_dim, ex.replay.act_dim, seed=4).save(path)
    upload = SimpleNamespace(name="mine.npz", content=path.read_bytes())
    ex._on_upload(SimpleNamespace(target=SimpleNamespace(value=upload)))  # noqa: SLF001
    ex.settle()
    assert ex.replay.label == "mine.npz" and ex.replay.policy is not None


def test_job_runner_runs_one_job_at_a_time() -> None:
    from app.jobs import JobRunner

    runner = JobRunner()
    release = threading.Event()
    done: list[tuple[object, BaseException | None]] = []
    try:
        assert runner.submit("slow", lambda report, check: release.wait(5.0) and 7,
                             on_progress=lambda f, t: None,
                             on_done=lambda r, e: done.append((r, e)))
        assert not runner.submit("second", lambda report, check: 1,
                                 on_progress=lambda f, t: None, on_done=lambda r, e: None)
        release.set()
        deadline = time.perf_counter() + 5.0
        while not done and time.perf_counter() < deadline:
            time.sleep(0.01)
        assert done == [(7, None)] and runner.busy is None
        assert runner.submit("failing", lambda report, check: 1 / 0,
                             on_progress=lambda f, t: None,
                             on_done=lambda r, e: done.append((r, e)))
        while len(done) < 2 and time.perf_counter() < deadline:
            time.sleep(0.01)
        assert isinstance(done[1][1], ZeroDivisionError) and runner.thread.is_alive()
    finally:
        runner.stop()
    assert not runner.thread.is_alive()


class _ProtocolClient:
    """A browser stand-in on viser's websocket: counts as a client, sends GUI updates."""

    def __init__(self, port: int) -> None:
        self.ws = websockets.sync.client.connect(
            f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"],
            max_size=None, open_timeout=10)
        self._stop = threading.Event()
        self._reader = threading.Thread(target=self._drain, daemon=True)
        self._reader.start()
        # A connection is a client only after its first camera message.
        self.send({"type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0),
                   "position": (1.0, 1.0, 1.0), "fov": 1.0, "near": 0.01, "far": 100.0,
                   "image_height": 480, "image_width": 640, "look_at": (0.0, 0.0, 0.0),
                   "up_direction": (0.0, 0.0, 1.0)})

    def _drain(self) -> None:  # read everything the server sends, so it never backs up
        while not self._stop.is_set():
            try:
                self.ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except Exception:
                return

    def send(self, message: dict) -> None:
        self.ws.send(msgspec.msgpack.encode(message))

    def set_value(self, handle: viser.GuiSliderHandle, value: float) -> None:
        self.send({"type": "GuiUpdateMessage", "uuid": handle._impl.uuid,  # noqa: SLF001
                   "updates": {"value": value}})

    def close(self) -> None:
        self._stop.set()
        self.ws.close()
        self._reader.join(2.0)


def test_rapid_slider_events_from_two_clients_stay_consistent(ex: Explorer) -> None:
    port = ex.server.get_port()
    clients = [_ProtocolClient(port), _ProtocolClient(port)]
    try:
        deadline = time.perf_counter() + 10.0
        while len(ex.server.get_clients()) < 2 and time.perf_counter() < deadline:
            time.sleep(0.05)
        assert len(ex.server.get_clients()) == 2
        names = list(ex.sliders)
        rng = np.random.default_rng(0)
        steps_before = ex.viewer.step_count
        for k in range(300):  # both tabs drag, overlapping the same sliders
            c = clients[k % 2]
            name = names[int(rng.integers(0, 6))]
            c.set_value(ex.sliders[name], float(np.round(rng.uniform(), 2)))
            if k == 150:
                c.set_value(ex.progress_slider, 0.4)
        # A connection's messages are handled in order: once each client's sentinel (a
        # text box without callbacks) shows, every slider value it sent has been set.
        sentinels = (ex.policy_path, ex.run_path)
        for i, (c, box) in enumerate(zip(clients, sentinels, strict=True)):
            c.send({"type": "GuiUpdateMessage", "uuid": box._impl.uuid,  # noqa: SLF001
                    "updates": {"value": f"sentinel {i}"}})
        deadline = time.perf_counter() + 20.0
        while any(box.value != f"sentinel {i}" for i, box in enumerate(sentinels)):
            assert time.perf_counter() < deadline, "the server did not handle the burst"
            time.sleep(0.05)
        time.sleep(0.3)  # slider callbacks still running in viser's pool enqueue now
        ex.settle()
        sliders = np.array([ex.sliders[n].value for n in ex.space.names])
        np.testing.assert_allclose(ex.env.alpha, sliders)
        np.testing.assert_allclose(ex.alpha_target, sliders)
        # The scene shows this robot: every mesh node has the scale the model implies.
        scale = ex.morph.scale(ex.env.model)
        for g in sorted(ex.morph.scaled_geoms):
            node = ex.scene.node(g)
            expected = scale[g] if ex.scene.is_shown(g) else np.zeros(3)
            np.testing.assert_allclose(node.handle.batched_scales[node.index], expected,
                                       rtol=1e-5, atol=1e-7)
        assert ex.viewer.running and ex.viewer.step_count > steps_before
    finally:
        for c in clients:
            c.close()
        ex.policy_path.value = ex.run_path.value = ""


def _add_phase(path: Path, phase: int, alpha: np.ndarray, obs_dim: int,
               act_dim: int) -> np.ndarray:
    """Phase ``phase`` of a fake DEPS run, from ``alpha``; returns where it ended."""
    from herd_core.runs import RunDir

    run = RunDir(path)
    rng = np.random.default_rng(phase + 1)
    end = np.clip(alpha + 0.1 + 0.05 * rng.uniform(size=alpha.size), 0.0, 1.0)
    run.write_phase(phase, {"phase": phase, "method": "deps", "alpha_start": alpha.tolist(),
                            "l": (end - alpha).tolist(), "target": end.tolist(),
                            "J": rng.normal(size=alpha.size).tolist(), "status": "done",
                            "alpha_end": end.tolist(), "train_iters_used": 2,
                            "sim_episodes_used": 40, "success_rate": 0.7},
                    policy=GaussianMLPPolicy.random(obs_dim, act_dim, seed=phase))
    run.append_metric({"step": phase, "kind": "train", "phase": phase,
                       "success_rate": 0.5 + 0.1 * phase, "sim_episodes": 40 * (phase + 1)})
    return end


def _write_run(path: Path, dim: int, obs_dim: int, act_dim: int) -> None:
    from herd_core.assembly.placement import base_pose_record
    from herd_core.runs import RunDir

    RunDir.create(path, {"task": "door", "robot": "sawyer", "method": "deps", "alpha_dim": dim,
                         "eval_episodes": 10}, base_pose_record("door", "sawyer"))
    alpha = np.zeros(dim)
    for phase in range(3):
        alpha = _add_phase(path, phase, alpha, obs_dim, act_dim)


def test_following_a_run_parses_only_what_changed(tmp_path: Path) -> None:
    from app.runview import load_run
    from herd_core.runs import RunDir

    path = tmp_path / "run"
    _write_run(path, 4, 3, 2)
    first = load_run(path)
    end = _add_phase(path, 3, first.phase_alpha(2), 3, 2)
    with open(path / "metrics.jsonl", "ab") as f:
        f.write(b'{"step": 4, "kind": "tra')            # a record still being written
    second = load_run(path, previous=first)
    fresh = load_run(path)
    assert second.metrics == fresh.metrics and second.phases == fresh.phases
    assert [m["step"] for m in second.metrics] == [0, 1, 2, 3]     # the torn line waits
    assert second.metrics[0] is first.metrics[0]                  # not parsed again
    assert second.phases[0] is first.phases[0] and second.phases[3] is not None
    np.testing.assert_allclose(second.phase_alpha(3), end)
    # a resume cuts metrics.jsonl back to its checkpoint and writes records anew, and may
    # rewrite a phase file: what the earlier load read is gone, so it reads them again
    run = RunDir(path)
    run.truncate_metrics(len(b"".join((path / "metrics.jsonl").read_bytes().splitlines(True)[:2])))
    run.append_metric({"step": 2, "kind": "train", "phase": 2, "success_rate": 0.25,
                       "sim_episodes": 999})
    run.append_metric({"step": 3, "kind": "train", "phase": 3, "success_rate": 0.35,
                       "sim_episodes": 1999})
    run.append_metric({"step": 4, "kind": "train", "phase": 3, "success_rate": 0.45,
                       "sim_episodes": 2999})
    assert (path / "metrics.jsonl").stat().st_size > second.metrics_end   # longer, not equal
    rec = second.phases[3] | {"success_rate": 0.1}
    run.write_phase(3, rec)
    third = load_run(path, previous=second)
    assert third.metrics == load_run(path).metrics
    assert [m["sim_episodes"] for m in third.metrics] == [40, 80, 999, 1999, 2999]
    assert third.phases[3]["success_rate"] == 0.1 and third.phases[0] is second.phases[0]
    # another folder's earlier load is not reused
    other = tmp_path / "other"
    _write_run(other, 4, 3, 2)
    assert load_run(other, previous=third).metrics == load_run(other).metrics
    assert "forked" not in third.markdown()
    # a fork (herd fork) says where it branched from
    (other / "fork.json").write_text(json.dumps({
        "format": "herd-fork-v1", "parent": str(path), "step": 2, "phase": 1,
        "changed": {"eval_deterministic": [True, False]}}))
    assert ("forked from `run` in phase 1 (eval_deterministic True → False)"
            in load_run(other).markdown())
    assert "other robots" not in load_run(other).markdown()
    # a run made before herd recorded where its robot stood: the first placement's robots
    (other / "placement.json").unlink()
    assert ("**made on other robots**: its base stood at (-0.2, -0.7, 0.112) m, yaw 90°"
            in load_run(other).markdown())


def test_run_folder_shows_phases_and_scrubs_the_robot(ex: Explorer, tmp_path: Path) -> None:
    _write_run(tmp_path / "run", ex.space.dim, ex.replay.obs_dim, ex.replay.act_dim)
    ex.run_path.value = str(tmp_path / "nowhere")
    ex.load_run_button.value = True
    ex.settle()
    assert "Run not loaded" in ex.run_md.content
    from herd_core.runs import RunDir

    RunDir.create(tmp_path / "hammer", {"task": "hammer", "robot": "sawyer", "method": "deps"})
    RunDir.create(tmp_path / "expert", {"kind": "herd-expert-v1", "task": "door",
                                        "robot": "sawyer"})
    for name, message in (("hammer", "the run is hammer on sawyer"), ("expert", "expert run")):
        ex.run_path.value = str(tmp_path / name)
        ex.load_run_button.value = True
        ex.settle()
        assert "Run not loaded" in ex.run_md.content and message in ex.run_md.content
    ex.run_path.value = str(tmp_path / "run")
    ex.load_run_button.value = True
    ex.settle()
    assert ex.run is not None and "3 phases" in ex.run_md.content
    assert "stopped" in ex.run_md.content   # no result.json, no transfer holding the lock
    assert ex.alpha_plot is not None
    assert len(ex.alpha_plot.data) == 1 + len(ex.space.groups)  # x + one series per group
    assert len(ex.alpha_plot.data[0]) == 4                        # start + 3 phase ends
    assert list(ex.run_success_plot.data[1]) == pytest.approx([0.5, 0.6, 0.7])
    assert not ex.snap_button.disabled
    ex.phase_slider.value = 1  # the scrubber: phase 1's robot and policy
    ex.settle()
    np.testing.assert_allclose(ex.env.alpha, ex.run.phase_alpha(1))
    assert "phase 1" in ex.replay.label and count_bars(ex.phase_bars.content) == ex.space.dim
    assert "success 70% (7 of 10, 95 % interval 40–89 %)" in ex.phase_md.content
    ex.source_button.value = True
    ex.settle()
    ex.snap_button.value = True
    ex.settle()
    np.testing.assert_allclose(ex.env.alpha, ex.run.phase_alpha(1))
    # follow the run: a fourth phase appears while the robot and the replay stay put
    ex.follow_box.value = True
    try:
        _add_phase(tmp_path / "run", 3, ex.run.phase_alpha(2), ex.replay.obs_dim,
                   ex.replay.act_dim)
        # The follower may read the folder between the phase file and its metrics record, as
        # it may a live transfer's; it catches up on its next look.
        deadline = time.perf_counter() + 10
        while "4 phases" not in ex.run_md.content or len(ex.run_success_plot.data[1]) < 4:
            assert time.perf_counter() < deadline, ex.run_md.content
            time.sleep(0.05)
        ex.settle()
        assert len(ex.alpha_plot.data[0]) == 5 and ex.phase_slider.max == 3
        assert list(ex.run_success_plot.data[1]) == pytest.approx([0.5, 0.6, 0.7, 0.8])
        np.testing.assert_allclose(ex.env.alpha, ex.run.phase_alpha(1))
    finally:
        ex.follow_box.value = False


def test_the_arm_step_limit_follows_the_number_and_the_loaded_run(ex: Explorer,
                                                                   tmp_path: Path) -> None:
    assert ex.env.ik_max_step == ex.ik_number.value == 0.25
    ex.ik_number.value = 0.4
    ex.settle()
    assert ex.env.ik_max_step == ex.env.controller.max_step == 0.4
    assert ex._ensure_sampler().ik_max_step == 0.4      # the jobs' sampler, rebuilt with it
    ex.last_error = None
    ex.ik_number.value = 0.0
    ex.settle()
    assert ex.last_error is not None and "ik_max_step must lie in (0, 1]" in ex.last_error
    assert ex.env.ik_max_step == 0.4
    from herd_core.runs import RunDir

    for name, recorded, expected in (("fast", 0.3, 0.3), ("old", None, 0.25)):
        config = {"task": "door", "robot": "sawyer", "method": "deps", "alpha_dim": ex.space.dim}
        if recorded is not None:
            config["ik_max_step"] = recorded
        RunDir.create(tmp_path / name, config)
        ex.run_path.value = str(tmp_path / name)
        ex.load_run_button.value = True
        ex.settle()
        assert ex.env.ik_max_step == ex.ik_number.value == expected, ex.run_md.content
    assert ex._ensure_sampler().ik_max_step == 0.25


def test_train_k_iterations_draws_the_success_curve(ex: Explorer) -> None:
    ex.progress_slider.value = 0.1
    ex.settle()
    ex.k_number.value = 2
    ex.train_button.value = True
    assert ex.wait_for_jobs(timeout=180.0)
    assert "done: 2 iterations" in ex.train_md.content, ex.train_md.content
    n = ex.config.train.eval_episodes
    assert re.search(rf"last evaluation \d+% \(\d+ of {n}, 95 % interval \d+–\d+ %\)",
                     ex.train_md.content), ex.train_md.content
    x = ex.success_plot.data[0]
    assert list(x) == [1.0, 2.0]
    assert "trained 2 its" in ex.replay.label


def test_serve_explorer_on_port_zero(capsys: pytest.CaptureFixture[str]) -> None:
    from app.explorer import serve_explorer

    ex = serve_explorer(ExplorerConfig(sampler_workers=0), port=0)
    try:
        assert ex.viewer.running
        assert f"http://127.0.0.1:{ex.server.get_port()}" in capsys.readouterr().out
        np.testing.assert_array_equal(ex.env.alpha, 0.0)  # the default: Sawyer at α = 0
        assert ex.config.task == "door" and ex.config.robot == "sawyer"
    finally:
        ex.stop()
    assert not ex.viewer.running


def test_cli_flags() -> None:
    from app.cli import build_view_parser

    args = build_view_parser().parse_args([])
    assert (args.task, args.robot, args.host, args.port, args.policy, args.run, args.xml) == \
        ("door", "sawyer", "127.0.0.1", 8080, None, None, None)
    args = build_view_parser().parse_args(["--robot", "jaco", "--run", "r", "--port", "0"])
    assert args.robot == "jaco" and args.run == Path("r") and args.port == 0


def test_cli_rejects_bad_input_before_serving(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    from app.cli import view_main
    from app.explorer import Explorer

    def served(self: Explorer) -> None:  # instead of waiting for Ctrl+C
        self.stop()
        raise AssertionError("the explorer was served despite the bad input")

    monkeypatch.setattr(Explorer, "wait", served)

    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a policy")
    bad_xml = tmp_path / "bad.xml"
    bad_xml.write_text("<mujoco><worldbody><geom/></worldbody>", encoding="utf-8")
    cases = [(["--port", "70000"], "70000 is not a TCP port"),
             (["--workers", "-1"], "expected 0 or more, got -1"),
             (["--run", str(tmp_path / "missing")], "no such file or folder"),
             (["--xml", str(bad_xml)], f"--xml {bad_xml}: XML parse error"),
             (["--run", str(tmp_path)], "not a herd run folder"),
             (["--policy", str(junk)], f"policy {junk}: cannot load a policy")]
    for argv, message in cases:
        with pytest.raises(SystemExit) as stop:
            view_main([*argv, "--port", "0"] if "--port" not in argv else argv)
        err = capsys.readouterr()
        assert stop.value.code == 2 and message in err.err, (argv, err.err)
        assert "herd explorer: http" not in err.out  # no URL: it failed before serving


def test_record_refuses_bad_values_before_writing(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    from app.record import main, record

    out = tmp_path / "scenes"
    for kwargs, message in [({"frames": 0}, "frames >= 2"), ({"frames": 1}, "frames >= 2"),
                            ({"fps": 0.0}, "fps > 0"), ({"fps": float("nan")}, "fps > 0"),
                            ({"every": 0}, "every >= 1"), ({"max_faces": -5}, "max_faces")]:
        with pytest.raises(ValueError, match=message):
            record("door", "sawyer", out, **kwargs)  # type: ignore[arg-type]
    assert not out.exists()  # nothing written, so no good recording is ever replaced
    missing = tmp_path / "missing.npz"
    assert main(["--out", str(out), "--kind", "demo", "--demo", str(missing)]) == 2
    assert f"herd record: error: [Errno 2] No such file or directory: '{missing}'" in \
        capsys.readouterr().err


def test_record_writes_a_small_sweep(tmp_path: Path) -> None:
    from app.record import record

    rec = record("door", "sawyer", tmp_path, frames=3, fps=5.0, max_faces=300, stem="s")
    assert rec.viser_path.stat().st_size > 10_000 and rec.frames == 3
    assert rec.html_path is not None
    page = rec.html_path.read_text(encoding="utf-8")
    assert page.lstrip().lower().startswith("<!doctype html") or "<html" in page[:2000].lower()
    with pytest.raises(ValueError, match="needs a policy"):
        record("door", "sawyer", tmp_path, kind="replay")


def test_record_writes_a_policy_replay(tmp_path: Path) -> None:
    from app.record import record

    policy = tmp_path / "p.npz"
    GaussianMLPPolicy.random(39, 28, seed=0).save(policy)
    rec = record("door", "sawyer", tmp_path, kind="replay", policy=policy, alpha=0.5,
                 steps=6, every=2, max_faces=300, html=False)
    assert rec.frames == 3 and rec.html_path is None and rec.viser_path.is_file()
    GaussianMLPPolicy.random(46, 26, seed=0).save(policy)  # a hammer-sized policy
    with pytest.raises(ValueError, match="observations of size 46"):
        record("door", "sawyer", tmp_path, kind="replay", policy=policy)


def test_record_replays_on_a_deps_robot_from_a_phase_file(tmp_path: Path) -> None:
    """A DEPS phase's robot is not on the diagonal: the replay takes α from the phase file and
    plays on exactly that robot."""
    import json

    from app.record import main, record

    policy = tmp_path / "p.npz"
    GaussianMLPPolicy.random(39, 28, seed=0).save(policy)
    alpha = np.linspace(0.0, 0.8, 40)
    phase = tmp_path / "0007.json"
    phase.write_text(json.dumps({"phase": 7, "alpha_end": alpha.tolist()}))
    rc = main(["--kind", "replay", "--policy", str(policy), "--alpha", str(phase), "--steps", "4",
               "--every", "2", "--max-faces", "300", "--no-html", "--stem", "r",
               "--out", str(tmp_path)])
    assert rc == 0 and (tmp_path / "r.viser").is_file()
    assert main(["--kind", "replay", "--policy", str(policy), "--alpha", "1.5",
                 "--out", str(tmp_path)]) == 2
    with pytest.raises(ValueError, match="40 numbers"):
        record("door", "sawyer", tmp_path, kind="replay", policy=policy, alpha=[0.1, 0.2])


def test_record_writes_a_retargeted_demonstration(tmp_path: Path) -> None:
    from herd_core.assets import shared_data_dir

    if shared_data_dir() is None:
        pytest.skip("the YCB meshes are third-party reference data (../shared/data)")
    from app.record import record
    from herd_core.demos.retarget import RetargetResult

    frames = 6
    pose = np.tile([-0.1, 0.1, 0.0849, 1.0, 0.0, 0.0, 0.0], (frames, 1))
    zeros = np.zeros(frames)
    demo = RetargetResult(
        hand_qpos=np.zeros((frames, 30)), hand_qvel=np.zeros((frames, 30)), object_pose=pose,
        object_vel=np.zeros((frames, 6)), world_from_frame=np.eye(4), keypoint_error_mm=zeros,
        penetration_cm3=zeros, penetration_cm3_without_penalty=zeros,
        keypoint_error_mm_without_penalty=zeros, hand_qpos_without_penalty=np.zeros((frames, 30)),
        object_name="006_mustard_bottle", fps=30.0).save(tmp_path / "r.npz")
    rec = record(f"ycb:006_mustard_bottle@{demo}", "adroit", tmp_path, kind="demo", demo=demo,
                 every=2, max_faces=300, html=False)
    assert rec.frames == 3 and rec.viser_path.stat().st_size > 10_000
    assert rec.duration == pytest.approx(3 * 2 / 30.0)
    with pytest.raises(ValueError, match="needs a retargeted"):
        record("door", "sawyer", tmp_path, kind="demo")


def test_a_phase_before_any_training_replays_the_runs_expert(tmp_path: Path) -> None:
    """reference_runs/ leaves out the phase files that are the third-party expert itself: such
    a phase replays the run's expert file; a trained phase without its file replays nothing."""
    from app.runview import load_run
    from herd_core.runs import RunDir, atomic_save_policy

    expert = tmp_path / "expert.npz"
    atomic_save_policy(expert, GaussianMLPPolicy.random(39, 28, seed=0))
    path = tmp_path / "run"
    RunDir.create(path, {"task": "door", "robot": "sawyer", "method": "deps", "alpha_dim": 2,
                         "expert": str(expert)})
    run = RunDir(path)
    for phase, iters in enumerate((0, 0, 3, 0)):     # phases 0, 1 pass the check untrained
        run.write_phase(phase, {"phase": phase, "status": "done", "alpha_end": [0.1, 0.1],
                                "train_iters_used": iters},
                        policy=GaussianMLPPolicy.random(39, 28, seed=phase))
    for phase in (1, 3):
        (path / "phases" / f"{phase:04d}.npz").unlink()
    view = load_run(path)
    assert [view.phase_untrained(i) for i in range(4)] == [True, True, False, False]
    assert view.phase_policy(0) == path / "phases" / "0000.npz"
    assert view.phase_policy(1) == expert
    assert view.phase_policy(2) == path / "phases" / "0002.npz"
    assert view.phase_policy(3) is None
    expert.unlink()
    assert load_run(path).phase_policy(1) is None


def test_a_flat_jacobian_sample_is_explained(tmp_path: Path) -> None:
    """J = 0 from equal returns is not a bug to the reader: the phase view says why."""
    from app.runview import load_run
    from herd_core.runs import RunDir

    path = tmp_path / "run"
    RunDir.create(path, {"task": "door", "robot": "sawyer", "method": "deps", "alpha_dim": 2})
    run = RunDir(path)
    for phase, rho, draws in ((0, [-20.0] * 3, None), (1, [-20.0, 5.0, -20.0], 3),
                              (2, [1.0, 2.0, 3.0], None), (3, [-20.0] * 3, 4)):
        rec = {"phase": phase, "status": "done", "alpha_end": [0.1, 0.1], "J": [0.0, 0.0],
               "jacobian_rho": rho} | ({"jacobian_draws": draws} if draws else {})
        run.write_phase(phase, rec)
    view = load_run(path)
    notes = [view.phase_jacobian_note(i) for i in range(4)]
    assert notes[0].startswith("J = 0: all 3 rollouts returned -20,") and "scene sets" not in notes[0]
    assert notes[1].startswith("J from 3 scene sets")
    assert notes[2] == ""
    assert notes[3].startswith("J = 0: all 3 rollouts on 4 scene sets returned -20")
