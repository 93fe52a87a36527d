"""A training run's progress as it goes: one CSV row per learner per behaviour.

:class:`CsvProgressLog` is a :class:`~chaos_naf.paper.algorithm.BehaviourHook`: pass it to
``chaos_naf.train(config, seeds, hooks=[CsvProgressLog(path, seeds)])`` (``chaos-naf train`` does)
and the file gains E rows after every behaviour's greedy evaluation, flushed to disk at once, so
``tail -f`` or a notebook shows a long run's learning while it runs (with the evaluations beside
the training, as ``chaos-naf train`` runs them on more than one core, a behaviour's rows arrive
with its evaluation, while the next behaviour trains). Columns:

=====================  ===========================================================================
``stage``              0 for the training; k for the k-th retraining round of ``bias-removal``
                       (its self-check failures trained again from fresh seeds)
``behaviour``          1..M within the stage
``learner``            the learner's row within the stage (in a retraining round, the row among
                       the learners retrained; ``seed`` names it)
``seed``               the seed of the learner these numbers measure
``restarts``           restarts of this row within the stage so far (our capture-check restarts,
                       ``bias-removal``), counting one made right after this behaviour: the next
                       row of the learner then has a new seed. 0 for the paper's method
``learning_curve``     the mean reward of the greedy behaviours after this behaviour (Fig. 6)
``training_reward``    the mean reward of the exploring behaviour's stored transitions
``capture_fraction``   greedy starts that end in D
``td_loss``            mean TD loss of the behaviour's gradient steps (``nan``: none yet)
``max_value``          the largest V over D'
``elapsed_s``          seconds since the log was created
=====================  ===========================================================================

The numbers are those of ``history.npz`` (to every digit: written with ``repr``); NaN is ``nan``.
Restarts are seen by watching each row's seed change from one call to the next (no state of another
module is read); a restart right after the first behaviour of a retraining round is not seen.
"""
from __future__ import annotations

import csv
import io
import os
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from ..paper.algorithm import BehaviourEnd, BehaviourHook

__all__ = ["CsvProgressLog", "COLUMNS", "read_progress"]

COLUMNS = ("stage", "behaviour", "learner", "seed", "restarts", "learning_curve", "training_reward",
           "capture_fraction", "td_loss", "max_value", "elapsed_s")

#: The history records the rows carry, by column.
_RECORDS = ("learning_curve", "training_reward", "capture_fraction", "td_loss", "max_value")


def _number(value) -> str:
    value = float(value)
    return repr(value) if np.isfinite(value) else ("nan" if np.isnan(value) else repr(value))


class CsvProgressLog(BehaviourHook):
    """Write the header to ``path`` now (replacing what was there), then append E rows after each
    behaviour. ``seeds``: the seeds the run starts with (lets a restart after behaviour 1 be seen);
    ``fsync``: force each behaviour's rows to disk, not only to the operating system. It only
    writes, so training need not wait for it (``may_change_learners`` is False)."""

    def __init__(self, path, seeds: Sequence[int] | None = None, *, fsync: bool = True):
        self.path = Path(path)
        self.fsync = bool(fsync)
        self.stage = -1
        self._first_seeds = None if seeds is None else [int(s) for s in seeds]
        self._seeds: list[int] | None = None
        self._restarts: np.ndarray | None = None
        self._last_index = None
        self._started = time.perf_counter()
        self.rows_written = 0
        self._write(",".join(COLUMNS) + "\n", mode="w")

    def _write(self, text: str, mode: str = "a") -> None:
        with open(self.path, mode, newline="") as file:
            file.write(text)
            file.flush()
            if self.fsync:
                os.fsync(file.fileno())

    def may_change_learners(self, index: int) -> bool:
        return False

    def __call__(self, end: BehaviourEnd) -> None:
        current = [int(s) for s in end.learners.seeds]
        if self._last_index is None or end.index <= self._last_index or len(current) != len(self._seeds):
            # a new stage: the first training, or a retraining round that starts again at behaviour 1
            self.stage += 1
            first = self._first_seeds if self.stage == 0 else None
            self._seeds = list(first) if first is not None and len(first) == len(current) else list(current)
            self._restarts = np.zeros(len(current), dtype=np.int64)
        self._last_index = end.index
        measured = self._seeds
        self._restarts += np.array([a != b for a, b in zip(measured, current)], dtype=np.int64)
        elapsed = time.perf_counter() - self._started
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        for i, seed in enumerate(measured):
            values = [_number(np.asarray(end.history[key])[end.index, i]) if key in end.history else "nan"
                      for key in _RECORDS]
            writer.writerow([self.stage, end.index + 1, i, seed, int(self._restarts[i]), *values, f"{elapsed:.3f}"])
        self._write(buffer.getvalue())
        self.rows_written += len(measured)
        self._seeds = current


def read_progress(path) -> dict:
    """A progress CSV as columns: name -> numpy array (ints for the first five, floats after)."""
    with open(path, newline="") as file:
        rows = list(csv.DictReader(file))
    columns = {}
    for k, name in enumerate(COLUMNS):
        values = [row[name] for row in rows]
        columns[name] = np.array(values, dtype=np.int64 if k < 5 else float)
    return columns
