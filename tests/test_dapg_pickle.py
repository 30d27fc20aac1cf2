"""DAPG expert pickles: torch-free loading, forward-pass agreement, and refusal of hostile files."""

from __future__ import annotations

import builtins
import collections
import copy
import hashlib
import io
import os
import pickle
import pickletools
import subprocess
import sys
import types
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
import torch._utils
import torch.storage
from torch import nn

from herd_core.dapg_pickle import TensorArray, load_dapg_policy, load_mjrl_object
from herd_core.policy import GaussianMLPPolicy
from herd_core.safe_pickle import PickleFormatError, UnsafePickleError

# From shared/data/README.md.
REAL_POLICIES = {
    "door": (39, (32, 32), 28, "288dd2131b905e40852d9eb032595bb9b3aa90b0502e9341e6b0e128b803478f"),
    "hammer": (46, (32, 32), 26, "14c6b603af09acf87247f8b45d58f9671790d8e4ca0c48c8db5e1f7c98126ef4"),
    "relocate": (39, (32, 32), 30, "41432c3125c97a8eb101d5d482f062b1f9bb72239a3abccae7428ef0e66413fc"),
    "pen": (45, (64, 64), 24, "061dba4907a76b83139ae5a8d0809faa9774dd028d12ce869036b620bd728740"),
}


# -- an independent reference reader for the real files: torch's own rebuilders ---------------

class _Holder:
    """Attribute bag for mjrl / torch.nn classes in the reference reader."""

    def __new__(cls, *args: Any, **kwargs: Any) -> _Holder:
        return super().__new__(cls)

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        pass

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)


class _TorchReferenceUnpickler(pickle.Unpickler):
    """Rebuilds tensors with real torch (storages via ``torch.load(weights_only=True)``)."""

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) == ("torch.storage", "_load_from_bytes"):
            return lambda b: torch.load(io.BytesIO(b), weights_only=True)
        if module == "torch._utils" and name in ("_rebuild_tensor_v2", "_rebuild_parameter"):
            return getattr(torch._utils, name)
        if (module, name) == ("builtins", "getattr"):
            return lambda obj, attr: attr
        if module.startswith(("mjrl.", "torch.nn.", "torch._C")):
            return _Holder
        if module.startswith("numpy") or (module, name) == ("collections", "OrderedDict"):
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"reference reader refuses {module}.{name}")


def _torch_reference_mean(path: Path, obs: np.ndarray) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # TypedStorage deprecation
        mlp = _TorchReferenceUnpickler(io.BytesIO(path.read_bytes())).load()
    net = mlp.model
    assert net.nonlinearity == "tanh"
    layers = net._modules["fc_layers"]._modules
    h = (torch.from_numpy(obs) - net.in_shift.double()) / (net.in_scale.double() + 1e-8)
    for i in range(len(layers)):
        params = layers[str(i)]._parameters
        h = nn.functional.linear(h, params["weight"].double(), params["bias"].double())
        if i < len(layers) - 1:
            h = torch.tanh(h)
    return (h * net.out_scale.double() + net.out_shift.double()).detach().numpy()


@pytest.mark.parametrize("task", sorted(REAL_POLICIES))
def test_real_dapg_policy_loads_with_readme_dims(shared_data: Path, task: str) -> None:
    obs_dim, hidden, act_dim, sha = REAL_POLICIES[task]
    path = shared_data / "hand_dapg" / "dapg" / "policies" / f"{task}-v0.pickle"
    assert hashlib.sha256(path.read_bytes()).hexdigest() == sha
    policy = load_dapg_policy(path)
    assert (policy.obs_dim, policy.hidden_sizes, policy.act_dim) == (obs_dim, hidden, act_dim)
    assert policy.min_log_std == -3.0
    assert -3.0 <= policy.log_std.min() < policy.log_std.max() < 0.0

    rng = np.random.default_rng(0)
    obs = policy.in_shift + rng.standard_normal((64, obs_dim)) * np.maximum(policy.in_scale, 0.1)
    np.testing.assert_allclose(policy.mean(obs), _torch_reference_mean(path, obs),
                               rtol=1e-9, atol=1e-9)


def test_real_dapg_policy_survives_save_load(shared_data: Path, tmp_path: Path) -> None:
    policy = load_dapg_policy(shared_data / "hand_dapg" / "dapg" / "policies" / "door-v0.pickle")
    policy.save(tmp_path / "door.npz")
    again = GaussianMLPPolicy.load(tmp_path / "door.npz")
    obs = np.linspace(-1, 1, 39)
    np.testing.assert_array_equal(again.mean(obs), policy.mean(obs))
    assert again.meta["origin"] == "dapg-pickle"


# -- synthetic mjrl pickles built with real torch (no shared data needed) ---------------------

class _FakeFCNetwork(nn.Module):
    """Mimics ``mjrl.utils.fc_network.FCNetwork`` (tanh MLP with in/out transforms)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...],
                 nonlinearity: Any = torch.tanh) -> None:
        super().__init__()
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.layer_sizes = (obs_dim, *hidden, act_dim)
        self.fc_layers = nn.ModuleList(nn.Linear(a, b) for a, b in
                                       zip(self.layer_sizes[:-1], self.layer_sizes[1:], strict=True))
        self.nonlinearity = nonlinearity
        gen = torch.Generator().manual_seed(1)
        # A strided view and a float64 tensor exercise storage offsets/strides and dtypes.
        self.in_shift = torch.randn(2 * obs_dim, generator=gen)[1::2]
        self.in_scale = torch.rand(obs_dim, generator=gen, dtype=torch.float64) + 0.5
        self.out_shift = torch.randn(act_dim, generator=gen)
        self.out_scale = torch.rand(act_dim, generator=gen) + 0.5
        self.transformations = dict(in_shift=self.in_shift, in_scale=self.in_scale,
                                    out_shift=self.out_shift, out_scale=self.out_scale)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = (x - self.in_shift) / (self.in_scale.float() + 1e-8)
        for layer in self.fc_layers[:-1]:
            h = self.nonlinearity(layer(h))
        return self.fc_layers[-1](h) * self.out_scale + self.out_shift


class _FakeMLP:
    """Mimics ``mjrl.policies.gaussian_mlp.MLP``, plus an Adam state keyed by tensors."""

    network_class: type[_FakeFCNetwork] = _FakeFCNetwork

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], **net_kw: Any) -> None:
        self.n, self.m, self.min_log_std = obs_dim, act_dim, -3
        self.model = self.network_class(obs_dim, act_dim, hidden, **net_kw)
        self.log_std = (torch.ones(act_dim) * -0.7).requires_grad_()
        self.trainable_params = [*self.model.parameters(), self.log_std]
        self.old_model = copy.deepcopy(self.model)
        self.log_std_val = np.float64(self.log_std.detach().numpy())
        self.d = np.int64(sum(p.numel() for p in self.trainable_params))
        self.optimizer = torch.optim.Adam(self.trainable_params, lr=1e-3)
        loss = self.model(torch.randn(4, obs_dim)).square().sum() + self.log_std.sum()
        loss.backward()
        self.optimizer.step()


@pytest.fixture
def fake_mjrl(monkeypatch: pytest.MonkeyPatch) -> type[_FakeMLP]:
    """The fake classes under mjrl's module paths, so that pickle names them like mjrl does."""
    network = type("FCNetwork", (_FakeFCNetwork,), {"__module__": "mjrl.utils.fc_network"})
    policy = type("MLP", (_FakeMLP,), {"__module__": "mjrl.policies.gaussian_mlp",
                                       "network_class": network})
    for name in ("mjrl", "mjrl.policies", "mjrl.utils"):
        monkeypatch.setitem(sys.modules, name, types.ModuleType(name))
    for cls in (network, policy):
        module = types.ModuleType(cls.__module__)
        setattr(module, cls.__name__, cls)
        monkeypatch.setitem(sys.modules, cls.__module__, module)
    return policy


def _pickle_fake(tmp_path: Path, cls: type[_FakeMLP], *args: Any, protocol: int = 3,
                 **kwargs: Any) -> tuple[Path, _FakeMLP]:
    mlp = cls(*args, **kwargs)
    path = tmp_path / "policy.pickle"
    path.write_bytes(pickle.dumps(mlp, protocol=protocol))  # mjrl's files are protocol 3
    return path, mlp


def _globals_in(data: bytes) -> set[str]:
    return {str(arg) for op, arg, _ in pickletools.genops(data) if op.name == "GLOBAL"}


def test_torch_still_pickles_storages_as_legacy_streams(fake_mjrl: type[_FakeMLP], tmp_path: Path) -> None:
    # The loader relies on this encoding; if torch ever changes it, this says so first.
    path, _ = _pickle_fake(tmp_path, fake_mjrl, 5, 3, (4,))
    data = path.read_bytes()
    assert {"mjrl.policies.gaussian_mlp MLP", "torch._utils _rebuild_tensor_v2",
            "torch.storage _load_from_bytes"} <= _globals_in(data)
    # Storage payloads open with PROTO 2 and the 10-byte LONG1 magic; other bytes are numpy data.
    blobs = [arg for op, arg, _ in pickletools.genops(data)
             if isinstance(arg, bytes) and arg[:4] == b"\x80\x02\x8a\x0a"]
    assert len(blobs) >= 2 * 2 + 1  # two layers' weight and bias, log_std
    for blob in blobs:
        stream = io.BytesIO(blob)
        assert pickle.load(stream) == 0x1950A86A20F9469CFC6C  # literals only: plain load is safe
        assert pickle.load(stream) == 1001


@pytest.mark.parametrize("hidden, protocol", [((8, 8), 3), ((5, 7, 4), 2), ((3,) * 11, 5)])
def test_synthetic_mjrl_pickle_matches_torch_forward(fake_mjrl: type[_FakeMLP], tmp_path: Path,
                                                     hidden: tuple[int, ...], protocol: int) -> None:
    path, mlp = _pickle_fake(tmp_path, fake_mjrl, 6, 3, hidden, protocol=protocol)
    policy = load_dapg_policy(path)
    assert (policy.obs_dim, policy.hidden_sizes, policy.act_dim) == (6, hidden, 3)
    np.testing.assert_array_equal(policy.log_std, mlp.log_std.detach().numpy())
    np.testing.assert_array_equal(policy.in_shift, mlp.model.in_shift.numpy())
    np.testing.assert_array_equal(policy.in_scale, mlp.model.in_scale.numpy())
    obs = np.random.default_rng(2).standard_normal((16, 6))
    with torch.no_grad():
        expected = mlp.model(torch.from_numpy(obs).float()).double().numpy()
    np.testing.assert_allclose(policy.mean(obs), expected, rtol=1e-5, atol=1e-5)


def test_transposed_parameters_and_adam_state_rebuild(fake_mjrl: type[_FakeMLP], tmp_path: Path) -> None:
    mlp = fake_mjrl(4, 2, (3,))
    first = mlp.model.fc_layers[0]
    assert isinstance(first, nn.Linear)
    first.weight = nn.Parameter(first.weight.detach().t().contiguous().t())  # stride (1, 3)
    assert not first.weight.is_contiguous()
    path = tmp_path / "policy.pickle"
    path.write_bytes(pickle.dumps(mlp, protocol=3))
    policy = load_dapg_policy(path)
    np.testing.assert_array_equal(policy.weights[0], first.weight.detach().numpy())

    # The optimizer state dict is keyed by tensors: rebuilt arrays must be hashable.
    raw = load_mjrl_object(path)
    state = raw.optimizer.state
    assert len(state) == len(mlp.trainable_params)
    assert all(isinstance(key, TensorArray) for key in state)
    assert raw.trainable_params[0] in state
    np.testing.assert_array_equal(state[raw.trainable_params[-1]]["exp_avg"],
                                  mlp.optimizer.state[mlp.log_std]["exp_avg"].numpy())


def test_relu_network_is_refused(fake_mjrl: type[_FakeMLP], tmp_path: Path) -> None:
    path, _ = _pickle_fake(tmp_path, fake_mjrl, 4, 2, (3,), nonlinearity=torch.relu)
    with pytest.raises(ValueError, match="not a DAPG policy pickle: .*nonlinearity.*relu"):
        load_dapg_policy(path)


def test_a_pickled_torch_module_is_not_a_policy(tmp_path: Path) -> None:
    path = tmp_path / "linear.pickle"
    path.write_bytes(pickle.dumps(nn.Linear(3, 2), protocol=3))
    with pytest.raises(ValueError, match="not a DAPG policy pickle: .*torch.nn.modules.linear.Linear"):
        load_dapg_policy(path)


# -- hostile and broken files ---------------------------------------------------------------

class _Reduce:
    """Pickles as ``func(*args)``, the way a crafted file would."""

    def __init__(self, func: Any, *args: Any) -> None:
        self.func, self.args = func, args

    def __reduce__(self) -> tuple[Any, tuple]:
        return self.func, self.args


def _write(tmp_path: Path, obj: Any, protocol: int = 3) -> Path:
    path = tmp_path / "hostile.pickle"
    path.write_bytes(pickle.dumps(obj, protocol=protocol))
    return path


@pytest.mark.parametrize("protocol", [2, 4])  # GLOBAL and STACK_GLOBAL opcodes
@pytest.mark.parametrize("make", [
    lambda marker: _Reduce(os.system, f"touch {marker}"),
    lambda marker: _Reduce(builtins.eval, f"open({str(marker)!r}, 'w')"),
    lambda marker: _Reduce(builtins.exec, f"open({str(marker)!r}, 'w')"),
    lambda marker: _Reduce(subprocess.Popen, ["touch", str(marker)]),
    lambda marker: _Reduce(getattr, collections.OrderedDict, "fromkeys"),
], ids=["os.system", "eval", "exec", "subprocess.Popen", "getattr-on-real-class"])
def test_code_running_pickles_are_refused(tmp_path: Path, make: Any, protocol: int) -> None:
    marker = tmp_path / "pwned"
    path = _write(tmp_path, {"model": make(marker)}, protocol)
    with pytest.raises(UnsafePickleError, match="refused"):
        load_dapg_policy(path)
    assert not marker.exists()


def test_refusal_names_the_global(tmp_path: Path) -> None:
    path = _write(tmp_path, _Reduce(subprocess.Popen, ["true"]), protocol=2)
    assert "commands Popen" in _globals_in(path.read_bytes())  # its Python 2 spelling
    with pytest.raises(UnsafePickleError, match=r"subprocess\.Popen"):
        load_dapg_policy(path)


def test_hostile_global_inside_a_storage_stream_is_refused(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    stream = b"".join(pickle.dumps(part, protocol=2) for part in (
        0x1950A86A20F9469CFC6C, 1001, {"little_endian": True},
        _Reduce(os.system, f"touch {marker}")))
    path = _write(tmp_path, _Reduce(torch.storage._load_from_bytes, stream))
    with pytest.raises(UnsafePickleError, match="system"):
        load_dapg_policy(path)
    assert not marker.exists()


class _PersistentPickler(pickle.Pickler):
    def persistent_id(self, obj: Any) -> Any:
        return ("storage", "os", "system") if obj == "external" else None


def test_persistent_ids_are_refused(tmp_path: Path) -> None:
    buffer = io.BytesIO()
    _PersistentPickler(buffer, protocol=3).dump({"x": "external"})
    path = tmp_path / "persistent.pickle"
    path.write_bytes(buffer.getvalue())
    with pytest.raises(UnsafePickleError, match="persistent id"):
        load_dapg_policy(path)


def test_tensor_reading_past_its_storage_is_refused(tmp_path: Path) -> None:
    storage = torch.arange(4.0)._typed_storage()
    bad = _Reduce(torch._utils._rebuild_tensor_v2, storage, 2, (10,), (1,), False,
                  collections.OrderedDict())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # TypedStorage deprecation
        path = _write(tmp_path, bad)
    with pytest.raises(ValueError, match="overruns its storage"):
        load_dapg_policy(path)


def test_huge_tensor_over_a_tiny_storage_is_refused(tmp_path: Path) -> None:
    storage = torch.arange(1.0)._typed_storage()
    bad = _Reduce(torch._utils._rebuild_tensor_v2, storage, 0, (1 << 20, 1 << 20), (0, 0),
                  False, collections.OrderedDict())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # TypedStorage deprecation
        path = _write(tmp_path, bad)
    with pytest.raises(ValueError, match="implausibly large"):
        load_dapg_policy(path)


def test_error_types_are_value_errors() -> None:
    assert issubclass(UnsafePickleError, ValueError)
    assert issubclass(PickleFormatError, ValueError)


@pytest.mark.parametrize("content, message", [
    (b"", "empty file"),
    (b"hello, this is a text file\n", "not a pickle file"),
    (pickle.dumps({"weights": [1, 2, 3]}, protocol=3), "pickled object is a dict"),
    (pickle.dumps([np.zeros(3)], protocol=3), "pickled object is a list"),
    (pickle.dumps(None, protocol=3) + b"extra", "unexpected bytes"),
], ids=["empty", "text", "plain-dict", "numpy-list", "trailing-bytes"])
def test_non_policy_files_give_clear_errors(tmp_path: Path, content: bytes, message: str) -> None:
    path = tmp_path / "not-a-policy.pickle"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=f"{path}: not a DAPG policy pickle: .*{message}"):
        load_dapg_policy(path)


def test_truncated_policy_pickle_is_a_clear_error(fake_mjrl: type[_FakeMLP], tmp_path: Path) -> None:
    path, _ = _pickle_fake(tmp_path, fake_mjrl, 5, 3, (4,))
    data = path.read_bytes()
    for cut in (3, len(data) // 3, len(data) // 2, len(data) - 1):
        path.write_bytes(data[:cut])
        with pytest.raises(ValueError, match="not a DAPG policy pickle: .*truncated"):
            load_dapg_policy(path)


def test_missing_file_raises_file_not_found(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        load_dapg_policy(tmp_path / "absent.pickle")
