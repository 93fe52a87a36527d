"""What the book and the command line conclude from measurements: intervals and outcome criteria,
each defined once.

* :func:`mean_confidence_interval` — the Student-t interval of a mean (Fig. 6's band), NaN-aware;
* :func:`share_confidence_interval` — the Wilson interval of a share of learners (inside [0, 1]);
* :data:`CAPTURE_SHARE`, :data:`PRECISION`, :func:`captures`, :func:`precise`, :func:`exact` — when
  a learner "captures" the state, when it is "precise" (1e-3) and "exact" (1e-9 with |u| < 1e-12):
  the criteria of chapters 5 and 6 and the ablations.
"""
from __future__ import annotations

import numpy as np

from ..paper.evaluation import true_fixed_points_or_none

__all__ = ["mean_confidence_interval", "share_confidence_interval", "CAPTURE_SHARE", "PRECISION", "EXACT_DISTANCE",
           "EXACT_INPUT", "captures", "precise", "exact", "precise_from_reference_start"]

#: A learner captures the state when its greedy loop ends in D from at least this share of starts.
CAPTURE_SHARE = 0.9

#: A learner is precise when, over its captured starts, the state ends within PRECISION of a true
#: fixed point (ground truth, for checking only) and the steady input is below PRECISION too.
PRECISION = 1e-3

#: A learner is exact when it ends within EXACT_DISTANCE of a true fixed point with a steady input
#: below EXACT_INPUT: the float64 bias removal's goal, the precision of OGY with the true model.
EXACT_DISTANCE, EXACT_INPUT = 1e-9, 1e-12


def captures(final: dict) -> np.ndarray:
    """Per learner (E,): the loop ends in D from >= :data:`CAPTURE_SHARE` of the random starts."""
    return np.asarray(final["capture_fraction"]) >= CAPTURE_SHARE


def precise(final: dict, precision: float = PRECISION, steady_input: float | None = None) -> np.ndarray:
    """Per learner (E,): captures, ends within ``precision`` of a true fixed point, steady |u| below
    ``steady_input`` (default: ``precision``)."""
    steady_input = precision if steady_input is None else steady_input
    return captures(final) & (np.nan_to_num(final["final_distance_to_true_fixed_point"], nan=np.inf) < precision) \
        & (np.nan_to_num(final["steady_abs_u"], nan=np.inf) < steady_input)


def exact(final: dict) -> np.ndarray:
    """Per learner (E,): :func:`precise` at :data:`EXACT_DISTANCE` with steady |u| < :data:`EXACT_INPUT`."""
    return precise(final, EXACT_DISTANCE, EXACT_INPUT)


def precise_from_reference_start(final: dict, system, precision: float = PRECISION,
                                 steady_input: float | None = None) -> np.ndarray:
    """Per learner (E,): from the system's reference start (Fig. 7's x0) the state ends within
    ``precision`` of a true fixed point with a final |u| below ``steady_input`` (default ``precision``)."""
    steady_input = precision if steady_input is None else steady_input
    truth = true_fixed_points_or_none(system)
    if truth is None:
        raise ValueError(f"{type(system).__name__} does not know its fixed points")
    ends = np.asarray(final["paper_start_final_state"])
    distance = np.linalg.norm(ends[:, None, :] - truth[None], axis=-1).min(axis=1)
    return (distance < precision) & (np.abs(final["paper_start_final_input"]).max(axis=1) < steady_input)


def share_confidence_interval(flags, confidence: float = 0.99) -> tuple[float, float, float]:
    """Share of True in ``flags`` with its Wilson score interval (two-sided, ``confidence``).

    Returns ``(share, low, high)``. Unlike a t-interval on 0/1 values, the interval stays inside
    [0, 1] and does not collapse to a point when every flag is equal (20 of 20 successes give
    [0.75, 1] at 99 %, not [1, 1]).
    """
    from scipy import stats

    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1); got {confidence!r}")
    flags = np.asarray(flags, dtype=bool).ravel()
    n = flags.size
    if n == 0:
        raise ValueError("a share needs at least one flag")
    interval = stats.binomtest(int(flags.sum()), n).proportion_ci(confidence_level=confidence, method="wilson")
    return float(flags.mean()), float(max(interval.low, 0.0)), float(min(interval.high, 1.0))


def mean_confidence_interval(values, confidence: float = 0.99, axis: int = -1):
    """Mean and two-sided Student-t confidence interval of ``values`` along ``axis``, ignoring NaN.

    Returns ``(mean, low, high)``, arrays with ``axis`` removed. With ``n`` finite values the
    half-width is ``t_{(1+c)/2, n-1} · s / sqrt(n)`` (``s`` the sample standard deviation with
    ``ddof = 1``): the band of Fig. 6 ("the 99% confidence interval" over 100 learners). Where fewer
    than two values are finite the interval is NaN (and the mean too where none is).
    """
    from scipy import stats

    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1); got {confidence!r}")
    values = np.asarray(values, dtype=float)
    finite = np.isfinite(values)
    n = finite.sum(axis=axis)
    with np.errstate(invalid="ignore", divide="ignore"):
        total = np.where(finite, values, 0.0).sum(axis=axis)
        mean = np.where(n > 0, total / np.maximum(n, 1), np.nan)
        deviation = np.where(finite, values - np.expand_dims(mean, axis), 0.0)
        variance = np.where(n > 1, (deviation ** 2).sum(axis=axis) / np.maximum(n - 1, 1), np.nan)
        sem = np.sqrt(variance / np.maximum(n, 1))
        t = stats.t.ppf(0.5 + confidence / 2.0, np.where(n > 1, n - 1, 1))
        half = np.where(n > 1, t * sem, np.nan)
    return mean, mean - half, mean + half
