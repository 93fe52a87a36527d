"""A result cache for the book: chapters that need the same trained learners compute them once.

The key hashes the configuration, the seeds, the system (its class and parameters and the source of
the module that defines it), the versions of numpy, scipy and torch and the source of every module
of the method wings (``chaos_naf/paper``, ``chaos_naf/ours``) and of this file, so a cached result
never outlives the code or configuration that made it. Entries are single ``.npz`` files written
atomically (:func:`~chaos_naf.paper.files.write_npz_atomically`).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
from pathlib import Path
from typing import Sequence

import numpy as np
import scipy
import torch

from .. import __version__
from ..ours.methods import METHODS, Config, train
from ..ours.relearning import RelearningStage, relearn_arrays, relearning_plan, stages_from_arrays
from ..paper.algorithm import TrainingResult
from ..paper.files import write_npz_atomically
from ..paper.network import NAFEnsemble
from ..paper.region import BoxRegion
from ..paper.systems import ControlledMap
from ..paper.task import make_task

__all__ = ["TRAINING_SOURCES", "cache_key", "cached_train", "cached_relearn"]

_PACKAGE = Path(__file__).resolve().parent.parent

#: The source files whose code a training run may execute: both method wings and this module.
TRAINING_SOURCES = tuple(sorted(p.relative_to(_PACKAGE).as_posix() for wing in ("paper", "ours")
                                for p in (_PACKAGE / wing).glob("*.py"))) + ("runs/cache.py",)


def _source_digest() -> str:
    digest = hashlib.sha256()
    for name in TRAINING_SOURCES:
        digest.update(name.encode())
        digest.update((_PACKAGE / name).read_bytes())
    return digest.hexdigest()


#: Digest of the package source as imported: the code that runs is the code that was imported,
#: so an edit made while a process runs must not give its results the edited code's key.
_SOURCE_DIGEST = _source_digest()


def _system_fingerprint(system: ControlledMap | None) -> dict | None:
    if system is None:
        return None  # the config's Gumowski–Mira map (its b and eta are in the config)
    module = sys.modules[type(system).__module__]
    source = Path(module.__file__).read_bytes() if getattr(module, "__file__", None) else b""
    return {"class": f"{type(system).__module__}.{type(system).__qualname__}", "name": system.name,
            "parameters": system.parameters(), "source": hashlib.sha256(source).hexdigest()}


def cache_key(config: Config, seeds: Sequence[int], system: ControlledMap | None = None) -> str:
    """The hash that names a cached training result."""
    text = json.dumps({"config": config.fingerprint(), "seeds": [int(s) for s in seeds],
                       "system": _system_fingerprint(system), "numpy": np.__version__, "scipy": scipy.__version__,
                       "torch": torch.__version__, "version": __version__, "source": _SOURCE_DIGEST}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def cached_train(config: Config, seeds: Sequence[int], cache_dir: str | os.PathLike = "_cache",
                 progress: bool = True, system: ControlledMap | None = None) -> TrainingResult:
    """:func:`chaos_naf.train`, or its stored result when the same key was computed before.

    ``system`` replaces the config's Gumowski–Mira map (any :class:`ControlledMap`; its region is
    estimated from its own uncontrolled data as in :func:`~chaos_naf.paper.task.make_task`). Its
    :meth:`~ControlledMap.parameters` must name everything that sets its dynamics, since they are
    part of the key.
    """
    path = Path(cache_dir) / f"train-{cache_key(config, seeds, system)}.npz"
    if path.exists():
        return _load(path, config, system)
    task = make_task(config, system=system) if system is not None else None
    result = train(config, seeds, task=task, progress=progress)
    _save(result, path)
    return result


def _extra_fields(kind: type) -> list[str]:
    """The per-learner arrays a method's result class adds to TrainingResult's fields."""
    base = {f.name for f in dataclasses.fields(TrainingResult)}
    return [f.name for f in dataclasses.fields(kind) if f.name not in base]


def _save(result: TrainingResult, path: Path) -> None:
    arrays = {f"history/{k}": v for k, v in result.history.items()}
    arrays.update({f"final/{k}": np.asarray(v) for k, v in result.final.items()})
    arrays.update({f"param/{i}": p.detach().cpu().numpy() for i, p in enumerate(result.network.params)})
    for name in ["bias", *_extra_fields(type(result))]:
        if getattr(result, name) is not None:
            arrays[name] = np.asarray(getattr(result, name))
    meta = {"seeds": result.seeds, "trained_seeds": result.trained_seeds, "wall_time_s": result.wall_time_s,
            "region": result.task.region.to_dict()}
    arrays["meta"] = np.array(json.dumps(meta))
    write_npz_atomically(arrays, path)


def _load(path: Path, config: Config, system: ControlledMap | None) -> TrainingResult:
    kind = METHODS[config.method].result_type
    with np.load(path, allow_pickle=False) as data:
        meta = json.loads(str(data["meta"]))
        task = make_task(config, system=system, region=BoxRegion.from_dict(meta["region"]))
        n_params = sum(1 for k in data.files if k.startswith("param/"))
        params = [torch.from_numpy(data[f"param/{i}"]) for i in range(n_params)]
        generators = [np.random.default_rng(0) for _ in meta["seeds"]]
        network = NAFEnsemble(generators, task.system.state_dim, task.system.input_dim, config.hidden,
                              config.mu_scale, config.device)
        network.load_learner_params(params)
        history = {k.split("/", 1)[1]: data[k] for k in data.files if k.startswith("history/")}
        final = {k.split("/", 1)[1]: data[k] for k in data.files if k.startswith("final/")}
        optional = {name: data[name] for name in ["bias", *_extra_fields(kind)] if name in data.files}
    return kind(config, meta["seeds"], task, network, history, final, meta["wall_time_s"],
                trained_seeds=meta["trained_seeds"], **optional)


def cached_relearn(result: TrainingResult, rows: Sequence[int], system, behaviours: int, *, seed_offset: int,
                   cache_dir: str | os.PathLike | None = "_cache", progress: bool = False) -> list[RelearningStage]:
    """:func:`chaos_naf.ours.relearning.relearn` through the cache: one ``.npz`` file per call, whose
    key covers the training key of the stages' config and seeds and the starting weights."""
    plan = relearning_plan(result, rows, system, behaviours, seed_offset=seed_offset)
    path = None
    if cache_dir is not None:
        key_text = json.dumps({"training": cache_key(plan.config.replace(behaviours=plan.behaviours), plan.seeds),
                               "initial": plan.digest(), "stages": plan.behaviours}, sort_keys=True)
        path = Path(cache_dir) / f"relearn-{hashlib.sha256(key_text.encode()).hexdigest()[:24]}.npz"
        if path.exists():
            with np.load(path, allow_pickle=False) as data:
                return stages_from_arrays({key: data[key] for key in data.files}, plan.config.mu_scale)
    arrays = relearn_arrays(plan, progress)
    if path is not None:
        write_npz_atomically(arrays, path)
    return stages_from_arrays(arrays, plan.config.mu_scale)
