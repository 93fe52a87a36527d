"""Ablations of the ``bias-removal`` method: which of its changes does what (ours)."""
from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from .cache import cached_train
from .config import Config
from .plotting import share_confidence_interval

__all__ = ["ABLATIONS", "ablation_config", "ablation_row", "run_ablations", "variant_result"]

#: Variant name → Config of that variant, given the number of behaviours.
ABLATIONS = {
    "paper": lambda M: Config.for_method("paper", behaviours=M),
    "sigma 0.5": lambda M: Config.for_method("paper", behaviours=M, ou_sigma=0.5),
    "clip TD <= 0": lambda M: Config.for_method("paper", behaviours=M, td_target_clip=0.0),
    "sigma 0.5 + clip": lambda M: Config.for_method("paper", behaviours=M, ou_sigma=0.5, td_target_clip=0.0),
    "bias removal on the paper's stage 1": lambda M: Config.for_method(
        "bias-removal", behaviours=M, ou_sigma=0.2, td_target_clip=None, restart_checks=(), retrain_attempts=0),
    "sigma 0.5 + clip + bias removal": lambda M: Config.for_method(
        "bias-removal", behaviours=M, restart_checks=(), retrain_attempts=0),
    "... + restarts on the capture check": lambda M: Config.for_method("bias-removal", behaviours=M,
                                                                       retrain_attempts=0),
    "... + retrain failed self-checks": lambda M: Config.for_method("bias-removal", behaviours=M),
}


def ablation_config(name: str, behaviours: int) -> Config:
    if name not in ABLATIONS:
        raise ValueError(f"unknown ablation {name!r}; choose from {', '.join(ABLATIONS)}")
    return ABLATIONS[name](behaviours)


def ablation_row(result) -> dict:
    """Per-variant figures: share of learners whose learned policy mu(s) captures the state (>= 90 %
    of random starts) after its first training, share whose final controller captures, that end
    within 1e-3 of a true fixed point with steady |u| < 1e-3 (from >= 90 % of starts, and from
    x0 = [0.2, 1.8]), each as a share with its 99 % Wilson interval, and the wall time."""
    final = result.final
    capture = final["capture_fraction"] >= 0.9
    policy_capture = final["capture_fraction"] if result.first_attempt_policy_capture is None \
        else result.first_attempt_policy_capture
    policy_captures = policy_capture >= 0.9
    precise = capture & (np.nan_to_num(final["final_distance_to_true_fixed_point"], nan=1.0) < 1e-3) \
        & (np.nan_to_num(final["steady_abs_u"], nan=1.0) < 1e-3)
    ends = final["paper_start_final_state"]
    truth = result.task.system.true_fixed_points()
    end_distance = np.linalg.norm(ends[:, None, :] - truth[None], axis=-1).min(axis=1)
    from_paper_start = (end_distance < 1e-3) & (np.abs(final["paper_start_final_input"]).max(axis=1) < 1e-3)
    row = {}
    for name, flags in (("policy capture", policy_captures), ("capture", capture), ("precise", precise),
                        ("precise from x0", from_paper_start)):
        row[name] = share_confidence_interval(flags)
    row["wall_time_s"] = result.wall_time_s
    return row


def variant_result(config: Config, seeds: Sequence[int], cache_dir="_cache", progress: bool = True):
    """The TrainingResult of one variant, through the cache.

    ``bias-removal`` without retraining only post-processes its first stage, which is the paper's
    method with the same settings: that stage is trained (or read from the cache) under the
    ``paper`` config, so a variant and its twin without bias removal share one training, and the
    probes, bias removal and self-check of :func:`~chaos_naf.improvement.retrain_failures` run on
    a copy. The result equals ``train(config, seeds)``.
    """
    if config.method != "bias-removal" or config.retrain_attempts > 0:
        return cached_train(config, seeds, cache_dir, progress)
    from .improvement import retrain_failures

    stage = cached_train(config.replace(method="paper"), seeds, cache_dir, progress)
    result = dataclasses.replace(stage, config=config, final=dict(stage.final))
    retrain_failures(result, train_again=None, progress=progress)   # no attempts: never called
    return result


def run_ablations(names: Sequence[str], seeds: Sequence[int], behaviours: int, cache_dir="_cache",
                  progress: bool = True) -> dict:
    """Every variant on the same seeds (:func:`variant_result`), as name → row."""
    return {name: ablation_row(variant_result(ablation_config(name, behaviours), seeds, cache_dir, progress))
            for name in names}
