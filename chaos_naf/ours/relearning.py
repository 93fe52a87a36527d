"""Ours, not the paper's: trained learners that keep learning on a changed plant.

A model-free learner adapts the way it learned: it re-estimates the region D from uncontrolled
data of the new plant (:func:`~chaos_naf.paper.task.make_task`) and continues training from its
trained weights (:func:`~chaos_naf.ours.methods.train` with ``initial_params``). A ``bias-removal``
learner also re-runs its closed-loop probe and bias removal on the new plant at the end of every
fine-tuning, and :func:`relearn` measures that probe on its own (no learning) as stage 0.

:func:`relearn` returns the controller of every selected learner after 0, 1, ..., M behaviours of
fine-tuning. Stage m is what a run of m behaviours from the trained weights with the same seeds
would end with; since nothing a behaviour draws depends on how many follow it, stage m is the
state after behaviour m of one continuing run of M behaviours, which is how they are computed
(M behaviours, not M (M + 1) / 2; ``tests`` check a stage against its own run of m behaviours).
A stage keeps only its controllers, so no greedy evaluation is computed on the way.
:func:`chaos_naf.runs.cache.cached_relearn` caches the stages in one ``.npz`` file.
"""
from __future__ import annotations

import hashlib
import json
import time
from typing import Mapping, NamedTuple, Sequence

import numpy as np
import torch

from ..paper.algorithm import LearnerStreams, TrainingResult, behaviour_bar, make_learners, torch_threads_for
from ..paper.compiled import ensemble_for
from ..paper.controller import Controller
from ..paper.region import BoxRegion
from ..paper.systems import GumowskiMira
from ..paper.task import make_task
from ..base.validation import check_integer
from .methods import METHODS

__all__ = ["RelearningStage", "RelearningPlan", "relearning_plan", "relearn", "relearn_arrays",
           "stages_from_arrays"]


class RelearningStage(NamedTuple):
    """The selected learners after ``behaviours`` behaviours of fine-tuning on the new plant."""

    behaviours: int
    controllers: list          #: one :class:`~chaos_naf.paper.controller.Controller` per selected learner,
    #: in the precision of the method's trained controllers (``TrainingResult.controller_precision``:
    #: the paper's float32, the bias removal's ``probe_precision``)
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
                 region: BoxRegion, precision: str) -> list:
    """One Controller per learner row of stacked weights (E, in, out) and biases (E, 1, out),
    evaluating its policy in ``precision``."""
    n_learners = params[0].shape[0]
    return [Controller([p[i] if k % 2 == 0 else p[i].reshape(-1) for k, p in enumerate(params)], mu_scale,
                       region, bias=None if bias is None else bias[i], precision=precision)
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


def relearn_arrays(plan: RelearningPlan, progress: bool = False) -> dict:
    """The stages of ``plan`` as flat arrays (name → array), the form :func:`stages_from_arrays` reads:
    the learners of one run of Algorithm 1 (:func:`~chaos_naf.paper.algorithm.make_learners`,
    warm-started from the trained weights) after 0, 1, ..., ``plan.behaviours`` behaviours, each
    passed through :func:`_finished_stage`."""
    config, seeds, initial = plan.config, plan.seeds, plan.initial
    task = make_task(config)
    arrays: dict = {}
    with torch_threads_for(config):
        started = time.perf_counter()
        _store(arrays, 0, _finished_stage(config, seeds, task, initial, progress, checked=False),
               time.perf_counter() - started, task.region)
        learners = make_learners(config, task, [LearnerStreams(seed) for seed in seeds])
        learners.warm_start(initial)
        for m in behaviour_bar(range(1, plan.behaviours + 1), "re-learning", len(seeds), progress):
            started = time.perf_counter()
            learners.behaviour()
            stage = _finished_stage(config, seeds, task, learners.network.params, progress, checked=True)
            _store(arrays, m, stage, time.perf_counter() - started, task.region)
    return arrays


def _finished_stage(config, seeds, task, params, progress, checked: bool) -> TrainingResult:
    """A stage's learners from their weights, as the method leaves them after training: the
    method's ``calibrate`` re-run on the new plant (:class:`~chaos_naf.ours.methods.Method`; for
    bias-removal the probe and the bias removal, no re-evaluation), and where ``checked`` its
    ``check`` (what a run of the method with neither restarts nor retraining ends with; stage 0, no
    training, is not checked)."""
    method = METHODS[config.method]
    network = ensemble_for(config, task.system, params, config.device)
    stage = method.result_type(config, list(seeds), task, network, history={}, final={}, wall_time_s=0.0)
    if method.calibrate is not None:
        method.calibrate(stage, progress)
    if checked and method.check is not None:
        stage.self_check_passed = method.check(stage)
    return stage


def _store(arrays: dict, m: int, stage: TrainingResult, seconds: float, region: BoxRegion) -> None:
    for k, p in enumerate(stage.network.params):
        arrays[f"{m}/param/{k}"] = p.detach().cpu().numpy()
    for name in ("bias", "fixed_point_estimates", "self_check_passed"):
        # the paper's TrainingResult has no records of the bias-removal method
        if getattr(stage, name, None) is not None:
            arrays[f"{m}/{name}"] = np.asarray(getattr(stage, name))
    arrays[f"{m}/meta"] = np.array(json.dumps({"wall_time_s": seconds, "region": region.to_dict(),
                                               "precision": stage.controller_precision}))


def stages_from_arrays(arrays: Mapping[str, np.ndarray], mu_scale: float) -> list[RelearningStage]:
    """The stages that :func:`relearn_arrays` stored in ``arrays``, each with its controllers (in
    the precision recorded with the stage), region and the bias removal's records."""
    stages, m = [], 0
    while f"{m}/meta" in arrays:
        meta = json.loads(str(arrays[f"{m}/meta"]))
        region = BoxRegion.from_dict(meta["region"])
        n_params = sum(1 for key in arrays if key.startswith(f"{m}/param/"))
        params = [np.asarray(arrays[f"{m}/param/{k}"]) for k in range(n_params)]
        optional = {name: np.asarray(arrays[f"{m}/{name}"]) if f"{m}/{name}" in arrays else None
                    for name in ("bias", "fixed_point_estimates", "self_check_passed")}
        controllers = _controllers(params, optional["bias"], mu_scale, region, meta["precision"])
        stages.append(RelearningStage(m, controllers, region,
                                      optional["fixed_point_estimates"], optional["self_check_passed"],
                                      meta["wall_time_s"]))
        m += 1
    return stages
