"""The one result store of the book: how a stored result is named, written, read and counted.

Both caches store through it: the trained learners and re-learning stages
(:mod:`chaos_naf.runs.cache`) and every other computation of the chapters
(:mod:`chaos_naf.runs.memo`).

* **Key** (:func:`entry_key`): a sha256 (24 hex digits) of the entry's kind, its JSON key data
  (what the result depends on besides code), the source of the package modules that make it as
  imported (:func:`~chaos_naf.runs.provenance.source_digest`; always this module's, the ground
  floor's and the method wings' but ``ours/sb3.py``, :data:`KEYED_SOURCES`), the package version
  and the versions of the libraries (:data:`VERSIONS`: Python, numpy, scipy, torch, numba,
  llvmlite, gymnasium, stable-baselines3, and the machine's architecture).
* **Fingerprint** (:func:`fingerprint`): a plant, a controller or any other object in key data, by
  its code and state. Its class and every class of its MRO are described by their code (the
  bytecode, constants and defaults of every function, the values of the globals and closures those
  functions read, recursively), wherever the class is defined (a package module, a script, a
  notebook cell), and the instance by every attribute (a wrapped plant such as ``Rescaled``'s
  included); classes of modules of :data:`KEYED_SOURCES` are named, since their source is in every
  key. An object that cannot be described (an attribute of a kind the description does not know,
  such as an open file or a lock) raises :class:`UncacheableSystem`; a training run, a re-learning
  or a region estimate of such a plant is computed, not stored, with one :class:`CacheWarning`.
* **Entry**: one ``.npz`` file ``{kind}-{key}.npz``, written atomically
  (:func:`~chaos_naf.base.files.write_npz_atomically`, the usual file mode), whose ``meta`` record
  holds :data:`ENTRY_FORMAT`, its key and a manifest of its arrays (dtype and shape of each).
* **Damage**: an entry that is not a regular file (a folder, a link, a FIFO, a device), truncated,
  unreadable, of another format or key, or whose arrays differ from its manifest, is computed again
  and replaced, with one :class:`CacheWarning`; a missing entry is computed without one. An entry
  that cannot be written (a full disk, its name held by a folder) gives one :class:`CacheWarning`
  and the result is returned uncached.
* **Log**: every read or computation through the store is appended to :data:`CACHE_LOG`.
"""
from __future__ import annotations

import datetime
import decimal
import fractions
import functools
import hashlib
import json
import os
import sys
import sysconfig
import types
import warnings
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from ..base.version import __version__
from ..base.files import read_npz_entry, remove_stale_temporaries_of, write_npz_atomically
from .provenance import PACKAGE, library_versions, source_digest, wing_sources

__all__ = ["CACHE_LOG", "CacheWarning", "UncacheableSystem", "DamagedEntry", "ENTRY_FORMAT", "VERSIONS",
           "KEYED_SOURCES", "STORE_SOURCES", "entry_key", "fingerprint", "manifest", "read_entry", "write_entry",
           "read_stored", "warn"]

#: (kind, read from the store?) of every entry read or computed by this process, in order (the
#: book's chapters say how much of their work came from the store).
CACHE_LOG: list[tuple[str, bool]] = []

#: Recorded in every entry; an entry of another format is computed again.
ENTRY_FORMAT = "chaos_naf.store/1"

#: The modules of ``runs`` that every key covers: the store and what it names results by.
STORE_SOURCES = ("runs/provenance.py", "runs/store.py")

#: The package modules whose source every key covers (package-relative): the ground floor and the
#: method wings but another library's agents (``ours/sb3.py``, which no NAF training run imports),
#: and the store.
KEYED_SOURCES = wing_sources(excluding=("ours/sb3.py",)) + STORE_SOURCES

#: What every stored result runs on besides the package: its version, numpy, scipy (region
#: clustering, the ODE solver, the OU filter), torch, numba and its LLVM (the compiled engine),
#: gymnasium and stable-baselines3 (where installed), Python and the machine's architecture.
VERSIONS = {"chaos_naf": __version__,
            **library_versions(("numpy", "scipy", "torch", "numba", "llvmlite", "gymnasium", "stable-baselines3"))}


class CacheWarning(UserWarning):
    """The store could not be used for one result (an entry was damaged or cannot be written, or
    an object of its key cannot be described); the result was computed."""


class UncacheableSystem(ValueError):
    """An object (a plant, a controller) whose code or state cannot be described for a key."""


class DamagedEntry(ValueError):
    """A stored entry that does not hold what its name promises."""


def warn(message: str, stacklevel: int = 3) -> None:
    """One :class:`CacheWarning` of ``message`` on one line."""
    warnings.warn(" ".join(message.split()), CacheWarning, stacklevel=stacklevel)


# -------------------------------------------------------------------------------------- the key
source_digest(KEYED_SOURCES)   # read as imported: an edit made while this process runs does not enter its keys


def entry_key(kind: str, data: Any, sources: Sequence[str] = ()) -> str:
    """The key of an entry of ``kind`` (see the module's text): ``data`` is its JSON key data,
    ``sources`` the package modules (package-relative) beyond :data:`KEYED_SOURCES` that make it."""
    modules = tuple(sorted(set(KEYED_SOURCES) | set(sources)))
    text = json.dumps({"kind": kind, "data": data, "source": source_digest(modules), "versions": VERSIONS},
                      sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:24]


# ------------------------------------------------------------------------------ the fingerprint
#: The modules whose source every key covers (:data:`KEYED_SOURCES`): their classes are named.
_HASHED_MODULES = frozenset(("chaos_naf." + name[:-3].replace("/", ".")).removesuffix(".__init__")
                            for name in KEYED_SOURCES)


def _library_roots() -> tuple[str, ...]:
    roots = set()
    for name in ("stdlib", "platstdlib", "purelib", "platlib"):
        path = sysconfig.get_paths().get(name)
        if path:
            roots.add(os.path.realpath(path))
    for prefix in {sys.base_prefix, sys.prefix, sys.exec_prefix}:
        roots.add(os.path.realpath(os.path.join(prefix, "lib")))
    return tuple(sorted(roots))


_LIBRARY_ROOTS = _library_roots()
_SKIPPED_CLASS_ENTRIES = {"__dict__", "__weakref__", "__module__", "__doc__", "__qualname__", "__annotations__",
                          "__orig_bases__", "__parameters__", "__abstractmethods__", "__firstlineno__",
                          "__static_attributes__"}


def _module_kind(name: str | None) -> str:
    """'package' (source in the key), 'library' (version in the key) or 'user' (described)."""
    if not name:
        return "user"
    if name in _HASHED_MODULES or name == "chaos_naf":
        return "package"
    if name == "builtins" or name in sys.builtin_module_names:
        return "library"
    module = sys.modules.get(name)
    file = getattr(module, "__file__", None)
    if module is None or not file:
        return "user"
    path = os.path.realpath(file)
    if path.startswith(str(PACKAGE) + os.sep):
        return "package-unhashed"
    return "library" if _is_library_file(path) else "user"


def _is_library_file(path: str) -> bool:
    path = os.path.realpath(path) if os.path.isabs(path) else path
    return any(path.startswith(root + os.sep) for root in _LIBRARY_ROOTS)


def _functions_of(value) -> list:
    if isinstance(value, types.FunctionType):
        return [value]
    found = []
    if isinstance(value, type):
        for item in vars(value).values():
            item = getattr(item, "__func__", item)
            if isinstance(item, property):
                item = item.fget
            if isinstance(item, types.FunctionType):
                found.append(item)
    return found


def _code_kind(value) -> str:
    """Like :func:`_module_kind`, but a class or function whose code lives outside the libraries is
    'user' whatever module it names (``__main__`` is pytest's or a tool's module under ``-m``)."""
    kind = _module_kind(getattr(value, "__module__", None))
    if kind == "package":
        return kind
    files = [f.__code__.co_filename for f in _functions_of(value)]
    if files:
        return "library" if all(_is_library_file(f) for f in files) else "user"
    return kind


def _library_version(name: str) -> str | None:
    top = sys.modules.get(name.split(".")[0])
    version = getattr(top, "__version__", None)
    return version if isinstance(version, str) else None


class _Describer:
    """A JSON-able description of code and values, for hashing; raises :class:`UncacheableSystem`
    for what it cannot describe."""

    MAX_DEPTH = 60

    def __init__(self):
        self.seen: dict[int, int] = {}
        self.keep: list = []    # keeps described objects alive, so their ids stay unique

    def value(self, value, depth: int = 0):
        if depth > self.MAX_DEPTH:
            raise UncacheableSystem("its state is nested too deeply to describe")
        if value is None or isinstance(value, (bool, str)):
            return value
        if isinstance(value, int):
            return ["int", str(value)]
        if isinstance(value, float):
            return ["float", repr(value)]
        if isinstance(value, complex):
            return ["complex", repr(value)]
        if isinstance(value, (bytes, bytearray)):
            return ["bytes", hashlib.sha256(bytes(value)).hexdigest()]
        if isinstance(value, np.generic):
            return ["np", value.dtype.str, repr(value.item())]
        if isinstance(value, np.ndarray):
            if value.dtype.hasobject:
                return ["ndarray-object", list(value.shape), [self.value(v, depth + 1) for v in value.ravel()]]
            return ["ndarray", value.dtype.str, list(value.shape),
                    hashlib.sha256(np.ascontiguousarray(value).tobytes()).hexdigest()]
        if isinstance(value, torch.Tensor):
            array = value.detach().cpu()
            return ["tensor", str(array.dtype), list(array.shape),
                    hashlib.sha256(array.contiguous().view(torch.uint8).numpy().tobytes()).hexdigest()
                    if array.numel() else ""]
        if isinstance(value, (types.ModuleType, type, types.FunctionType, types.BuiltinFunctionType,
                              types.MethodType, types.CodeType)) or callable(value) and not hasattr(value, "__dict__"):
            return self.code(value, depth)
        marker = id(value)
        if marker in self.seen:
            return ["ref", self.seen[marker]]
        self.seen[marker] = len(self.seen)
        self.keep.append(value)
        if isinstance(value, (list, tuple)):
            return [type(value).__name__, [self.value(v, depth + 1) for v in value]]
        if isinstance(value, (set, frozenset)):
            items = [self.value(v, depth + 1) for v in value]
            return [type(value).__name__, sorted(items, key=lambda item: json.dumps(item, sort_keys=True))]
        if isinstance(value, dict):
            items = [[self.value(k, depth + 1), self.value(v, depth + 1)] for k, v in value.items()]
            return ["dict", sorted(items, key=lambda item: json.dumps(item[0], sort_keys=True))]
        if isinstance(value, np.random.Generator):
            return ["Generator", self.value(value.bit_generator.state, depth + 1)]
        if isinstance(value, np.random.RandomState):
            return ["RandomState", self.value(value.get_state(legacy=False), depth + 1)]
        if isinstance(value, np.random.SeedSequence):
            return ["SeedSequence", self.value(value.state, depth + 1)]
        if isinstance(value, functools.partial):
            return ["partial", self.code(value.func, depth + 1), self.value(value.args, depth + 1),
                    self.value(value.keywords, depth + 1)]
        if isinstance(value, (staticmethod, classmethod)):
            return [type(value).__name__, self.code(value.__func__, depth + 1)]
        if isinstance(value, property):
            return ["property", *[self.code(f, depth + 1) if f is not None else None
                                  for f in (value.fget, value.fset, value.fdel)]]
        if isinstance(value, (types.MemberDescriptorType, types.GetSetDescriptorType)):
            return ["descriptor", value.__name__]
        if isinstance(value, (Path, range, slice, decimal.Decimal, fractions.Fraction, datetime.date,
                              datetime.time, datetime.timedelta, type(Ellipsis), type(NotImplemented))):
            return ["repr", type(value).__qualname__, repr(value)]
        state = {}
        if hasattr(value, "__dict__"):
            state.update(vars(value))
        for cls in type(value).__mro__:
            for slot in getattr(cls, "__slots__", ()) if not isinstance(getattr(cls, "__slots__", ()), str) else (
                    cls.__slots__,):
                if slot not in ("__dict__", "__weakref__") and hasattr(value, slot):
                    state[slot] = getattr(value, slot)
        if not state and not hasattr(value, "__dict__"):
            raise UncacheableSystem(f"it holds a {type(value).__module__}.{type(value).__qualname__} object, "
                                    f"which the cache cannot describe")
        return ["object", self.code(type(value), depth + 1),
                {name: self.value(item, depth + 1) for name, item in sorted(state.items())}]

    def code(self, value, depth: int = 0):
        """Modules, classes, functions and methods: named where their source or version is in the
        key, else described by their code."""
        if depth > self.MAX_DEPTH:
            raise UncacheableSystem("its code is nested too deeply to describe")
        if isinstance(value, types.ModuleType):
            kind = _module_kind(value.__name__)
            if kind == "user" and getattr(value, "__file__", None) and os.path.isfile(value.__file__):
                with open(value.__file__, "rb") as stream:
                    return ["module", value.__name__, hashlib.sha256(stream.read()).hexdigest()]
            return ["module", value.__name__, _library_version(value.__name__) if kind == "library" else kind]
        if isinstance(value, types.MethodType):
            return ["method", self.code(value.__func__, depth + 1), self.value(value.__self__, depth + 1)]
        if isinstance(value, types.CodeType):
            return self._code_object(value, None, depth + 1)
        module = getattr(value, "__module__", None)
        name = f"{module}.{getattr(value, '__qualname__', getattr(value, '__name__', '?'))}"
        kind = _code_kind(value) if isinstance(value, (type, types.FunctionType)) else _module_kind(module)
        if kind in ("package", "library") or not isinstance(value, (type, types.FunctionType)):
            if kind == "user" and not isinstance(value, (type, types.FunctionType)) and hasattr(value, "__dict__"):
                return self.value(value, depth + 1)   # a callable object of a user class
            return ["named", name, _library_version(module or "") if kind == "library" else kind]
        marker = id(value)
        if marker in self.seen:
            return ["ref", self.seen[marker]]
        self.seen[marker] = len(self.seen)
        self.keep.append(value)
        if isinstance(value, type):
            entries = {key: item for key, item in vars(value).items()
                       if key not in _SKIPPED_CLASS_ENTRIES and not key.startswith("_abc_")}
            return ["class", name, [self.code(base, depth + 1) for base in value.__bases__],
                    {key: self.value(item, depth + 1) for key, item in sorted(entries.items())}]
        function = value
        closure = [self.value(cell.cell_contents, depth + 1) if _cell_filled(cell) else "<empty>"
                   for cell in (function.__closure__ or ())]
        return ["function", name, self._code_object(function.__code__, function.__globals__, depth + 1),
                self.value(function.__defaults__, depth + 1), self.value(function.__kwdefaults__, depth + 1), closure]

    def _code_object(self, code: types.CodeType, globals_: dict | None, depth: int):
        constants = [self._code_object(c, globals_, depth + 1) if isinstance(c, types.CodeType) else self.value(c, depth + 1)
                     for c in code.co_consts]
        read = {}
        if globals_ is not None:
            for name in code.co_names:
                if name in globals_ and name not in read:
                    read[name] = self.value(globals_[name], depth + 1)
        return ["code", code.co_code.hex(), constants, list(code.co_names), code.co_argcount,
                code.co_posonlyargcount, code.co_kwonlyargcount, code.co_flags, read]


def _cell_filled(cell) -> bool:
    try:
        cell.cell_contents
    except ValueError:
        return False
    return True


def fingerprint(value: Any) -> str:
    """sha256 of the description of ``value``: its class's code and its whole state (see the
    module's text). Raises :class:`UncacheableSystem` (a ``ValueError``) for what it cannot describe."""
    describer = _Describer()
    try:
        text = json.dumps(describer.value(value), sort_keys=True)
    except UncacheableSystem:
        raise
    except (RecursionError, TypeError, ValueError, AttributeError) as error:
        raise UncacheableSystem(f"its code or state cannot be described ({type(error).__name__})") from None
    return hashlib.sha256(text.encode()).hexdigest()


# ------------------------------------------------------------------------------------ the entries
def manifest(arrays: dict) -> dict:
    """Name → [dtype, shape] of every array of ``arrays``."""
    return {name: [np.asarray(a).dtype.str, list(np.asarray(a).shape)] for name, a in arrays.items()}


def write_entry(arrays: dict, path: Path, key: str, meta: dict | None = None) -> None:
    """Store ``arrays`` (no ``meta`` among them) as the entry ``path`` of ``key`` atomically, with a
    ``meta`` record of ``meta``, :data:`ENTRY_FORMAT`, the key and the manifest; where that fails
    (the disk is full, the entry's name is held by a folder), say so in one warning and go on: the
    result is returned uncached."""
    if "meta" in arrays:
        raise ValueError("an entry's arrays may not be named 'meta' (the store's record)")
    record = dict(meta or {}, format=ENTRY_FORMAT, key=key, arrays=manifest(arrays))
    try:
        write_npz_atomically({**arrays, "meta": np.array(json.dumps(record))}, path)
    except OSError as error:
        warn(f"cache: cannot store the entry {str(path)!r} ({error.strerror or error}); the result is not cached",
             stacklevel=4)


def read_entry(path: Path, key: str) -> tuple[dict, dict]:
    """The meta record and the arrays of the entry ``path``, checked against its manifest and
    ``key``; :class:`DamagedEntry` (or what numpy raises for a damaged archive) otherwise."""
    arrays = read_npz_entry(path)
    if arrays is None:
        raise DamagedEntry("not a regular file of at most 8 GiB (a folder, a link, a pipe or a device)")
    if "meta" not in arrays:
        raise DamagedEntry("no meta record")
    meta = json.loads(str(arrays.pop("meta")))
    if not isinstance(meta, dict) or meta.get("format") != ENTRY_FORMAT:
        raise DamagedEntry(f"format {meta.get('format') if isinstance(meta, dict) else None!r}, "
                           f"expected {ENTRY_FORMAT!r}")
    if meta.get("key") != key:
        raise DamagedEntry(f"it was stored under key {meta.get('key')!r}")
    if meta.get("arrays") != manifest(arrays):
        raise DamagedEntry("its arrays differ from its manifest")
    return meta, arrays


def read_stored(path: Path, key: str, load: Callable[[dict, dict], Any], who: str) -> tuple[bool, Any]:
    """``(True, load(meta, arrays))`` of the entry ``path`` of ``key``; ``(False, None)`` where it
    is missing, or damaged (one :class:`CacheWarning` naming ``who``; ``load`` raises for what
    its kind of entry must hold): the result is to be computed again. Stale temporaries of the
    entry go first."""
    remove_stale_temporaries_of(path)
    if not os.path.lexists(path):
        return False, None
    try:
        return True, load(*read_entry(path, key))
    except Exception as error:   # noqa: BLE001 - any damage means: compute it again
        warn(f"{who}: the cache entry {str(path)!r} is damaged ({_reason(error)}); computing it again", stacklevel=4)
        return False, None


def _reason(error: BaseException) -> str:
    text = " ".join(str(error).split())[:200]
    if isinstance(error, DamagedEntry):
        return text
    return type(error).__name__ + (f": {text}" if text else "")
