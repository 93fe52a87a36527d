"""The computations of the book's chapter on periodic orbits, cached (:mod:`chaos_naf.runs.memo`).

:func:`orbit_study` trains learners of one method on one orbit with the book's settings for it
(:func:`chaos_naf.ours.periodic.train_orbit`) and measures them; what the chapter plots and quotes
comes back as arrays, read from ``cache_dir`` when a previous execution stored them.
"""
from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from ..ours import periodic
from ..ours.systems_registry import resolve
from ..paper.algorithm import LearnerStreams
from ..paper.evaluation import closed_loop, random_starts
from .memo import compute_all, computation

__all__ = ["EXACT_DISTANCE", "EXACT_INPUT", "orbit_study", "orbit_studies", "study_key"]

#: Starts per orbit point of a capture map (along the first coordinate of each box).
CAPTURE_GRID = 201

#: A start is held *to rounding* when the last p states lie within this of the true orbit ...
EXACT_DISTANCE = 1e-9
#: ... with a steady input below this.
EXACT_INPUT = 1e-12


def study_key(system: str, period: int, method: str, seeds: Sequence[int], starts: int,
              overrides: dict | None = None) -> dict:
    config = periodic.default_config(system, period, method, **(overrides or {}))
    return {"system": system, "period": int(period), "method": method, "seeds": [int(s) for s in seeds],
            "starts": int(starts), "config": config.fingerprint()}


def _compute(system: str, period: int, method: str, seeds: Sequence[int], starts: int,
             overrides: dict | None = None) -> dict:
    result = periodic.train_orbit(system, period, method, seeds=seeds, **(overrides or {}))
    task, config = result.task, result.config
    plant, region = task.system, task.region
    truth = periodic.true_orbit(plant, region.points)
    streams = [LearnerStreams(seed) for seed in result.trained_seeds]
    x0 = random_starts(plant, [s.eval for s in streams], starts, config.init_low, config.init_high,
                       config.start_burn_in)
    measured = periodic.orbit_metrics(plant, result.act(), region, len(seeds), x0, config.steps_per_behaviour,
                                      truth)
    # the learned policy of every learner across each box (first coordinate; the others at the point)
    line = np.linspace(-1.0, 1.0, 41)
    d = np.zeros((len(line), plant.state_dim))
    d[:, 0] = line
    policy = np.stack([result.act()(np.broadcast_to(region.observation(np.full(len(line), i), d),
                                                    (len(seeds), len(line), region.obs_dim)).copy())[..., 0]
                       for i in range(region.period)], axis=1)                  # (E, p, 41)
    # learner 0's time response from its first start
    from ..paper.evaluation import GreedyPolicy

    single = periodic.cycle_act(result.network.of_learners([0]), region, result.bias[:1], result.controller_precision)
    loop = closed_loop(plant, GreedyPolicy(single, region, 1, plant.input_dim), x0[0, :1], 400, record=True)
    # learner 0's capture map: a grid over every box of D (the first coordinate, the others at the
    # point), each start's closed loop for K steps: 0 leaves D, 1 ends in D, 2 held to rounding
    grid = np.linspace(-1.0, 1.0, CAPTURE_GRID)
    grid_starts = np.concatenate([region.points[i] + np.outer(grid, np.eye(plant.state_dim)[0]) * region.half
                                  for i in range(region.period)])
    grid_loop = closed_loop(plant, GreedyPolicy(single, region, 1, plant.input_dim), grid_starts,
                            config.steps_per_behaviour)
    grid_tail = closed_loop(plant, GreedyPolicy(single, region, 1, plant.input_dim), grid_loop.final_state,
                            region.period, record=True)
    with np.errstate(invalid="ignore"):
        grid_distance = np.linalg.norm(grid_tail.trajectory[:region.period][:, :, None, :] - truth,
                                       axis=-1).min(axis=-1).max(axis=0)
        grid_input = np.abs(grid_tail.inputs).max(axis=(0, 2))
    grid_in_d = region.contains(grid_tail.trajectory[-1])
    outcome = np.where(grid_in_d, 1, 0) + (grid_in_d & (grid_distance < EXACT_DISTANCE) & (grid_input < EXACT_INPUT))
    samples = task.estimate.samples
    pick = np.random.default_rng(0).permutation(len(samples))[:3000]
    E = len(seeds)

    def per_learner(name, default):
        value = getattr(result, name, None)
        return np.asarray(value if value is not None else np.full(E, default))

    return {"estimate": region.points, "truth": truth, "half_width": region.half,
            "multipliers": periodic.orbit_multipliers(plant, truth),
            "samples": samples[pick], "cluster_means": task.estimate.cluster_means,
            "orbit_clusters": task.estimate.orbit_clusters, "n_observed": np.array(task.estimate.n_observed),
            "captured": measured["captured"], "distance": measured["distance"], "abs_u": measured["abs_u"],
            "policy_line": line, "policy": policy, "bias": result.bias,
            "response": loop.trajectory[:, 0], "response_inputs": loop.inputs[:, 0],
            "capture_grid": grid, "capture_outcome": outcome.reshape(region.period, len(grid)),
            "self_check_passed": per_learner("self_check_passed", False).astype(bool),
            "certified_distance": per_learner("certified_distance", np.inf).astype(float),
            "attempts": per_learner("attempts", 1).astype(np.int64),
            "first_policy_capture": per_learner("first_attempt_policy_capture", np.nan).astype(float),
            "wall_time_s": np.array(result.wall_time_s)}


def _job(system: str, period: int, method: str, seeds: list, starts: int, cache_dir, overrides: dict | None = None):
    resolve(system)
    return computation("periodic-orbit", study_key(system, period, method, seeds, starts, overrides),
                       lambda: _compute(system, period, method, seeds, starts, overrides), cache_dir,
                       required=("captured", "distance", "abs_u", "truth", "capture_outcome"), sources=("runs/periodic_study.py",))


def orbit_study(system: str, period: int, method: str, seeds: Sequence[int], starts: int = 64,
                cache_dir: str | os.PathLike = "_cache", overrides: dict | None = None) -> dict:
    """Train ``method`` on the period-``period`` orbit of ``system`` for ``seeds`` (the book's
    settings, ``overrides`` changing single Config fields) and measure every learner from ``starts``
    random starts: arrays (see :func:`_compute`), computed once and read from ``cache_dir``
    afterwards."""
    (arrays, _), = compute_all([_job(system, period, method, [int(s) for s in seeds], starts, cache_dir,
                                     overrides)])
    return arrays


def orbit_studies(cases: Sequence[tuple], seeds: Sequence[int], starts: int = 64,
                  cache_dir: str | os.PathLike = "_cache",
                  workers: int | None = None, overrides: dict | None = None) -> dict:
    """:func:`orbit_study` of every ``(system, period, method)`` of ``cases`` (``overrides``
    changing single Config fields of every one, e.g. the short run's fewer behaviours), those not
    stored yet computed side by side in ``workers`` processes (None: every core; each study on one
    core, so the same numbers as one by one). Returns the arrays by case."""
    from .parallel import default_workers

    seeds = [int(s) for s in seeds]
    jobs = [_job(system, period, method, seeds, starts, cache_dir, overrides) for system, period, method in cases]
    done = compute_all(jobs, workers=default_workers() if workers is None else workers)
    return {tuple(case): arrays for case, (arrays, _) in zip(cases, done)}
