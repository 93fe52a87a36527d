"""Trained learners and re-learning stages for the book, through the result store
(:mod:`chaos_naf.runs.store`): chapters that need the same trained learners compute them once.

A training entry (``train-{key}.npz``) is keyed (:func:`cache_key`) by the configuration
(:meth:`~chaos_naf.Config.fingerprint`), the seeds and the system's
:func:`~chaos_naf.runs.store.fingerprint` (its code and state; None for the config's
Gumowski–Mira map), and covers the source of the modules a training run may execute
(:data:`TRAINING_SOURCES`) and the library versions of every key. A re-learning entry
(``relearn-{key}.npz``) is keyed by the training key of the stages' config and seeds, the new
plant's fingerprint and the starting weights.

An entry is checked when it is read, beyond the store's checks (format, key, manifest): its seeds,
region, the shape, type and finiteness of every weight, the shapes of every record. A damaged entry
is computed again; a system that cannot be described is trained without the cache (the store's
rules, one :class:`~chaos_naf.runs.store.CacheWarning` each).
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from ..base.validation import check_seeds
from ..ours.methods import Config
from ..ours.relearning import RelearningStage, relearn_arrays, relearning_plan, stages_from_arrays
from ..paper.algorithm import TrainingResult
from ..paper.controller import checked_region
from ..paper.region import BoxRegion
from ..paper.systems import ControlledMap
from ..paper.task import make_task
from .parallel import train_in_parallel
from .provenance import source_digest
from .result_arrays import check_result_arrays, result_from_arrays, result_to_arrays
from .store import (CACHE_LOG, ENTRY_FORMAT, KEYED_SOURCES, CacheWarning, DamagedEntry, UncacheableSystem, entry_key,
                    fingerprint, read_stored, warn, write_entry)

if TYPE_CHECKING:
    from ..paper.systems import GumowskiMira

__all__ = ["TRAINING_SOURCES", "CACHE_LOG", "cache_key", "cached_train", "cached_relearn", "CacheWarning", "UncacheableSystem",
           "ENTRY_FORMAT"]

#: The source files whose code a training run may execute: those of every key
#: (:data:`~chaos_naf.runs.store.KEYED_SOURCES`: the ground floor, the method wings but
#: ``ours/sb3.py``, the store) and the modules of ``runs`` a training goes through.
TRAINING_SOURCES = KEYED_SOURCES + ("runs/cache.py", "runs/parallel.py", "runs/result_arrays.py")
source_digest(TRAINING_SOURCES)   # read as imported: an edit made while this process runs does not enter its keys


def _system_fingerprint(system: ControlledMap | None):
    if system is None:
        return None  # the config's Gumowski–Mira map (its b and eta are in the config)
    return {"name": getattr(system, "name", None), "description": fingerprint(system)}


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
    """The key of a cached training result (see the module's text). Raises
    :class:`UncacheableSystem` (a ``ValueError``) for a system it cannot describe."""
    if not isinstance(config, Config):
        raise ValueError(f"config must be a chaos_naf.Config; got {type(config).__name__}")
    return entry_key("train", {"config": config.fingerprint(), "seeds": check_seeds(seeds),
                               "system": _system_fingerprint(system)}, TRAINING_SOURCES)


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
            warn(f"cached_train: the system {type(system).__qualname__} cannot be part of a cache key ({error}); "
                 f"training without the cache")
        else:
            path = folder / f"train-{key}.npz"
            found, result = read_stored(path, key, lambda meta, arrays: _load(meta, arrays, config, seeds, system),
                                        "cached_train")
            if found:
                CACHE_LOG.append(("train", True))
                return result
    task = make_task(config, system=system) if system is not None else None
    result = train_in_parallel(config, seeds, workers=workers, task=task, progress=bool(progress))
    if path is not None:
        arrays = result_to_arrays(result)
        write_entry(arrays, path, key, json.loads(str(arrays.pop("meta"))))
    CACHE_LOG.append(("train", False))
    return result


def _region_of(data, dim: int) -> BoxRegion:
    """The stored region ``data`` of a state of dimension ``dim`` (:func:`checked_region`)."""
    try:
        region = checked_region(data)
    except (KeyError, TypeError, ValueError) as error:
        raise DamagedEntry(f"its region is damaged ({' '.join(str(error).split())[:160]})") from None
    if not isinstance(region, BoxRegion) or np.shape(region.center) != (dim,):
        raise DamagedEntry(f"its region {data!r} is not a box of dimension {dim}")
    return region


def _load(meta: dict, arrays: dict, config: Config, seeds: list, system: ControlledMap | None) -> TrainingResult:
    state_dim, input_dim = (2, 1) if system is None else (system.state_dim, system.input_dim)
    try:
        check_result_arrays(meta, arrays, config, seeds, state_dim, input_dim)
    except ValueError as error:
        raise DamagedEntry(str(error)) from None
    region = _region_of(meta.get("region"), state_dim)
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
            warn(f"cached_relearn: the plant cannot be part of a cache key ({error}); computing without the cache")
        else:
            key = entry_key("relearn", {"training": training, "plant": plant, "initial": plan.digest(),
                                        "stages": plan.behaviours}, TRAINING_SOURCES)
            path = folder / f"relearn-{key}.npz"
            found, stages = read_stored(path, key, lambda meta, arrays: _load_stages(arrays, plan), "cached_relearn")
            if found:
                CACHE_LOG.append(("relearn", True))
                return stages
    arrays = relearn_arrays(plan, progress)
    CACHE_LOG.append(("relearn", False))
    if path is not None:
        write_entry(dict(arrays), path, key)
    return stages_from_arrays(arrays, plan.config.mu_scale)


def _load_stages(arrays: dict, plan) -> list[RelearningStage]:
    expected = [tuple(p.shape) for p in plan.initial]
    for m in range(plan.behaviours + 1):
        if f"{m}/meta" not in arrays:
            raise DamagedEntry(f"it lacks stage {m}")
        for k, shape in enumerate(expected):
            p = arrays.get(f"{m}/param/{k}")
            if p is None or p.shape != shape or not np.all(np.isfinite(p)):
                raise DamagedEntry(f"stage {m} weight array {k} is missing or not finite of shape {shape}")
    if f"{plan.behaviours + 1}/meta" in arrays:
        raise DamagedEntry("it holds more stages than asked for")
    stages = stages_from_arrays(arrays, plan.config.mu_scale)
    for stage in stages:
        _region_of(stage.region.to_dict(), len(stage.region.center))
    return stages
