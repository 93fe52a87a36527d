"""One map of the dysts catalogue measured for the book's chapter 13: :func:`catalogue_row` (the
chapter and the tests share it): the attractor, Sec. II's estimate, the paper's method and bias
removal (trained through the cache), OGY and delayed feedback, and the measured reason where a
method cannot hold the fixed point. The maps themselves are :mod:`chaos_naf.ours.catalogue`.
"""
from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from ..ours.bank import bank_over_starts
from ..ours.catalogue import (ACTUATORS, EXACT_TOL, DystsMap, attractor, best_dfc_gain, map_settings, multipliers,
                              nonsmooth, true_fixed_points)
from .outcomes import share_and_interval

__all__ = ["catalogue_row"]


def _shares(held: np.ndarray, trials: int) -> dict:
    mean, interval, _ = share_and_interval(held.mean(axis=1), trials)
    return {"share": mean, "low": interval[0], "high": interval[1]}


def _loop_measures(system, group, starts, target, region, unit: float, steps: int, tolerance: float) -> dict:
    """The closed loops of every controller of ``group`` from ``starts`` (system units): per
    controller and start, whether it ends held in D and whether within ``EXACT_TOL`` of the target
    (``unit``: the plant's units per system unit)."""
    with np.errstate(all="ignore"):
        out = bank_over_starts(system, group, starts, steps, target=target, tolerance=tolerance / unit)
        error = out["final_error"] * unit
        held = region.contains(out["final_state"]) & (out["last_move"] < 1e-6)
    exact = held & (error < EXACT_TOL)
    members = held.shape[0]
    return {"capture": _shares(held, held.shape[1]), "exact": _shares(exact, exact.shape[1]),
            "learners_exact": int((exact.mean(axis=1) >= 0.9).sum()), "members": members,
            "median_error": float(np.median(error[held])) if held.any() else float("nan")}


def catalogue_row(name: str, seeds: Sequence[int] = tuple(range(20)), cache_dir: str | os.PathLike = "_cache", *,
                  train: bool = True, n_starts: int = 64, eval_seed: int = 0, workers: int | None = None) -> dict:
    """One map's row of chapter 13, everything measured:

    * the attractor: ``dimension``, the share of orbits that diverge, the share of its states in D;
    * Sec. II (Eq. 2-3) on the settings of a new map: ``x_hat`` (None where no state satisfies
      Eq. 2) and D (``half_width``);
    * ground truth, for checking only: ``true_fixed_points``, the one nearest ``x_hat`` (``x_star``,
      ``x_hat_error``), its ``multipliers``, ``area_preserving`` (|det| = 1 to 1e-6),
      ``nonsmooth`` (no Jacobian there); ``nearest``, the fixed point nearest the attractor, its
      distance from it in units of h (``gap``) and its multipliers;
    * where Sec. II finds a fixed point: the paper's method and bias removal, ``len(seeds)`` learners
      each in units of D (:func:`chaos_naf.cached_train`, cached in ``cache_dir``), and OGY and delayed
      feedback from the true linearisation where it allows them: each with the share of (learner,
      start) pairs held in D (``capture``) and within :data:`EXACT_TOL` of ``x_star`` (``exact``),
      with 99 % Wilson intervals, from ``n_starts`` starts on the attractor;
    * ``reason``: why a method cannot hold the fixed point, where the measurements say so.
    """
    from ..ours import systems_registry as registry
    from ..ours.baselines import DelayedFeedbackController, OGYController, dlqr_gain, linearize
    from ..ours.methods import Config
    from ..paper.controller import Controller
    from ..paper.evaluation import random_starts
    from ..paper.region import BoxRegion
    from .cache import cached_train

    plant = DystsMap(name)
    settings = map_settings(name)
    h = settings["region_half_width"]
    points = attractor(name)
    finite = points[np.all(np.isfinite(points), axis=1)]
    truth = true_fixed_points(name)
    row = {"name": name, "dimension": plant.state_dim, "coordinate": plant.coordinate,
           "actuator": ACTUATORS[name][1], "input_gain": plant.input_gain, "half_width": h,
           "eps": settings["eps"], "extent": settings["extent"], "diverged": settings["diverged"],
           "true_fixed_points": truth.tolist(), "x_hat": None, "x_star": None, "multipliers": None,
           "in_D": float("nan"), "methods": {}, "reason": None}
    if len(truth) and len(finite):
        gaps = [float(np.abs(finite - point).max(axis=1).min()) for point in truth]
        point = truth[int(np.argmin(gaps))]
        mult = multipliers(name, point)
        row["nearest"] = {"point": point.tolist(), "gap": min(gaps) / h, "multipliers": [complex(v) for v in mult],
                          "area_preserving": bool(abs(abs(np.prod(mult)) - 1.0) < 1e-6),
                          "nonsmooth": nonsmooth(name, point)}
    config = registry.default_config(registry.DYSTS_PREFIX + name, "paper")
    try:
        learner_config, scaled, estimate = registry.rescaled_task_parts(plant, config)
    except ValueError as error:
        row["sec2_error"] = str(error)
        row["reason"] = _reason(row)
        return row
    x_hat = estimate.fixed_point
    region = BoxRegion.around(x_hat, h)
    row.update(x_hat=x_hat.tolist(), kept=int(estimate.cluster_sizes[0]),
               in_D=float(region.contains(finite).mean()) if len(finite) else 0.0)
    if len(truth):
        index = int(np.argmin(np.abs(truth - x_hat).max(axis=1)))
        x_star = truth[index]
        mult = multipliers(name, x_star)
        row.update(x_star=x_star.tolist(), x_hat_error=float(np.abs(x_star - x_hat).max()),
                   multipliers=[complex(v) for v in mult], largest_multiplier=float(np.abs(mult[0])),
                   area_preserving=bool(abs(abs(np.prod(mult)) - 1.0) < 1e-6),
                   nonsmooth=nonsmooth(name, x_star))
        row["in_D_star"] = bool(np.abs(x_star - x_hat).max() <= h)
    starts = random_starts(plant, [np.random.default_rng(eval_seed)], n_starts, settings["init_low"],
                           settings["init_high"], Config().start_burn_in)[0]
    steps = int(config.steps_per_behaviour)
    target = np.asarray(row["x_star"]) if row["x_star"] is not None else x_hat
    if train:
        for method in ("paper", "bias-removal"):
            method_config = registry.default_config(registry.DYSTS_PREFIX + name, method)
            learner, scaled_plant, _ = registry.rescaled_task_parts(plant, method_config, estimate)
            try:
                result = cached_train(learner, seeds, cache_dir, progress=False, system=scaled_plant,
                                      workers=workers)
            except Exception as error:  # noqa: BLE001 - a failed training is the row's measurement
                row["methods"][method] = {"failed": f"{type(error).__name__}: {error}"}
                continue
            group = [Controller.from_training(result, i) for i in range(len(seeds))]
            measured = _loop_measures(scaled_plant, group, scaled_plant.from_plant(starts),
                                      scaled_plant.from_plant(target), result.task.region, h, steps, 1e-3)
            if method == "bias-removal":
                measured["self_check_passed"] = int(np.sum(result.self_check_passed))
            row["methods"][method] = measured
    if row["x_star"] is not None and row["in_D_star"]:
        A, B = linearize(plant, target)
        try:
            K = dlqr_gain(A, B)
        except ValueError as error:
            row["methods"]["OGY"] = {"failed": str(error)}
        else:
            ogy = OGYController(K, target, 0.1 * h, u_max=Config().mu_scale)
            row["methods"]["OGY"] = _loop_measures(plant, [ogy], starts, target, region, 1.0, steps, 1e-3)
        K, radius = best_dfc_gain(A, B, np.random.default_rng(eval_seed))
        row["dfc_radius"] = radius
        if radius < 1.0:
            dfc = DelayedFeedbackController(K, region=region, u_max=Config().mu_scale)
            row["methods"]["delayed feedback"] = _loop_measures(plant, [dfc], starts, target, region, 1.0, steps,
                                                                1e-3)
        else:
            row["methods"]["delayed feedback"] = {"failed": f"no gain stabilises the linearised loop (least "
                                                            f"spectral radius {radius:.3f})"}
    row["reason"] = _reason(row)
    return row


def _moduli(values) -> str:
    return ", ".join(f"{abs(complex(v)):.3g}" for v in values)


def _reason(row: dict) -> str | None:
    """Why bias removal does not hold the fixed point exactly for 90 % of learners, from the row's
    measurements (None where it does). Where Sec. II finds no fixed point, the fixed point of the map
    nearest the attractor (ground truth) says why."""
    if row["x_hat"] is None:
        error, near = row.get("sec2_error", ""), row.get("nearest")
        if "no state satisfied" in error:
            first = "Sec. II finds no fixed point: no state satisfies Eq. (2)"
        else:
            first = (f"Sec. II finds no fixed point: Eq. (2) keeps nearly every state, since the attractor's "
                     f"extent {row['extent']:.3g} (an orbit that drifts) makes eps = {row['eps']:.3g}")
        if near is None:
            return f"{first}; Newton finds no fixed point of the map"
        detail = f"the fixed point nearest the attractor has multipliers of modulus {_moduli(near['multipliers'])}"
        if near["area_preserving"]:
            return f"{first}; area-preserving: {detail} and |det J| = 1"
        if "no state satisfied" not in error:
            return f"{first}; {detail}"
        if near["gap"] > 1.0:
            return f"{first}; {detail} and lies {near['gap']:.3g} h from the attractor, outside it"
        return (f"{first}; {detail} and lies {near['gap']:.2g} h from the attractor, but no observed state "
                f"moves by less than eps in one step")
    ours = row["methods"].get("bias-removal")
    if ours is None:
        return "not trained"
    if "failed" not in ours and ours["learners_exact"] >= 0.9 * ours["members"]:
        return None
    if row["x_star"] is None:
        return "Sec. II's estimate is no fixed point: Newton finds none"
    if not row["in_D_star"]:
        return "Sec. II's estimate is no fixed point: the true fixed point nearest it lies outside D"
    if row.get("nonsmooth"):
        return "a discontinuity at the fixed point: finite-difference Jacobians of two steps disagree"
    if row.get("area_preserving"):
        return "area-preserving: |det J| = 1 at the fixed point"
    if "failed" in ours:
        if "non-finite" in ours["failed"]:
            return ("a divergent basin: input kicks take the state where the map is not finite "
                    "(training stops on a non-finite state)")
        return f"training fails ({ours['failed']})"
    if row["diverged"] > 0:
        return f"a divergent basin: {row['diverged']:.0%} of uncontrolled orbits diverge"
    text = f"{ours['learners_exact']} of {ours['members']} learners exact"
    unstable = [v for v in row["multipliers"] if abs(complex(v)) > 1]
    if len(unstable) > 1:
        text += f"; every multiplier is unstable ({_moduli(unstable)}), with one input"
    if row["in_D"] < 0.02:
        text += f"; the attractor spends {row['in_D']:.1%} of its time in D"
    return text
