"""Hand Manipulation Suite glove demonstrations: numpy-only loading and size checks."""

from __future__ import annotations

import codecs
import collections
import datetime
import hashlib
import os
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from herd_core.demos.glove import GloveDemo, load_glove_demos
from herd_core.safe_pickle import UnsafePickleError

DOOR_DEMOS_SHA256 = "d6ec9a090261f901e5c9bf10082799e30c8d34c3f28aef4026e492a1aefc96c3"


def test_real_door_demos(shared_data: Path) -> None:
    path = shared_data / "hand_dapg" / "dapg" / "demonstrations" / "door-v0_demos.pickle"
    assert hashlib.sha256(path.read_bytes()).hexdigest() == DOOR_DEMOS_SHA256
    demos = load_glove_demos(path, obs_dim=39, act_dim=28)
    assert len(demos) == 25
    assert all(isinstance(d, GloveDemo) for d in demos)
    lengths = [d.length for d in demos]
    assert min(lengths) == 223 and max(lengths) == 300
    for demo in demos:
        assert demo.observations.shape == (demo.length, 39)
        assert demo.rewards.shape == (demo.length,)
        assert demo.actions.dtype == np.float64
        assert {k: v.shape for k, v in demo.init_state.items()} == {
            "qpos": (30,), "qvel": (30,), "door_body_pos": (3,)}
    # Kept unclipped, as recorded (README: about -1.28..1.37).
    actions = np.concatenate([d.actions for d in demos])
    assert -1.3 < actions.min() < -1.0 and 1.0 < actions.max() < 1.4


def test_real_door_demos_with_wrong_act_dim(shared_data: Path) -> None:
    path = shared_data / "hand_dapg" / "dapg" / "demonstrations" / "door-v0_demos.pickle"
    with pytest.raises(ValueError, match=r"demo 0: key 'actions' has shape \(300, 28\), "
                                         r"expected .*\(300, 30\)"):
        load_glove_demos(path, obs_dim=39, act_dim=30)


# -- synthetic files ------------------------------------------------------------------------

def _demo_dict(steps: int, obs_dim: int = 5, act_dim: int = 3, seed: int = 0) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    return {
        "observations": rng.standard_normal((steps, obs_dim)),
        "actions": rng.uniform(-1.3, 1.3, (steps, act_dim)).astype(np.float32),
        "rewards": rng.standard_normal(steps),
        "init_state_dict": {"qpos": rng.standard_normal(7), "qvel": np.zeros(7),
                            "door_body_pos": np.array([0.0, 1.0, 2.0])},
    }


def _write(tmp_path: Path, obj: Any, protocol: int = 3) -> Path:
    path = tmp_path / "demos.pickle"
    path.write_bytes(pickle.dumps(obj, protocol=protocol))
    return path


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_synthetic_demos_round_trip(tmp_path: Path, protocol: int) -> None:
    raw = [_demo_dict(10, seed=0), _demo_dict(4, seed=1)]
    demos = load_glove_demos(_write(tmp_path, raw, protocol), obs_dim=5, act_dim=3)
    assert [d.length for d in demos] == [10, 4]
    for demo, entry in zip(demos, raw, strict=True):
        np.testing.assert_array_equal(demo.observations, entry["observations"])
        np.testing.assert_array_equal(demo.actions, entry["actions"])  # float32 -> float64, unclipped
        assert demo.actions.dtype == np.float64
        np.testing.assert_array_equal(demo.rewards, entry["rewards"])
        assert demo.init_state.keys() == entry["init_state_dict"].keys()
        np.testing.assert_array_equal(demo.init_state["door_body_pos"], [0.0, 1.0, 2.0])


def test_numpy2_module_names_are_accepted(tmp_path: Path) -> None:
    # numpy 2 writes numpy._core.multiarray; GLOBAL opcodes hold names as plain text.
    data = pickle.dumps([_demo_dict(3)], protocol=2)
    assert b"numpy.core.multiarray" in data
    path = tmp_path / "demos.pickle"
    path.write_bytes(data.replace(b"numpy.core.multiarray", b"numpy._core.multiarray"))
    (demo,) = load_glove_demos(path, obs_dim=5, act_dim=3)
    assert demo.length == 3


def test_numpy_scalars_in_init_state(tmp_path: Path) -> None:
    entry = _demo_dict(3)
    entry["init_state_dict"]["door_angle"] = np.float64(0.25)
    (demo,) = load_glove_demos(_write(tmp_path, [entry]), obs_dim=5, act_dim=3)
    assert demo.init_state["door_angle"].shape == () and demo.init_state["door_angle"] == 0.25


@pytest.mark.parametrize("key, change, message", [
    ("observations", lambda d: d["observations"][:, :4], r"demo 1: key 'observations' has shape "
                                                         r"\(6, 4\), expected \(T, obs_dim\) = \(6, 5\)"),
    ("actions", lambda d: np.zeros((6, 2)), r"demo 1: key 'actions' has shape \(6, 2\), "
                                            r"expected \(T, act_dim\) = \(6, 3\)"),
    ("rewards", lambda d: np.zeros(7), r"demo 1: key 'rewards' has shape \(7,\), expected \(T,\)"),
    ("observations", lambda d: d["observations"][:5], r"demo 1: key 'observations' has shape \(5, 5\)"),
    ("actions", lambda d: np.full((6, 3), np.nan), r"demo 1: key 'actions' contains NaN"),
    ("actions", lambda d: np.array(["a"] * 6), r"demo 1: key 'actions' is an array of dtype <U1"),
    ("rewards", lambda d: list(range(6)), r"demo 1: key 'rewards' is a list"),
    ("init_state_dict", lambda d: [1, 2], r"demo 1: key 'init_state_dict' is a list"),
    ("init_state_dict", lambda d: {"qpos": "x"}, r"init_state_dict'\['qpos'\] is a str"),
])
def test_wrong_sizes_name_demo_and_key(tmp_path: Path, key: str, change: Any, message: str) -> None:
    raw = [_demo_dict(4), _demo_dict(6)]
    raw[1][key] = change(raw[1])
    with pytest.raises(ValueError, match=message):
        load_glove_demos(_write(tmp_path, raw), obs_dim=5, act_dim=3)


def test_missing_key_is_named(tmp_path: Path) -> None:
    entry = _demo_dict(3)
    del entry["init_state_dict"]
    with pytest.raises(ValueError, match=r"demo 0 lacks key\(s\) \['init_state_dict'\]"):
        load_glove_demos(_write(tmp_path, [entry]), obs_dim=5, act_dim=3)


@pytest.mark.parametrize("content, message", [
    ({"observations": np.zeros((3, 5))}, "holds a dict, expected a list"),
    ([], "list is empty"),
    ([np.zeros(3)], "demo 0 is a ndarray, expected a dict"),
    ([_demo_dict(3), "x"], "demo 1 is a str"),
    ([{**_demo_dict(3), "actions": np.zeros((0, 3))}], "expected at least one step"),
])
def test_not_a_list_of_demo_dicts(tmp_path: Path, content: Any, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        load_glove_demos(_write(tmp_path, content), obs_dim=5, act_dim=3)


@pytest.mark.parametrize("content, message", [
    (b"", "empty file"),
    (b"observations,actions\n1,2\n", "not a pickle file"),
])
def test_non_pickle_files(tmp_path: Path, content: bytes, message: str) -> None:
    path = tmp_path / "demos.pickle"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=message):
        load_glove_demos(path, obs_dim=5, act_dim=3)


def test_truncated_demo_file(tmp_path: Path) -> None:
    data = pickle.dumps([_demo_dict(20)], protocol=3)
    path = tmp_path / "demos.pickle"
    for cut in (2, len(data) // 2, len(data) - 1):
        path.write_bytes(data[:cut])
        with pytest.raises(ValueError, match="truncated"):
            load_glove_demos(path, obs_dim=5, act_dim=3)


class _Reduce:
    def __init__(self, func: Any, *args: Any) -> None:
        self.func, self.args = func, args

    def __reduce__(self) -> tuple[Any, tuple]:
        return self.func, self.args


@pytest.mark.parametrize("value, refused", [
    (collections.OrderedDict(a=np.zeros(2)), r"collections\.OrderedDict"),
    (datetime.date(2022, 12, 1), r"datetime\.date"),
    (np.zeros(3, dtype=object), None),  # object arrays are refused after loading (below)
])
def test_non_numpy_classes_are_refused(tmp_path: Path, value: Any, refused: str | None) -> None:
    entry = _demo_dict(3)
    entry["init_state_dict"]["extra"] = value
    path = _write(tmp_path, [entry])
    if refused is None:
        with pytest.raises(ValueError, match="'extra'\\] is an array of dtype object"):
            load_glove_demos(path, obs_dim=5, act_dim=3)
        return
    with pytest.raises(UnsafePickleError, match=f"refused to load global {refused}"):
        load_glove_demos(path, obs_dim=5, act_dim=3)


def test_code_running_demo_file_is_refused(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    entry = _demo_dict(3)
    entry["rewards"] = _Reduce(os.system, f"touch {marker}")
    with pytest.raises(UnsafePickleError, match="system"):
        load_glove_demos(_write(tmp_path, [entry]), obs_dim=5, act_dim=3)
    assert not marker.exists()


@pytest.mark.parametrize("call, message", [
    (lambda: _Reduce(codecs.encode, b"x" * 64, "zlib_codec"), "only pickle's latin1"),
    (lambda: _Reduce(codecs.encode, "x", "rot13"), "only pickle's latin1"),
    (lambda: _Reduce(bytes, 1 << 40), r"refused bytes\(\.\.\.\)"),
])
def test_protocol2_bytes_helpers_are_narrow(tmp_path: Path, call: Any, message: str) -> None:
    path = _write(tmp_path, [call()], protocol=2)
    with pytest.raises(UnsafePickleError, match=f"^{path}: .*{message}"):
        load_glove_demos(path, obs_dim=5, act_dim=3)


def test_dims_must_be_positive(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="obs_dim must be a positive int"):
        load_glove_demos(tmp_path / "whatever.pickle", obs_dim=0, act_dim=3)
