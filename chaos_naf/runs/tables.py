"""What the chapters compute from closed-loop arrays and how their tables print, defined once.

The closed loops of :func:`~chaos_naf.ours.bank.bank_over_starts` and
:func:`~chaos_naf.runs.evaluations.cached_bank_loops` return arrays of shape (members, starts):
``final_state``, ``final_error`` (distance of the last state to the target), ``final_abs_u``,
``last_move`` (the size of the last step), ``reached_step``, ``effort``. From them:

* :func:`held` — a start is *held* when its loop ends inside the region D and has stopped moving
  (its last step shorter than :data:`HOLD_MOVE`, plus an allowance for noise);
* :func:`median_where` — a median over the starts a mask selects (NaN where none is);
* :func:`ranked` — members from best to worst;
* :func:`affine_fit` — the least-squares affine fit u ≈ c + wᵀs of a learned input over D′;
* :func:`config_starts`, :func:`learner_loops` — the starts a configuration's behaviours start
  from, and each trained learner's greedy loop from them (the chapters' exercises);
* :func:`number_cell`, :func:`interval_cell`, :func:`markdown_table` — how a table shows them;
* :func:`counted` — a count with its noun in the right number ("1 point", "2 points").
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Iterable, NamedTuple, Sequence

import numpy as np

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

    from ..paper.algorithm import TrainingResult
    from ..paper.config import AlgorithmConfig
    from ..paper.evaluation import ClosedLoop
    from ..paper.region import BoxRegion
    from ..paper.systems import ControlledMap

__all__ = ["HOLD_MOVE", "held", "median_where", "median_held_error", "ranked", "AffineFit", "affine_fit",
           "config_starts", "learner_loops", "number_cell", "interval_cell", "markdown_table", "counted"]

#: A start is held when its loop's last step is shorter than this (and it ends inside D).
HOLD_MOVE = 1e-6


def held(out: dict, region: BoxRegion, move: float = HOLD_MOVE) -> np.ndarray:
    """Which starts are held: the loop ends inside ``region`` and its last step is shorter than
    ``move`` (:data:`HOLD_MOVE`; a noisy loop passes a larger allowance)."""
    return np.asarray(region.contains(out["final_state"])) & (np.asarray(out["last_move"]) < move)


def median_where(values: ArrayLike, mask: ArrayLike) -> float:
    """The median of ``values`` where ``mask`` is true, pooled over members and starts; NaN where
    the mask selects nothing."""
    values, mask = np.asarray(values), np.asarray(mask, dtype=bool)
    return float(np.median(values[mask])) if mask.any() else float("nan")


def median_held_error(out: dict, held_starts: ArrayLike) -> np.ndarray:
    """Per member, the median final error over its held starts (inf for a member that holds none)."""
    return np.array([np.median(e[h]) if h.any() else np.inf
                     for e, h in zip(np.asarray(out["final_error"]), np.asarray(held_starts, dtype=bool))])


def ranked(out: dict, held_starts: ArrayLike, score: ArrayLike | None = None) -> np.ndarray:
    """Member indices from best to worst: the largest share of starts where ``score`` is true
    (``held_starts`` when None), ties broken by the smaller median final error over the held starts."""
    score = held_starts if score is None else score
    return np.lexsort((median_held_error(out, held_starts), -np.asarray(score, dtype=float).mean(axis=1)))


class AffineFit(NamedTuple):
    """``coefficients`` is ``[c, w_1, ..., w_n]`` of u ≈ c + wᵀs, ``r_squared`` the share of the
    input's variance the fit explains, ``max_residual`` the largest |u − fit| over the grid."""

    coefficients: np.ndarray
    r_squared: float
    max_residual: float


def affine_fit(policy, grid: ArrayLike) -> AffineFit:
    """Least-squares fit u ≈ c + wᵀs of the first input ``policy(grid)[:, 0]`` over the points
    ``grid`` (rows of s, e.g. :func:`~chaos_naf.paper.evaluation.grid_over_region`)."""
    grid = np.asarray(grid, dtype=float)
    u = np.asarray(policy(grid), dtype=float).reshape(len(grid), -1)[:, 0]
    design = np.column_stack([np.ones(len(grid)), grid])
    coefficients, *_ = np.linalg.lstsq(design, u, rcond=None)
    residual = u - design @ coefficients
    r_squared = 1 - residual.var() / u.var() if u.var() > 0 else float("nan")
    return AffineFit(coefficients, float(r_squared), float(np.abs(residual).max()))


def config_starts(plant: ControlledMap, config: AlgorithmConfig, count: int, seed: int) -> np.ndarray:
    """``count`` starts on the attractor of ``plant``, (count, n), drawn as ``config``'s
    behaviours start (its box ``init_low``–``init_high`` and ``start_burn_in`` uncontrolled steps)
    from ``numpy.random.default_rng(seed)``."""
    from ..paper.evaluation import random_starts

    return random_starts(plant, [np.random.default_rng(seed)], count, config.init_low, config.init_high,
                         config.start_burn_in)[0]


def learner_loops(plant: ControlledMap, result: TrainingResult, starts: ArrayLike, steps: int,
                  target: ArrayLike | None = None) -> list[ClosedLoop]:
    """Each learner of ``result`` as its controller file would hold it
    (:meth:`~chaos_naf.paper.controller.Controller.from_training`), in its greedy closed loop on
    ``plant`` from ``starts`` for ``steps`` steps (``target``: the point ``final_error`` is
    measured to): one :class:`~chaos_naf.paper.evaluation.ClosedLoop` per learner."""
    from ..paper.controller import Controller
    from ..paper.evaluation import closed_loop

    return [closed_loop(plant, Controller.from_training(result, i), starts, steps, target=target)
            for i in range(len(result.seeds))]


def number_cell(value: float, fmt: str = ".3f") -> str:
    """``value`` in ``fmt``, or an en dash where it is not finite (nothing measured)."""
    return "–" if value is None or not np.isfinite(value) else format(value, fmt)


def interval_cell(value: float, low: float | None = None, high: float | None = None, digits: int = 2) -> str:
    """``value [low, high]``; ``value`` may be a ``(value, low, high)`` triple, or a
    ``(value, [low, high], n)`` of :func:`~chaos_naf.runs.outcomes.share_and_interval`. Without an
    interval only the value; an en dash where the value is not finite."""
    if low is None and isinstance(value, (tuple, list)):
        if len(value) == 3 and isinstance(value[1], (tuple, list)):
            value, (low, high) = value[0], value[1]
        elif len(value) == 3 and value[1] is None:
            value = value[0]
        else:
            value, low, high = value
    if value is None or not np.isfinite(value):
        return "–"
    if low is None or high is None:
        return f"{value:.{digits}f}"
    return f"{value:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def markdown_table(header: Sequence[str], rows: Iterable[Sequence[object]], align: str | None = None) -> str:
    """A Markdown table: ``header`` names the columns, each row gives one cell per column (str()
    of it), ``align`` one letter per column (``l`` left, ``r`` right; default: the first left,
    the others right)."""
    header = list(header)
    align = align or "l" + "r" * (len(header) - 1)
    if len(align) != len(header):
        raise ValueError(f"align has {len(align)} letters for {len(header)} columns")
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---:" if a == "r" else "---" for a in align) + "|"]
    for row in rows:
        row = [str(cell) for cell in row]
        if len(row) != len(header):
            raise ValueError(f"a row has {len(row)} cells for {len(header)} columns")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def counted(n: int, one: str, many: str | None = None) -> str:
    """``n`` and its noun: ``one`` for 1, else ``many`` (default ``one + "s"``)."""
    return f"{n} {one if n == 1 else (many or one + 's')}"
