"""Scene and viewer tests: inline MJCF, a viser server on port 0, no browser."""

from __future__ import annotations

import importlib.util
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType

import mujoco
import numpy as np
import pytest
import viser

from app.scene import MujocoScene, SceneConfig, mat2quat
from app.viewer import Viewer, ViewerConfig, serve


def _import_run_viewer() -> ModuleType:
    """run_viewer.py is a script at the repo root, not a package module: load it by path."""
    if "run_viewer" in sys.modules:
        return sys.modules["run_viewer"]
    path = Path(__file__).resolve().parent.parent / "run_viewer.py"
    spec = importlib.util.spec_from_file_location("run_viewer", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["run_viewer"] = module  # dataclasses look their module up while executing
    spec.loader.exec_module(module)
    return module


run_viewer = _import_run_viewer()

# A free body with one geom of each kind, a static box and plane, and a group-4 capsule
# (ADROIT's collision group) that must not get a node by default.
_XML = """
<mujoco>
  <asset>
    <material name="red" rgba="1 0 0 1"/>
    <mesh name="tet" vertex="0 0 0  0.1 0 0  0 0.1 0  0 0 0.1"
          face="0 2 1  0 1 3  0 3 2  1 2 3"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="2 2 0.1"/>
    <geom name="table" type="box" size="0.3 0.2 0.05" pos="0 0 -0.05" rgba="0.2 0.4 0.6 1"/>
    <body name="thing" pos="0 0 1">
      <freejoint/>
      <geom name="box" type="box" size="0.1 0.05 0.02" pos="0.3 0 0" rgba="0 1 0 1"/>
      <geom name="sphere" type="sphere" size="0.05" pos="0 0.3 0" material="red"/>
      <geom name="capsule" type="capsule" size="0.03 0.1" pos="-0.3 0 0" euler="0 90 0"/>
      <geom name="mesh" type="mesh" mesh="tet" pos="0 -0.3 0"/>
      <geom name="collision" type="capsule" size="0.02 0.05" group="4"/>
      <geom name="ghost" type="sphere" size="0.02" rgba="1 1 1 0"/>
    </body>
  </worldbody>
</mujoco>
"""


def _gid(model: mujoco.MjModel, name: str) -> int:
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)


def _ref_quat(xmat: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, xmat)
    return q


def _batched(scene: MujocoScene, geom_id: int) -> tuple[viser.BatchedMeshHandle, int]:
    node = scene.node(geom_id)
    assert isinstance(node.handle, viser.BatchedMeshHandle) and node.index is not None
    return node.handle, node.index


def _scale(scene: MujocoScene, geom_id: int) -> np.ndarray:
    handle, index = _batched(scene, geom_id)
    assert handle.batched_scales is not None
    return handle.batched_scales[index]


def _position(scene: MujocoScene, geom_id: int) -> np.ndarray:
    handle, index = _batched(scene, geom_id)
    return handle.batched_positions[index]


def _same_rotation(q1: np.ndarray, q2: np.ndarray) -> bool:
    return abs(abs(float(np.dot(q1, q2))) - 1.0) < 1e-5


def _wait_until(cond: Callable[[], bool], timeout: float = 1.5) -> bool:
    deadline = time.perf_counter() + timeout
    while time.perf_counter() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


@pytest.fixture
def server() -> Iterator[viser.ViserServer]:
    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    try:
        s.stop()
    except RuntimeError:
        pass


@pytest.fixture
def model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(_XML)


@pytest.fixture
def moved_data(model: mujoco.MjModel) -> mujoco.MjData:
    data = mujoco.MjData(model)
    data.qpos[:3] = [0.4, -0.2, 1.3]
    data.qpos[3:7] = np.array([0.8, 0.1, -0.4, 0.3]) / np.linalg.norm([0.8, 0.1, -0.4, 0.3])
    mujoco.mj_forward(model, data)
    return data


# -- scene -----------------------------------------------------------------------------


def test_nodes_for_visible_geoms_only(server: viser.ViserServer, model: mujoco.MjModel) -> None:
    scene = MujocoScene(server, model)
    expected = sorted(_gid(model, n) for n in ("floor", "table", "box", "sphere", "capsule",
                                                "mesh"))
    assert scene.geom_ids.tolist() == expected
    assert isinstance(scene.node(_gid(model, "floor")).handle, viser.GridHandle)
    # Batching: far fewer handles than geoms would be if each shape had its own.
    assert len(scene.handles) == 6  # moving box/sphere/cylinder/mesh, static box, plane

    with_collision = MujocoScene(server, model, SceneConfig(visible_groups=frozenset({0, 4}),
                                                            root="/other"))
    assert _gid(model, "collision") in with_collision.geom_ids.tolist()
    assert _gid(model, "mesh") in with_collision.geom_ids.tolist()  # mesh is group 0 here


def test_update_moves_nodes_to_geom_poses(server: viser.ViserServer, model: mujoco.MjModel,
                                          moved_data: mujoco.MjData) -> None:
    scene = MujocoScene(server, model)
    scene.update(moved_data)
    for g in scene.geom_ids:
        if scene.node(int(g)).index is None:
            continue  # the plane is static
        handle, index = _batched(scene, int(g))
        np.testing.assert_allclose(handle.batched_positions[index], moved_data.geom_xpos[g],
                                   atol=1e-6)
        assert _same_rotation(handle.batched_wxyzs[index], _ref_quat(moved_data.geom_xmat[g]))

    # The capsule's caps sit at +-half-length along the geom's z axis.
    c = _gid(model, "capsule")
    axis = moved_data.geom_xmat[c].reshape(3, 3)[:, 2]
    caps = _batched(scene, _gid(model, "sphere"))[0].batched_positions
    for sign in (1.0, -1.0):
        target = moved_data.geom_xpos[c] + sign * 0.1 * axis
        assert np.min(np.linalg.norm(caps - target, axis=1)) < 1e-6

    # Static geoms were placed at build time and stay where the model puts them.
    np.testing.assert_allclose(_position(scene, _gid(model, "table")), [0.0, 0.0, -0.05],
                               atol=1e-6)


def test_refresh_shapes_rescales_and_hides(server: viser.ViserServer, model: mujoco.MjModel,
                                           moved_data: mujoco.MjData) -> None:
    scene = MujocoScene(server, model)
    scene.update(moved_data)
    c, b, s = _gid(model, "capsule"), _gid(model, "box"), _gid(model, "sphere")
    box_handle, _ = _batched(scene, b)
    sphere_handle, _ = _batched(scene, s)
    mesh_before = box_handle.vertices.copy()
    np.testing.assert_allclose(_scale(scene, c), [0.03, 0.03, 0.1], rtol=1e-6)

    model.geom_size[c] = [0.06, 0.15, 0.0]
    model.geom_size[b] = [0.2, 0.05, 0.01]
    scene.refresh_shapes(model)
    np.testing.assert_allclose(_scale(scene, c), [0.06, 0.06, 0.15], rtol=1e-6)
    np.testing.assert_allclose(_scale(scene, b), [0.2, 0.05, 0.01], rtol=1e-6)
    np.testing.assert_array_equal(box_handle.vertices, mesh_before)  # no mesh re-send
    # Caps follow the new half-length without waiting for the next frame.
    axis = moved_data.geom_xmat[c].reshape(3, 3)[:, 2]
    caps = sphere_handle.batched_positions
    target = moved_data.geom_xpos[c] + 0.15 * axis
    assert np.min(np.linalg.norm(caps - target, axis=1)) < 1e-6

    # Zero size hides: the instance collapses, a batch with nothing left is hidden.
    model.geom_size[s, 0] = 0.0
    model.geom_size[b, 1] = 1e-7
    scene.refresh_shapes(model)
    assert not scene.is_shown(s) and not scene.is_shown(b) and scene.is_shown(c)
    np.testing.assert_array_equal(_scale(scene, s), [0.0, 0.0, 0.0])
    assert sphere_handle.visible  # the capsule caps still live in the sphere batch
    assert not box_handle.visible

    model.geom_size[b] = [0.1, 0.05, 0.02]
    scene.refresh_shapes(model)
    assert scene.is_shown(b) and box_handle.visible
    np.testing.assert_allclose(_scale(scene, b), [0.1, 0.05, 0.02], rtol=1e-6)


def test_refresh_shapes_mesh_scale_and_static_pose(server: viser.ViserServer,
                                                   model: mujoco.MjModel) -> None:
    scene = MujocoScene(server, model)
    m = _gid(model, "mesh")
    np.testing.assert_allclose(_scale(scene, m), [1.0, 1.0, 1.0])
    scale = np.ones((model.ngeom, 3))
    scale[m] = [2.0, 1.0, 0.5]
    scene.refresh_shapes(model, mesh_scale=scale)
    np.testing.assert_allclose(_scale(scene, m), [2.0, 1.0, 0.5])

    # None keeps the last mesh scale; a morphed static geom is re-placed from the model.
    t = _gid(model, "table")
    model.geom_pos[t] = [0.1, 0.0, -0.05]
    scene.refresh_shapes(model)
    np.testing.assert_allclose(_scale(scene, m), [2.0, 1.0, 0.5])
    np.testing.assert_allclose(_position(scene, t), [0.1, 0.0, -0.05], atol=1e-6)

    scene.refresh_shapes(model, mesh_scale=np.zeros(model.ngeom))
    assert not scene.is_shown(m) and not _batched(scene, m)[0].visible
    with pytest.raises(ValueError, match="mesh_scale"):
        scene.refresh_shapes(model, mesh_scale=np.ones((2, 3)))


def test_mat2quat_matches_mujoco() -> None:
    rng = np.random.default_rng(0)
    quats = rng.normal(size=(200, 4))
    # Half-turns about each axis: trace -1, where a naive formula divides by zero.
    quats[:3] = np.eye(4)[1:]
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    mats = np.zeros((len(quats), 9))
    for i, q in enumerate(quats):
        mujoco.mju_quat2Mat(mats[i], q)
    ours = mat2quat(mats)
    assert np.all(ours[:, 0] >= 0)
    assert all(_same_rotation(a, b) for a, b in zip(ours, quats, strict=True))


def test_adroit_door_shows_visual_group() -> None:
    from herd_core.assets import adroit_asset_dir

    model = mujoco.MjModel.from_xml_path(str(adroit_asset_dir() / "adroit_door.xml"))
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        scene = MujocoScene(server, model)
        shown = set(scene.geom_ids.tolist())
        groups = np.asarray(model.geom_group)
        assert {g for g in range(model.ngeom) if groups[g] == 1} <= shown  # hand meshes
        assert not {g for g in range(model.ngeom) if groups[g] == 4} & shown  # collision
        assert not scene.skipped
    finally:
        server.stop()


# -- viewer ----------------------------------------------------------------------------


def test_sim_thread_runs_commands_from_other_threads(server: viser.ViserServer,
                                                     model: mujoco.MjModel) -> None:
    data = mujoco.MjData(model)
    step_threads: set[int] = set()

    def step(m: mujoco.MjModel, d: mujoco.MjData) -> None:
        step_threads.add(threading.get_ident())
        mujoco.mj_step(m, d)

    viewer = Viewer(model, data, server, step_fn=step).start()
    try:
        results: list[int] = []
        worker = threading.Thread(target=lambda: results.append(
            viewer.call(threading.get_ident)))
        worker.start()
        worker.join(2.0)
        assert results == [viewer.sim_thread.ident]
        assert _wait_until(lambda: viewer.step_count > 5)
        assert step_threads == {viewer.sim_thread.ident}
        # Real-time pacing: sim time never runs ahead of wall time (speed 1).
        assert viewer.call(lambda: data.time) < 1.5
        assert _wait_until(lambda: viewer.frame_count > 1)

        failing = viewer.submit(lambda: 1 / 0)
        with pytest.raises(ZeroDivisionError):
            failing.result(1.0)
        assert viewer.running  # a failing command does not kill the loop
    finally:
        viewer.stop()


def test_gui_callbacks_only_enqueue(server: viser.ViserServer, model: mujoco.MjModel) -> None:
    data = mujoco.MjData(model)
    viewer = Viewer(model, data, server, config=ViewerConfig(start_paused=True)).start()
    try:
        viewer.call(lambda: mujoco.mj_step(model, data))
        viewer.speed_slider.value = 2.0  # runs the callback here, like a browser event would
        viewer.pause_button.value = True  # click: play
        assert viewer.call(lambda: (viewer.paused, viewer.speed)) == (False, 2.0)
        assert viewer.pause_button.label == "Pause"
        viewer.reset_button.value = True
        viewer.set_paused(True).result(1.0)
        assert viewer.call(lambda: data.time) < 0.1
        assert viewer.step_count < 50
    finally:
        viewer.stop()


def test_step_fn_error_pauses_instead_of_crashing(server: viser.ViserServer,
                                                  model: mujoco.MjModel) -> None:
    def bad_step(m: mujoco.MjModel, d: mujoco.MjData) -> None:
        raise RuntimeError("boom")

    viewer = Viewer(model, mujoco.MjData(model), server, step_fn=bad_step).start()
    try:
        assert _wait_until(lambda: viewer.paused)
        assert viewer.running
        assert viewer.call(lambda: "boom" in viewer.status.content)
    finally:
        viewer.stop()


def test_serve_port0_and_clean_stop(model: mujoco.MjModel) -> None:
    viewer = serve(model, mujoco.MjData(model), port=0)
    assert viewer.server.get_port() > 0
    assert viewer.running
    viewer.stop()
    assert not viewer.running
    viewer.stop()  # idempotent
    with pytest.raises(RuntimeError):
        viewer.submit(lambda: None)


# -- CLI -------------------------------------------------------------------------------


def test_cli_defaults_and_xml_source(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    args = run_viewer.build_parser().parse_args([])
    assert (args.task, args.robot, args.host, args.port, args.policy, args.xml) == \
        ("door", "sawyer", "127.0.0.1", 8080, None, None)

    xml = tmp_path / "scene.xml"
    xml.write_text(_XML)
    source = run_viewer.load_source(run_viewer.build_parser().parse_args(["--xml", str(xml)]))
    assert source.model.ngeom == 8 and "MJCF" in source.label



def _fake_herd_core_exports(monkeypatch: pytest.MonkeyPatch, make_env: object | None) -> None:
    """Make ``from herd_core import make_env`` give ``make_env`` (None: fail to import)."""
    import herd_core

    def lookup(name: str) -> object:
        if name == "make_env" and make_env is not None:
            return make_env
        raise AttributeError(name)

    # herd_core resolves its exports lazily through a module __getattr__; replace that.
    monkeypatch.setattr(herd_core, "__getattr__", lookup, raising=False)


def test_cli_falls_back_to_gym_scene(monkeypatch: pytest.MonkeyPatch) -> None:
    _fake_herd_core_exports(monkeypatch, None)
    source = run_viewer.load_source(run_viewer.build_parser().parse_args(["--task", "hammer"]))
    assert "ADROIT hammer" in source.label and source.model.ngeom > 0
    assert source.step_fn is None  # passive: the viewer's default mj_step


def test_cli_steps_herd_env_with_zero_actions(monkeypatch: pytest.MonkeyPatch) -> None:
    class FakeEnv:
        """Just what run_viewer uses of a gymnasium env."""

        def __init__(self, task: str, robot: str) -> None:
            self.args = (task, robot)
            self.model = mujoco.MjModel.from_xml_string(_XML)
            self.data = mujoco.MjData(self.model)
            self.unwrapped = self
            self.action_space = type("Box", (), {"shape": (3,), "dtype": np.float64})()
            self.actions: list[np.ndarray] = []
            self.resets = 0

        def reset(self, seed: int | None = None) -> tuple[None, dict]:
            self.resets += 1
            return None, {}

        def step(self, action: np.ndarray) -> tuple[None, float, bool, bool, dict]:
            self.actions.append(action)
            mujoco.mj_step(self.model, self.data)
            return None, 0.0, False, len(self.actions) % 2 == 0, {}

        def close(self) -> None:
            pass

    envs: list[FakeEnv] = []
    _fake_herd_core_exports(monkeypatch, lambda task, robot: envs.append(FakeEnv(task, robot))
                            or envs[-1])
    source = run_viewer.load_source(
        run_viewer.build_parser().parse_args(["--task", "relocate", "--robot", "jaco"]))
    env = envs[0]
    assert env.args == ("relocate", "jaco") and source.model is env.model
    assert source.step_fn is not None and source.reset_fn is not None
    source.step_fn(source.model, source.data)
    source.step_fn(source.model, source.data)  # truncated: resets
    assert all(np.array_equal(a, np.zeros(3)) for a in env.actions)
    assert env.resets == 2 and source.data.time > 0
