"""A run folder read back and its controllers run greedily: what ``chaos-naf evaluate`` and
``chaos-naf plot`` compute, and :func:`evaluate`, the same from Python.

:func:`open_run` reads a folder written by ``chaos-naf train`` through the run folder's checks
(:func:`~chaos_naf.runs.run_folder.read_summary`, :func:`~chaos_naf.runs.run_folder.load_controllers`,
:func:`~chaos_naf.runs.run_folder.run_system_record`,
:func:`~chaos_naf.runs.run_folder.check_controllers_fit`): a folder that fails one is refused with a
one-line :class:`~chaos_naf.runs.run_folder.RunFolderError` before any work.
"""
from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..ours.methods import Config
from ..paper.algorithm import TrainingResult
from ..paper.controller import Controller
from ..base.files import dumps_json
from .outcomes import aggregate
from .publishing import RunFolderError
from .run_folder import check_controllers_fit, check_evaluation_fits, load_controllers, read_summary, run_system_record

if TYPE_CHECKING:
    from ..paper.evaluation import ControlLaw
    from ..paper.region import BoxRegion
    from ..paper.systems import ControlledMap

__all__ = ["OpenRun", "open_run", "open_result", "evaluate_controller", "evaluate", "EVALUATION_KEYS", "FIGURES", "capture_outcomes",
           "run_figures", "CAPTURE_TOLERANCE"]

LOGGER = logging.getLogger("chaos_naf")

#: The metrics of :func:`evaluate` averaged over the controllers (``mean``, ``ci99``, ``n_finite``).
EVALUATION_KEYS = ("capture_fraction", "mean_reward", "final_distance_to_true_fixed_point",
                   "final_distance_to_estimate", "steady_abs_u", "paper_start_distance_to_true_fixed_point",
                   "paper_start_distance_to_estimate", "paper_start_final_abs_u")


@dataclass(frozen=True)
class OpenRun:
    """A run folder read and checked: its ``summary``, ``controllers`` (``(row, Controller)`` per
    learner), the recorded ``config`` and the ``system`` it trained on."""

    folder: Path | None     #: None for a training result in memory (:func:`open_result`)
    summary: dict
    controllers: list
    config: Config
    system: object


def open_run(folder: str | os.PathLike) -> OpenRun:
    """Read the run folder ``folder``: every controller file from inside it, the summary checked
    against them and the system rebuilt from their records. One-line :class:`RunFolderError`
    otherwise."""
    from ..ours.systems_registry import system_from_record

    folder = Path(folder)
    summary = read_summary(folder)
    controllers = load_controllers(folder, summary)
    config_data = summary.get("config") or {}
    try:
        config = Config.from_dict(config_data) if config_data else Config()
    except (TypeError, ValueError) as error:
        raise RunFolderError(f"the config in {str(folder / 'summary.json')!r} is invalid: {error}") from None
    try:
        system = system_from_record(run_system_record(summary, [(r, c.metadata) for r, c in controllers]))
    except (TypeError, ValueError) as error:
        raise RunFolderError(f"the system in summary.json is invalid: {error}") from None
    check_controllers_fit(folder, controllers, system)
    LOGGER.debug("read %s: %d controller(s) of %s on %s", os.fspath(folder), len(controllers), config.method,
                 system.name)
    return OpenRun(folder, summary, controllers, config, system)


def open_result(result: TrainingResult) -> OpenRun:
    """A training result in memory seen as the run folder :func:`~chaos_naf.runs.run_folder.write_run`
    would write from it: a controller per learner (:meth:`Controller.from_training`, the weights
    that folder's files hold), its config and plant; no folder."""
    controllers = []
    for i, seed in enumerate(result.seeds):
        controller = Controller.from_training(result, i)
        controllers.append(({"seed": int(seed), "controller": f"learner {i}"}, controller))
    first = controllers[0][1]
    summary = {"fixed_point": first.metadata["fixed_point"], "period": first.period, "orbit": first.orbit.tolist()}
    return OpenRun(None, summary, controllers, result.config, result.task.system)


def evaluate_controller(controller: Controller, system: ControlledMap, starts: np.ndarray, steps: int) -> dict:
    """Greedy metrics from the system's reference start (x0 = [0.2, 1.8], Fig. 7) and from
    ``starts`` (B, n) for one controller, through the package's one closed-loop engine."""
    from ..paper.algorithm import true_points_or_none
    from ..paper.evaluation import closed_loop, closed_loop_metrics
    from ..paper.reward import QuadraticReward

    region = controller.region
    true_points = true_points_or_none(system, region)   # a periodic orbit's: its true points
    config = controller.metadata.get("config") or {}
    weights = (config.get("m1", Config.m1) * np.eye(system.state_dim),
               config.get("m2", Config.m2) * np.eye(system.input_dim), config.get("q", Config.q))
    if controller.period > 1:       # Eq. (6) against the orbit's next point
        from ..ours.periodic import CycleReward

        reward = CycleReward(region, *weights)
    else:
        reward = QuadraticReward(*weights)
    loop = closed_loop(system, controller, starts, steps, region=region, reward=reward)
    metrics = {k: float(v[0]) for k, v in closed_loop_metrics(loop, region, true_points).items()}
    row = {"capture_fraction": metrics["capture_fraction"], "mean_reward": metrics["mean_reward"],
           "final_distance_to_estimate": metrics["final_distance_to_estimate"],
           "final_distance_to_true_fixed_point": metrics.get("final_distance_to_true_fixed_point"),
           "steady_abs_u": metrics["steady_abs_u"]}
    if system.reference_start is not None:
        paper = closed_loop(system, controller, system.reference_start[None, :], steps)
        final = paper.final_state[0]
        row["paper_start_final_state"] = final.tolist()
        row["paper_start_inside"] = bool(region.contains(final))
        row["paper_start_distance_to_estimate"] = float(np.linalg.norm(final - controller.fixed_point))
        row["paper_start_distance_to_true_fixed_point"] = (
            None if true_points is None else float(np.linalg.norm(true_points - final, axis=1).min()))
        row["paper_start_final_abs_u"] = float(paper.final_abs_u[0])
    return row


def evaluate(run: str | os.PathLike | TrainingResult, starts: int = 16, seed: int = 12345,
             steps: int | None = None) -> dict:
    """Run every controller of the run folder ``run`` (or of a training result in memory, as the
    folder written from it would hold them: :func:`open_result`; ``dir`` is then None) greedily from the system's reference start
    (x0 = [0.2, 1.8] for the paper's map) and from ``starts`` random starts on the attractor (drawn
    with ``seed``), for ``steps`` steps each (None: the training's K). Returns what
    ``chaos-naf evaluate --json DIR --starts STARTS --seed SEED --steps STEPS`` prints, as JSON
    reads it (lists, numbers, None for NaN or infinity): ``dir``, ``starts``, ``seed``, ``steps``,
    ``fixed_point``, ``period`` and ``orbit`` (the estimated orbit; a fixed point is period 1; for
    a periodic orbit the distances are to its nearest point), ``learners`` (one object per controller), ``mean``, ``ci99`` and ``n_finite``
    over the controllers (:data:`EVALUATION_KEYS`). The defaults are the command's. A folder that is
    not a valid run is refused with a one-line :class:`RunFolderError` (a ``ValueError``)."""
    from ..base.validation import check_integer
    from ..paper.evaluation import random_starts

    starts = check_integer("starts", starts, 1)
    seed = check_integer("seed", seed, 0)
    run = open_result(run) if isinstance(run, TrainingResult) else open_run(run)
    steps = run.config.steps_per_behaviour if steps is None else check_integer("steps", steps, 1)
    check_evaluation_fits(starts, run.system, steps=steps, burn_in=run.config.start_burn_in,
                          controllers=len(run.controllers))
    generator = np.random.default_rng(seed)
    points = random_starts(run.system, [generator], starts, run.config.init_low, run.config.init_high,
                           run.config.start_burn_in)[0]
    rows = []
    for row, controller in run.controllers:
        evaluated = evaluate_controller(controller, run.system, points, steps)
        rows.append({"seed": row.get("seed"), "controller": row["controller"], **evaluated})
    LOGGER.debug("evaluated %d controller(s) from %d starts for %d steps", len(rows), starts, steps)
    mean, ci99, count = aggregate(rows, EVALUATION_KEYS, trials=starts)
    data = {"dir": None if run.folder is None else str(run.folder), "starts": starts, "seed": seed, "steps": steps,
            "fixed_point": run.summary.get("fixed_point"), "period": int(run.summary.get("period") or 1),
            "orbit": run.summary.get("orbit"), "learners": rows, "mean": mean, "ci99": ci99,
            "n_finite": count}
    return json.loads(dumps_json(data))


#: The figures of :func:`run_figures`, by file stem.
FIGURES = ("learning_curve", "time_response", "control_map", "capture_map")

#: A start of the capture map ends "at a true fixed point" within this distance (Euclidean).
CAPTURE_TOLERANCE = 1e-3


def _curve_from_summary(run: OpenRun) -> tuple[list, list | None, list | None]:
    """The summary's mean learning curve and its 99 % interval; refused unless it is lists of
    numbers (or None) of one length."""
    where = str(run.folder / "summary.json")
    record = run.summary.get("learning_curve")
    if record is None:      # a summary without the reduced curve: the learners' curves
        curves = [row.get("learning_curve") for row, _ in run.controllers]
        try:
            array = np.asarray(curves, dtype=float)
        except (TypeError, ValueError):
            array = None
        if array is None or array.ndim != 2 or array.shape[1] == 0:
            raise RunFolderError(f"{where!r} records no learning curve")
        return array.T, None, None
    try:
        if not isinstance(record, dict):
            raise ValueError("not an object")
        columns = []
        for key in ("mean", "ci99_low", "ci99_high"):
            values = record.get(key)
            if not isinstance(values, list) or not values:
                raise ValueError(f"{key!r} is not a non-empty list")
            columns.append(np.array([np.nan if v is None else v for v in values], dtype=float))
        if len({len(c) for c in columns}) != 1:
            raise ValueError("its lists differ in length")
    except (TypeError, ValueError) as error:
        raise RunFolderError(f"the learning_curve in {where!r} is invalid ({error})") from None
    return tuple(columns)


def capture_outcomes(controller: ControlLaw, system: ControlledMap, region: BoxRegion, points: int,
                     steps: int) -> np.ndarray:
    """The outcome codes of :data:`~chaos_naf.runs.plotting.CAPTURE_OUTCOMES` for the starts of a
    ``points`` × ``points`` grid over ``region`` (``points`` for a map of one state) after ``steps``
    closed-loop steps: 0 the final state is outside D, 1 in D, 2 within :data:`CAPTURE_TOLERANCE`
    of a true fixed point (where the system knows them; ground truth, for the picture only).
    Shape (points, points) (rows: y), or (points,)."""
    from ..paper.evaluation import closed_loop, grid_over_region, true_fixed_points_or_none

    grid = grid_over_region(region, points) + np.asarray(region.center, dtype=float)
    loop = closed_loop(system, controller, grid, steps)
    final = loop.final_state
    outcome = region.contains(final).astype(np.int64)
    truth = true_fixed_points_or_none(system)
    if truth is not None:
        distance = np.linalg.norm(final[:, None, :] - np.asarray(truth, dtype=float)[None], axis=2).min(axis=1)
        outcome[np.isfinite(distance) & (distance < CAPTURE_TOLERANCE)] = 2
    return outcome.reshape((points,) * region.dim)


def run_figures(run: OpenRun, *, learner: int = 0, steps: int | None = None, grid: int = 41,
                seed: int = 12345) -> dict:
    """The figures of a run, by name (:data:`FIGURES`), drawn with the book's helpers
    (:mod:`chaos_naf.runs.plotting`): the summary's mean learning curve with its 99 % interval
    (Fig. 6); for controller row ``learner``, the time response from the system's reference start
    (x0 = [0.2, 1.8], Fig. 7; a start drawn on the attractor with ``seed`` where the system has
    none), its input over D' (Fig. 8) with the converged state marked, and its capture map over a
    ``grid`` × ``grid`` grid of starts in D. ``steps``: the closed loops' length (None: the
    training's K). A map of more than two states, or a periodic orbit's controller, gets no control
    and capture maps (a note is logged). The caller closes the figures."""
    from ..base.validation import check_integer
    from ..paper.evaluation import random_starts, simulate
    from . import plotting

    learner = check_integer("learner", learner, 0)
    if learner >= len(run.controllers):
        raise RunFolderError(f"--learner {learner}: the run has {len(run.controllers)} controller(s) "
                             f"(rows 0..{len(run.controllers) - 1})")
    steps = run.config.steps_per_behaviour if steps is None else check_integer("steps", steps, 1)
    grid = check_integer("grid", grid, 2)
    row, controller = run.controllers[learner]
    system, region = run.system, controller.region
    maps = system.state_dim <= 2 and controller.period == 1
    check_evaluation_fits(grid ** system.state_dim if maps else 1, system, steps=steps,
                          burn_in=run.config.start_burn_in)
    figures = {}
    mean, low, high = _curve_from_summary(run)
    if np.ndim(mean) == 2:
        fig = plotting.plot_learning_curve(mean, 0.99, label=f"{len(run.controllers)} learner(s)")
    else:
        fig = plotting.plot_mean_and_interval(mean, low, high, 0.99, label=f"mean of {len(run.controllers)} learner(s)")
    fig.axes[0].set_title(f"learning curve: {run.config.method} on {system.name}", fontsize="small")
    figures["learning_curve"] = fig

    if system.reference_start is not None:
        x0, where = np.asarray(system.reference_start, dtype=float), "the reference start"
    else:
        x0 = random_starts(system, [np.random.default_rng(seed)], 1, run.config.init_low, run.config.init_high,
                           run.config.start_burn_in)[0, 0]
        where = f"a start on the attractor (seed {seed})"
    trajectory, inputs = simulate(controller, system, x0, steps)
    fig = plotting.plot_time_response(trajectory, inputs, region if controller.period == 1 else None)
    start_text = ", ".join(f"{v:.3g}" for v in x0)
    fig.axes[0].set_title(f"learner {learner} (seed {row.get('seed')}) from {where} x0 = [{start_text}]",
                          fontsize="small")
    figures["time_response"] = fig
    if not maps:
        LOGGER.warning("no control or capture map for %s: drawn for maps of one or two states and fixed "
                       "points only", system.name)
        return figures
    final = trajectory[-1]
    mark = final - np.asarray(region.center, dtype=float) if bool(region.contains(final)) else None
    fig = plotting.plot_control_map(controller, region, points=max(grid, 101), mark=mark)
    fig.axes[0].set_title(f"learned input over D' (learner {learner})", fontsize="small")
    figures["control_map"] = fig
    outcome = capture_outcomes(controller, system, region, grid, steps)
    share = float(np.mean(outcome >= 1))
    figures["capture_map"] = plotting.plot_capture_map(
        outcome, region, mark=controller.fixed_point,
        title=f"learner {learner}: {share:.2f} of {outcome.size} starts in D end in D after {steps} steps")
    return figures
