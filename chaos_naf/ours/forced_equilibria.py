"""Ours, not the paper's: the fixed point from forced equilibria (step 2 of the bias removal,
:mod:`chaos_naf.ours.bias_removal`).

A closed loop that settles with a constant input ``u*`` at ``x*`` has found an equilibrium of the
map forced by that input, ``F(x*, u*) = x*``. Settled pairs ``(x*, u*)`` lie on the curve of forced
equilibria; along its main direction ``t`` the fit takes ``u*(t)`` and ``x*(t)`` as quadratics and
returns the point where ``u*`` vanishes (or, where the fitted parabola only touches zero, as at a
degenerate fixed point, its vertex): there the forced equilibrium needs no input, so it is a fixed
point of the uncontrolled map. Nothing here runs the plant; the settled pairs come from the probes
(:mod:`chaos_naf.ours.fixed_point_probe`).

* :func:`fixed_point_from_settled` — the fit of the float32 probes: a root of the fitted ``u*(t)``;
* :func:`fit_forced_equilibria` — the fit of the float64 probes: a parabola within its own noise of
  zero touches it, with the estimate's jackknife noise and the curve's curvature and slope
  (:class:`CurveFit`);
* :func:`certified_distance` — from that curvature and slope, how far from the fixed point a loop
  that settles with a given steady input can lie.
"""
from __future__ import annotations

import warnings
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["CurveFit", "fixed_point_from_settled", "fit_forced_equilibria", "certified_distance"]


class CurveFit(NamedTuple):
    """What :func:`fit_forced_equilibria` found for one learner."""

    point: np.ndarray     #: (n,) the estimate of the fixed point: the forced equilibrium that needs no input
    noise: float          #: jackknife standard error of ``point`` (inf with fewer than 4 settled probes)
    curvature: float      #: |d²u*/dt²| / 2 along the curve, t in state units (input per state unit²)
    slope: float          #: |du*/dt| at the estimate (input per state unit)
    touching: bool        #: the fitted u*(t) only touches zero (a degenerate fixed point): the vertex


def _fit_curve(states: np.ndarray, inputs: np.ndarray, noise_aware: bool):
    """The fit: ``(point, curvature, slope, touching)`` or None (see :func:`fit_forced_equilibria`);
    ``noise_aware`` takes a parabola within its residual noise of zero to touch it."""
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
    """The fit for one learner as the float32 probes do it: the state on the fitted curve of
    forced equilibria where the input vanishes, a root of the fitted u*(t) where it has one.
    ``states`` (J, n), ``inputs`` (J, 1) of settled probes; None with fewer than 3."""
    fit = _fit_curve(states, inputs, noise_aware=False)
    return None if fit is None else fit[0]


def fit_forced_equilibria(states: np.ndarray, inputs: np.ndarray) -> CurveFit | None:
    """The fit for one learner as the float64 probes do it: the fit of
    :func:`fixed_point_from_settled`, except that a parabola whose lowest value is within its
    residual noise of zero is taken to touch zero (its vertex is the estimate), with the estimate's
    jackknife standard error (leave one probe out) and the curve's curvature. None where no
    estimate exists."""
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
