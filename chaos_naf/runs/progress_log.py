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
:class:`TensorBoardLog` writes the same records as TensorBoard scalars (``chaos-naf train
--tensorboard LOGDIR``; needs the ``tensorboard`` package).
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

__all__ = ["CsvProgressLog", "TensorBoardLog", "tensorboard_missing", "COLUMNS", "read_progress"]

COLUMNS = ("stage", "behaviour", "learner", "seed", "restarts", "learning_curve", "training_reward",
           "capture_fraction", "td_loss", "max_value", "elapsed_s")

#: The history records the rows carry, by column.
_RECORDS = ("learning_curve", "training_reward", "capture_fraction", "td_loss", "max_value")


def _number(value) -> str:
    value = float(value)
    return repr(value) if np.isfinite(value) else ("nan" if np.isnan(value) else repr(value))


class _BehaviourRows(BehaviourHook):
    """What a progress log records after each behaviour: the rows of :data:`COLUMNS` (without
    ``elapsed_s``), one per learner, with the stage and the restarts seen by watching the seeds.
    ``seeds``: the seeds the run starts with (lets a restart after behaviour 1 be seen). It only
    reads, so training need not wait for it (``may_change_learners`` is False)."""

    def __init__(self, seeds: Sequence[int] | None = None):
        self.stage = -1
        self._first_seeds = None if seeds is None else [int(s) for s in seeds]
        self._seeds: list[int] | None = None
        self._restarts: np.ndarray | None = None
        self._last_index = None

    def may_change_learners(self, index: int) -> bool:
        return False

    def _rows(self, end: BehaviourEnd) -> list[tuple]:
        """``(stage, behaviour, learner, seed, restarts, {record: value})`` per learner of ``end``."""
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
        rows = []
        for i, seed in enumerate(measured):
            values = {key: float(np.asarray(end.history[key])[end.index, i]) if key in end.history else float("nan")
                      for key in _RECORDS}
            rows.append((self.stage, end.index + 1, i, seed, int(self._restarts[i]), values))
        self._seeds = current
        return rows


class CsvProgressLog(_BehaviourRows):
    """Write the header to ``path`` now (replacing what was there), then append E rows after each
    behaviour. ``seeds``: the seeds the run starts with (lets a restart after behaviour 1 be seen);
    ``fsync``: force each behaviour's rows to disk, not only to the operating system. It only
    writes, so training need not wait for it (``may_change_learners`` is False)."""

    def __init__(self, path: str | os.PathLike, seeds: Sequence[int] | None = None, *, fsync: bool = True):
        super().__init__(seeds)
        self.path = Path(path)
        self.fsync = bool(fsync)
        self._started = time.perf_counter()
        self.rows_written = 0
        self._write(",".join(COLUMNS) + "\n", mode="w")

    def _write(self, text: str, mode: str = "a") -> None:
        with open(self.path, mode, newline="") as file:
            file.write(text)
            file.flush()
            if self.fsync:
                os.fsync(file.fileno())

    def __call__(self, end: BehaviourEnd) -> None:
        rows = self._rows(end)
        elapsed = time.perf_counter() - self._started
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        for stage, behaviour, learner, seed, restarts, values in rows:
            writer.writerow([stage, behaviour, learner, seed, restarts, *(_number(values[key]) for key in _RECORDS),
                             f"{elapsed:.3f}"])
        self._write(buffer.getvalue())
        self.rows_written += len(rows)


def tensorboard_missing() -> str | None:
    """None when :class:`TensorBoardLog` can write (the ``tensorboard`` package and torch's
    ``SummaryWriter`` import), else why not, in a few words."""
    try:
        import tensorboard  # noqa: F401
        from torch.utils.tensorboard import SummaryWriter  # noqa: F401
    except ImportError as error:
        return " ".join(str(error).split()) or "it cannot be imported"
    return None


class TensorBoardLog(_BehaviourRows):
    """The records of :class:`CsvProgressLog` as TensorBoard scalars, through torch's
    ``SummaryWriter`` (needs the ``tensorboard`` package): after each behaviour, for each learner
    row i, the scalars ``RECORD/learner_i`` for the records ``learning_curve``, ``training_reward``,
    ``capture_fraction``, ``td_loss``, ``max_value`` and ``seed/learner_i``, ``restarts/learner_i``,
    at step = the behaviour (1..M), written to ``logdir`` and flushed. A retraining round of
    ``bias-removal`` (stage k >= 1) writes ``stage_k/RECORD/learner_i``. NaN (no TD loss yet) is
    written as NaN. :meth:`close` when the run ends."""

    def __init__(self, logdir: str | os.PathLike, seeds: Sequence[int] | None = None):
        super().__init__(seeds)
        from torch.utils.tensorboard import SummaryWriter

        self.logdir = Path(logdir)
        self.writer = SummaryWriter(log_dir=str(self.logdir))
        self.scalars_written = 0

    def __call__(self, end: BehaviourEnd) -> None:
        for stage, behaviour, learner, seed, restarts, values in self._rows(end):
            prefix = "" if stage == 0 else f"stage_{stage}/"
            for key, value in (*values.items(), ("seed", float(seed)), ("restarts", float(restarts))):
                self.writer.add_scalar(f"{prefix}{key}/learner_{learner}", value, behaviour)
                self.scalars_written += 1
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


def read_progress(path: str | os.PathLike) -> dict:
    """A progress CSV as columns: name -> numpy array (ints for the first five, floats after)."""
    with open(path, newline="") as file:
        rows = list(csv.DictReader(file))
    columns = {}
    for k, name in enumerate(COLUMNS):
        values = [row[name] for row in rows]
        columns[name] = np.array(values, dtype=np.int64 if k < 5 else float)
    return columns
