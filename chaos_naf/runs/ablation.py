"""Ablations of the ``bias-removal`` method: which of its changes does what (ours)."""
from __future__ import annotations

import functools
import os
from typing import TYPE_CHECKING, Sequence

import numpy as np

from ..ours.bias_removal import BiasRemovalResult, retrain_failures
from ..ours.methods import Config
from ..base.validation import check_integer
from .cache import cache_key, cached_train
from .memo import computation, compute_all
from .outcomes import (EXACT_DISTANCE, EXACT_INPUT, captures, exact, precise, precise_from_reference_start,
                       share_confidence_interval)
from .parallel import default_workers, in_processes

if TYPE_CHECKING:
    from ..paper.algorithm import TrainingResult

__all__ = ["ABLATIONS", "ablation_config", "ablation_row", "cached_ablation_row", "run_ablations", "training_config",
           "variant_result"]

#: The bias removal in the network's own float32 precision with fixed probe stages (as first published here).
FLOAT32_PROBES = dict(probe_precision="float32", probe_tolerance=1e-6, probe_refinements=0, self_check_distance=None)

#: Variant name → Config of that variant, given the number of behaviours. Every variant but the
#: last removes the bias in float32 (FLOAT32_PROBES); the last is the method as it stands.
ABLATIONS = {
    "paper": lambda M: Config.for_method("paper", behaviours=M),
    "sigma 0.5": lambda M: Config.for_method("paper", behaviours=M, ou_sigma=0.5),
    "clip TD <= 0": lambda M: Config.for_method("paper", behaviours=M, td_target_clip=0.0),
    "sigma 0.5 + clip": lambda M: Config.for_method("paper", behaviours=M, ou_sigma=0.5, td_target_clip=0.0),
    "bias removal on the paper's stage 1": lambda M: Config.for_method(
        "bias-removal", behaviours=M, ou_sigma=0.2, td_target_clip=None, restart_checks=(), retrain_attempts=0,
        **FLOAT32_PROBES),
    "sigma 0.5 + clip + bias removal": lambda M: Config.for_method(
        "bias-removal", behaviours=M, restart_checks=(), retrain_attempts=0, **FLOAT32_PROBES),
    "... + restarts on the capture check": lambda M: Config.for_method("bias-removal", behaviours=M,
                                                                       retrain_attempts=0, **FLOAT32_PROBES),
    "... + retrain failed self-checks": lambda M: Config.for_method("bias-removal", behaviours=M, **FLOAT32_PROBES),
    "... + float64 probes and certified self-check (= bias-removal)": lambda M: Config.for_method(
        "bias-removal", behaviours=M),
}


def ablation_config(name: str, behaviours: int) -> Config:
    if name not in ABLATIONS:
        raise ValueError(f"unknown ablation {name!r}; choose from {', '.join(ABLATIONS)}")
    return ABLATIONS[name](behaviours)


def ablation_row(result: TrainingResult) -> dict:
    """Per-variant figures: share of learners whose learned policy mu(s) captures the state (>= 90 %
    of random starts) after its first training, share whose final controller captures, that end
    within 1e-3 of a true fixed point with steady |u| < 1e-3 ("precise") and within 1e-9 with
    steady |u| < 1e-12 ("exact"), from >= 90 % of starts and from x0 = [0.2, 1.8], each as a share
    with its 99 % Wilson interval, and the wall time."""
    final = result.final
    policy_final = final
    if isinstance(result, BiasRemovalResult) and result.first_attempt_policy_capture is not None:
        policy_final = {"capture_fraction": result.first_attempt_policy_capture}
    row = {}
    for name, flags in (("policy capture", captures(policy_final)), ("capture", captures(final)),
                        ("precise", precise(final)),
                        ("precise from x0", precise_from_reference_start(final, result.task.system)),
                        ("exact", exact(final)),
                        ("exact from x0", precise_from_reference_start(final, result.task.system, EXACT_DISTANCE,
                                                                       EXACT_INPUT))):
        row[name] = share_confidence_interval(flags)
    row["wall_time_s"] = result.wall_time_s
    return row


def training_config(config: Config) -> Config:
    """The configuration whose training :func:`variant_result` trains (or reads) for ``config``:
    ``config`` itself, or for ``bias-removal`` without retraining or restarts its first stage, the
    ``paper`` method with the same settings (shared by a variant and its twin without bias removal)."""
    if config.method != "bias-removal" or config.retrain_attempts > 0 or config.restart_checks:
        return config
    return config.replace(method="paper", restart_checks=())


def variant_result(config: Config, seeds: Sequence[int], cache_dir: str | os.PathLike | None = "_cache",
                   progress: bool = True, workers: int | None = None) -> TrainingResult:
    """The TrainingResult of one variant, through the cache, trained on ``workers`` processes
    (default: every core; bitwise the one-process result, :func:`~chaos_naf.runs.cache.cached_train`).

    ``bias-removal`` without retraining only post-processes its first stage, which is the paper's
    method with the same settings (:func:`training_config`): that stage is trained (or read from
    the cache) under the ``paper`` config, so a variant and its twin without bias removal share one
    training, and the probes, bias removal and self-check of
    :func:`~chaos_naf.ours.bias_removal.retrain_failures` run on a copy. The result equals
    ``train(config, seeds)``.
    """
    trained = training_config(config)
    if trained is config:
        return cached_train(config, seeds, cache_dir, progress, workers=workers)
    stage = cached_train(trained, seeds, cache_dir, progress, workers=workers)
    result = BiasRemovalResult.from_stage(stage, config=config)
    retrain_failures(result, train_again=None, progress=progress)   # no attempts: never called
    return result


#: The modules an ablation row runs besides the method wings (part of its cache key).
ROW_SOURCES = ("runs/ablation.py", "runs/cache.py", "runs/outcomes.py", "runs/parallel.py", "runs/result_arrays.py")


def _row(name: str, seeds: list, behaviours: int, cache_dir, progress: bool, workers: int | None) -> dict:
    row = ablation_row(variant_result(ablation_config(name, behaviours), seeds, cache_dir, progress, workers))
    return {key: np.asarray(value, dtype=float) for key, value in row.items()}


def _row_computation(name: str, seeds: list, behaviours: int, cache_dir, progress: bool, workers: int | None):
    key_data = {"variant": name, "config": ablation_config(name, behaviours).to_dict(), "seeds": seeds}
    compute = functools.partial(_row, name, seeds, behaviours, cache_dir, progress, workers)
    return computation("ablation-row", key_data, compute, cache_dir, sources=ROW_SOURCES,
                       required=("wall_time_s", "capture", "exact"))


def _as_row(arrays: dict) -> dict:
    return {key: float(value) if value.ndim == 0 else tuple(float(v) for v in value) for key, value in arrays.items()}


def cached_ablation_row(name: str, seeds: Sequence[int], behaviours: int,
                        cache_dir: str | os.PathLike | None = "_cache", progress: bool = True,
                        workers: int | None = None) -> dict:
    """:func:`ablation_row` of one variant, stored as a whole (``{cache_dir}/ablation-row-{key}.npz``,
    :mod:`chaos_naf.runs.memo`): the probes and the final evaluations of a variant that only
    post-processes a stored training (:func:`variant_result`) are computed once, not at every
    execution of the chapter. ``cache_dir=None``: computed, nothing stored."""
    ablation_config(name, behaviours)   # an unknown name fails here, before any work
    seeds = [int(s) for s in seeds]
    if cache_dir is None:
        return _as_row(_row(name, seeds, behaviours, None, progress, workers))
    [(arrays, _)] = compute_all([_row_computation(name, seeds, behaviours, cache_dir, progress, workers)])
    return _as_row(arrays)


def _train_one(config: Config, seeds: list, cache_dir, progress: bool) -> None:
    cached_train(config, seeds, cache_dir, progress, workers=1)   # stored; nothing to send back


def run_ablations(names: Sequence[str], seeds: Sequence[int], behaviours: int,
                  cache_dir: str | os.PathLike | None = "_cache", progress: bool = True,
                  workers: int | None = None) -> dict:
    """Every variant on the same seeds (:func:`cached_ablation_row`), as name → row, on
    ``workers`` processes (default: every core). With a cache, the trainings that the missing rows
    need (:func:`training_config`, each distinct one once) run side by side, one process each
    (bitwise the result of any number of processes), then the rows are computed from them, side by
    side too; the same rows as one variant after the other. Without a cache (``cache_dir=None``)
    the variants run one after the other, each trained on ``workers`` processes."""
    configs = {name: ablation_config(name, behaviours) for name in names}   # an unknown name fails here
    seeds = [int(s) for s in seeds]
    workers = default_workers() if workers is None else check_integer("workers", workers, 1)
    if cache_dir is None or workers == 1:
        return {name: cached_ablation_row(name, seeds, behaviours, cache_dir, progress, workers) for name in names}
    entries = [_row_computation(name, seeds, behaviours, cache_dir, progress=False, workers=1) for name in names]
    needed = {}
    for name, entry in zip(names, entries):
        if not entry.path.exists():
            trained = training_config(configs[name])
            needed.setdefault(cache_key(trained, seeds), trained)   # as cached_train names it
    if len(needed) == 1:
        [config] = needed.values()
        cached_train(config, seeds, cache_dir, progress, workers=workers)
    elif needed:
        dearest_first = sorted(needed.values(), key=lambda c: (c.retrain_attempts > 0, bool(c.restart_checks)),
                               reverse=True)   # retraining, then restarts: the longest first
        in_processes(_train_one, [(config, seeds, cache_dir, progress and i == 0)
                                  for i, config in enumerate(dearest_first)], workers)
    return {name: _as_row(arrays) for name, (arrays, _) in zip(names, compute_all(entries, workers))}
