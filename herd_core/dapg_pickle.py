"""Read the DAPG (mjrl ``gaussian_mlp.MLP``) expert pickles without torch or mjrl.

The pickles name mjrl and torch classes and rebuild every tensor through
``torch._utils._rebuild_tensor_v2(torch.storage._load_from_bytes(<legacy torch.save stream>))``.
Importing torch (or mjrl) would let the file run code from those packages, and the old torch
``nn`` internals the files name no longer exist. So the tensor rebuilders become numpy
functions, the known mjrl/torch classes become :class:`~herd_core.safe_pickle.InertObject`
attribute holders, and every other global is refused.
"""

from __future__ import annotations

import io
import math
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from herd_core.policy import GaussianMLPPolicy
from herd_core.safe_pickle import (
    InertObject,
    PickleFormatError,
    RestrictedUnpickler,
    UnsafePickleError,
    check_pickle_header,
    inert_class,
    numpy_array_globals,
    restricted_load,
    run_unpickler,
)

# A legacy ``torch.save`` stream opens with these two pickled ints (torch/serialization.py).
_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
_LEGACY_PROTOCOL = 1001

# Storage classes as the legacy stream names them (``torch.<Kind>Storage``); data is
# little-endian. BFloat16 has no numpy dtype and never occurs in mjrl policies.
_STORAGE_DTYPES: dict[str, str] = {
    "DoubleStorage": "<f8", "FloatStorage": "<f4", "HalfStorage": "<f2",
    "LongStorage": "<i8", "IntStorage": "<i4", "ShortStorage": "<i2",
    "CharStorage": "i1", "ByteStorage": "u1", "BoolStorage": "?",
}

# Classes that become inert holders: the mjrl objects themselves and the torch containers,
# layers, losses and optimisers they hold. Being inert, these cannot run code; the prefixes
# exist so that a file naming anything else (os, subprocess, builtins.eval...) is refused.
_INERT_PREFIXES: tuple[str, ...] = ("mjrl.", "torch.nn.modules.", "torch.nn.backends.",
                                    "torch.optim.")
_INERT_NAMES: frozenset[tuple[str, str]] = frozenset({
    # Namespaces mjrl's ``nonlinearity`` (torch.tanh) is fetched from with getattr.
    ("torch._C", "_VariableFunctions"), ("torch._C", "_VariableFunctionsClass"),
})

_MLP_CLASS_SUFFIX = "gaussian_mlp.MLP"

# mjrl policies and baselines hold thousands of parameters; 2**27 leaves room for anything
# real while keeping a crafted size from forcing a multi-GB allocation.
_MAX_TENSOR_ELEMENTS = 1 << 27


class TensorArray(np.ndarray):
    """A numpy array rebuilt from a pickled torch tensor.

    Hashable by identity, like ``torch.Tensor``: optimizer state in these pickles is a dict
    keyed by the parameter tensors.
    """

    __hash__ = object.__hash__  # type: ignore[assignment]


@dataclass(frozen=True)
class _StorageType:
    """What ``torch.FloatStorage`` (etc.) resolves to inside a legacy stream."""

    name: str
    dtype: np.dtype


@dataclass(frozen=True)
class _StorageRef:
    """A persistent id of the legacy stream: storage ``key``, optionally a view into it."""

    key: str
    dtype: np.dtype
    numel: int
    view: tuple[int, int] | None  # (offset, size) in elements


@dataclass(frozen=True)
class _Storage:
    """A rebuilt storage: flat data that tensors index with offset/size/stride."""

    data: np.ndarray


class _LegacyObjectUnpickler(RestrictedUnpickler):
    """The 4th pickle of a legacy stream: its storages are persistent ids, collected here."""

    def __init__(self, file: io.BytesIO, *, allowed: Mapping[tuple[str, str], Any],
                 source: str, protocol: int, records: dict[str, _StorageRef]) -> None:
        super().__init__(file, allowed=allowed, source=source, protocol=protocol)
        self._records = records

    def persistent_load(self, pid: Any) -> Any:
        ref = _parse_storage_pid(pid, self.source)
        known = self._records.setdefault(ref.key, ref)
        if (known.dtype, known.numel) != (ref.dtype, ref.numel):
            raise PickleFormatError(f"{self.source}: storage {ref.key!r} is declared twice "
                                    "with different types or sizes")
        return ref


def _parse_storage_pid(pid: Any, source: str) -> _StorageRef:
    """Validate ``('storage', <Kind>Storage, key, location, numel[, view_metadata])``."""
    if not (isinstance(pid, tuple) and len(pid) in (5, 6) and pid[0] == "storage"):
        raise UnsafePickleError(f"{source}: refused persistent id {pid!r:.120} (only torch "
                                "storage references are allowed)")
    kind, key, location, numel = pid[1:5]
    view_meta = pid[5] if len(pid) == 6 else None
    if not isinstance(kind, _StorageType):
        raise UnsafePickleError(f"{source}: storage reference of unknown type {kind!r:.80}")
    if not (isinstance(key, str) and isinstance(location, str) and _is_count(numel)):
        raise PickleFormatError(f"{source}: malformed storage reference {pid!r:.120}")
    view = None
    if view_meta is not None:
        # Old torch saved a storage slice as (view_key, offset, size) into the root storage.
        if not (isinstance(view_meta, tuple) and len(view_meta) == 3
                and _is_count(view_meta[1]) and _is_count(view_meta[2])
                and view_meta[1] + view_meta[2] <= numel):
            raise PickleFormatError(f"{source}: malformed storage view {view_meta!r:.120}")
        view = (int(view_meta[1]), int(view_meta[2]))
    return _StorageRef(key=key, dtype=kind.dtype, numel=int(numel), view=view)


def _is_count(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


class _TorchStandIns:
    """The globals a DAPG pickle may name, and the numpy code that stands in for them.

    One instance per file: it carries the file name for messages and caches the inert
    classes so that one pickled class maps to one Python type within that file.
    """

    def __init__(self, source: str) -> None:
        self.source = source
        self._inert: dict[tuple[str, str], type[InertObject]] = {}

    # -- allow-list ----------------------------------------------------------------------
    def allowed(self) -> dict[tuple[str, str], Any]:
        table = numpy_array_globals()
        table |= {
            ("torch._utils", "_rebuild_tensor_v2"): self.rebuild_tensor,
            ("torch._utils", "_rebuild_parameter"): self.rebuild_parameter,
            ("torch._utils", "_rebuild_parameter_with_state"): self.rebuild_parameter,
            ("torch.storage", "_load_from_bytes"): self.load_storage,
            ("torch", "device"): _device_name,
            ("torch", "Size"): tuple,
            ("collections", "OrderedDict"): OrderedDict,
            # Optimizer state is a defaultdict(dict); a plain dict keeps its items.
            ("collections", "defaultdict"): _plain_dict,
            ("builtins", "dict"): dict,
            ("builtins", "set"): set,
            ("builtins", "getattr"): self.inert_getattr,
            ("copyreg", "_reconstructor"): self.reconstructor,
        }
        return table

    def fallback(self, module: str, name: str) -> type[InertObject] | None:
        if (module, name) in _INERT_NAMES or module.startswith(_INERT_PREFIXES):
            return self.inert(module, name)
        return None

    def inert(self, module: str, name: str) -> type[InertObject]:
        key = (module, name)
        if key not in self._inert:
            self._inert[key] = inert_class(module, name)
        return self._inert[key]

    # -- stand-ins -----------------------------------------------------------------------
    def inert_getattr(self, obj: Any, name: Any, *default: Any) -> type[InertObject]:
        """``getattr`` restricted to inert holders: names the attribute, never fetches it."""
        cls = obj if isinstance(obj, type) else type(obj)
        if not (issubclass(cls, InertObject) and isinstance(name, str)):
            raise UnsafePickleError(f"{self.source}: refused getattr({obj!r:.80}, {name!r:.80}) "
                                    "on an object that is not an inert placeholder")
        return self.inert(cls.pickled_module, f"{cls.pickled_name}.{name}")

    def reconstructor(self, cls: Any, base: Any, state: Any = None) -> InertObject:
        # Protocol 0/1 spelling of NEWOBJ; only ever allowed to make inert holders.
        if not (isinstance(cls, type) and issubclass(cls, InertObject) and base is object):
            raise UnsafePickleError(f"{self.source}: refused copyreg._reconstructor for "
                                    f"{cls!r:.80}")
        return cls.__new__(cls)

    def rebuild_parameter(self, data: Any, requires_grad: Any = False, *rest: Any) -> TensorArray:
        if not isinstance(data, TensorArray):
            raise PickleFormatError(f"{self.source}: parameter data is {type(data).__name__}, "
                                    "not a tensor")
        return data

    def rebuild_tensor(self, storage: Any, offset: Any, size: Any, stride: Any,
                       *rest: Any) -> TensorArray:
        """numpy version of ``torch._utils._rebuild_tensor_v2`` (rest: grad flag, hooks...)."""
        if not isinstance(storage, _Storage):
            raise PickleFormatError(f"{self.source}: tensor built from {type(storage).__name__}, "
                                    "not a storage")
        if not (_is_count(offset) and isinstance(size, tuple) and isinstance(stride, tuple)
                and len(size) == len(stride) and all(map(_is_count, size + stride))):
            raise PickleFormatError(f"{self.source}: malformed tensor geometry "
                                    f"offset={offset!r:.40} size={size!r:.80} stride={stride!r:.80}")
        data = storage.data
        if math.prod(size) > _MAX_TENSOR_ELEMENTS:
            # Zero strides let a tiny storage claim a huge tensor; the copy below would be real.
            raise PickleFormatError(f"{self.source}: tensor of size {size} is implausibly large "
                                    "for a policy file")
        if 0 in size:
            return np.zeros(size, dtype=data.dtype).view(TensorArray)
        last = offset + sum((n - 1) * s for n, s in zip(size, stride, strict=True))
        # as_strided reads raw memory: the geometry must stay inside the storage.
        if last >= data.size:
            raise PickleFormatError(f"{self.source}: tensor of size {size} (offset {offset}, "
                                    f"stride {stride}) overruns its storage of {data.size}")
        view = np.lib.stride_tricks.as_strided(
            data[offset:], shape=size, strides=tuple(s * data.itemsize for s in stride),
            writeable=False)
        return np.array(view, order="C").view(TensorArray)

    def load_storage(self, payload: Any) -> _Storage:
        """numpy version of ``torch.storage._load_from_bytes``: parse a legacy torch.save."""
        source = f"{self.source} (embedded torch storage)"
        if not isinstance(payload, bytes):
            raise PickleFormatError(f"{source}: expected bytes, got {type(payload).__name__}")
        check_pickle_header(payload, source)
        stream = io.BytesIO(payload)
        if _plain_pickle(stream, source) != _LEGACY_MAGIC:
            raise PickleFormatError(f"{source}: not a legacy torch.save stream (bad magic)")
        if _plain_pickle(stream, source) != _LEGACY_PROTOCOL:
            raise PickleFormatError(f"{source}: unsupported torch.save protocol")
        sys_info = _plain_pickle(stream, source)
        if not (isinstance(sys_info, dict) and sys_info.get("little_endian") is True):
            raise PickleFormatError(f"{source}: only little-endian torch.save streams are "
                                    f"supported (sys info {sys_info!r:.120})")
        records: dict[str, _StorageRef] = {}
        kinds = {("torch", n): _StorageType(n, np.dtype(d)) for n, d in _STORAGE_DTYPES.items()}
        # torch writes every pickle of the stream with one protocol, the one the header shows.
        root = run_unpickler(_LegacyObjectUnpickler(stream, allowed=kinds, source=source,
                                                    protocol=payload[1], records=records),
                             source)
        keys = _plain_pickle(stream, source)
        if not (isinstance(keys, list) and set(keys) == set(records)
                and len(keys) == len(records)):
            raise PickleFormatError(f"{source}: storage key list {keys!r:.120} does not match "
                                    "the storages referenced")
        data = {key: _read_storage_data(stream, records[key], source) for key in keys}
        if stream.read(1):
            raise PickleFormatError(f"{source}: unexpected bytes after the storage data")
        if not isinstance(root, _StorageRef):
            raise PickleFormatError(f"{source}: stream holds {type(root).__name__}, "
                                    "not a storage")
        flat = data[root.key]
        if root.view is not None:
            flat = flat[root.view[0]:root.view[0] + root.view[1]]
        return _Storage(flat)


def _plain_pickle(stream: io.BytesIO, source: str) -> Any:
    """One pickle of literals only (ints, strings, lists, dicts): no globals at all."""
    return run_unpickler(RestrictedUnpickler(stream, allowed={}, source=source), source)


def _read_storage_data(stream: io.BytesIO, ref: _StorageRef, source: str) -> np.ndarray:
    """Per key: int64 little-endian element count, then the raw elements."""
    header = stream.read(8)
    if len(header) != 8:
        raise PickleFormatError(f"{source}: truncated storage data for key {ref.key!r}")
    count = int(np.frombuffer(header, dtype="<i8")[0])
    if count != ref.numel:
        raise PickleFormatError(f"{source}: storage {ref.key!r} holds {count} elements, "
                                f"its reference says {ref.numel}")
    raw = stream.read(count * ref.dtype.itemsize)
    if len(raw) != count * ref.dtype.itemsize:
        raise PickleFormatError(f"{source}: truncated storage data for key {ref.key!r}")
    return np.frombuffer(raw, dtype=ref.dtype).copy()


def _device_name(*args: Any) -> str:
    """``torch.device('cuda', 5)`` -> ``'cuda:5'``; the location is irrelevant to numpy."""
    if not args or not all(isinstance(a, (str, int)) for a in args):
        raise PickleFormatError(f"malformed torch.device arguments {args!r:.80}")
    return ":".join(str(a) for a in args)


def _plain_dict(*args: Any) -> dict:
    return {}


# -- policy extraction -------------------------------------------------------------------

def load_mjrl_object(path: str | Path) -> Any:
    """The restricted-unpickled object tree of an mjrl/torch pickle (policy, baseline...).

    mjrl and torch classes come back as :class:`~herd_core.safe_pickle.InertObject` holders
    (their pickled state as attributes) and tensors as :class:`TensorArray`. Raises
    :class:`UnsafePickleError` for globals outside the allow-list and ``ValueError`` for
    data that is not a well-formed pickle.
    """
    stand_ins = _TorchStandIns(str(path))
    return restricted_load(path, allowed=stand_ins.allowed(), fallback=stand_ins.fallback)


def load_dapg_policy(path: str | Path) -> GaussianMLPPolicy:
    """Load a DAPG / mjrl ``gaussian_mlp.MLP`` pickle as a :class:`GaussianMLPPolicy`.

    Nothing from torch or mjrl is imported. Raises :class:`UnsafePickleError` when the file
    names a global outside the allow-list, ``ValueError`` ("...: not a DAPG policy pickle:
    <reason>") for anything else that is not such a policy, and ``OSError`` when the file
    cannot be read.
    """
    path = Path(path)
    try:
        return _policy_from_mlp(load_mjrl_object(path), path)
    except UnsafePickleError:
        raise
    except ValueError as e:
        raise ValueError(f"{path}: not a DAPG policy pickle: {_strip_source(e, path)}") from e


def _strip_source(error: Exception, path: Path) -> str:
    text = str(error)
    prefix = f"{path}: "
    return text[len(prefix):] if text.startswith(prefix) else text


def _policy_from_mlp(obj: Any, path: Path) -> GaussianMLPPolicy:
    if not isinstance(obj, InertObject) or not _qualname(obj).endswith(_MLP_CLASS_SUFFIX):
        raise ValueError(f"the pickled object is {_describe(obj)}, not an mjrl "
                         f"{_MLP_CLASS_SUFFIX}")
    model = _attr(obj, "model", "the policy")
    _check_nonlinearity(model)
    weights, biases = _fc_layers(model)
    transforms = {name: _float_array(_transform(model, name), f"model.{name}")
                  for name in ("in_shift", "in_scale", "out_shift", "out_scale")}
    log_std = _float_array(_attr(obj, "log_std", "the policy"), "log_std")
    min_log_std = getattr(obj, "min_log_std", -3.0)
    if not isinstance(min_log_std, (int, float, np.integer, np.floating)):
        raise ValueError(f"min_log_std is {_describe(min_log_std)}, not a number")
    policy = GaussianMLPPolicy(weights=weights, biases=biases, log_std=log_std,
                               min_log_std=float(min_log_std),
                               meta={"origin": "dapg-pickle", "file": path.name}, **transforms)
    _check_declared_dims(obj, policy)
    return policy


def _fc_layers(model: Any) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Weights (out, in) and biases of ``model.fc_layers`` (a ModuleList), in layer order."""
    layers = _modules(_modules(model, "model").get("fc_layers"), "model.fc_layers")
    # ModuleList keys are '0', '1', ...; sort numerically so that depth 10+ stays ordered.
    if not layers or sorted(layers) != sorted(map(str, range(len(layers)))):
        raise ValueError(f"model.fc_layers has keys {list(layers)}, expected '0'..'n-1'")
    weights, biases = [], []
    for index in range(len(layers)):
        where = f"model.fc_layers[{index}]"
        params = getattr(layers[str(index)], "_parameters", None)
        if not isinstance(params, Mapping) or not {"weight", "bias"} <= set(params):
            raise ValueError(f"{where} is {_describe(layers[str(index)])}, not a Linear layer")
        weights.append(_float_array(params["weight"], f"{where}.weight", ndim=2))
        biases.append(_float_array(params["bias"], f"{where}.bias"))
    return weights, biases


def _modules(module: Any, where: str) -> Mapping[str, Any]:
    children = getattr(module, "_modules", None)
    if not isinstance(module, InertObject) or not isinstance(children, Mapping):
        raise ValueError(f"{where} is {_describe(module)}, not a torch module")
    return children


def _transform(model: Any, name: str) -> Any:
    # mjrl keeps the transforms as plain attributes; a registered buffer would also do.
    if name in vars(model):
        return vars(model)[name]
    buffers = getattr(model, "_buffers", None)
    if isinstance(buffers, Mapping) and name in buffers:
        return buffers[name]
    raise ValueError(f"the network has no {name}")


def _check_nonlinearity(model: Any) -> None:
    """herd's policies are tanh MLPs; an mjrl network built with relu would load wrongly."""
    nonlinearity = getattr(model, "nonlinearity", None)
    if nonlinearity is None:
        return
    is_inert = isinstance(nonlinearity, type) and issubclass(nonlinearity, InertObject)
    if not is_inert or _qualname(nonlinearity).rsplit(".", 1)[-1] != "tanh":
        raise ValueError(f"the network's nonlinearity is {_describe(nonlinearity)}; only tanh "
                         "networks are supported")


def _check_declared_dims(obj: Any, policy: GaussianMLPPolicy) -> None:
    for owner, attr, actual in ((obj, "n", policy.obs_dim), (obj, "m", policy.act_dim),
                                (obj.model, "obs_dim", policy.obs_dim),
                                (obj.model, "act_dim", policy.act_dim)):
        declared = getattr(owner, attr, None)
        if isinstance(declared, (int, np.integer)) and int(declared) != actual:
            raise ValueError(f"declared {attr}={int(declared)} but the layers give {actual}")
    if not all(np.isfinite(getattr(policy, name)).all()
               for name in ("log_std", "in_shift", "in_scale", "out_shift", "out_scale")):
        raise ValueError("log_std or the in/out transforms contain NaN or inf")


def _attr(obj: Any, name: str, owner: str) -> Any:
    if name not in vars(obj):
        raise ValueError(f"{owner} has no attribute {name!r}")
    return vars(obj)[name]


def _float_array(value: Any, where: str, ndim: int = 1) -> np.ndarray:
    if not isinstance(value, np.ndarray) or value.dtype.kind not in "fiu":
        raise ValueError(f"{where} is {_describe(value)}, not a numeric tensor")
    array = np.asarray(value, dtype=np.float64)
    if array.ndim != ndim:
        raise ValueError(f"{where} has shape {array.shape}, expected {ndim} dimension(s)")
    return array


def _qualname(obj: Any) -> str:
    # From the class: pickled state may set instance attributes of any name.
    cls = obj if isinstance(obj, type) else type(obj)
    return f"{cls.pickled_module}.{cls.pickled_name}"


def _describe(value: Any) -> str:
    if isinstance(value, InertObject) or (isinstance(value, type)
                                          and issubclass(value, InertObject)):
        return _qualname(value)
    if isinstance(value, np.ndarray):
        return f"an array {value.shape} {value.dtype}"
    return f"a {type(value).__name__}"
