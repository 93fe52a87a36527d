"""Ours, not the paper's: the closed-loop probe of the fixed point (steps 1–3 of the bias removal,
:mod:`chaos_naf.ours.bias_removal`), from black-box runs of the plant only.

* :func:`probe_settled_points` — step 1: run the greedy loop ``u = mu(s) - shift`` for several
  shifts; where a run settles, the settled state and input are an equilibrium of the forced map,
  ``F(x*, u*) = x*``;
* :func:`closed_loop_fixed_point` — steps 1–3: probe with constant offsets, fit the settled points
  (:mod:`chaos_naf.ours.forced_equilibria`), re-probe around the estimate with the policy's
  zero-input point moved to both sides of it, and fit again, stage by stage; it returns the
  estimate and the input the policy applies there (:class:`FixedPointProbe`).
"""
from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from tqdm import tqdm

from ..paper.evaluation import GreedyPolicy, closed_loop
from .forced_equilibria import CurveFit, fit_forced_equilibria, fixed_point_from_settled

if TYPE_CHECKING:
    from ..paper.config import AlgorithmConfig
    from ..paper.network import NAFEnsemble
    from ..paper.task import Task

__all__ = ["ProbeResult", "probe_settled_points", "FixedPointProbe", "closed_loop_fixed_point"]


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


def _fit_learners(task: Task, probe: ProbeResult, precision: str) -> tuple[np.ndarray, list[CurveFit | None] | None]:
    """Step 2 for every learner of ``probe``, with the fit of ``precision``'s probes
    (:func:`~chaos_naf.ours.forced_equilibria.fixed_point_from_settled` for float32,
    :func:`~chaos_naf.ours.forced_equilibria.fit_forced_equilibria` for float64): the estimates
    (E, n), NaN where there is none inside D, and for float64 the fits (None where there is no
    estimate inside D; no list for float32)."""
    estimates = np.full((probe.states.shape[0], task.system.state_dim), np.nan)
    fits = []
    for i, keep in enumerate(probe.settled):
        states, inputs = probe.states[i, keep], probe.inputs[i, keep]
        if precision == "float32":
            fit, point = None, fixed_point_from_settled(states, inputs)
        else:
            fit = fit_forced_equilibria(states, inputs)
            point = None if fit is None else fit.point
        inside = point is not None and task.region.contains(point)
        if inside:
            estimates[i] = point
        fits.append(fit if inside else None)
    return estimates, (None if precision == "float32" else fits)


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
    know their noise (:func:`~chaos_naf.ours.forced_equilibria.fit_forced_equilibria`), and up to
    ``config.probe_refinements`` further stages follow, each at a tenth of the previous spacing, for
    the learners whose estimate still moved by more than its own noise; a stage's estimate replaces
    the previous one only where its noise is smaller.
    """
    precision = config.probe_precision
    E, n, m = network.n_learners, task.system.state_dim, task.system.input_dim
    center = np.asarray(task.region.center)
    start = np.broadcast_to(center, (E, n)).copy()
    offsets = np.concatenate([[0.0], np.asarray(config.probe_offsets, dtype=float)])

    def probe_and_fit(shift, starts):
        probe = probe_settled_points(task, network, shift, starts, config.probe_steps, config.probe_tolerance,
                                     precision)
        return (probe, *_fit_learners(task, probe, precision))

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
