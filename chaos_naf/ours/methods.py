"""The training methods and the configuration a user builds: the registry that maps a method's
name to what runs.

* ``paper`` — Algorithm 1 as published (:func:`chaos_naf.paper.algorithm.train`);
* ``bias-removal`` — ours (:func:`chaos_naf.ours.bias_removal.first_stage`, then
  :func:`~chaos_naf.ours.bias_removal.finish_training`).

:class:`Config` is :class:`~chaos_naf.paper.config.AlgorithmConfig` (every setting of Algorithm 1,
the paper's values as defaults) plus the method and the settings of our additions. :func:`train`
runs ``config.method``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Mapping, Sequence

from ..paper import algorithm
from ..paper.algorithm import Evaluations, TrainingResult, torch_threads_for
from ..paper.config import AlgorithmConfig, ConfigError, checked_init
from ..paper.task import Task, make_task
from ..base.validation import check_integer, check_number, check_seeds
from .bias_removal import BiasRemovalResult, find_bias, finish_training, first_stage, self_check

if TYPE_CHECKING:
    import numpy as np
    import torch

    from ..paper.algorithm import BehaviourHook, Learners

__all__ = ["Config", "Method", "METHODS", "METHOD_SETTINGS", "train"]


@checked_init
@dataclass(frozen=True)
class Config(AlgorithmConfig):
    """Every setting of a training run: Algorithm 1's (inherited, with their sources) and those of
    the methods built on it. Each field says where its default comes from."""

    method: str = "paper"
    """Training method, one of :data:`METHODS` (``paper``: the published Algorithm 1)."""
    restart_checks: tuple = ()
    """``bias-removal`` only: after each of these behaviours, a learner whose greedy policy keeps the
    state in D from fewer than half of its ``eval_starts`` starts is restarted from a fresh seed
    (:mod:`chaos_naf.ours.restarts`); checks at or after the last behaviour are ignored, since a
    restarted learner needs behaviours left. The check needs no truth, only the estimated D. Empty
    restarts nothing; ``bias-removal`` checks after behaviours 6 and 12: a learner stuck with
    V ~ -q everywhere (leaving D looks as good as staying) rarely recovers, and a fresh learner
    captures within 6-8 behaviours in about 5 of 6 cases (measured when the method was designed;
    the book reports how many learners of its run were restarted, in its chapter on bias removal)."""
    probe_offsets: tuple = (-0.05, 0.05, -0.1, 0.1)
    """``bias-removal`` only: constant input offsets of the closed-loop fixed-point probe."""
    probe_spacings: tuple = (0.01, 0.001)
    """``bias-removal`` only: spacing of the re-probes around the current estimate, one stage each."""
    self_check_runs: int = 5
    """``bias-removal`` only: greedy runs from random starts in the self-check. A learner passes
    when every run ends in D with |u| < 1e-3; it needs no knowledge of the true fixed point."""
    retrain_attempts: int = 0
    """``bias-removal`` only: how often a learner that fails its self-check is trained again from a
    fresh seed (``seed + 1000003 * attempt``); 2 in :data:`METHOD_SETTINGS`."""
    probe_steps: int = 10000
    """``bias-removal`` only: steps each probe is allowed to settle."""
    probe_precision: str = "float32"
    """``bias-removal`` only: the precision the trained network is evaluated in for the probes, the
    bias and the controller: "float32" (the network's own, as trained) or "float64" (the same
    weights in double precision, so a settled loop can settle to rounding; ``bias-removal``)."""
    probe_tolerance: float = 1e-6
    """``bias-removal`` only: a probe has settled when its last step moved less than this (infinity
    norm). 1e-6 suits float32, whose settled states keep moving by ~1e-8; float64 meets 1e-13."""
    probe_refinements: int = 0
    """``bias-removal`` with float64 probes only: at most this many further re-probe stages after
    ``probe_spacings``, each at a tenth of the previous spacing, while a learner's estimate moved by
    more than its own noise (a jackknife over the probe points); 3 for ``bias-removal``."""
    self_check_distance: float | None = None
    """``bias-removal`` with float64 probes only: the self-check also requires the certified
    distance of every settled run to the fixed point (from the curvature and slope of the probes'
    forced-equilibrium curve, no truth) to be below this, in state units; 1e-6 for ``bias-removal``.
    None: the input test alone (the float32 method)."""

    TUPLE_FIELDS = AlgorithmConfig.TUPLE_FIELDS + ("probe_offsets", "probe_spacings", "restart_checks")

    def problems(self) -> list[str]:
        problems = super().problems()

        def check(function, *args, **kwargs):
            try:
                function(*args, **kwargs)
            except ValueError as error:
                problems.append(str(error))

        if not isinstance(self.probe_precision, str) or self.probe_precision not in ("float32", "float64"):
            problems.append(f"probe_precision must be 'float32' or 'float64'; got {self.probe_precision!r}")
        check(check_number, "probe_tolerance", self.probe_tolerance, low=0, low_open=True)
        check(check_integer, "probe_refinements", self.probe_refinements, 0)
        if self.self_check_distance is not None:
            check(check_number, "self_check_distance", self.self_check_distance, low=0, low_open=True)
        if not isinstance(self.method, str) or self.method not in METHODS:
            problems.append(f"method must be one of {', '.join(METHODS)}; got {self.method!r}")
        elif self.method == "paper" and self.restart_checks:
            problems.append(f"restart_checks belong to the bias-removal method; method 'paper' got "
                            f"{self.restart_checks!r}")
        check(check_integer, "retrain_attempts", self.retrain_attempts, 0)
        for name in ("probe_steps", "self_check_runs"):
            check(check_integer, name, getattr(self, name), 1)
        if not (isinstance(self.restart_checks, tuple) and all(
                isinstance(b, int) and not isinstance(b, bool) and b >= 1 for b in self.restart_checks)):
            problems.append(f"restart_checks must be a tuple of behaviour numbers >= 1; got {self.restart_checks!r}")
        for name in ("probe_offsets", "probe_spacings"):
            value = getattr(self, name)
            if not (isinstance(value, tuple) and all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) and abs(v) < float("inf") for v in value)):
                problems.append(f"{name} must be a tuple of finite numbers; got {value!r}")
        if isinstance(self.probe_spacings, tuple) and any(
                isinstance(v, (int, float)) and v <= 0 for v in self.probe_spacings):
            problems.append(f"probe_spacings must be positive; got {self.probe_spacings!r}")
        return problems

    @classmethod
    def for_method(cls, method: str = "paper", **overrides: Any) -> "Config":
        """The configuration of a method of :data:`METHODS`: its settings, then ``overrides``.
        ``bias-removal`` trains its first stage with sigma = 0.5 and TD targets clipped to <= 0 for
        20 behaviours, settings that capture reliably (the book's chapter on bias removal, and its
        ablation)."""
        if not isinstance(method, str) or method not in METHODS:
            raise ConfigError(f"method must be one of {', '.join(METHODS)}; got {method!r}")
        return cls(**{**METHODS[method].settings, **overrides, "method": method})


@dataclass(frozen=True)
class Method:
    """A training method: what it is, the settings it changes from the defaults, and what runs:
    ``stage(config, seeds, *, task, progress, initial_params, hooks, evaluations)`` trains (the
    keywords of :func:`~chaos_naf.paper.algorithm.train`) and returns a ``result_type``; ``finish``
    (None: nothing) then works on the trained learners in place, ``finish(result, progress, *,
    hooks, evaluations)`` (the bias removal's probes, self-check and retraining), each learner's
    outcome its own, so that groups of learners may be finished apart
    (:func:`~chaos_naf.runs.parallel.train_in_parallel`). :meth:`run` is the two in turn.

    Trained weights become the method's controller without training by ``calibrate(result,
    progress)`` (None: the policy as learned), in place (the bias removal's probe and bias,
    :func:`~chaos_naf.ours.bias_removal.find_bias`); ``check(result)`` (None: none) is the method's
    truth-free check of those controllers, a bool per learner (E,)
    (:func:`~chaos_naf.ours.bias_removal.self_check`). Fine-tuning on a changed plant
    (:mod:`chaos_naf.ours.relearning`) uses both."""

    name: str
    description: str
    settings: Mapping
    stage: Callable[..., TrainingResult]
    result_type: type
    finish: Callable[..., None] | None = None
    calibrate: Callable[[TrainingResult, bool], None] | None = None
    check: Callable[[TrainingResult], np.ndarray] | None = None

    def run(self, config: AlgorithmConfig, seeds: Sequence[int], *, task: Task | None = None, progress: bool = True,
            initial_params: Sequence[torch.Tensor] | None = None, hooks: Sequence[BehaviourHook] = (),
            evaluations: Callable[[Learners], Evaluations] = Evaluations) -> TrainingResult:
        """The method: ``stage``, then ``finish``."""
        with torch_threads_for(config):
            task = task if task is not None else make_task(config)
            result = self.stage(config, seeds, task=task, progress=progress, initial_params=initial_params,
                                hooks=hooks, evaluations=evaluations)
            if self.finish is not None:
                self.finish(result, progress, hooks=hooks, evaluations=evaluations)
        return result


METHODS: dict[str, Method] = {
    "paper": Method("paper", "Algorithm 1 as published: NAF learning inside D, policy applied as learned.",
                    {}, algorithm.train, TrainingResult),
    "bias-removal": Method(
        "bias-removal",
        "ours: paper's NAF (sigma=0.5, TD targets clipped to <= 0, restarts of learners that do not hold "
        "the state), then a model-free closed-loop fixed-point probe and removal of the policy's bias "
        "u = mu(s) - mu(s*).",
        {"ou_sigma": 0.5, "td_target_clip": 0.0, "behaviours": 20, "restart_checks": (6, 12), "retrain_attempts": 2,
         "probe_precision": "float64", "probe_tolerance": 1e-13, "probe_refinements": 3, "self_check_distance": 1e-6},
        first_stage, BiasRemovalResult, finish_training, find_bias, self_check),
}

#: Settings each method changes from the defaults (the paper's method changes nothing).
METHOD_SETTINGS = {name: dict(method.settings) for name, method in METHODS.items()}


def train(config: Config | None = None, seeds: Sequence[int] = (0,), *, task: Task | None = None, progress: bool = True,
          initial_params: Sequence[torch.Tensor] | None = None, hooks: Sequence[BehaviourHook] = (),
          evaluations: Callable[[Learners], Evaluations] | None = None) -> TrainingResult:
    """Train ``len(seeds)`` learners with the method ``config.method`` (see :data:`METHODS`).

    ``task`` (:func:`~chaos_naf.paper.task.make_task`) replaces the config's Gumowski–Mira task;
    ``initial_params`` warm-starts the learners (see :func:`chaos_naf.paper.algorithm.train`);
    ``hooks`` are called at the end of every behaviour; ``evaluations`` (None: in this process)
    computes the greedy evaluations (:class:`~chaos_naf.paper.algorithm.Evaluations`).
    Returns the method's ``result_type``."""
    config = Config() if config is None else config
    if not isinstance(config, Config):
        raise ValueError(f"config must be a chaos_naf.Config; got {type(config).__name__}")
    seeds = check_seeds(seeds)
    if task is not None and not isinstance(task, Task):
        raise ValueError(f"task must be a chaos_naf.paper.task.Task (from make_task); got {type(task).__name__}")
    dims = (task.system.state_dim, task.system.input_dim) if task is not None else (2, 1)
    config.check_fits(len(seeds), *dims, name="len(seeds)")       # before anything is allocated
    return METHODS[config.method].run(config, seeds, task=task, progress=progress, initial_params=initial_params,
                                      hooks=hooks, evaluations=evaluations or Evaluations)
