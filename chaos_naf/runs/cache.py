"""A result cache for the book: chapters that need the same trained learners compute them once.

The key (:func:`cache_key`) hashes everything a training run executes or reads:

* the configuration (:meth:`~chaos_naf.Config.fingerprint`) and the seeds;
* the system: its class and every class of its MRO, described by their code (the bytecode,
  constants and defaults of every function, the values of the globals and closures those functions
  read, recursively), wherever the class is defined (a package module, a script, a notebook cell),
  and the state of the instance (every attribute, a wrapped plant such as ``Rescaled``'s included);
  classes of the package are named, since their source is in the next item;
* the source of every module of the method wings (``chaos_naf/paper``, ``chaos_naf/ours``) and of
  the modules of ``runs`` a training goes through (:data:`TRAINING_SOURCES`), as imported;
* the versions of Python, numpy, scipy (region clustering, the ODE solver, the OU filter) and torch,
  and the machine's architecture (both from :mod:`chaos_naf.runs.provenance`, which
  :mod:`chaos_naf.runs.memo` uses too).

A system that cannot be described (an attribute of a kind the description does not know, such as
an open file) is trained without the cache, with one :class:`CacheWarning`.

Entries are single ``.npz`` files written atomically
(:func:`~chaos_naf.paper.files.write_npz_atomically`, the usual file mode) that record their key and
a manifest of their arrays. An entry is checked when it is read (its key, seeds, region, the shape,
type and finiteness of every weight, the shapes of every record); a damaged, truncated, empty or
foreign entry is computed again and replaced, with one :class:`CacheWarning`.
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
from typing import TYPE_CHECKING, Sequence

import numpy as np
import torch

from .. import __version__
from ..ours.methods import Config
from ..ours.relearning import RelearningStage, relearn_arrays, relearning_plan, stages_from_arrays
from ..paper.algorithm import TrainingResult
from ..paper.files import read_npz_entry, remove_stale_temporaries_of, write_npz_atomically
from ..paper.region import BoxRegion
from ..paper.systems import ControlledMap
from ..paper.task import make_task
from ..paper.validation import check_seeds
from .parallel import train_in_parallel
from .provenance import PACKAGE, library_versions, source_digest, wing_sources
from .result_arrays import check_result_arrays, result_from_arrays, result_to_arrays

if TYPE_CHECKING:
    from ..paper.systems import GumowskiMira

__all__ = ["TRAINING_SOURCES", "CACHE_LOG", "cache_key", "cached_train", "cached_relearn", "CacheWarning", "UncacheableSystem",
           "ENTRY_FORMAT"]

#: (kind, read from the cache?) of every cached_train and cached_relearn call of this process, in order
#: (the book's chapters say how much of their work came from the cache).
CACHE_LOG: list[tuple[str, bool]] = []

#: Modules of the method wings that no NAF training run imports (another library's agents).
NOT_TRAINING = ("ours/sb3.py",)

#: The source files whose code a training run may execute: both method wings and the modules of
#: ``runs`` it goes through.
TRAINING_SOURCES = wing_sources(excluding=NOT_TRAINING) + (
    "runs/cache.py", "runs/parallel.py", "runs/provenance.py", "runs/result_arrays.py")

#: Recorded in every entry; an entry of another format is computed again.
ENTRY_FORMAT = "chaos_naf.cache/2"


class CacheWarning(UserWarning):
    """The cache could not be used for one call (an entry was damaged, or a system cannot be
    described); the result was computed."""


class UncacheableSystem(ValueError):
    """A system whose code or state cannot be described for a cache key."""


#: Digest of the package source as imported (:func:`~chaos_naf.runs.provenance.source_digest`).
_SOURCE_DIGEST = source_digest(TRAINING_SOURCES)

#: The modules whose source :data:`_SOURCE_DIGEST` covers.
_HASHED_MODULES = frozenset(("chaos_naf." + name[:-3].replace("/", ".")).removesuffix(".__init__")
                            for name in TRAINING_SOURCES)

#: What a training run runs on besides the package: numpy, scipy (region clustering, the ODE
#: solver, the OU filter), torch, numba and its LLVM (the compiled engine), Python and the machine's architecture.
_LIBRARIES = library_versions(("numpy", "scipy", "torch", "numba", "llvmlite"))


# ------------------------------------------------------------------------------- the description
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


def _system_fingerprint(system: ControlledMap | None):
    if system is None:
        return None  # the config's Gumowski–Mira map (its b and eta are in the config)
    describer = _Describer()
    try:
        description = {"class": describer.code(type(system)), "state": describer.value(system)}
        text = json.dumps(description, sort_keys=True)
    except UncacheableSystem:
        raise
    except (RecursionError, TypeError, ValueError, AttributeError) as error:
        raise UncacheableSystem(f"its code or state cannot be described ({type(error).__name__})") from None
    return {"name": getattr(system, "name", None), "description": hashlib.sha256(text.encode()).hexdigest()}


# ---------------------------------------------------------------------------------- arguments
def _check_training_arguments(config, seeds, system, progress) -> list[int]:
    if not isinstance(config, Config):
        raise ValueError(f"config must be a chaos_naf.Config; got {type(config).__name__}")
    seeds = check_seeds(seeds)
    if system is not None and not isinstance(system, ControlledMap):
        raise ValueError(f"system must be a chaos_naf ControlledMap or None; got {type(system).__name__}")
    if not isinstance(progress, (bool, np.bool_)):
        raise ValueError(f"progress must be True or False; got {progress!r}")
    state_dim = 2 if system is None else system.state_dim
    input_dim = 1 if system is None else system.input_dim
    if len(config.init_low) != state_dim:
        raise ValueError(f"init_low and init_high must have one entry per state ({state_dim}); got "
                         f"{config.init_low!r} and {config.init_high!r}")
    config.check_fits(len(seeds), state_dim, input_dim, name="len(seeds)")
    return seeds


def _cache_folder(cache_dir) -> Path:
    """``cache_dir`` as a folder the cache can write in (created if missing); ValueError otherwise."""
    if not isinstance(cache_dir, (str, os.PathLike)) or isinstance(os.fspath(cache_dir), bytes):
        raise ValueError(f"cache_dir must be a folder path or None; got {cache_dir!r}")
    folder = Path(cache_dir)
    if not str(cache_dir).strip():
        raise ValueError(f"cache_dir must name a folder; got {cache_dir!r}")
    if os.path.lexists(folder) and not folder.is_dir():
        raise ValueError(f"cache_dir {str(folder)!r} exists and is not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".probe.{os.getpid()}.tmp"
        probe.write_bytes(b"probe")
        probe.unlink()
    except OSError as error:
        raise ValueError(f"cache_dir {str(folder)!r} cannot be written ({error.strerror or error})") from None
    return folder


def cache_key(config: Config, seeds: Sequence[int], system: ControlledMap | None = None) -> str:
    """The hash that names a cached training result (see the module's docstring). Raises
    :class:`UncacheableSystem` (a ``ValueError``) for a system it cannot describe."""
    if not isinstance(config, Config):
        raise ValueError(f"config must be a chaos_naf.Config; got {type(config).__name__}")
    text = json.dumps({"config": config.fingerprint(), "seeds": check_seeds(seeds),
                       "system": _system_fingerprint(system), "libraries": _LIBRARIES, "version": __version__,
                       "source": _SOURCE_DIGEST}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def _warn(message: str) -> None:
    warnings.warn(" ".join(message.split()), CacheWarning, stacklevel=3)


# ---------------------------------------------------------------------------------- training
def cached_train(config: Config, seeds: Sequence[int], cache_dir: str | os.PathLike | None = "_cache",
                 progress: bool = True, system: ControlledMap | None = None, workers: int | None = 1) -> TrainingResult:
    """:func:`chaos_naf.train`, or its stored result when the same key was computed before.
    ``workers`` processes share the learners of a run that is computed
    (:func:`~chaos_naf.runs.parallel.train_in_parallel`: bitwise the one-process result, so the
    key does not depend on it; None: every core available).

    ``system`` replaces the config's Gumowski–Mira map (any :class:`ControlledMap`; its region is
    estimated from its own uncontrolled data as in :func:`~chaos_naf.paper.task.make_task`); its
    code and state are part of the key. A bad argument raises a ``ValueError`` before any work;
    ``cache_dir=None`` trains without the cache.
    """
    seeds = _check_training_arguments(config, seeds, system, progress)
    path = key = None
    if cache_dir is not None:
        folder = _cache_folder(cache_dir)
        try:
            key = cache_key(config, seeds, system)
        except UncacheableSystem as error:
            _warn(f"cached_train: the system {type(system).__qualname__} cannot be part of a cache key ({error}); "
                  f"training without the cache")
        else:
            path = folder / f"train-{key}.npz"
            remove_stale_temporaries_of(path)
            if path.exists():
                try:
                    result = _load(path, key, config, seeds, system)
                    CACHE_LOG.append(("train", True))
                    return result
                except Exception as error:   # noqa: BLE001 - any damage means: compute it again
                    _warn(f"cached_train: the cache entry {str(path)!r} is damaged ({_reason(error)}); "
                          f"computing it again")
    task = make_task(config, system=system) if system is not None else None
    result = train_in_parallel(config, seeds, workers=workers, task=task, progress=bool(progress))
    if path is not None:
        _save(result, path, key)
    CACHE_LOG.append(("train", False))
    return result


def _reason(error: BaseException) -> str:
    text = " ".join(str(error).split())[:200]
    if isinstance(error, _Damaged):
        return text
    return type(error).__name__ + (f": {text}" if text else "")


def _manifest(arrays: dict) -> dict:
    return {name: [np.asarray(a).dtype.str, list(np.asarray(a).shape)] for name, a in arrays.items()}


def _save(result: TrainingResult, path: Path, key: str) -> None:
    arrays = result_to_arrays(result)
    meta = json.loads(str(arrays.pop("meta")))
    meta.update(format=ENTRY_FORMAT, key=key, arrays=_manifest(arrays))
    arrays["meta"] = np.array(json.dumps(meta))
    store_entry(arrays, path)


def store_entry(arrays: dict, path: Path) -> None:
    """Write a cache entry atomically; where that fails (the disk is full, the entry's name is
    held by a folder), say so in one warning and go on: the result is returned uncached."""
    try:
        write_npz_atomically(arrays, path)
    except OSError as error:
        _warn(f"cache: cannot store the entry {str(path)!r} ({error.strerror or error}); the result is not cached")


class _Damaged(ValueError):
    """A cache entry that does not hold what its name promises."""


def _checked_region(data, dim: int) -> BoxRegion:
    region = BoxRegion.from_dict(data)
    center, low, high = (np.asarray(v, dtype=float) for v in (region.center, region.low, region.high))
    if not (center.shape == low.shape == high.shape == (dim,) and np.all(np.isfinite(center))
            and np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(low < high)
            and np.all(low <= center) and np.all(center <= high)):
        raise _Damaged(f"its region {data!r} is not a finite box of dimension {dim}")
    return region


def _read_entry(path: Path, key: str) -> tuple[dict, dict]:
    """The meta data and the arrays of an entry, checked against its manifest and ``key``."""
    arrays = read_npz_entry(path)
    if arrays is None:
        raise _Damaged("not a regular file of at most 8 GiB (a folder, a link, a pipe or a device)")
    if "meta" not in arrays:
        raise _Damaged("no meta record")
    meta = json.loads(str(arrays.pop("meta")))
    if not isinstance(meta, dict) or meta.get("format") != ENTRY_FORMAT:
        raise _Damaged(f"format {meta.get('format') if isinstance(meta, dict) else None!r}, expected {ENTRY_FORMAT!r}")
    if meta.get("key") != key:
        raise _Damaged(f"it was stored under key {meta.get('key')!r}")
    if meta.get("arrays") != _manifest(arrays):
        raise _Damaged("its arrays differ from its manifest")
    return meta, arrays


def _load(path: Path, key: str, config: Config, seeds: list, system: ControlledMap | None) -> TrainingResult:
    meta, arrays = _read_entry(path, key)
    state_dim, input_dim = (2, 1) if system is None else (system.state_dim, system.input_dim)
    try:
        check_result_arrays(meta, arrays, config, seeds, state_dim, input_dim)
    except ValueError as error:
        raise _Damaged(str(error)) from None
    region = _checked_region(meta.get("region"), state_dim)
    task = make_task(config, system=system, region=region)
    return result_from_arrays({**arrays, "meta": np.array(json.dumps(meta))}, config, task)


# -------------------------------------------------------------------------------- relearning
def cached_relearn(result: TrainingResult, rows: Sequence[int], system: GumowskiMira, behaviours: int, *,
                   seed_offset: int, cache_dir: str | os.PathLike | None = "_cache",
                   progress: bool = False) -> list[RelearningStage]:
    """:func:`chaos_naf.ours.relearning.relearn` through the cache: one ``.npz`` file per call, whose
    key covers the training key of the stages' config and seeds, the new plant and the starting
    weights. A damaged entry is computed again (one :class:`CacheWarning`)."""
    plan = relearning_plan(result, rows, system, behaviours, seed_offset=seed_offset)
    path = key = None
    if cache_dir is not None:
        folder = _cache_folder(cache_dir)
        try:
            training = cache_key(plan.config.replace(behaviours=plan.behaviours), plan.seeds)
            plant = _system_fingerprint(system)
        except UncacheableSystem as error:
            _warn(f"cached_relearn: the plant cannot be part of a cache key ({error}); computing without the cache")
        else:
            key_text = json.dumps({"training": training, "plant": plant, "initial": plan.digest(),
                                   "stages": plan.behaviours}, sort_keys=True)
            key = hashlib.sha256(key_text.encode()).hexdigest()[:24]
            path = folder / f"relearn-{key}.npz"
            remove_stale_temporaries_of(path)
            if path.exists():
                try:
                    stages = _load_stages(path, key, plan)
                    CACHE_LOG.append(("relearn", True))
                    return stages
                except Exception as error:   # noqa: BLE001 - any damage means: compute it again
                    _warn(f"cached_relearn: the cache entry {str(path)!r} is damaged ({_reason(error)}); "
                          f"computing it again")
    arrays = relearn_arrays(plan, progress)
    CACHE_LOG.append(("relearn", False))
    if path is not None:
        stored = dict(arrays)
        stored["meta"] = np.array(json.dumps({"format": ENTRY_FORMAT, "key": key, "arrays": _manifest(arrays)}))
        store_entry(stored, path)
    return stages_from_arrays(arrays, plan.config.mu_scale)


def _load_stages(path: Path, key: str, plan) -> list[RelearningStage]:
    meta, arrays = _read_entry(path, key)
    expected = [tuple(p.shape) for p in plan.initial]
    for m in range(plan.behaviours + 1):
        if f"{m}/meta" not in arrays:
            raise _Damaged(f"it lacks stage {m}")
        for k, shape in enumerate(expected):
            p = arrays.get(f"{m}/param/{k}")
            if p is None or p.shape != shape or not np.all(np.isfinite(p)):
                raise _Damaged(f"stage {m} weight array {k} is missing or not finite of shape {shape}")
    if f"{plan.behaviours + 1}/meta" in arrays:
        raise _Damaged("it holds more stages than asked for")
    stages = stages_from_arrays(arrays, plan.config.mu_scale)
    for stage in stages:
        _checked_region(stage.region.to_dict(), len(stage.region.center))
    return stages
