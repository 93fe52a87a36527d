"""Training on several processes (chaos_naf.runs.parallel): the evaluations beside the training and
the learners in chunks, each bitwise the one-process run; no chunks for a plant whose rows step
together."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from chaos_naf import Config, train
from chaos_naf.paper.algorithm import BehaviourHook, Learners
from chaos_naf.paper.compiled import CompiledLearners
from chaos_naf.paper.systems import GumowskiMira
from chaos_naf.paper.task import make_task
from chaos_naf.runs.parallel import EvaluationProcess, train_in_parallel


TINY = dict(steps_per_behaviour=400, update_interval=20, observe_initial=2000, observe_steps=2000, eval_starts=2,
            final_eval_starts=4, learning_starts=8)      # conftest's tiny_config, for another method


def _same(a, b) -> bool:
    return all(np.array_equal(np.asarray(a.history[k]), np.asarray(b.history[k]), equal_nan=True) for k in a.history) \
        and all(np.array_equal(np.asarray(a.final[k]), np.asarray(b.final[k]), equal_nan=True) for k in a.final)


class CoupledMap(GumowskiMira):
    """The Gumowski–Mira map with a rounding-level pull towards the batch mean: a row's next state
    depends on the rows stepped with it, as in a batch integrated by one adaptive ODE solve."""

    rows_independent = False

    def _step(self, x, u):
        return super()._step(x, u) + 1e-12 * x.mean(axis=0)


class CoupledButClaimsIndependence(CoupledMap):
    rows_independent = True


def _same_weights(a, b) -> bool:
    return all(torch.equal(x.detach(), y.detach()) for x, y in zip(a.network.params, b.network.params))


@pytest.mark.parametrize("workers", [2, 3, 4])   # evaluations beside; beside, one process idle; two chunks
def test_more_processes_give_the_one_process_run_bitwise(tiny_config, tiny_task, workers):
    seeds = [0, 1, 2, 3]
    alone = train(tiny_config, seeds, task=tiny_task, progress=False)
    parallel = train_in_parallel(tiny_config, seeds, workers=workers, task=tiny_task)
    assert _same(parallel, alone) and _same_weights(parallel, alone)


@pytest.mark.parametrize("seeds", [[4], [0, 1, 2, 3, 5]])   # the final evaluation split: nothing here; 2 and 3
def test_evaluations_beside_the_training_are_the_in_process_ones_with_restarts(tiny_task, seeds):
    """bias-removal restarts learners after its checks (new eval streams reach the child) and waits
    for those evaluations; its other behaviours train while the last one is evaluated."""
    config = Config.for_method("bias-removal", **TINY, behaviours=4, restart_checks=(1, 2), retrain_attempts=0)
    alone = train(config, seeds, task=tiny_task, progress=False)
    beside = train(config, seeds, task=tiny_task, progress=False, evaluations=EvaluationProcess)
    assert alone.restarts.sum() > 0
    np.testing.assert_array_equal(beside.restarts, alone.restarts)
    assert _same(beside, alone) and _same_weights(beside, alone)
    # train_in_parallel: the training beside its evaluations, then the probes in two chunks
    split = train_in_parallel(config, seeds, workers=2, task=tiny_task)
    np.testing.assert_array_equal(split.bias, alone.bias)
    assert _same(split, alone) and _same_weights(split, alone)


@pytest.mark.parametrize("workers", [2, 4])      # trained beside, finished in 2 chunks; 2 and 4 chunks
def test_the_work_after_training_in_chunks_is_the_one_process_run_with_retraining(tiny_task, workers):
    config = Config.for_method("bias-removal", **TINY, behaviours=2, restart_checks=(), retrain_attempts=1,
                               probe_steps=300, self_check_runs=2)
    seeds = [0, 1, 2, 3, 5]
    alone = train(config, seeds, task=tiny_task, progress=False)
    assert alone.attempts.max() == 2          # some learner was trained again
    split = train_in_parallel(config, seeds, workers=workers, task=tiny_task)
    for name in ("bias", "fixed_point_estimates", "self_check_passed", "attempts", "first_attempt_capture",
                 "first_attempt_policy_capture", "fixed_point_noise", "certified_distance"):
        np.testing.assert_array_equal(getattr(split, name), getattr(alone, name))
    assert split.trained_seeds == alone.trained_seeds
    assert _same(split, alone) and _same_weights(split, alone)


class Observer(BehaviourHook):
    def __init__(self):
        self.seen = []

    def may_change_learners(self, index: int) -> bool:
        return False

    def __call__(self, end):
        self.seen.append((end.index, end.metrics["capture_fraction"].copy()))


def test_an_observing_hook_sees_every_behaviour_in_order_with_its_own_metrics(tiny_config, tiny_task):
    config = tiny_config.replace(behaviours=3)
    observer = Observer()
    result = train(config, [0, 1], task=tiny_task, progress=False, hooks=[observer], evaluations=EvaluationProcess)
    assert [index for index, _ in observer.seen] == [0, 1, 2]
    for index, capture in observer.seen:
        np.testing.assert_array_equal(capture, result.history["capture_fraction"][index])


def test_an_error_in_the_evaluation_process_is_raised_in_training(tiny_config, tiny_task, monkeypatch):
    def diverges(self, *args, **kwargs):
        raise FloatingPointError("the closed loop produced a non-finite state")

    monkeypatch.setattr(Learners, "greedy_metrics", diverges)      # the forked child inherits it
    monkeypatch.setattr(CompiledLearners, "greedy_metrics", diverges)
    with pytest.raises(FloatingPointError, match="non-finite"):
        train(tiny_config, [0, 1], task=tiny_task, progress=False, evaluations=EvaluationProcess)


def test_a_plant_whose_rows_step_together_trains_in_one_process(tiny_config):
    seeds = [0, 1, 2, 3]
    config = tiny_config.replace(behaviours=1)
    coupled = make_task(config, system=CoupledMap())
    alone = train(config, seeds, task=coupled, progress=False)
    assert _same(train_in_parallel(config, seeds, workers=2, task=coupled), alone)
    # the coupling is real: split over two processes, the same plant gives another run
    claims = make_task(config, system=CoupledButClaimsIndependence())
    assert not _same(train_in_parallel(config, seeds, workers=4, task=claims),
                     train(config, seeds, task=claims, progress=False))
