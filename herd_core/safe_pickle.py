"""Restricted unpickling for third-party pickles (DAPG experts, human demonstrations).

``pickle.load`` on a downloaded file runs whatever callables the file names. Here every global a
pickle asks for is looked up in an allow-list given per use; a name that is not on it raises
:class:`UnsafePickleError` before anything is imported. The allow-list maps ``(module, name)``
to the object that stands in for it, which need not be the original: loaders substitute numpy
rebuilders or inert placeholders for torch and mjrl classes.

Every value on an allow-list must be safe to call with arbitrary arguments built from the same
pickle, because REDUCE, NEWOBJ and BUILD can call it with anything the file constructs.
"""

from __future__ import annotations

import _compat_pickle  # pickle's own Python 2 -> 3 name table
import io
import pickle
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, ClassVar

# Real pickles seen by herd are a few MB; the cap keeps a hostile or wrong path from
# pulling gigabytes into memory before the first opcode is even checked.
DEFAULT_MAX_BYTES = 1 << 30

Resolver = Callable[[str, str], Any]
"""Optional fallback for names absent from the allow-list: returns a stand-in, or None to refuse."""


class UnsafePickleError(ValueError):
    """The pickle names a global (or uses a feature) that the loader does not allow."""


class PickleFormatError(ValueError):
    """The data is not a (complete, well-formed) pickle of the expected kind."""


class RestrictedUnpickler(pickle.Unpickler):
    """An unpickler whose ``find_class`` only answers from an explicit allow-list.

    ``allowed`` maps ``(module, name)`` to the object returned for that global; ``fallback``
    may supply stand-ins for whole families of names (returning None refuses the name).
    Persistent ids are refused unless a subclass overrides :meth:`persistent_load`.
    ``protocol`` is the pickle's protocol when known: below 3, names are translated from
    their Python 2 spelling (``__builtin__.set``) as plain ``pickle`` does, so that the
    allow-list and refusal messages always speak Python 3.
    """

    def __init__(self, file: io.BufferedIOBase | io.BytesIO, *,
                 allowed: Mapping[tuple[str, str], Any], fallback: Resolver | None = None,
                 source: str = "<pickle>", protocol: int | None = None) -> None:
        super().__init__(file)
        self._allowed = dict(allowed)
        self._fallback = fallback
        self._py2_names = protocol is not None and protocol < 3
        self.source = source

    def find_class(self, module: str, name: str) -> Any:
        key = (str(module), str(name))
        if self._py2_names:
            key = _python3_name(*key)
        if key in self._allowed:
            return self._allowed[key]
        if self._fallback is not None:
            target = self._fallback(*key)
            if target is not None:
                return target
        raise UnsafePickleError(f"{self.source}: refused to load global {key[0]}.{key[1]} "
                                "(not on this loader's allow-list; nothing was imported)")

    def persistent_load(self, pid: Any) -> Any:
        # The default would only say "no persistent_load function"; a stray persistent id in
        # a file that should have none is a sign of a different or crafted format.
        raise UnsafePickleError(f"{self.source}: refused persistent id {_short_repr(pid)} "
                                "(this format has no external references)")


class InertObject:
    """Stand-in for a pickled class or function: records what it is given, runs nothing.

    Instantiating it (REDUCE, NEWOBJ) keeps the arguments; BUILD stores the pickled state as
    attributes. It defines no ``__getattr__`` and no behaviour, so nothing downstream can
    mistake it for the real object. Subclasses made by :func:`inert_class` carry the name.
    """

    pickled_module: ClassVar[str] = ""
    pickled_name: ClassVar[str] = ""

    def __new__(cls, *args: Any, **kwargs: Any) -> InertObject:
        self = super().__new__(cls)
        self.__dict__["_inert_args"] = args
        self.__dict__["_inert_kwargs"] = kwargs
        return self

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        pass

    def __setstate__(self, state: Any) -> None:
        # Same shapes pickle's default BUILD accepts: a dict, or (dict | None, slot dict).
        parts = state if isinstance(state, tuple) and len(state) == 2 else (state, None)
        for part in parts:
            if part is None:
                continue
            if not isinstance(part, dict):
                self.__dict__["_inert_state"] = part
                continue
            for key, value in part.items():
                if isinstance(key, str):
                    self.__dict__[key] = value

    def __repr__(self) -> str:
        return f"<inert {self.pickled_module}.{self.pickled_name}>"


def inert_class(module: str, name: str) -> type[InertObject]:
    """A fresh :class:`InertObject` subclass standing in for global ``module.name``."""
    attrs = {"pickled_module": module, "pickled_name": name, "__module__": __name__,
             "__qualname__": f"inert[{module}.{name}]"}
    return type(f"inert[{module}.{name}]", (InertObject,), attrs)


def check_pickle_header(data: bytes, source: str, min_protocol: int = 2) -> None:
    """Reject empty files and data that does not start like a binary pickle.

    Protocol 0 pickles are plain text, so without this any text file would get as far as an
    obscure opcode error; every format herd reads is protocol 2 or newer.
    """
    if not data:
        raise PickleFormatError(f"{source}: empty file, not a pickle")
    if data[0] != pickle.PROTO[0] or len(data) < 2:
        raise PickleFormatError(f"{source}: not a pickle file (starts with {data[:16]!r}; "
                                f"expected a protocol {min_protocol}+ pickle header)")
    if not min_protocol <= data[1] <= pickle.HIGHEST_PROTOCOL:
        raise PickleFormatError(f"{source}: unsupported pickle protocol {data[1]} "
                                f"(expected {min_protocol}..{pickle.HIGHEST_PROTOCOL})")


def restricted_loads(data: bytes, *, allowed: Mapping[tuple[str, str], Any],
                     fallback: Resolver | None = None, source: str = "<pickle>",
                     unpickler: type[RestrictedUnpickler] = RestrictedUnpickler,
                     min_protocol: int = 2) -> Any:
    """Unpickle one object from ``data`` with an allow-list; the whole buffer must be consumed.

    Raises :class:`UnsafePickleError` for refused globals and :class:`PickleFormatError` for
    anything that is not a complete pickle (empty, text, truncated, trailing bytes, corrupt).
    """
    check_pickle_header(data, source, min_protocol)
    stream = io.BytesIO(data)
    obj = run_unpickler(unpickler(stream, allowed=allowed, fallback=fallback, source=source,
                                  protocol=data[1]), source)
    if stream.tell() != len(data):
        raise PickleFormatError(f"{source}: {len(data) - stream.tell()} unexpected bytes after "
                                "the end of the pickle")
    return obj


def restricted_load(path: str | Path, *, allowed: Mapping[tuple[str, str], Any],
                    fallback: Resolver | None = None,
                    unpickler: type[RestrictedUnpickler] = RestrictedUnpickler,
                    max_bytes: int = DEFAULT_MAX_BYTES) -> Any:
    """:func:`restricted_loads` on the contents of ``path`` (read whole, up to ``max_bytes``).

    A missing or unreadable file raises the usual ``OSError``, not a format error.
    """
    path = Path(path)
    source = str(path)
    size = path.stat().st_size
    if size > max_bytes:
        raise PickleFormatError(f"{source}: {size} bytes is larger than the {max_bytes}-byte "
                                "limit for this kind of file")
    data = path.read_bytes()
    return restricted_loads(data, allowed=allowed, fallback=fallback, source=source,
                            unpickler=unpickler)


def run_unpickler(unpickler: pickle.Unpickler, source: str) -> Any:
    """``unpickler.load()`` with every failure turned into a ValueError that names ``source``.

    Stand-ins may raise anything when a crafted pickle feeds them odd arguments, so all
    exceptions are wrapped; refusals (already ValueErrors naming the source) pass through.
    """
    try:
        return unpickler.load()
    except (UnsafePickleError, PickleFormatError) as e:
        if str(e).startswith(source):
            raise
        # Raised by a stand-in, which does not know the file name.
        raise type(e)(f"{source}: {e}") from e
    except EOFError as e:
        raise PickleFormatError(f"{source}: truncated pickle (ran out of data)") from e
    except pickle.UnpicklingError as e:
        raise PickleFormatError(f"{source}: corrupt or truncated pickle ({e})") from e
    except RecursionError as e:
        raise PickleFormatError(f"{source}: pickle nests too deeply") from e
    except Exception as e:
        raise PickleFormatError(f"{source}: malformed pickle ({type(e).__name__}: {e})") from e


def numpy_array_globals() -> dict[tuple[str, str], Any]:
    """Allow-list entries for pickled numpy arrays, dtypes and scalars, at any protocol.

    Listed under both ``numpy.core`` (numpy 1.x writers) and ``numpy._core`` (numpy 2.x), and
    taken from numpy's own reduce output so that neither path is imported here (numpy 2 warns
    on ``numpy.core``). Protocol 5 rebuilds array data with ``_frombuffer``; protocol 2 has no
    bytes opcode, so Python 3 writes bytes as ``_codecs.encode(text, 'latin1')`` (or
    ``bytes()`` when empty), which get narrow stand-ins. All of these only rebuild plain data:
    object-dtype contents still pass through the same restricted ``find_class``.
    """
    import numpy as np

    reconstruct = np.zeros(1).__reduce__()[0]
    frombuffer = np.zeros(1).__reduce_ex__(5)[0]
    scalar = np.float64(0.0).__reduce__()[0]
    table: dict[tuple[str, str], Any] = {("numpy", "ndarray"): np.ndarray,
                                         ("numpy", "dtype"): np.dtype,
                                         ("_codecs", "encode"): _latin1_bytes,
                                         ("builtins", "bytes"): _empty_bytes}
    for core in ("numpy.core", "numpy._core"):
        table[(f"{core}.multiarray", "_reconstruct")] = reconstruct
        table[(f"{core}.multiarray", "scalar")] = scalar
        table[(f"{core}.numeric", "_frombuffer")] = frombuffer
    return table


def _latin1_bytes(text: Any, encoding: Any = "utf-8", errors: Any = "strict") -> bytes:
    # Only the exact call pickle writes: other codecs could import modules or decompress.
    if not (isinstance(text, str) and encoding in ("latin1", "latin-1") and errors == "strict"):
        raise UnsafePickleError(f"refused _codecs.encode with encoding {encoding!r:.40} "
                                "(only pickle's latin1 bytes encoding is allowed)")
    return text.encode("latin1")


def _empty_bytes(*args: Any) -> bytes:
    # bytes(n) would allocate n bytes; pickle only ever writes bytes() for b"".
    if args:
        raise UnsafePickleError("refused bytes(...) with arguments")
    return b""


def _python3_name(module: str, name: str) -> tuple[str, str]:
    """The Python 3 name of a global written by a protocol 0-2 pickler (pickle's fix_imports)."""
    if (module, name) in _compat_pickle.NAME_MAPPING:
        return _compat_pickle.NAME_MAPPING[(module, name)]
    return _compat_pickle.IMPORT_MAPPING.get(module, module), name


def _short_repr(value: Any, limit: int = 120) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."
