"""Ours, not the paper's: trained learners that keep learning on a changed plant.

A model-free learner adapts the way it learned: it re-estimates the region D from uncontrolled
data of the new plant (:func:`~chaos_naf.paper.task.make_task`) and continues training from its
trained weights (:func:`~chaos_naf.ours.methods.train` with ``initial_params``). A ``bias-removal``
learner also re-runs its closed-loop probe and bias removal on the new plant at the end of every
fine-tuning, and :func:`relearn` measures that probe on its own (no learning) as stage 0.

:func:`relearn` returns the controller of every selected learner after 0, 1, ..., M behaviours of
fine-tuning. Stage m is a run of m behaviours from the trained weights with the same seeds, so
its first m - 1 behaviours are exactly stage m - 1's: the stages are the snapshots of one
continuing run (it costs M (M + 1) / 2 behaviours instead of M).
:func:`chaos_naf.runs.cache.cached_relearn` caches the stages in one ``.npz`` file.
"""
from __future__ import annotations

import hashlib
import json
import time
from typing import NamedTuple, Sequence

import numpy as np
import torch

from ..paper.algorithm import TrainingResult, torch_threads_for
from ..paper.controller import Controller
from ..paper.network import NAFEnsemble
from ..paper.region import BoxRegion
from ..paper.systems import GumowskiMira
from ..paper.task import make_task
from ..paper.validation import check_integer
from .bias_removal import BiasRemovalResult, remove_bias
from .methods import train

__all__ = ["RelearningStage", "RelearningPlan", "relearning_plan", "relearn", "relearn_arrays",
           "stages_from_arrays"]


class RelearningStage(NamedTuple):
    """The selected learners after ``behaviours`` behaviours of fine-tuning on the new plant."""

    behaviours: int
    controllers: list          #: one :class:`~chaos_naf.controller.Controller` per selected learner
    region: BoxRegion          #: D re-estimated from the new plant's uncontrolled data
    fixed_point_estimates: np.ndarray | None   #: (E, n) closed-loop estimates (bias-removal), else None
    self_check_passed: np.ndarray | None       #: (E,) bias-removal's self-check, else None
    wall_time_s: float         #: seconds to compute this stage (when it was computed)


def _digest_params(params: Sequence[torch.Tensor]) -> str:
    digest = hashlib.sha256()
    for p in params:
        digest.update(np.ascontiguousarray(p.detach().cpu().numpy()).tobytes())
    return digest.hexdigest()


def _controllers(params: Sequence[np.ndarray], bias: np.ndarray | None, mu_scale: float,
                 region: BoxRegion) -> list:
    """One Controller per learner row of stacked weights (E, in, out) and biases (E, 1, out)."""
    n_learners = params[0].shape[0]
    return [Controller([p[i] if k % 2 == 0 else p[i].reshape(-1) for k, p in enumerate(params)], mu_scale,
                       region, bias=None if bias is None else bias[i])
            for i in range(n_learners)]


class RelearningPlan(NamedTuple):
    """What :func:`relearn` will compute: the config of every stage, the seeds, the starting weights."""

    config: object
    seeds: list
    initial: list
    behaviours: int

    def digest(self) -> str:
        """A hash of the starting weights (with the config and seeds, what determines the stages)."""
        return _digest_params(self.initial)


def relearning_plan(result: TrainingResult, rows: Sequence[int], system: GumowskiMira, behaviours: int, *,
                    seed_offset: int) -> RelearningPlan:
    """Check the arguments of :func:`relearn` and say what it computes (see there)."""
    rows = [int(i) for i in rows]
    n_learners = result.network.n_learners
    if not rows or len(set(rows)) != len(rows) or not all(0 <= i < n_learners for i in rows):
        raise ValueError(f"rows must be distinct learner indices in 0..{n_learners - 1}; got {rows}")
    behaviours = check_integer("behaviours", behaviours, 1)
    if not isinstance(system, GumowskiMira):
        raise ValueError(f"relearn needs a GumowskiMira plant (its b and eta go into the config); "
                         f"got {type(system).__name__}")
    if system.input_gain != result.task.system.input_gain:
        raise ValueError("the new plant must keep the input gain (the config has no field for it)")
    # A learner that keeps learning is never replaced by a fresh one (no retraining, no restarts).
    config = result.config.replace(b=system.b, eta=system.eta, retrain_attempts=0, restart_checks=())
    seeds = [int(result.trained_seeds[i]) + int(seed_offset) for i in rows]
    initial = [p.detach()[rows].clone() for p in result.network.params]
    return RelearningPlan(config, seeds, initial, behaviours)


def relearn(result: TrainingResult, rows: Sequence[int], system: GumowskiMira, behaviours: int, *,
            seed_offset: int, progress: bool = False) -> list[RelearningStage]:
    """Stages 0..``behaviours`` of fine-tuning learners ``rows`` of ``result`` on ``system``.

    Every stage uses the config of ``result`` with the new plant's b and eta (so its region is
    re-estimated from the new plant) and neither retraining nor restarts from fresh seeds; the
    learners' seeds are ``seed + seed_offset``, fresh streams for starts, exploration and replay. Stage 0 is the
    trained network on the re-estimated D (for ``bias-removal``: with its probe and bias removal
    re-run on the new plant); stage m fine-tunes for m behaviours (for ``bias-removal``: then
    probes and removes the bias again). ``chaos_naf.runs.cache.cached_relearn`` caches the stages.
    """
    plan = relearning_plan(result, rows, system, behaviours, seed_offset=seed_offset)
    return stages_from_arrays(relearn_arrays(plan, progress), plan.config.mu_scale)


def relearn_arrays(plan: RelearningPlan, progress: bool = False, evaluations=None) -> dict:
    """The stages of ``plan`` as flat arrays (name → array), the form :func:`stages_from_arrays` reads.
    ``evaluations`` computes each stage's greedy evaluations (see :func:`~chaos_naf.ours.methods.train`)."""
    config, seeds, initial = plan.config, plan.seeds, plan.initial
    task = make_task(config)
    arrays: dict = {}
    with torch_threads_for(config):  # stage 0's probes run outside train()
        started = time.perf_counter()
        stage0 = _untrained_stage(config, seeds, task, initial, progress)
        _store(arrays, 0, stage0, time.perf_counter() - started, task.region)
        for m in range(1, plan.behaviours + 1):
            started = time.perf_counter()
            tuned = train(config.replace(behaviours=m), seeds, task=task, progress=progress, initial_params=initial,
                          evaluations=evaluations)
            _store(arrays, m, tuned, time.perf_counter() - started, task.region)
    return arrays


def _untrained_stage(config, seeds, task, initial, progress) -> TrainingResult:
    """Stage 0: the trained weights on the new task; for bias-removal, re-probed on the new plant."""
    network = NAFEnsemble.from_params(initial, task.system.state_dim, task.system.input_dim, config.hidden,
                                      config.mu_scale, config.device)
    kind = BiasRemovalResult if config.method == "bias-removal" else TrainingResult
    stage = kind(config, list(seeds), task, network, history={}, final={}, wall_time_s=0.0)
    if config.method == "bias-removal":
        remove_bias(stage, progress)
    return stage


def _store(arrays: dict, m: int, stage: TrainingResult, seconds: float, region: BoxRegion) -> None:
    for k, p in enumerate(stage.network.params):
        arrays[f"{m}/param/{k}"] = p.detach().cpu().numpy()
    for name in ("bias", "fixed_point_estimates", "self_check_passed"):
        # the paper's TrainingResult has no records of the bias-removal method
        if getattr(stage, name, None) is not None:
            arrays[f"{m}/{name}"] = np.asarray(getattr(stage, name))
    arrays[f"{m}/meta"] = np.array(json.dumps({"wall_time_s": seconds, "region": region.to_dict()}))


def stages_from_arrays(arrays, mu_scale: float) -> list[RelearningStage]:
    stages, m = [], 0
    while f"{m}/meta" in arrays:
        meta = json.loads(str(arrays[f"{m}/meta"]))
        region = BoxRegion.from_dict(meta["region"])
        n_params = sum(1 for key in arrays if key.startswith(f"{m}/param/"))
        params = [np.asarray(arrays[f"{m}/param/{k}"]) for k in range(n_params)]
        optional = {name: np.asarray(arrays[f"{m}/{name}"]) if f"{m}/{name}" in arrays else None
                    for name in ("bias", "fixed_point_estimates", "self_check_passed")}
        stages.append(RelearningStage(m, _controllers(params, optional["bias"], mu_scale, region), region,
                                      optional["fixed_point_estimates"], optional["self_check_passed"],
                                      meta["wall_time_s"]))
        m += 1
    return stages
