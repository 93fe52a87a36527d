"""Training on several cores.

On the compiled engine (the default) one training uses every core by itself: its kernels run the
learners in parallel threads (:func:`~chaos_naf.paper.compiled.kernel_threads`), each learner's
numbers its own. The reference engine (torch) has two exact ways to use more than one core, both
bitwise the result of one process:

* **the evaluation beside the training** (:class:`EvaluationProcess`): the greedy evaluation after
  a behaviour needs only a copy of the weights, so a second process computes it while the next
  behaviour trains. It pays on two cores because most of a step's cost is fixed (Python and numpy
  calls), not per learner: 100 learners in one process cost little more than 50;
* **chunks of learners**, one training process each: learners are independent (each has its own
  streams, network, buffer and plant state, and the lock-step arithmetic of one learner does not
  depend on the others: ``tests`` check a learner alone against the same learner in an ensemble).

:func:`train_in_parallel` uses both: ``workers // 2`` chunks, each training beside its evaluation
process, then, for a method with work after training (the bias removal's probes, in the training
process), ``workers`` chunks of learners for that work. The region is estimated once, before the
split. A chunk sends its result as flat arrays (:mod:`chaos_naf.runs.result_arrays`). The work after
training (the bias removal's probes, on the network in float64 whatever the engine) is split into
``workers`` chunks on both engines.
"""
from __future__ import annotations

import multiprocessing
import os
import signal
import time
from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np
import torch

from ..ours.methods import METHODS, Config, train
from ..paper.algorithm import (Evaluations, Learners, TrainingResult, greedy_metrics, torch_threads_for,
                               value_extremes)
from ..paper.compiled import kernel_threads, resolve_engine
from ..paper.task import Task, make_task
from ..base.validation import check_integer, check_seeds
from .result_arrays import merge_arrays, result_from_arrays, result_to_arrays, split_arrays

if TYPE_CHECKING:
    from ..paper.systems import ControlledMap

__all__ = ["train_in_parallel", "default_workers", "EvaluationProcess", "evaluations_on_cores", "in_processes"]


def default_workers() -> int:
    """The cores this process may use (``os.sched_getaffinity``), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def evaluations_on_cores(config: Config, system: ControlledMap) -> type[EvaluationProcess] | None:
    """How a training of ``config`` on ``system`` in this process best computes its greedy
    evaluations: on the reference engine, :class:`EvaluationProcess` where this process may use more
    than one core; else None (in this process: the compiled engine's kernels use every core)."""
    engine, _ = resolve_engine(config, system)
    return EvaluationProcess if engine == "reference" and default_workers() > 1 else None


class EvaluationProcess(Evaluations):
    """The greedy evaluations of one training, computed in a child process forked with the learners,
    while this process trains the next behaviour.

    At each ``submit`` the child receives a copy of the weights, and the streams of learners that a
    hook restarted since the last one (the child owns the ``eval`` streams, as this process would:
    it draws from them in the same order). It runs the same code on the same weights, so it gives
    the numbers of :class:`~chaos_naf.paper.algorithm.Evaluations`. An error in the child is raised
    here, at the next ``submit``, ``collect`` or ``final``; the child exits when this process closes
    the connection (``close``, or its own end).

    Where the child ends without an answer (killed, or stopped by a signal), this process computes
    what it owed itself: it keeps every copy of the weights it sent and the streams as they were
    sent, evaluates them again in order (the ``eval`` streams advance as the child's did) and goes
    on in this process, with the same numbers."""

    def __init__(self, learners: Learners):
        super().__init__(learners)
        self._known = list(learners.streams)     # the streams the child holds
        self._initial = list(learners.streams)   # ... as it was forked with them
        self._sent: list = []                    # (index, weights, restarted) of every evaluation sent
        self._waiting: list[int] = []            # submitted, not yet received
        self._alone = False                      # the child ended: everything is computed here
        parent, child = multiprocessing.Pipe()
        pid = os.fork()
        if pid == 0:                                                     # the child
            parent.close()
            code = 1
            try:
                signal.signal(signal.SIGTERM, signal.SIG_DFL)   # stopped: this process ends, the parent goes on
                signal.signal(signal.SIGINT, signal.SIG_IGN)    # Ctrl-C is the parent's to handle
                _serve(learners, child)
                code = 0
            finally:
                os._exit(code)
        child.close()
        self._pid, self._connection = pid, parent

    def _send(self, kind: str, index: int) -> None:
        learners = self.learners
        restarted = {row: stream for row, (stream, known) in enumerate(zip(learners.streams, self._known))
                     if stream is not known}
        self._known = list(learners.streams)
        weights = [p.detach().cpu().numpy().copy() for p in learners.network.params]
        if kind == "evaluate":
            self._sent.append((index, weights, restarted))
        try:
            self._connection.send((kind, index, weights, restarted))
        except (BrokenPipeError, ConnectionResetError, EOFError):
            raise _ChildEnded from None

    def _answer(self) -> tuple[str, int, object]:
        try:
            status, index, payload = self._connection.recv()
        except (EOFError, ConnectionResetError):
            raise _ChildEnded from None
        if status == "error":
            self._waiting.clear()      # the child has stopped
            raise payload
        return status, index, payload

    def _receive(self) -> tuple[int, dict]:
        _, index, payload = self._answer()
        self._waiting.remove(index)
        return index, payload

    def _take_over(self) -> None:
        """The child ended without an answer: every evaluation it was sent computed again here, in
        order, on a copy of the network (the ``eval`` streams advance as the child's did); those not
        yet received are handed on. From here on every evaluation is computed in this process."""
        import copy

        learners = self.learners
        config, task = learners.config, learners.task
        owed = set(self._waiting)
        self._waiting.clear()
        self._reap()
        network = copy.deepcopy(learners.network)
        streams = list(self._initial)
        for index, weights, restarted in self._sent:
            for row, stream in restarted.items():
                streams[row] = stream
            network.load_learner_params([torch.from_numpy(w) for w in weights])
            metrics = greedy_metrics(config, task, network.act, [s.eval for s in streams], config.eval_starts)
            metrics.update(value_extremes(network, task.region, config.eval_grid))
            if index in owed:
                self._finished.append((index, metrics))
        self._finished.sort(key=lambda pair: pair[0])
        self._alone = True

    def submit(self, index: int) -> None:
        if self._alone:
            return super().submit(index)
        # The child reads the next weights only after it has answered: take its answer first
        # (no deadlock when both sides send more than a pipe holds).
        try:
            while self._waiting:
                self._finished.append(self._receive())
        except _ChildEnded:
            self._take_over()
            return super().submit(index)
        self._waiting.append(index)
        try:
            self._send("evaluate", index)   # recorded in _sent before it is sent
        except _ChildEnded:
            self._take_over()

    def collect(self, through: int) -> list:
        if not self._alone:
            try:
                while self._waiting and (self._waiting[0] <= through or self._connection.poll()):
                    self._finished.append(self._receive())
            except _ChildEnded:
                self._take_over()
        return super().collect(through)

    def final(self) -> dict:
        # The final evaluation is the longest (final_eval_starts starts per learner): both
        # processes compute it, each for half of the learners (the child sends the eval streams of
        # this process's half first), unless the plant steps its rows together.
        learners = self.learners
        if not self._alone:
            try:
                while self._waiting:
                    self._finished.append(self._receive())
            except _ChildEnded:
                self._take_over()
        if self._alone:
            return super().final()
        half = len(learners.streams) // 2 if learners.task.system.rows_independent else 0
        try:
            self._send("final", half)
            self._waiting.append(half)
            swapped = self._answer()[2]
        except _ChildEnded:
            self._take_over()
            return super().final()
        for row, eval_stream in swapped.items():
            learners.streams[row].eval = eval_stream
        parts = [_final_of_rows(learners, range(half))] if half else []
        try:
            parts.append(self._receive()[1])
        except _ChildEnded:
            # the child's rows: their streams advanced here as the child's were (the replay draws from
            # this process's rows too, which have had their final evaluation), then evaluated here
            self._take_over()
            parts.append(_final_of_rows(learners, range(half, len(learners.streams))))
        metrics = {key: np.concatenate([np.asarray(part[key]) for part in parts]) for key in parts[0]}
        metrics.update(value_extremes(learners.network, learners.task.region, learners.config.eval_grid))
        return metrics

    def _reap(self) -> None:
        if self._pid is None:
            return
        try:
            os.waitpid(self._pid, 0)
        except ChildProcessError:
            pass
        self._pid = None

    def close(self) -> None:
        if self._pid is not None and self._waiting:   # closed early (an error here): the child's work is not wanted
            os.kill(self._pid, signal.SIGKILL)
        self._connection.close()
        self._reap()


class _ChildEnded(Exception):
    """The evaluation process ended without an answer."""


def _serve(learners: Learners, connection) -> None:
    """The child of :class:`EvaluationProcess`: evaluate what arrives until the final one or the end."""
    in_process = Evaluations(learners)
    while True:
        try:
            kind, index, weights, restarted = connection.recv()
        except EOFError:
            return
        for row, stream in restarted.items():
            learners.streams[row] = stream
        learners.load_weights([torch.from_numpy(w) for w in weights])
        try:
            if kind == "final":      # index: the learners from which on the child evaluates
                connection.send(("streams", index, {row: learners.streams[row].eval for row in range(index)}))
                answer = _final_of_rows(learners, range(index, len(learners.streams)))
            else:
                in_process.submit(index)
                answer = in_process.collect(index)[0][1]
        except Exception as error:   # noqa: BLE001 - raised again in the training process
            connection.send(("error", index, error))
            return
        connection.send(("ok", index, answer))
        if kind == "final":
            return


def _final_of_rows(learners: Learners, rows) -> dict:
    """The closed-loop part of the final evaluation (:meth:`Evaluations.final` less the value
    extremes) for the learners ``rows`` alone: for each of them the numbers of all learners'."""
    rows = list(rows)
    act = learners.network.of_learners(rows).act
    return greedy_metrics(learners.config, learners.task, act, [learners.streams[row].eval for row in rows],
                          learners.config.final_eval_starts, with_reference_start=True)


def train_in_parallel(config: Config, seeds: Sequence[int], *, workers: int | None = None, task: Task | None = None,
                      progress: bool = False) -> TrainingResult:
    """:func:`chaos_naf.train` on ``workers`` cores (default: the cores available; 1 runs in this
    process on one core), then the method's work on the trained learners (``Method.finish``: the
    bias removal's probes, self-check and retraining) in ``workers`` chunks of learners, one process
    each. The method's training (``Method.stage``) runs on the compiled engine in this process, its
    kernels on ``workers`` threads; on the reference engine in ``workers // 2`` chunks of learners,
    each beside the process that computes its greedy evaluations (:class:`EvaluationProcess`). A
    plant whose rows are not independent (``ControlledMap.rows_independent``) is never split into
    chunks. Bitwise the result of one process on one core; ``wall_time_s`` is the wall time of the
    whole run. With ``progress``, the first chunk shows its bar."""
    seeds = check_seeds(seeds)
    workers = default_workers() if workers is None else check_integer("workers", workers, 1)
    started = time.perf_counter()
    task = task if task is not None else make_task(config)          # the region once, for every chunk
    method = METHODS[config.method]
    compiled = resolve_engine(config, task.system)[0] == "compiled"
    if workers <= 1:
        with kernel_threads(1):
            return train(config, seeds, task=task, progress=progress)
    split = task.system.rows_independent    # else its learners step together: not split
    chunks = max(1, min(workers // 2, len(seeds))) if split and not compiled else 1
    with torch_threads_for(config), kernel_threads(workers):
        if compiled:
            result = method.stage(config, seeds, task=task, progress=progress)
        elif chunks == 1:
            result = method.stage(config, seeds, task=task, progress=progress, evaluations=EvaluationProcess)
        else:
            parts = [list(map(int, part)) for part in np.array_split(np.array(seeds), chunks)]
            arrays = in_processes(_train_chunk, [(config, part, task, progress and i == 0)
                                                  for i, part in enumerate(parts)])
            result = result_from_arrays(merge_arrays(arrays), config, task)
        if method.finish is not None:
            finishers = max(1, min(workers, len(seeds))) if split else 1
            if finishers == 1:
                method.finish(result, progress)
            else:
                parts = split_arrays(result_to_arrays(result), finishers)
                arrays = in_processes(_finish_chunk, [(config, part, task, progress and i == 0)
                                                       for i, part in enumerate(parts)])
                result = result_from_arrays(merge_arrays(arrays), config, task)
    result.wall_time_s = time.perf_counter() - started
    return result


def in_processes(function: Callable[..., object], arguments: list, workers: int | None = None) -> list:
    """``function(*a)`` for every ``a`` of ``arguments``, in forked processes: one each, or at most
    ``workers``, which take the arguments in their order (put the dearest first)."""
    processes = len(arguments) if workers is None else min(workers, len(arguments))
    with multiprocessing.get_context("fork").Pool(processes) as pool:
        return pool.starmap(function, arguments, chunksize=1)


def _train_chunk(config: Config, seeds: list, task: Task, progress: bool) -> dict:
    torch.set_num_threads(1)
    return result_to_arrays(METHODS[config.method].stage(config, seeds, task=task, progress=progress,
                                                         evaluations=EvaluationProcess))


def _finish_chunk(config: Config, arrays: dict, task: Task, progress: bool) -> dict:
    torch.set_num_threads(1)
    result = result_from_arrays(arrays, config, task)
    with kernel_threads(1):          # each chunk has a core of its own
        METHODS[config.method].finish(result, progress)
    return result_to_arrays(result)
