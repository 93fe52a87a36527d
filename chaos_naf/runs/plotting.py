"""Matplotlib helpers for the book's figures (Fig. 1 and 5–8 of the paper). Each returns its Figure.

The helpers never choose a backend (no ``matplotlib.use``): the notebooks draw inline and the
tests set Agg themselves. Every helper accepts an ``ax`` to draw into where that makes sense, so
that chapters can compose panels; without one it makes a new figure.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any, Callable, Sequence

import numpy as np

from ..paper.evaluation import grid_over_region
from .outcomes import mean_confidence_interval

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure
    from matplotlib.legend import Legend
    from matplotlib.typing import ColorType
    from numpy.typing import ArrayLike

    from ..ours.sb3 import SB3Actors
    from ..paper.controller import Controller
    from ..paper.network import NAFEnsemble
    from ..paper.region import BoxRegion

__all__ = ["book_style", "BOOK_DPI", "TEXT_WIDTH_INCHES", "legend", "plot_attractor", "plot_region",
           "plot_learning_curve", "plot_mean_and_interval", "plot_time_response", "plot_control_map",
           "plot_capture_map", "CAPTURE_OUTCOMES", "ATTRACTOR_GREY", "KEPT_ORANGE"]

#: Colours of Fig. 5: uncontrolled states in grey, kept (near-stationary) states in orange.
ATTRACTOR_GREY = "0.55"
KEPT_ORANGE = "tab:orange"


#: Resolution of the book's figures (pixels per inch of figure size).
BOOK_DPI = 150

#: The width a figure of the book is drawn at: its text column, about 8 inches on a wide screen.
TEXT_WIDTH_INCHES = 8.0


def book_style() -> None:
    """Matplotlib settings of the book's chapters: figures at :data:`BOOK_DPI`, fonts that stay legible
    at the text width. Call once at the top of a chapter."""
    import matplotlib as mpl

    mpl.rcParams.update({"figure.dpi": BOOK_DPI, "savefig.dpi": BOOK_DPI, "font.size": 10,
                         "axes.titlesize": 10, "axes.labelsize": 10, "legend.fontsize": 9,
                         "xtick.labelsize": 9, "ytick.labelsize": 9})


def _new_axes(ax=None, figsize=(5.0, 4.0)):
    import matplotlib.pyplot as plt

    if ax is not None:
        return ax.figure, ax
    fig, ax = plt.subplots(figsize=figsize, layout="constrained")
    return fig, ax


def legend(ax: Axes, marker_size: float = 20.0, **options: Any) -> Legend:
    """``ax.legend(**options)`` with scatter markers enlarged to ``marker_size`` (points²), so that
    the tiny dots of an attractor stay visible in the legend. Returns the Legend."""
    from matplotlib.collections import PathCollection

    options.setdefault("fontsize", "small")
    result = ax.legend(**options)
    for handle in getattr(result, "legend_handles", getattr(result, "legendHandles", [])):
        if isinstance(handle, PathCollection):
            handle.set_sizes([marker_size])
    return result


def plot_region(region: BoxRegion, ax: Axes | None = None, *, transformed: bool = False,
                label: str | None = "region $D$", **style: Any) -> Figure:
    """Draw the box D of Fig. 1 (or D' = D - x_hat_f with ``transformed=True``) as a dashed
    rectangle (``style`` overrides the Rectangle's keywords). Returns the Figure."""
    from matplotlib.patches import Rectangle

    fig, ax = _new_axes(ax)
    low, high = np.asarray(region.low, dtype=float), np.asarray(region.high, dtype=float)
    center = np.asarray(region.center, dtype=float)
    if transformed:
        low, high, center = low - center, high - center, np.zeros_like(center)
    options = {"fill": False, "edgecolor": "tab:blue", "linestyle": "--", "linewidth": 1.5}
    options.update(style)
    ax.add_patch(Rectangle(tuple(low[:2]), *(high[:2] - low[:2]), label=label, **options))
    ax.update_datalim([tuple(low[:2]), tuple(high[:2])])
    ax.autoscale_view()
    return fig


def plot_attractor(points: ArrayLike, kept: ArrayLike | None = None, region: BoxRegion | None = None,
                   fixed_point: ArrayLike | None = None, ax: Axes | None = None, *,
                   max_points: int = 400_000, point_size: float = 0.05, kept_size: float = 4.0) -> Figure:
    """Fig. 5 (and, with ``region``, Fig. 1): uncontrolled states ``points`` (N, 2) in grey, the kept
    states of Eq. (2) ``kept`` (L, 2) in orange, the box D and a marker at ``fixed_point``.

    More than ``max_points`` points are thinned evenly (the picture does not change). The scatter
    is rasterized so that vector output stays small. Returns the Figure.
    """
    fig, ax = _new_axes(ax, figsize=(5.5, 4.5))
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    points = points[np.all(np.isfinite(points), axis=1)]
    if len(points) > max_points:
        points = points[:: int(np.ceil(len(points) / max_points))]
    ax.scatter(points[:, 0], points[:, 1], s=point_size, c=ATTRACTOR_GREY, marker=".", linewidths=0,
               rasterized=True, label="uncontrolled states")
    if kept is not None and len(kept):
        kept = np.asarray(kept, dtype=float).reshape(-1, 2)
        ax.scatter(kept[:, 0], kept[:, 1], s=kept_size, c=KEPT_ORANGE, marker="o", linewidths=0,
                   rasterized=True, label=r"kept states, Eq. (2)")
    if region is not None:
        plot_region(region, ax)
    if fixed_point is not None:
        fixed_point = np.asarray(fixed_point, dtype=float).ravel()
        ax.plot(fixed_point[0], fixed_point[1], marker="x", color="k", markersize=8, linestyle="none",
                label=r"$\hat{x}_f$")
    ax.set_xlabel("$x$")
    ax.set_ylabel("$y$")
    legend(ax, loc="best")
    return fig


def plot_learning_curve(curves: ArrayLike, confidence: float = 0.99, ax: Axes | None = None,
                        label: str | None = None, color: ColorType | None = None) -> Figure:
    """Fig. 6: ``curves`` of shape (M, E) (behaviours × learners); the mean over learners as a line
    and the Student-t ``confidence`` interval as a band, both ignoring NaN. A 1-D array is one
    learner (no band). Behaviours are numbered from 1 on the horizontal axis. Returns the Figure."""
    curves = np.asarray(curves, dtype=float)
    if curves.ndim == 1:
        curves = curves[:, None]
    if curves.ndim != 2:
        raise ValueError(f"curves must have shape (M, E); got {curves.shape}")
    mean, low, high = mean_confidence_interval(curves, confidence, axis=1)
    if curves.shape[1] == 1:
        low = high = None
    return plot_mean_and_interval(mean, low, high, confidence, ax=ax, label=label, color=color)


def plot_mean_and_interval(mean: ArrayLike, low: ArrayLike | None = None, high: ArrayLike | None = None,
                           confidence: float = 0.99, ax: Axes | None = None, label: str | None = None,
                           color: ColorType | None = None) -> Figure:
    """Fig. 6 from numbers already reduced: the mean learning curve ``mean`` (M,) as a line and its
    ``confidence`` interval ``[low, high]`` (M,) as a band (None, or NaN entries: no band there),
    e.g. the ``learning_curve`` of a run's summary.json. Behaviours are numbered from 1. Returns the
    Figure."""
    fig, ax = _new_axes(ax, figsize=(6.0, 3.8))
    mean = np.asarray(mean, dtype=float).ravel()
    episodes = np.arange(1, len(mean) + 1)
    (line,) = ax.plot(episodes, mean, label=label, color=color, marker="o" if len(mean) == 1 else None)
    if low is not None and high is not None:
        low, high = np.asarray(low, dtype=float).ravel(), np.asarray(high, dtype=float).ravel()
        if low.shape != mean.shape or high.shape != mean.shape:
            raise ValueError(f"the interval ({low.shape}, {high.shape}) does not fit the mean {mean.shape}")
        if len(mean) == 1 and np.isfinite(low[0]) and np.isfinite(high[0]):   # one behaviour: a bar
            ax.errorbar(episodes, mean, yerr=[mean - low, high - mean], color=line.get_color(), capsize=4,
                        linestyle="none", label=None if label is None else f"{confidence:.0%} interval")
        elif np.any(np.isfinite(low) & np.isfinite(high)):
            ax.fill_between(episodes, low, high, color=line.get_color(), alpha=0.25, linewidth=0,
                            label=None if label is None else f"{confidence:.0%} interval")
    ax.set_xlabel("behaviour (episode)")
    ax.set_ylabel("mean immediate reward")
    if label is not None:
        ax.legend(loc="lower right", fontsize="small")
    return fig


def _one_series(name: str, values) -> np.ndarray:
    """``values`` of shape (K, ..., d) with unit middle axes as (K, d); anything else is an error."""
    values = np.asarray(values, dtype=float)
    if values.ndim == 1:
        return values[:, None]
    middle = values.shape[1:-1]
    if int(np.prod(middle)) != 1:
        raise ValueError(f"{name} of shape {values.shape} holds several series; select one learner "
                         "and one start, e.g. trajectory[:, i, b]")
    return values.reshape(values.shape[0], values.shape[-1])


def plot_time_response(trajectory: ArrayLike, inputs: ArrayLike, region: BoxRegion | None = None, *,
                       labels: Sequence[str] = ("$x_k$", "$y_k$"),
                       axes: Sequence[Axes] | np.ndarray | None = None) -> Figure:
    """Fig. 7: the states ``trajectory`` (K+1, n) and the inputs ``inputs`` (K, m) against k, one
    panel per state component and one for u. Leading or trailing unit axes (e.g. a single learner
    and start of :func:`chaos_naf.simulate`) are squeezed. With ``region`` the bounds of D
    are dashed lines and the steps where the state lies in D are shaded. Returns the Figure."""
    import matplotlib.pyplot as plt

    trajectory = _one_series("trajectory", trajectory)
    inputs = _one_series("inputs", inputs)
    if inputs.shape[0] not in (trajectory.shape[0], trajectory.shape[0] - 1):
        raise ValueError(f"inputs ({inputs.shape[0]} steps) do not fit the trajectory "
                         f"({trajectory.shape[0]} states)")
    n, m = trajectory.shape[1], inputs.shape[1]
    if axes is None:
        fig, axes = plt.subplots(n + m, 1, sharex=True, figsize=(6.5, 1.6 * (n + m) + 0.6),
                                 layout="constrained")
    else:
        axes = np.ravel(axes)
        fig = axes[0].figure
    k = np.arange(trajectory.shape[0])
    inside = None if region is None else region.contains(trajectory)
    names = list(labels) + [f"$x^{{({i})}}_k$" for i in range(len(labels), n)]
    for i in range(n):
        axes[i].plot(k, trajectory[:, i], color="tab:blue", linewidth=1)
        axes[i].set_ylabel(names[i])
        if region is not None:
            for bound in (region.low[i], region.high[i]):
                axes[i].axhline(bound, color="tab:blue", linestyle="--", linewidth=0.8, alpha=0.6)
    for j in range(m):
        axes[n + j].plot(np.arange(inputs.shape[0]), inputs[:, j], color="tab:red", linewidth=1)
        axes[n + j].set_ylabel("$u_k$" if m == 1 else f"$u^{{({j})}}_k$")
    if inside is not None and inside.any():
        for ax in axes[: n + m]:
            ax.fill_between(k, 0, 1, where=inside, transform=ax.get_xaxis_transform(), color="tab:green",
                            alpha=0.12, linewidth=0, step="mid")
    axes[n + m - 1].set_xlabel("$k$")
    return fig


def _control_values(controller: Callable | object, grid: np.ndarray, learner: int) -> np.ndarray:
    """The first input component of ``controller`` at transformed states ``grid`` (B, n), shape (B,)."""
    # imported here: they import torch, which drawing stored results does not need (1.4 s)
    from ..ours.sb3 import SB3Actors
    from ..paper.controller import Controller
    from ..paper.network import NAFEnsemble

    if isinstance(controller, Controller):  # policy maps s to mu(s) - bias
        values = np.asarray(controller.policy(grid), dtype=float)
    elif isinstance(controller, (NAFEnsemble, SB3Actors)):  # act maps (E, B, n) to (E, B, m)
        E = controller.n_learners
        values = np.asarray(controller.act(np.broadcast_to(grid, (E, *grid.shape))), dtype=float)
        return values[learner, :, 0]
    else:
        values = np.asarray(controller(grid), dtype=float)
    if values.ndim == 3:  # a policy of the (E, B, n) -> (E, B, m) kind given (B, n)
        values = values[learner]
    if values.ndim == 2:
        values = values[:, 0]
    if values.shape != (len(grid),):
        raise ValueError(f"the controller returned shape {values.shape} for {len(grid)} states")
    return values


def plot_control_map(controller_or_function: Controller | NAFEnsemble | SB3Actors | Callable[[np.ndarray], ArrayLike],
                     region: BoxRegion, points: int = 101, mark: ArrayLike | None = None, ax: Axes | None = None, *,
                     learner: int = 0, cmap: str = "coolwarm", vmax: float | None = None,
                     colorbar_label: str = "$u = \\mu(s)$") -> Figure:
    """Fig. 8: the control input over D' as a colour map on a ``points`` × ``points`` grid.

    ``controller_or_function`` is a :class:`~chaos_naf.paper.controller.Controller` (its ``policy``,
    i.e. ``mu(s) - bias``), a :class:`~chaos_naf.paper.network.NAFEnsemble` or
    :class:`~chaos_naf.ours.sb3.SB3Actors` (its ``act``; learner ``learner`` is drawn) or a
    function of transformed states ``s`` (B, n) returning inputs (B,) or (B, m).
    (A Controller *called* on states applies phi itself; here the grid is already in D'.) ``mark`` (transformed coordinates, e.g. the converged state of Fig. 7) gets a cross.
    The colour scale is symmetric about 0 (``vmax`` defaults to the largest |u|). For a map of one
    state, u is drawn against s as a line. Returns the Figure.
    """

    fig, ax = _new_axes(ax, figsize=(5.2, 4.3))
    half = region.half_width
    if len(half) == 1:  # a map of one state: u against s
        grid = np.linspace(-half[0], half[0], points)[:, None]
        u = _control_values(controller_or_function, grid, learner)
        ax.plot(grid[:, 0], u, color="tab:red", linewidth=1.2)
        ax.axhline(0.0, color="0.6", linewidth=0.8)
        if mark is not None:
            ax.axvline(float(np.ravel(mark)[0]), color="k", linestyle=":", linewidth=1)
        ax.set_xlabel("$s$")
        ax.set_ylabel(colorbar_label)
        return fig
    if len(half) != 2:
        raise ValueError(f"the control map is drawn over a region of 1 or 2 dimensions; D has {len(half)}")
    grid = grid_over_region(region, points)
    u = _control_values(controller_or_function, grid, learner).reshape(points, points)
    extent = (-half[0], half[0], -half[1], half[1])
    scale = float(np.nanmax(np.abs(u))) if vmax is None else float(vmax)
    scale = scale if scale > 0 else 1.0
    image = ax.imshow(u, origin="lower", extent=extent, cmap=cmap, vmin=-scale, vmax=scale,
                      aspect="auto", interpolation="nearest")
    fig.colorbar(image, ax=ax, label=colorbar_label)
    if mark is not None:
        mark = np.asarray(mark, dtype=float).ravel()
        ax.plot(mark[0], mark[1], marker="x", color="k", markersize=10, markeredgewidth=2,
                linestyle="none")
    ax.set_xlabel("$s^x$")
    ax.set_ylabel("$s^y$")
    return fig


#: What :func:`plot_capture_map` colours, by outcome code: (label, colour).
CAPTURE_OUTCOMES = ((0, "leaves $D$ (or diverges)", "0.88"), (1, "ends in $D$", "tab:orange"),
                    (2, "ends within tolerance of a true fixed point", "tab:green"))


def plot_capture_map(outcome: ArrayLike, region: BoxRegion, mark: ArrayLike | None = None, ax: Axes | None = None, *,
                     title: str | None = None) -> Figure:
    """The starts of a grid over D by their outcome after K closed-loop steps (the basins figure of
    chapter 7): ``outcome`` of shape (P, P) for a map of two states (rows: y, columns: x, over D in
    the map's coordinates) or (P,) for one, holding the codes of :data:`CAPTURE_OUTCOMES` (0 leaves
    D, 1 ends in D, 2 ends at a true fixed point). ``mark`` (the map's coordinates, e.g. x_hat_f)
    gets a plus. Returns the Figure."""
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    fig, ax = _new_axes(ax, figsize=(5.2, 4.3))
    outcome = np.asarray(outcome)
    low, high = np.asarray(region.low, dtype=float), np.asarray(region.high, dtype=float)
    colours = ListedColormap([colour for _, _, colour in CAPTURE_OUTCOMES])
    if outcome.ndim == 1:
        if len(low) != 1:
            raise ValueError(f"an outcome of shape {outcome.shape} needs a region of one dimension")
        image = outcome[None, :]
        extent = (low[0], high[0], 0.0, 1.0)
        ax.set_yticks([])
        ax.set_xlabel("$x_0$")
    elif outcome.ndim == 2:
        if len(low) != 2:
            raise ValueError(f"an outcome of shape {outcome.shape} needs a region of two dimensions")
        image = outcome
        extent = (low[0], high[0], low[1], high[1])
        ax.set_xlabel("$x$")
        ax.set_ylabel("$y$")
    else:
        raise ValueError(f"outcome must have shape (P,) or (P, P); got {outcome.shape}")
    ax.imshow(image, origin="lower", extent=extent, cmap=colours, vmin=0, vmax=len(CAPTURE_OUTCOMES) - 1,
              interpolation="nearest", aspect="auto")
    if mark is not None:
        mark = np.asarray(mark, dtype=float).ravel()
        ax.plot(mark[0], mark[1] if len(mark) > 1 else 0.5, "k+", markersize=10, markeredgewidth=1.5)
    present = set(np.unique(outcome).tolist())
    handles = [Patch(color=colour, label=label) for code, label, colour in CAPTURE_OUTCOMES if code in present]
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.14 if outcome.ndim == 2 else -0.3),
              fontsize="small", ncol=1, frameon=False)
    if title is not None:
        ax.set_title(title, fontsize="small")
    return fig
