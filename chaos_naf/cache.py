"""A result cache for the book: chapters that need the same trained learners compute them once.

The key hashes the configuration, the seeds, the system (its class and parameters), the versions
of numpy and torch and the source of every module a training run executes
(:data:`TRAINING_MODULES`), so a cached result never outlives the code or configuration that made
it. Modules that only analyse results (baselines, plots, the command line) are not hashed: editing
them cannot change a trained learner. Entries are single ``.npz`` files written atomically.
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from . import __version__
from .config import Config
from .network import NAFEnsemble
from .region import BoxRegion
from .systems import ControlledMap
from .task import make_task
from .trainer import TrainingResult, train

__all__ = ["TRAINING_MODULES", "cache_key", "cached_train", "write_npz_atomically"]

#: The package modules whose code a training run executes (``tests/test_cache.py`` checks that
#: importing the training path loads no other module of the package). The package's ``__init__``
#: only lists exports and registers the environment; its version is part of the key on its own.
TRAINING_MODULES = ("buffer", "cache", "config", "evaluate", "experiments", "improvement",
                    "network", "noise", "region", "reward", "systems", "task", "trainer")


def _source_digest() -> str:
    digest = hashlib.sha256()
    for name in TRAINING_MODULES:
        path = Path(__file__).parent / f"{name}.py"
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


#: Digest of the package source as imported: the code that runs is the code that was imported,
#: so an edit made while a process runs must not give its results the edited code's key.
_SOURCE_DIGEST = _source_digest()


def _system_fingerprint(system: ControlledMap | None) -> dict | None:
    if system is None:
        return None  # the config's Gumowski–Mira map (its b and eta are in the config)
    module = sys.modules[type(system).__module__]
    source = Path(module.__file__).read_bytes() if getattr(module, "__file__", None) else b""
    # The source of the module that defines the system: a system from outside TRAINING_MODULES
    # (a Poincare map, a user's own map) must not keep a result its edited code would not give.
    return {"class": f"{type(system).__module__}.{type(system).__qualname__}", "name": system.name,
            "parameters": system.parameters(), "source": hashlib.sha256(source).hexdigest()}


def cache_key(config: Config, seeds: Sequence[int], system: ControlledMap | None = None) -> str:
    """The hash that names a cached training result."""
    text = json.dumps({"config": config.fingerprint(), "seeds": [int(s) for s in seeds],
                       "system": _system_fingerprint(system),
                       "numpy": np.__version__, "torch": torch.__version__, "version": __version__,
                       "source": _SOURCE_DIGEST}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def cached_train(config: Config, seeds: Sequence[int], cache_dir: str | os.PathLike = "_cache",
                 progress: bool = True, system: ControlledMap | None = None) -> TrainingResult:
    """:func:`~chaos_naf.trainer.train`, or its stored result when the same key was computed before.

    ``system`` replaces the config's Gumowski–Mira map (any :class:`ControlledMap`; its region is
    estimated from its own uncontrolled data as in :func:`~chaos_naf.task.make_task`). Its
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


#: The optional per-learner arrays of a TrainingResult (set by the bias-removal method).
_OPTIONAL_ARRAYS = ("bias", "fixed_point_estimates", "self_check_passed", "first_attempt_capture",
                    "first_attempt_policy_capture")


def _save(result: TrainingResult, path: Path) -> None:
    arrays = {f"history/{k}": v for k, v in result.history.items()}
    arrays.update({f"final/{k}": np.asarray(v) for k, v in result.final.items()})
    arrays.update({f"param/{i}": p.detach().cpu().numpy() for i, p in enumerate(result.network.params)})
    for name in _OPTIONAL_ARRAYS:
        if getattr(result, name) is not None:
            arrays[name] = getattr(result, name)
    arrays["attempts"] = result.attempts
    arrays["restarts"] = result.restarts
    meta = {"seeds": result.seeds, "trained_seeds": result.trained_seeds, "wall_time_s": result.wall_time_s,
            "region": result.task.region.to_dict()}
    arrays["meta"] = np.array(json.dumps(meta))
    write_npz_atomically(arrays, path)


def write_npz_atomically(arrays: dict, path: Path) -> None:
    """``np.savez`` to ``path`` through a temporary file in the same folder, renamed at the end:
    a reader never sees a half-written file, and an interrupted write leaves nothing behind."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=path.parent, suffix=".npz.tmp")
    try:
        with os.fdopen(handle, "wb") as file:
            np.savez(file, **arrays)
        os.replace(temporary, path)
    except BaseException:
        os.unlink(temporary)
        raise


def _load(path: Path, config: Config, system: ControlledMap | None) -> TrainingResult:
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
        optional = {name: data[name] for name in _OPTIONAL_ARRAYS if name in data.files}
        attempts = data["attempts"]
        restarts = data["restarts"]
    return TrainingResult(config, meta["seeds"], task, network, history, final, meta["wall_time_s"],
                          attempts=attempts, trained_seeds=meta["trained_seeds"], restarts=restarts, **optional)
