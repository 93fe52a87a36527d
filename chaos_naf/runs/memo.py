"""Cached computations beyond training: results of the chapters (closed-loop evaluations, probes,
SB3 learners) that a build computes once and every later execution (a warm build, nbval) reads.

A :class:`Computation` is a function with no arguments that returns arrays, and the file its
result is stored in. The file's name is ``{kind}-{key}.npz``, the key a sha256 (24 hex digits) of

* ``key_data``, a JSON description of everything the result depends on besides code (the caller
  makes it: digests of weights and starts from :func:`array_digest`, the system from
  :func:`system_description`, sizes and settings);
* the source, as imported, of every module of the method wings (``chaos_naf/paper``,
  ``chaos_naf/ours``) and of the caller's ``sources`` (e.g. the module that defines the
  computation), so that no result outlives a change to the code that made it;
* the versions of Python, numpy, scipy, torch, gymnasium and stable-baselines3 (where installed),
  and the machine's architecture.

:func:`compute_all` reads what is there, checks that every stored entry has the arrays its
computation promises (a damaged, truncated or foreign file is computed again), computes the
missing ones (in forked worker processes, dearest first, when asked; a result does not depend on
the number of workers) and writes each atomically. Every read or computation is recorded in
:data:`chaos_naf.runs.cache.CACHE_LOG`, so a chapter's :class:`~chaos_naf.runs.book.ChapterClock`
counts it.
"""
from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import pickle
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable, NamedTuple, Sequence

import numpy as np

from .. import __version__
from ..paper.files import read_npz_entry
from .cache import CACHE_LOG, store_entry
from .provenance import library_versions, source_digest, wing_sources

if TYPE_CHECKING:
    from ..paper.systems import ControlledMap

__all__ = ["METHOD_SOURCES", "Computation", "computation", "compute_all", "array_digest",
           "system_description", "made_by_package", "pickled_digest", "key_value"]

#: The modules of both method wings (``chaos_naf/paper``, ``chaos_naf/ours``), package-relative:
#: every key covers their source.
METHOD_SOURCES = wing_sources()

_METHOD_DIGEST = source_digest(METHOD_SOURCES)

_VERSIONS = {"chaos_naf": __version__,
             **library_versions(("numpy", "scipy", "torch", "numba", "llvmlite", "gymnasium", "stable-baselines3"))}


def array_digest(arrays: Iterable[np.ndarray]) -> str:
    """sha256 of arrays: dtype, shape and bytes of each, in order."""
    digest = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        digest.update(f"{a.dtype.str}{a.shape}".encode())
        digest.update(a.tobytes())
    return digest.hexdigest()


def made_by_package(obj: object) -> bool:
    """Whether ``obj`` is an instance of a class of this package, whose code every key covers (a
    class defined elsewhere, e.g. in a notebook, has code no key covers: its results are not stored)."""
    return type(obj).__module__.split(".")[0] == "chaos_naf"


def pickled_digest(obj: object) -> str:
    """sha256 of ``obj`` pickled: every parameter and every piece of state it holds."""
    return hashlib.sha256(pickle.dumps(obj, protocol=4)).hexdigest()


def key_value(value: Any) -> Any:
    """``value`` as JSON for a key: numpy arrays and scalars as lists and numbers, inf kept (as
    JSON's Infinity), nested containers converted throughout."""
    if isinstance(value, dict):
        return {str(k): key_value(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [key_value(v) for v in value]
    if isinstance(value, np.ndarray):
        return key_value(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value


def system_description(system: ControlledMap) -> dict:
    """A plant in a key: its class and its parameters (its code is the method wings', in every key)."""
    return {"class": f"{type(system).__module__}.{type(system).__qualname__}", "parameters": system.parameters()}


class Computation(NamedTuple):
    """A computation and the file its arrays are stored in."""

    path: Path
    compute: Callable[[], dict]   #: no arguments; returns name → array
    cost: float                   #: relative cost, to compute the dearest first
    required: tuple = ()          #: arrays a stored entry must have (else it is computed again)
    kind: str = ""                #: what it is, for the cache log


def computation(kind: str, key_data: dict, compute: Callable[[], dict], cache_dir: str | os.PathLike, *,
                cost: float = 1.0, required: Sequence[str] = (), sources: Sequence[str] = ()) -> Computation:
    """The :class:`Computation` stored as ``{cache_dir}/{kind}-{key}.npz`` (see the module's text
    for what the key covers; ``sources``: package modules beyond the method wings that it runs)."""
    key = hashlib.sha256(json.dumps({"kind": kind, "data": key_data, "versions": _VERSIONS, "methods": _METHOD_DIGEST,
                                     "sources": source_digest(tuple(sources))}, sort_keys=True).encode()).hexdigest()[:24]
    return Computation(Path(cache_dir) / f"{kind}-{key}.npz", compute, float(cost), tuple(required), kind)


def _read(path: Path, required: tuple) -> dict | None:
    """The arrays of an entry, None when it is missing, damaged or lacks a required array."""
    if not os.path.lexists(path):
        return None
    try:
        arrays = read_npz_entry(path)   # None: not a regular file (a folder, a pipe): computed again
    except Exception:   # noqa: BLE001 - damaged or truncated: computed again
        return None
    return arrays if arrays is not None and all(k in arrays for k in required) else None


#: The computations a pool's forked workers run (they inherit it; nothing is pickled but the index).
_PENDING: list = []


def _run_pending(index: int) -> dict:
    import warnings

    import torch

    warnings.filterwarnings("ignore")   # a worker's warnings would reach the page's stderr
    torch.set_num_threads(1)            # tiny networks: more threads only contend
    return _PENDING[index]()


def compute_all(computations: Sequence[Computation], workers: int = 1) -> list[tuple[dict, bool]]:
    """Every computation's arrays: read from its file, or computed (the missing ones in ``workers``
    forked processes, dearest first) and written atomically. Returns ``(arrays, from_cache)``s."""
    global _PENDING
    if not isinstance(workers, (int, np.integer)) or isinstance(workers, bool) or workers < 1:
        raise ValueError(f"workers must be an integer >= 1; got {workers!r}")
    found = [_read(c.path, c.required) for c in computations]
    missing = sorted((i for i, arrays in enumerate(found) if arrays is None), key=lambda i: -computations[i].cost)

    def store(i: int, arrays: dict) -> None:   # at once: an interrupted run keeps what it finished
        found[i] = {k: np.asarray(v) for k, v in arrays.items()}
        store_entry(found[i], computations[i].path)

    if len(missing) > 1 and workers > 1:
        _PENDING = [computations[i].compute for i in missing]
        try:   # fork, as runs.parallel: the workers need not import and set up everything again
            context = multiprocessing.get_context("fork")
            with ProcessPoolExecutor(min(workers, len(missing)), mp_context=context) as pool:
                futures = {pool.submit(_run_pending, j): i for j, i in enumerate(missing)}
                for future in as_completed(futures):
                    store(futures[future], future.result())
        finally:
            _PENDING = []
    else:
        for i in missing:
            store(i, computations[i].compute())
    done = [(arrays, i not in missing) for i, arrays in enumerate(found)]
    CACHE_LOG.extend((c.kind or "computation", hit) for c, (_, hit) in zip(computations, done))
    return done
