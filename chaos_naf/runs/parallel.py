"""Training on several cores: the learners split into chunks, one process per chunk.

Learners are independent (each has its own streams, network, buffer and plant state, and the
lock-step arithmetic of one learner does not depend on the others: ``tests`` check a learner alone
against the same learner in an ensemble), so a run of E learners split into W chunks gives
bitwise the result of the run in one process. The region is estimated once, before the split.

A worker sends its chunk as flat arrays (:mod:`chaos_naf.runs.result_arrays`).
"""
from __future__ import annotations

import multiprocessing
import os
import time
from typing import Sequence

import numpy as np
import torch

from ..ours.methods import Config, train
from ..paper.algorithm import TrainingResult
from ..paper.task import Task, make_task
from ..paper.validation import check_integer, check_seeds
from .result_arrays import merge_arrays, result_from_arrays, result_to_arrays

__all__ = ["train_in_parallel", "default_workers"]


def default_workers() -> int:
    """The cores this process may use (``os.sched_getaffinity``), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _train_chunk(config: Config, seeds: list, task: Task, progress: bool) -> dict:
    torch.set_num_threads(1)
    return result_to_arrays(train(config, seeds, task=task, progress=progress))


def train_in_parallel(config: Config, seeds: Sequence[int], *, workers: int | None = None, task: Task | None = None,
                      progress: bool = False) -> TrainingResult:
    """:func:`chaos_naf.train` with the learners split over ``workers`` processes (default: the
    cores available; 1 runs in this process; always 1 for a plant whose rows are not independent,
    ``ControlledMap.rows_independent``). Bitwise the result of one process; ``wall_time_s``
    is the wall time of the whole run. With ``progress``, the first worker shows its bar."""
    seeds = check_seeds(seeds)
    workers = default_workers() if workers is None else check_integer("workers", workers, 1)
    workers = min(workers, len(seeds))
    if task is not None and not task.system.rows_independent:
        workers = 1     # its learners step together (ControlledMap.rows_independent): not split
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
