"""What the book and the command line conclude from measurements: intervals and outcome criteria,
each defined once.

* :func:`mean_confidence_interval` — the Student-t interval of a mean (Fig. 6's band), NaN-aware;
* :func:`share_confidence_interval` — the Wilson interval of a share of learners (inside [0, 1]);
* :func:`aggregate` — the mean and 99 % interval of each metric over learners that a run's
  summary reports (:func:`mean_and_interval`, :func:`share_and_interval` for shares of starts);
* :data:`CAPTURE_SHARE`, :data:`PRECISION`, :func:`captures`, :func:`precise`, :func:`exact` — when
  a learner "captures" the state, when it is "precise" (1e-3) and "exact" (1e-9 with |u| < 1e-12):
  the criteria of chapters 5 and 6 (the learned controller, bias removal) and the ablations.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Iterable

import numpy as np

from ..paper.evaluation import true_fixed_points_or_none

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

    from ..paper.systems import ControlledMap

__all__ = ["mean_confidence_interval", "share_confidence_interval", "CAPTURE_SHARE", "PRECISION", "EXACT_DISTANCE",
           "EXACT_INPUT", "captures", "precise", "exact", "precise_from_reference_start", "mean_and_interval",
           "share_and_interval", "SHARE_METRICS", "aggregate"]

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


def precise_from_reference_start(final: dict, system: ControlledMap, precision: float = PRECISION,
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


def share_confidence_interval(flags: ArrayLike, confidence: float = 0.99) -> tuple[float, float, float]:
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


def mean_confidence_interval(values: ArrayLike, confidence: float = 0.99,
                             axis: int = -1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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


def mean_and_interval(values: Iterable[float | None]) -> tuple[float, list | None, int]:
    """NaN-aware mean and 99% t-interval of ``values``: (mean, [low, high] or None, count)."""
    values = np.asarray([np.nan if v is None else v for v in values], dtype=float)
    n = int(np.isfinite(values).sum())
    mean, low, high = mean_confidence_interval(values, 0.99)
    if n == 0:
        return float("nan"), None, 0
    return float(mean), (None if n < 2 else [float(low), float(high)]), n


def share_and_interval(shares: Iterable[float | None], trials: int) -> tuple[float, list | None, int]:
    """A proportion over learners: the mean of ``shares`` (each learner's share of its ``trials``
    starts, such as the capture fraction) and the 99 % Wilson interval of the share of all
    (learner, start) pairs, which stays inside [0, 1] however few the learners: (mean, [low, high]
    or None, count of finite shares)."""
    values = np.asarray([np.nan if v is None else v for v in shares], dtype=float)
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return float("nan"), None, 0
    pairs = np.zeros(finite.size * int(trials), dtype=bool)
    pairs[:int(np.rint(finite * trials).sum())] = True
    _, low, high = share_confidence_interval(pairs, 0.99)
    return float(finite.mean()), [low, high], int(finite.size)


#: The metrics of a learner that are shares of its evaluation's starts.
SHARE_METRICS = ("capture_fraction",)


def aggregate(rows: list[dict], keys: Iterable[str], trials: int | None = None) -> tuple[dict, dict, dict]:
    """Mean, 99 % interval and count of finite values of each of ``keys`` over ``rows``: Student's
    t-interval over the learners, but for a share of ``trials`` starts (:data:`SHARE_METRICS`,
    when ``trials`` is given) the Wilson interval over the (learner, start) pairs
    (:func:`share_and_interval`)."""
    mean, ci, count = {}, {}, {}
    for key in keys:
        values = [row.get(key) for row in rows]
        if trials is not None and key in SHARE_METRICS:
            mean[key], ci[key], count[key] = share_and_interval(values, trials)
        else:
            mean[key], ci[key], count[key] = mean_and_interval(values)
    return mean, ci, count
