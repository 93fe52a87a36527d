"""Ours, not the paper's: trained learners that keep learning on a changed plant.

A model-free learner adapts the way it learned: it re-estimates the region D from uncontrolled
data of the new plant (:func:`~chaos_naf.task.make_task`) and continues Algorithm 1 from its
trained weights (:func:`~chaos_naf.trainer.train` with ``initial_params``). A ``bias-removal``
learner also re-runs its closed-loop probe and bias removal on the new plant at the end of every
fine-tuning, and :func:`relearn` measures that probe on its own (no learning) as stage 0.

:func:`relearn` returns the controller of every selected learner after 0, 1, ..., M behaviours of
fine-tuning. Stage m is a run of m behaviours from the trained weights with the same seeds, so
its first m - 1 behaviours are exactly stage m - 1's: the stages are the snapshots of one
continuing run (it costs M (M + 1) / 2 behaviours instead of M). The result is cached in one
``.npz`` file, written atomically, whose key covers the training key of
:func:`~chaos_naf.cache.cache_key`, the starting weights and this module's source.
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np
import torch

from .cache import cache_key, write_npz_atomically
from .controller import Controller
from .improvement import remove_bias
from .network import NAFEnsemble
from .region import BoxRegion
from .systems import GumowskiMira
from .task import make_task
from .trainer import TrainingResult, train

__all__ = ["RelearningStage", "relearn"]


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


def relearn(result: TrainingResult, rows: Sequence[int], system: GumowskiMira, behaviours: int, *,
            seed_offset: int, cache_dir: str | os.PathLike | None = "_cache",
            progress: bool = False) -> list[RelearningStage]:
    """Stages 0..``behaviours`` of fine-tuning learners ``rows`` of ``result`` on ``system``.

    Every stage uses the config of ``result`` with the new plant's b and eta (so its region is
    re-estimated from the new plant) and neither retraining nor restarts from fresh seeds; the
    learners' seeds are ``seed + seed_offset``, fresh streams for starts, exploration and replay. Stage 0 is the
    trained network on the re-estimated D (for ``bias-removal``: with its probe and bias removal
    re-run on the new plant); stage m fine-tunes for m behaviours (for ``bias-removal``: then
    probes and removes the bias again). ``cache_dir=None`` computes without caching.
    """
    rows = [int(i) for i in rows]
    n_learners = result.network.n_learners
    if not rows or len(set(rows)) != len(rows) or not all(0 <= i < n_learners for i in rows):
        raise ValueError(f"rows must be distinct learner indices in 0..{n_learners - 1}; got {rows}")
    if not isinstance(behaviours, (int, np.integer)) or isinstance(behaviours, bool) or behaviours < 1:
        raise ValueError(f"behaviours must be a positive integer; got {behaviours!r}")
    if not isinstance(system, GumowskiMira):
        raise ValueError(f"relearn needs a GumowskiMira plant (its b and eta go into the config); "
                         f"got {type(system).__name__}")
    if system.input_gain != result.task.system.input_gain:
        raise ValueError("the new plant must keep the input gain (the config has no field for it)")
    # A learner that keeps learning is never replaced by a fresh one (no retraining, no restarts).
    config = result.config.replace(b=system.b, eta=system.eta, retrain_attempts=0, restart_checks=())
    seeds = [int(result.trained_seeds[i]) + int(seed_offset) for i in rows]
    initial = [p.detach()[rows].clone() for p in result.network.params]
    key_text = json.dumps({"training": cache_key(config.replace(behaviours=int(behaviours)), seeds),
                           "initial": _digest_params(initial), "stages": int(behaviours),
                           "module": hashlib.sha256(Path(__file__).read_bytes()).hexdigest()}, sort_keys=True)
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f"relearn-{hashlib.sha256(key_text.encode()).hexdigest()[:24]}.npz"
        if path.exists():
            return _load(path, config.mu_scale)
    task = make_task(config)
    arrays: dict = {}
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as train() does: tiny tensors, extra threads only contend (stage 0's probes)
    try:
        started = time.perf_counter()
        stage0 = _untrained_stage(config, seeds, task, initial, progress)
        _store(arrays, 0, stage0, time.perf_counter() - started, task.region)
        for m in range(1, int(behaviours) + 1):
            started = time.perf_counter()
            tuned = train(config.replace(behaviours=m), seeds, task=task, progress=progress, initial_params=initial)
            _store(arrays, m, tuned, time.perf_counter() - started, task.region)
    finally:
        torch.set_num_threads(threads)
    if path is not None:
        write_npz_atomically(arrays, path)
    return _stages(arrays, config.mu_scale)


def _untrained_stage(config, seeds, task, initial, progress) -> TrainingResult:
    """Stage 0: the trained weights on the new task; for bias-removal, re-probed on the new plant."""
    network = NAFEnsemble([np.random.default_rng(0) for _ in seeds], task.system.state_dim, task.system.input_dim,
                          config.hidden, config.mu_scale, config.device)
    network.load_learner_params(initial)
    stage = TrainingResult(config, list(seeds), task, network, history={}, final={}, wall_time_s=0.0)
    if config.method == "bias-removal":
        remove_bias(stage, progress)
    return stage


def _store(arrays: dict, m: int, stage: TrainingResult, seconds: float, region: BoxRegion) -> None:
    for k, p in enumerate(stage.network.params):
        arrays[f"{m}/param/{k}"] = p.detach().cpu().numpy()
    for name in ("bias", "fixed_point_estimates", "self_check_passed"):
        if getattr(stage, name) is not None:
            arrays[f"{m}/{name}"] = np.asarray(getattr(stage, name))
    arrays[f"{m}/meta"] = np.array(json.dumps({"wall_time_s": seconds, "region": region.to_dict()}))


def _stages(arrays, mu_scale: float) -> list[RelearningStage]:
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


def _load(path: Path, mu_scale: float) -> list[RelearningStage]:
    with np.load(path, allow_pickle=False) as data:
        arrays = {key: data[key] for key in data.files}
    return _stages(arrays, mu_scale)
