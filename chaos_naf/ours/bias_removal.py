"""Ours, not the paper's: remove the learned policy's bias at a fixed point found from closed-loop data.

Why it is needed (see the book's chapter on the learned controller; its chapter on bias removal
follows the steps below): at the Gumowski–Mira fixed
point (1, 0) the Jacobian has an eigenvalue exactly 1, so every small constant input ``u = c``
has a nearby equilibrium of the forced map, and the reward of Eq. (6) for holding it,
``-M2 c^2`` per step, is far below what the critic can resolve. The learned loop therefore settles
on one of these forced equilibria with a constant nonzero input.

The fix uses only black-box runs of the plant:

1. *Probe* (:mod:`chaos_naf.ours.fixed_point_probe`). Run the greedy loop ``u = mu(s) - bias + c``
   for a few constant offsets ``c``. Where it settles, ``x*`` is an equilibrium of the map forced
   by the settled input ``u*``: ``F(x*, u*) = x*``.
2. *Fit* (:mod:`chaos_naf.ours.forced_equilibria`). The settled pairs lie on the curve of forced
   equilibria. Along its main direction ``t`` fit ``u*(t)`` and ``x*(t)`` by quadratics and take
   the point where ``u*`` vanishes (or, where the fitted parabola only touches zero, as at a
   degenerate fixed point, its vertex): there the forced equilibrium needs no input, so it is a
   fixed point of the uncontrolled map.
3. *Re-probe* around that estimate, with the policy's zero-input point moved to both sides of
   it, and fit again (twice, with finer spacing).
4. *Remove the bias:* ``u = mu(s) - mu(s_hat*)`` with ``s_hat* = x_hat* - x_hat_f``, so the
   controller applies no input at the estimated fixed point.

This module is the method built on those steps: its result (:class:`BiasRemovalResult`), the bias
removal (:func:`find_bias`, :func:`remove_bias`), the truth-free :func:`self_check`, and the
training around them (:func:`first_stage`, :func:`finish_training`, :func:`retrain_failures`).
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any, Callable, Sequence

import numpy as np
import torch

from ..paper.algorithm import Evaluations, LearnerStreams, TrainingResult, greedy_metrics, train, value_extremes
from ..paper.evaluation import GreedyPolicy, closed_loop, random_starts
from .fixed_point_probe import closed_loop_fixed_point
from .forced_equilibria import certified_distance
from .restarts import CaptureCheckRestarts

if TYPE_CHECKING:
    from ..paper.algorithm import BehaviourHook, Learners
    from ..paper.config import AlgorithmConfig
    from ..paper.evaluation import EnsembleAct
    from ..paper.network import NAFEnsemble
    from ..paper.task import Task

__all__ = ["SELF_CHECK_MAX_INPUT", "RETRAIN_SEED_STRIDE", "BiasRemovalResult", "result_from_stage", "replace_learners",
           "recorded_values",
           "biased_act", "find_bias",
           "remove_bias", "self_check", "first_stage", "finish_training", "retrain_failures"]

#: A retrained learner's seed is ``seed + RETRAIN_SEED_STRIDE * attempt``.
RETRAIN_SEED_STRIDE = 1_000_003


#: The self-check's limit on the steady input: the goal's |u| < 1e-3, with no knowledge of the map.
SELF_CHECK_MAX_INPUT = 1e-3


@dataclass
class BiasRemovalResult(TrainingResult):
    """A :class:`~chaos_naf.paper.algorithm.TrainingResult` of the ``bias-removal`` method, with
    what the method adds per learner (arrays (E,) unless said)."""

    restarts: np.ndarray | None = None                #: restarts within the last training
    fixed_point_estimates: np.ndarray | None = None   #: (E, n) closed-loop estimates (NaN: probes failed)
    self_check_passed: np.ndarray | None = None       #: the truth-free self-check
    attempts: np.ndarray | None = None                #: trainings per learner (1 + retrainings)
    #: capture fraction of the bias-removed controller before any retraining
    first_attempt_capture: np.ndarray | None = None
    #: capture fraction of the learned policy mu(s) itself (no bias removed) after the first training,
    #: from the ``final_eval_starts`` starts: what NAF learning alone achieved
    first_attempt_policy_capture: np.ndarray | None = None
    #: float64 probes only: (E, stages, n) the estimate after every probe stage (NaN: none yet), the
    #: last one repeated for the stages a learner did not need
    probe_estimates: np.ndarray | None = None
    #: float64 probes only: (E,) jackknife standard error of the final estimate (state units)
    fixed_point_noise: np.ndarray | None = None
    #: float64 probes only: (E,) curvature |u*''|/2 and slope |u*'| of the fitted forced-equilibrium curve
    curve_curvature: np.ndarray | None = None
    curve_slope: np.ndarray | None = None
    #: (E,) the self-check's certified bound on the distance of its settled states to the fixed point
    certified_distance: np.ndarray | None = None

    def __post_init__(self):
        super().__post_init__()
        E = len(self.seeds)
        if self.attempts is None:
            self.attempts = np.ones(E, dtype=np.int64)
        if self.restarts is None:
            self.restarts = np.zeros(E, dtype=np.int64)

    @classmethod
    def from_stage(cls, stage: TrainingResult, **values: Any) -> "BiasRemovalResult":
        """The first stage's result (Algorithm 1 with the method's settings) as this class."""
        return result_from_stage(cls, stage, **values)

    @property
    def controller_precision(self) -> str:
        """The precision of the bias-removed controller: the probes' (``config.probe_precision``)."""
        return self.config.probe_precision

    def learner_record(self, i: int) -> dict:
        return {**super().learner_record(i), **recorded_values(self, i, _RECORDED)}


def biased_act(network: NAFEnsemble, bias: np.ndarray, precision: str = "float32") -> EnsembleAct:
    """The policy ``mu(s) - bias`` of E learners (``bias`` (E, m)) on states (E, n) or (E, B, n),
    the network evaluated in ``precision``."""
    def act(s, learners=None):
        if learners is None:
            mu, own = network.act(s, precision), bias
        else:
            mu, own = network.act(s, precision, learners=learners), bias[learners]
        return mu - (own if mu.ndim == 2 else own[:, None, :])
    return act


def find_bias(result: BiasRemovalResult, progress: bool = True) -> None:
    """Step 4 for every learner of a :class:`BiasRemovalResult`, in place: the fixed point from
    :func:`~chaos_naf.ours.fixed_point_probe.closed_loop_fixed_point`, then
    ``u = mu(s) - mu(s_hat*)``. Sets ``result.bias`` (E, m), ``result.fixed_point_estimates`` (E, n;
    NaN where the probes failed, in which case that learner's bias stays 0), with float64 probes
    also ``probe_estimates`` (E, stages, n), ``fixed_point_noise``, ``curve_curvature`` and
    ``curve_slope``."""
    found = closed_loop_fixed_point(result.task, result.network, result.config, progress)
    result.bias, result.fixed_point_estimates = found.bias, found.estimates
    if result.config.probe_precision == "float64":
        result.probe_estimates = found.history
        result.fixed_point_noise, result.curve_curvature, result.curve_slope = found.noise, found.curvature, found.slope


def remove_bias(result: BiasRemovalResult, progress: bool = True) -> None:
    """:func:`find_bias`, then ``result.final`` re-evaluated for the bias-removed controller."""
    find_bias(result, progress)
    result.final = _greedy_with_bias(result)


def _greedy_with_bias(result) -> dict:
    """The final greedy metrics of Algorithm 1's training for the bias-removed policy."""
    config, task = result.config, result.task
    streams = [LearnerStreams(seed) for seed in result.trained_seeds]
    metrics = greedy_metrics(config, task, biased_act(result.network, result.bias, config.probe_precision),
                             [s.eval for s in streams], config.final_eval_starts, with_reference_start=True)
    metrics.update(value_extremes(result.network, task.region, config.eval_grid))
    return metrics


def self_check(result: BiasRemovalResult) -> np.ndarray:
    """Truth-free check per learner (E,): in ``config.self_check_runs`` greedy runs of the
    bias-removed controller from random starts on the attractor, does every run end in D with
    ``|u| < SELF_CHECK_MAX_INPUT``? With ``config.self_check_distance`` (float64 probes), every
    run's :func:`~chaos_naf.ours.forced_equilibria.certified_distance` must also be below it; the
    largest is kept in ``result.certified_distance``. Uses the learner's own ``check`` stream, so it
    does not depend on E."""
    config, (system, region, _, _) = result.config, result.task
    streams = [LearnerStreams(seed) for seed in result.trained_seeds]
    E, n = len(streams), system.state_dim
    starts = random_starts(system, [s.check for s in streams], config.self_check_runs, config.init_low,
                           config.init_high, config.start_burn_in)
    policy = GreedyPolicy(biased_act(result.network, result.bias, config.probe_precision), region, E,
                          system.input_dim)
    run = closed_loop(system, policy, starts.reshape(-1, n), config.steps_per_behaviour)
    held = (region.contains(run.final_state) & (run.final_abs_u < SELF_CHECK_MAX_INPUT)).reshape(E, -1)
    if config.self_check_distance is not None and result.curve_curvature is not None:
        bound = certified_distance(run.final_abs_u.reshape(E, -1), result.curve_curvature[:, None],
                                   result.curve_slope[:, None])
        result.certified_distance = np.where(held.all(axis=1), bound.max(axis=1), np.inf)
        held &= bound < config.self_check_distance
    return held.all(axis=1)


def first_stage(config: AlgorithmConfig, seeds: Sequence[int], *, task: Task | None = None, progress: bool = True,
                initial_params: Sequence[torch.Tensor] | None = None, hooks: Sequence[BehaviourHook] = (),
                evaluations: Callable[[Learners], Evaluations] = Evaluations) -> BiasRemovalResult:
    """The method's training: Algorithm 1 (:func:`~chaos_naf.paper.algorithm.train`, the same
    keywords) with the method's settings and :class:`~chaos_naf.ours.restarts.CaptureCheckRestarts`."""
    restarts = CaptureCheckRestarts(config.restart_checks, config.behaviours)
    stage = train(config, seeds, task=task, progress=progress, initial_params=initial_params,
                  hooks=[restarts, *hooks], evaluations=evaluations)
    return BiasRemovalResult.from_stage(stage, restarts=restarts.counts)


def finish_training(result: BiasRemovalResult, progress: bool = True, *, hooks: Sequence[BehaviourHook] = (),
                    evaluations: Callable[[Learners], Evaluations] = Evaluations) -> None:
    """The method's work after :func:`first_stage`, in place: :func:`retrain_failures` (the probe,
    the bias removal, the self-check, and the retraining by :func:`first_stage` of the learners that
    fail it, with ``hooks`` and ``evaluations``). Each learner's outcome is its own: the learners
    may be finished in separate groups (:func:`chaos_naf.runs.parallel.train_in_parallel`)."""
    config, task = result.config, result.task
    retrain_failures(result, lambda seeds: first_stage(config, seeds, task=task, progress=progress, hooks=hooks,
                                                        evaluations=evaluations), progress)


def retrain_failures(result: BiasRemovalResult, train_again: Callable[[Sequence[int]], TrainingResult],
                     progress: bool = True) -> None:
    """Bias removal, then up to ``config.retrain_attempts`` rounds in which every learner that fails
    :func:`self_check` is trained again from a fresh seed (``train_again(seeds)`` returns a
    TrainingResult for those seeds) and replaces its failed network, in place."""
    result.first_attempt_policy_capture = result.final["capture_fraction"].copy()
    remove_bias(result, progress)
    result.self_check_passed = self_check(result)
    result.first_attempt_capture = result.final["capture_fraction"].copy()
    for attempt in range(1, result.config.retrain_attempts + 1):
        failed = np.flatnonzero(~result.self_check_passed)
        if failed.size == 0:
            break
        seeds = [result.seeds[i] + RETRAIN_SEED_STRIDE * attempt for i in failed]
        retry = train_again(seeds)
        remove_bias(retry, progress)
        retry.self_check_passed = self_check(retry)
        replace_learners(result, failed, retry, _LEARNER_FIELDS)


#: What a retrained learner replaces of a :class:`BiasRemovalResult` beside its network, history and
#: final metrics (fields that are None in the retraining are left as they are).
_LEARNER_FIELDS = ("bias", "fixed_point_estimates", "self_check_passed", "restarts", "probe_estimates",
                   "fixed_point_noise", "curve_curvature", "curve_slope", "certified_distance")


def _floats(values) -> list:
    return np.asarray(values, dtype=float).tolist()


#: What a controller file records of a :class:`BiasRemovalResult`'s learner: (key, field, type).
_RECORDED = (("attempts", "attempts", int), ("restarts", "restarts", int),
             ("self_check_passed", "self_check_passed", bool),
             ("fixed_point_estimate", "fixed_point_estimates", _floats),
             ("certified_distance", "certified_distance", float), ("fixed_point_noise", "fixed_point_noise", float),
             ("first_training_policy_capture", "first_attempt_policy_capture", float),
             ("first_training_controller_capture", "first_attempt_capture", float))


def recorded_values(result: TrainingResult, i: int, entries: Sequence[tuple]) -> dict:
    """Learner ``i``'s values for its controller file: ``{key: kind(result.field[i])}`` for each
    ``(key, field, kind)`` of ``entries`` whose field the result has (not None)."""
    return {key: kind(getattr(result, name)[i]) for key, name, kind in entries if getattr(result, name) is not None}


def result_from_stage(cls: type, stage: TrainingResult, **values: Any) -> TrainingResult:
    """A first stage's :class:`~chaos_naf.paper.algorithm.TrainingResult` as the subclass ``cls``
    of a method that works on it further, with ``values`` for the subclass's own fields."""
    base = {f.name: getattr(stage, f.name) for f in fields(TrainingResult)}
    base["final"] = dict(stage.final)
    return cls(**{**base, **values})


def replace_learners(result: TrainingResult, rows: np.ndarray, retry: TrainingResult, names: Sequence[str]) -> None:
    """The learners ``rows`` of ``result`` replaced, in place, by the learners of ``retry`` (their
    retraining, in the same order): the network's weights, the history, the final metrics, the
    per-learner arrays ``names`` (where the retraining has them) and the seeds; each replaced
    learner's ``attempts`` grows by one and the retraining's wall time is added."""
    with torch.no_grad():
        for own, new in zip(result.network.params, retry.network.params):
            own[rows] = new.detach().to(own.device)
    result.network.weights_changed()
    for key, values in retry.history.items():
        result.history[key][:, rows] = values
    for key, values in retry.final.items():
        result.final[key][rows] = values
    for name in names:
        values = getattr(retry, name)
        if values is not None:
            getattr(result, name)[rows] = values
    for row, seed in zip(rows, retry.trained_seeds):
        result.trained_seeds[row] = seed
    result.attempts[rows] += 1
    result.wall_time_s += retry.wall_time_s
