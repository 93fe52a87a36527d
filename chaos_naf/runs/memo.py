"""Cached computations beyond training: results of the chapters (closed-loop evaluations, probes,
SB3 learners) that a build computes once and every later execution (a warm build, nbval) reads,
through the result store (:mod:`chaos_naf.runs.store`).

A :class:`Computation` is a function with no arguments that returns arrays, and the entry its
result is stored in: ``{kind}-{key}.npz``, the key the store's
(:func:`~chaos_naf.runs.store.entry_key`) of

* ``key_data``, a JSON description of everything the result depends on besides code (the caller
  makes it: digests of weights and starts from :func:`array_digest`, plants and controllers from
  :func:`~chaos_naf.runs.store.fingerprint`, sizes and settings, through :func:`key_value`);
* the source, as imported, of every module of the method wings (:data:`METHOD_SOURCES`) and of the
  caller's ``sources`` (e.g. the module that defines the computation), so that no result outlives a
  change to the code that made it; and the library versions of every key.

:func:`compute_all` reads what is there, checks that every stored entry is whole (the store's
checks) and has the arrays its computation promises (a damaged, truncated or foreign entry is
computed again, with one :class:`~chaos_naf.runs.store.CacheWarning`), computes the missing ones
(in forked worker processes, dearest first, when asked; a result does not depend on the number of
workers) and writes each atomically. Every read or computation is recorded in
:data:`chaos_naf.runs.store.CACHE_LOG`, so a chapter's :class:`~chaos_naf.runs.book.ChapterClock`
counts it.
"""
from __future__ import annotations

import hashlib
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any, Callable, Iterable, NamedTuple, Sequence

import numpy as np

from ..base.files import to_jsonable
from .provenance import source_digest, wing_sources
from .store import CACHE_LOG, DamagedEntry, entry_key, read_stored, write_entry

__all__ = ["METHOD_SOURCES", "Computation", "computation", "compute_all", "array_digest", "made_by_package",
           "key_value"]

#: The modules of the method wings (and the ground floor they stand on), package-relative: every
#: key of a computation covers their source.
METHOD_SOURCES = wing_sources()
source_digest(METHOD_SOURCES)   # read as imported: an edit made while this process runs does not enter its keys


def array_digest(arrays: Iterable[np.ndarray]) -> str:
    """sha256 of arrays: dtype, shape and bytes of each, in order."""
    digest = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        digest.update(f"{a.dtype.str}{a.shape}".encode())
        digest.update(a.tobytes())
    return digest.hexdigest()


def made_by_package(obj: object) -> bool:
    """Whether ``obj`` is an instance of a class of this package: the closed loops and region
    estimates of the chapters are stored for those only (with an object of a class defined
    elsewhere, e.g. in a notebook, they are computed, not stored)."""
    return type(obj).__module__.split(".")[0] == "chaos_naf"


def key_value(value: Any) -> Any:
    """``value`` as JSON for a key: numpy arrays and scalars as lists and numbers, inf kept (as
    JSON's Infinity), nested containers converted throughout
    (:func:`~chaos_naf.base.files.to_jsonable` with ``finite=False``)."""
    return to_jsonable(value, finite=False)


class Computation(NamedTuple):
    """A computation and the entry its arrays are stored in."""

    path: Path
    compute: Callable[[], dict]   #: no arguments; returns name → array (none named "meta")
    cost: float                   #: relative cost, to compute the dearest first
    required: tuple = ()          #: arrays a stored entry must have (else it is computed again)
    kind: str = ""                #: what it is, for the cache log
    key: str = ""                 #: the entry's key, recorded in it


def computation(kind: str, key_data: dict, compute: Callable[[], dict], cache_dir: str | os.PathLike, *,
                cost: float = 1.0, required: Sequence[str] = (), sources: Sequence[str] = ()) -> Computation:
    """The :class:`Computation` stored as ``{cache_dir}/{kind}-{key}.npz`` (see the module's text
    for what the key covers; ``sources``: package modules beyond the method wings that it runs)."""
    key = entry_key(kind, key_data, METHOD_SOURCES + tuple(sources))
    return Computation(Path(cache_dir) / f"{kind}-{key}.npz", compute, float(cost), tuple(required), kind, key)


def _read(job: Computation) -> dict | None:
    """The arrays of a computation's entry, None when it is missing, or damaged or lacks a required
    array (then with one warning)."""
    def load(meta: dict, arrays: dict) -> dict:
        lacking = [name for name in job.required if name not in arrays]
        if lacking:
            raise DamagedEntry(f"it lacks the arrays {lacking}")
        return arrays

    return read_stored(job.path, job.key, load, "compute_all")[1]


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
    found = [_read(c) for c in computations]
    missing = sorted((i for i, arrays in enumerate(found) if arrays is None), key=lambda i: -computations[i].cost)

    def store(i: int, arrays: dict) -> None:   # at once: an interrupted run keeps what it finished
        found[i] = {k: np.asarray(v) for k, v in arrays.items()}
        write_entry(found[i], computations[i].path, computations[i].key)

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
