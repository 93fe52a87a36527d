"""Training on several cores: the learners split into chunks, one process per chunk.

Learners are independent (each has its own streams, network, buffer and plant state, and the
lock-step arithmetic of one learner does not depend on the others: ``tests`` check a learner alone
against the same learner in an ensemble), so a run of E learners split into W chunks gives
bitwise the result of the run in one process. The region is estimated once, before the split.

:func:`result_to_arrays` and :func:`result_from_arrays` turn a training result into flat arrays
and back: the form a worker sends and the result cache stores.
"""
from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import time
from typing import Sequence

import numpy as np
import torch

from ..ours.methods import METHODS, Config, train
from ..paper.algorithm import TrainingResult
from ..paper.network import NAFEnsemble
from ..paper.task import Task, make_task
from ..paper.validation import check_integer

__all__ = ["train_in_parallel", "default_workers", "result_to_arrays", "result_from_arrays", "merge_arrays"]


def default_workers() -> int:
    """The cores this process may use (``os.sched_getaffinity``), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _extra_fields(kind: type) -> list[str]:
    base = {f.name for f in dataclasses.fields(TrainingResult)}
    return [f.name for f in dataclasses.fields(kind) if f.name not in base]


def result_to_arrays(result: TrainingResult) -> dict:
    """``result`` as name → numpy array (the region and the seeds in a JSON ``meta`` entry)."""
    arrays = {f"history/{k}": np.asarray(v) for k, v in result.history.items()}
    arrays.update({f"final/{k}": np.asarray(v) for k, v in result.final.items()})
    arrays.update({f"param/{i}": p.detach().cpu().numpy() for i, p in enumerate(result.network.params)})
    for name in ["bias", *_extra_fields(type(result))]:
        if getattr(result, name) is not None:
            arrays[name] = np.asarray(getattr(result, name))
    meta = {"seeds": [int(s) for s in result.seeds], "trained_seeds": [int(s) for s in result.trained_seeds],
            "wall_time_s": float(result.wall_time_s), "region": result.task.region.to_dict()}
    arrays["meta"] = np.array(json.dumps(meta))
    return arrays


def result_from_arrays(arrays: dict, config: Config, task: Task) -> TrainingResult:
    """The result :func:`result_to_arrays` wrote, of the class ``config.method`` returns."""
    kind = METHODS[config.method].result_type
    meta = json.loads(str(arrays["meta"]))
    n_params = sum(1 for k in arrays if k.startswith("param/"))
    params = [torch.from_numpy(np.array(arrays[f"param/{i}"])) for i in range(n_params)]
    network = NAFEnsemble([np.random.default_rng(0) for _ in meta["seeds"]], task.system.state_dim,
                          task.system.input_dim, config.hidden, config.mu_scale, config.device)
    network.load_learner_params(params)
    history = {k.split("/", 1)[1]: np.asarray(v) for k, v in arrays.items() if k.startswith("history/")}
    final = {k.split("/", 1)[1]: np.asarray(v) for k, v in arrays.items() if k.startswith("final/")}
    optional = {name: np.asarray(arrays[name]) for name in ["bias", *_extra_fields(kind)] if name in arrays}
    return kind(config, meta["seeds"], task, network, history, final, meta["wall_time_s"],
                trained_seeds=meta["trained_seeds"], **optional)


def merge_arrays(parts: Sequence[dict]) -> dict:
    """The arrays of consecutive chunks of learners as the arrays of one run: per-learner records
    concatenated along the learner axis (axis 1 of histories (M, E), axis 0 otherwise)."""
    merged = {}
    for key in parts[0]:
        if key == "meta":
            metas = [json.loads(str(part["meta"])) for part in parts]
            merged["meta"] = np.array(json.dumps({
                "seeds": [s for m in metas for s in m["seeds"]],
                "trained_seeds": [s for m in metas for s in m["trained_seeds"]],
                "wall_time_s": max(m["wall_time_s"] for m in metas), "region": metas[0]["region"]}))
        else:
            merged[key] = np.concatenate([part[key] for part in parts], axis=1 if key.startswith("history/") else 0)
    return merged


def _train_chunk(config: Config, seeds: list, task: Task, progress: bool) -> dict:
    torch.set_num_threads(1)
    return result_to_arrays(train(config, seeds, task=task, progress=progress))


def train_in_parallel(config: Config, seeds: Sequence[int], *, workers: int | None = None, task: Task | None = None,
                      progress: bool = False) -> TrainingResult:
    """:func:`chaos_naf.train` with the learners split over ``workers`` processes (default: the
    cores available; 1 runs in this process). Bitwise the result of one process; ``wall_time_s``
    is the wall time of the whole run. With ``progress``, the first worker shows its bar."""
    seeds = [int(s) for s in seeds]
    workers = default_workers() if workers is None else check_integer("workers", workers, 1)
    workers = min(workers, len(seeds))
    if len(set(seeds)) != len(seeds) or not seeds:
        raise ValueError(f"seeds must be distinct and at least one; got {seeds}")
    if workers <= 1:
        return train(config, seeds, task=task, progress=progress)
    started = time.perf_counter()
    task = task if task is not None else make_task(config)          # the region once, for every chunk
    chunks = [list(map(int, chunk)) for chunk in np.array_split(np.array(seeds), workers)]
    context = multiprocessing.get_context("fork")
    with context.Pool(workers) as pool:
        parts = pool.starmap(_train_chunk, [(config, chunk, task, progress and i == 0) for i, chunk in enumerate(chunks)])
    arrays = merge_arrays(parts)
    result = result_from_arrays(arrays, config, task)
    result.wall_time_s = time.perf_counter() - started
    return result
