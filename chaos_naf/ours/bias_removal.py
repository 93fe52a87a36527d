"""Ours, not the paper's: remove the learned policy's bias at a fixed point found from closed-loop data.

Why it is needed (see the book's chapter on the learned controller): at the Gumowski–Mira fixed
point (1, 0) the Jacobian has an eigenvalue exactly 1, so every small constant input ``u = c``
has a nearby equilibrium of the forced map, and the reward of Eq. (6) for holding it,
``-M2 c^2`` per step, is far below what the critic can resolve. The learned loop therefore settles
on one of these forced equilibria with a constant nonzero input.

The fix uses only black-box runs of the plant:

1. *Probe.* Run the greedy loop ``u = mu(s) - bias + c`` for a few constant offsets ``c``. Where it
   settles, ``x*`` is an equilibrium of the map forced by the settled input ``u*``:
   ``F(x*, u*) = x*``.
2. *Fit.* The settled pairs lie on the curve of forced equilibria. Along its main direction ``t``
   fit ``u*(t)`` and ``x*(t)`` by quadratics and take the point where ``u*`` vanishes (or, where the
   fitted parabola only touches zero, as at a degenerate fixed point, its vertex): there the
   forced equilibrium needs no input, so it is a fixed point of the uncontrolled map.
3. *Re-probe* around that estimate, with the policy's zero-input point moved to both sides of
   it, and fit again (twice, with finer spacing).
4. *Remove the bias:* ``u = mu(s) - mu(s_hat*)`` with ``s_hat* = x_hat* - x_hat_f``, so the
   controller applies no input at the estimated fixed point.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any, Callable, NamedTuple, Sequence

import numpy as np
from numpy.typing import ArrayLike
import torch
from tqdm import tqdm

from ..paper.algorithm import Evaluations, LearnerStreams, TrainingResult, greedy_metrics, train, value_extremes
from ..paper.evaluation import GreedyPolicy, closed_loop, random_starts
from .restarts import CaptureCheckRestarts

if TYPE_CHECKING:
    from ..paper.algorithm import BehaviourHook, Learners
    from ..paper.config import AlgorithmConfig
    from ..paper.evaluation import EnsembleAct
    from ..paper.network import NAFEnsemble
    from ..paper.task import Task

__all__ = ["ProbeResult", "CurveFit", "SELF_CHECK_MAX_INPUT", "probe_settled_points", "fixed_point_from_settled",
           "fit_forced_equilibria", "certified_distance", "FixedPointProbe", "closed_loop_fixed_point",
           "find_bias", "remove_bias", "self_check", "retrain_failures", "RETRAIN_SEED_STRIDE", "BiasRemovalResult",
           "biased_act", "first_stage", "finish_training"]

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
        base = {f.name: getattr(stage, f.name) for f in fields(TrainingResult)}
        base["final"] = dict(stage.final)
        return cls(**{**base, **values})

    @property
    def controller_precision(self) -> str:
        """The precision of the bias-removed controller: the probes' (``config.probe_precision``)."""
        return self.config.probe_precision

    def learner_record(self, i: int) -> dict:
        record = super().learner_record(i)
        record.update(attempts=int(self.attempts[i]), restarts=int(self.restarts[i]))
        if self.self_check_passed is not None:
            record["self_check_passed"] = bool(self.self_check_passed[i])
        if self.fixed_point_estimates is not None:
            record["fixed_point_estimate"] = np.asarray(self.fixed_point_estimates[i], dtype=float).tolist()
        if self.certified_distance is not None:
            record["certified_distance"] = float(self.certified_distance[i])
        if self.fixed_point_noise is not None:
            record["fixed_point_noise"] = float(self.fixed_point_noise[i])
        if self.first_attempt_policy_capture is not None:
            record["first_training_policy_capture"] = float(self.first_attempt_policy_capture[i])
            record["first_training_controller_capture"] = float(self.first_attempt_capture[i])
        return record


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


class ProbeResult(NamedTuple):
    """Settled points of the probes: arrays (E, J, ·) with ``settled`` (E, J) marking valid ones."""

    states: np.ndarray
    inputs: np.ndarray
    settled: np.ndarray


def probe_settled_points(task: Task, network: NAFEnsemble, shift: np.ndarray, start: np.ndarray, steps: int,
                         tolerance: float = 1e-6, precision: str = "float32") -> ProbeResult:
    """Run ``u = mu(s) - shift[i, j]`` for every learner i and probe j (``shift`` of shape
    (E, J, m)) from the states ``start`` (E, n), the network evaluated in ``precision``; a run has
    settled when its last step moved less than ``tolerance`` (infinity norm) and it ended inside D.
    The recorded input is the one the plant received, so each settled pair satisfies
    ``F(x*, u*) = x*``."""
    system, region, _, _ = task
    E, J, _ = shift.shape
    n, m = system.state_dim, system.input_dim
    def shifted(s, learners=None):   # learners only where some are idle: any act(s, precision) serves E = 1
        if learners is None:
            return network.act(s, precision) - shift
        return network.act(s, precision, learners=learners) - shift[learners]

    policy = GreedyPolicy(shifted, region, E, m)
    x = np.broadcast_to(start[:, None, :], (E, J, n)).reshape(E * J, n)
    if steps > 1:
        x = closed_loop(system, policy, x, steps - 1).final_state
    after = closed_loop(system, policy, x, 1)
    moved = np.abs(after.final_state - x).max(axis=-1).reshape(E, J)
    final_state = after.final_state.reshape(E, J, n)
    settled = (moved < tolerance) & region.contains(final_state)
    return ProbeResult(final_state, after.final_input.reshape(E, J, m), settled)


class CurveFit(NamedTuple):
    """What :func:`fit_forced_equilibria` found for one learner."""

    point: np.ndarray     #: (n,) the estimate of the fixed point: the forced equilibrium that needs no input
    noise: float          #: jackknife standard error of ``point`` (inf with fewer than 4 settled probes)
    curvature: float      #: |d²u*/dt²| / 2 along the curve, t in state units (input per state unit²)
    slope: float          #: |du*/dt| at the estimate (input per state unit)
    touching: bool        #: the fitted u*(t) only touches zero (a degenerate fixed point): the vertex


def _fit_curve(states: np.ndarray, inputs: np.ndarray, noise_aware: bool):
    """The fit of step 2: ``(point, curvature, touching)`` or None (see :func:`fit_forced_equilibria`)."""
    if len(states) < 3:
        return None
    centre = states.mean(axis=0)
    _, _, vt = np.linalg.svd(states - centre, full_matrices=False)
    t = (states - centre) @ vt[0]
    span = np.ptp(t)
    if span <= 0:
        return None
    t = t / span  # unit spread: the re-probes span ~1e-3, and a raw quadratic fit is ill-conditioned
    with warnings.catch_warnings():
        # Fewer than 3 distinct settled points (probes that settled on the same point) leave the
        # quadratic undetermined: no estimate rather than an arbitrary one.
        warnings.simplefilter("error", np.exceptions.RankWarning)
        try:
            u_fit = np.polyfit(t, inputs[:, 0], 2)
            coordinate_fits = [np.polyfit(t, states[:, i], 2) for i in range(states.shape[1])]
        except np.exceptions.RankWarning:
            return None
    touching = False
    if noise_aware and u_fit[0] != 0:
        # Where the parabola's lowest value is within the fit's own noise of zero, its two roots
        # are an artefact of that noise (they lie sqrt(noise / curvature) either side of the
        # vertex): the curve touches zero, and the vertex is the estimate.
        residual = inputs[:, 0] - np.polyval(u_fit, t)
        dof = len(t) - 3
        sigma = np.sqrt(residual @ residual / dof) if dof > 0 else 0.0
        floor = 8 * np.finfo(float).eps * np.abs(inputs[:, 0]).max()
        vertex = -u_fit[1] / (2 * u_fit[0])
        touching = abs(np.polyval(u_fit, vertex)) <= 3 * sigma + floor
    if touching:
        candidates = [vertex]
    else:
        candidates = [r.real for r in np.roots(u_fit) if abs(r.imag) < 1e-12]
        candidates = [r for r in candidates if t.min() - 1.0 <= r <= t.max() + 1.0]
        if not candidates and u_fit[0] != 0:
            candidates = [-u_fit[1] / (2 * u_fit[0])]               # the parabola only touches zero
            touching = True
    if not candidates:
        return None
    nearest = t[np.argmin(np.abs(inputs[:, 0]))]
    t_star = min(candidates, key=lambda r: abs(r - nearest))
    point = np.array([np.polyval(fit, t_star) for fit in coordinate_fits])
    slope = abs(float(np.polyval(np.polyder(u_fit), t_star))) / span
    return point, abs(float(u_fit[0])) / span ** 2, slope, bool(touching)


def fixed_point_from_settled(states: np.ndarray, inputs: np.ndarray) -> np.ndarray | None:
    """Step 2 for one learner: the state on the fitted curve of forced equilibria where the input
    vanishes. ``states`` (J, n), ``inputs`` (J, 1) of settled probes; None with fewer than 3.
    This is the float32 method's fit: a root of the fitted u*(t) where it has one."""
    fit = _fit_curve(states, inputs, noise_aware=False)
    return None if fit is None else fit[0]


def fit_forced_equilibria(states: np.ndarray, inputs: np.ndarray) -> CurveFit | None:
    """Step 2 as the float64 method does it: the fit of :func:`fixed_point_from_settled`, except
    that a parabola whose lowest value is within its residual noise of zero is taken to touch zero
    (its vertex is the estimate), with the estimate's jackknife standard error (leave one probe out)
    and the curve's curvature. None where no estimate exists."""
    fit = _fit_curve(states, inputs, noise_aware=True)
    if fit is None:
        return None
    point, curvature, slope, touching = fit
    noise = np.inf
    J = len(states)
    if J >= 4:
        others = [_fit_curve(np.delete(states, j, axis=0), np.delete(inputs, j, axis=0), noise_aware=True)
                  for j in range(J)]
        if all(o is not None for o in others):
            points = np.stack([o[0] for o in others])
            noise = float(np.sqrt((J - 1) / J * ((points - points.mean(axis=0)) ** 2).sum(axis=1).sum()))
    return CurveFit(point, noise, curvature, slope, touching)


def _fit_each(task, probe: ProbeResult) -> np.ndarray:
    estimates = np.full((probe.states.shape[0], task.system.state_dim), np.nan)
    for i, keep in enumerate(probe.settled):
        point = fixed_point_from_settled(probe.states[i, keep], probe.inputs[i, keep])
        if point is not None and task.region.contains(point):
            estimates[i] = point
    return estimates


def _fit_each_with_noise(task, probe: ProbeResult) -> list:
    """:func:`fit_forced_equilibria` per learner (None where there is no estimate inside D)."""
    fits = []
    for i, keep in enumerate(probe.settled):
        fit = fit_forced_equilibria(probe.states[i, keep], probe.inputs[i, keep])
        fits.append(fit if fit is not None and task.region.contains(fit.point) else None)
    return fits


class FixedPointProbe(NamedTuple):
    """What :func:`closed_loop_fixed_point` found, per learner."""

    estimates: np.ndarray        #: (E, n) the fixed point's estimate (NaN where the probes failed)
    bias: np.ndarray             #: (E, m) mu(s_hat*), the input the policy applies there (0 where none)
    noise: np.ndarray            #: (E,) jackknife standard error of the estimate (inf: unknown, float32)
    curvature: np.ndarray        #: (E,) |u*''|/2 of the fitted forced-equilibrium curve (NaN: unknown)
    slope: np.ndarray            #: (E,) |u*'| at the estimate (NaN: unknown)
    history: np.ndarray          #: (E, stages, n) the estimate after every stage


def closed_loop_fixed_point(task: Task, network: NAFEnsemble, config: AlgorithmConfig,
                            progress: bool = False) -> FixedPointProbe:
    """Steps 1–3 for E learners of any policy: ``network`` needs ``n_learners`` and
    ``act(s, precision)`` on transformed states (E, B, n) or (E, n) (a
    :class:`~chaos_naf.paper.network.NAFEnsemble`, or another agent's policy adapted to it). Uses
    ``config``'s probe settings (``probe_offsets``, ``probe_spacings``, ``probe_steps``,
    ``probe_precision``, ``probe_tolerance``, ``probe_refinements``); only black-box runs of the plant.

    Stage 1 probes constant offsets ``config.probe_offsets`` (and 0) around the learned policy.
    Each later stage re-probes around the current estimate ``x_hat*``: probe j puts the policy's
    zero-input point at ``x_hat* + j h v`` (``j = -2..2``, ``v`` the main direction of the
    stage-1 settled points, ``h`` from ``config.probe_spacings``), so the settled points straddle
    the fixed point, and the fit is repeated on them.

    With ``config.probe_precision = "float64"`` the policy is evaluated in double precision, fits
    know their noise (:func:`fit_forced_equilibria`), and up to ``config.probe_refinements``
    further stages follow, each at a tenth of the previous spacing, for the learners whose
    estimate still moved by more than its own noise; a stage's estimate replaces the previous one
    only where its noise is smaller.
    """
    precision = config.probe_precision
    E, n, m = network.n_learners, task.system.state_dim, task.system.input_dim
    center = np.asarray(task.region.center)
    start = np.broadcast_to(center, (E, n)).copy()
    offsets = np.concatenate([[0.0], np.asarray(config.probe_offsets, dtype=float)])

    def probe_and_fit(shift, starts):
        probe = probe_settled_points(task, network, shift, starts, config.probe_steps, config.probe_tolerance,
                                     precision)
        if precision == "float32":
            return probe, _fit_each(task, probe), None
        fits = _fit_each_with_noise(task, probe)
        return probe, np.array([f.point if f is not None else np.full(n, np.nan) for f in fits]), fits

    probe, estimates, fits = probe_and_fit(np.broadcast_to(-offsets[None, :, None], (E, len(offsets), m)).copy(),
                                           start)
    noise, curvature, slope = np.full(E, np.inf), np.full(E, np.nan), np.full(E, np.nan)

    def keep_fits(rows, fits):
        for i in rows:
            noise[i], curvature[i], slope[i] = fits[i].noise, fits[i].curvature, fits[i].slope

    if fits is not None:
        keep_fits([i for i, f in enumerate(fits) if f is not None], fits)
    direction = np.tile(np.eye(n)[0], (E, 1))
    for i, keep in enumerate(probe.settled):
        if keep.sum() >= 2:
            points = probe.states[i, keep]
            direction[i] = np.linalg.svd(points - points.mean(axis=0), full_matrices=False)[2][0]
    steps = np.arange(-2, 3)
    history = [estimates.copy()]
    moved = np.full(E, np.inf)
    schedule = list(config.probe_spacings)
    refinements = config.probe_refinements if precision == "float64" else 0
    stages = tqdm(total=len(schedule) + refinements, desc="closed-loop probes", disable=not progress)
    spacing, stage = None, 0
    while True:
        fixed = stage < len(schedule)
        if fixed:
            spacing = schedule[stage]
        else:
            active = np.all(np.isfinite(estimates), axis=1) & (moved > noise)
            if stage - len(schedule) >= refinements or not active.any():
                break
            spacing = spacing / 10
        valid = np.all(np.isfinite(estimates), axis=1)
        points = estimates[:, None, :] + spacing * steps[None, :, None] * direction[:, None, :]  # (E, 5, n)
        points = np.where(valid[:, None, None], points, center)
        shift = network.act(points - center, precision)              # zero input at each probe point
        _, refined, fits = probe_and_fit(shift, np.where(valid[:, None], estimates, start))
        better = valid & np.all(np.isfinite(refined), axis=1)
        if not fixed:
            # a refinement replaces an estimate only where it is more precise, for the learners still moving
            better &= active & np.array([f is not None and f.noise < noise[i] for i, f in enumerate(fits)])
        moved = np.where(better, np.linalg.norm(np.nan_to_num(refined - estimates, nan=np.inf), axis=1),
                         0.0 if not fixed else moved)
        estimates[better] = refined[better]
        if fits is not None:
            keep_fits(np.flatnonzero(better), fits)
        history.append(estimates.copy())
        stages.update()
        stage += 1
    stages.close()
    valid = np.all(np.isfinite(estimates), axis=1)
    s_star = np.where(valid[:, None], estimates - center, 0.0)
    bias = np.where(valid[:, None], network.act(s_star, precision), 0.0)
    history += [estimates.copy()] * (1 + len(schedule) + refinements - len(history))
    return FixedPointProbe(estimates, bias, noise, curvature, slope, np.stack(history, axis=1))


def find_bias(result: BiasRemovalResult, progress: bool = True) -> None:
    """Step 4 for every learner of a :class:`BiasRemovalResult`, in place: the fixed point from
    :func:`closed_loop_fixed_point`, then ``u = mu(s) - mu(s_hat*)``. Sets ``result.bias`` (E, m),
    ``result.fixed_point_estimates`` (E, n; NaN where the probes failed, in which case that
    learner's bias stays 0), with float64 probes also ``probe_estimates`` (E, stages, n),
    ``fixed_point_noise``, ``curve_curvature`` and ``curve_slope``."""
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


def certified_distance(abs_u: ArrayLike, curvature: ArrayLike, slope: ArrayLike) -> np.ndarray:
    """From the probe data alone: how far from the fixed point an equilibrium of the bias-removed
    loop can lie when its steady input is ``abs_u``. On the fitted forced-equilibrium curve
    ``|u*(d)| = curvature d^2 + slope d`` around the fixed point, the input ``abs_u`` is reached at
    ``d = 2 abs_u / (slope + sqrt(slope^2 + 4 curvature abs_u))`` (``sqrt(abs_u / curvature)`` where
    the curve only touches zero, ``abs_u / slope`` where it crosses); the bound is twice that, a
    margin for the fit's own error. inf where the curve is unknown."""
    abs_u = np.asarray(abs_u, dtype=float)
    curvature, slope = np.asarray(curvature, dtype=float), np.asarray(slope, dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        d = 2 * abs_u / (slope + np.sqrt(slope ** 2 + 4 * curvature * abs_u))
    d = np.where(abs_u == 0, 0.0, d)
    return np.where(np.isfinite(curvature) & np.isfinite(slope), 2 * d, np.inf)


def self_check(result: BiasRemovalResult) -> np.ndarray:
    """Truth-free check per learner (E,): in ``config.self_check_runs`` greedy runs of the
    bias-removed controller from random starts on the attractor, does every run end in D with
    ``|u| < SELF_CHECK_MAX_INPUT``? With ``config.self_check_distance`` (float64 probes), every
    run's :func:`certified_distance` must also be below it; the largest is kept in
    ``result.certified_distance``. Uses the learner's own ``check`` stream, so it does not depend on E."""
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
        _replace_learners(result, failed, retry)
        result.attempts[failed] += 1
        result.wall_time_s += retry.wall_time_s


def _replace_learners(result, rows: np.ndarray, retry) -> None:
    with torch.no_grad():
        for own, new in zip(result.network.params, retry.network.params):
            own[rows] = new.detach().to(own.device)
    result.network.weights_changed()
    for key, values in retry.history.items():
        result.history[key][:, rows] = values
    for key, values in retry.final.items():
        result.final[key][rows] = values
    result.bias[rows] = retry.bias
    result.fixed_point_estimates[rows] = retry.fixed_point_estimates
    result.self_check_passed[rows] = retry.self_check_passed
    result.restarts[rows] = retry.restarts
    for name in ("probe_estimates", "fixed_point_noise", "curve_curvature", "curve_slope", "certified_distance"):
        values = getattr(retry, name)
        if values is not None:
            getattr(result, name)[rows] = values
    for row, seed in zip(rows, retry.trained_seeds):
        result.trained_seeds[row] = seed
