"""Ours, not the paper's: the paper's method on a period-p orbit, model-free (the book's chapter 10).

The paper stabilises "a periodic orbit" and treats a fixed point "without loss of generality". This
module is the period-p case, built from the same pieces and the same black box ``system.step``:

* **Sec. II for period p** (:func:`estimate_orbit`): uncontrolled states with
  ``||x_{k+p} - x_k|| < eps`` that are not near-returns of a proper divisor of p (Eq. 2 for F^p),
  clustered as for the fixed point (:func:`~chaos_naf.paper.region.cluster_states`); which cluster
  the map sends each cluster to is read from the same data, and a chain of p distinct clusters
  that closes is the orbit: its means, in the map's order, are the estimate ``x_hat_1..x_hat_p``.
* **D for the orbit** (:class:`~chaos_naf.paper.region.CycleRegion`, in the paper's wing so that
  a controller file can hold it): the union of p boxes, one around each ``x_hat_i``.
  The learner observes ``(x - x_hat_i) / h`` for the nearest point i, in units of D (chapter 8),
  and, for p > 1, the one-hot code of i: the same deviation asks for other inputs at other
  points of the orbit, so the policy must know where on the orbit it is.
* **The reward of Eq. (6) on the orbit** (:class:`CycleReward`): the deviation from the orbit's
  next point, ``x' - x_hat_{i+1}``, against the deviation now, ``x - x_hat_i``: zero for a
  state that the map carries along the orbit with no input, as Eq. (6) is zero for a stationary one.
* **Algorithm 1** unchanged (:func:`~chaos_naf.paper.algorithm.train`, on the reference engine).
* **Bias removal on the cycle** (:func:`cycle_bias`): the greedy loop with an input offset per orbit
  point settles on a forced p-cycle; its p inputs are a smooth function of the p offsets near a
  hyperbolic orbit, and Newton's method on that function, with the Jacobian from probes with
  perturbed offsets, finds the offsets for which the settled cycle needs no input: the
  uncontrolled orbit. The probes' sensitivity of the settled states to the settled inputs bounds the
  distance to the orbit of a loop that settles with a small input (:func:`cycle_self_check`).
* **Baselines on the orbit** with the model: OGY as periodic LQR on the linearisation of F around
  the true orbit (:func:`ogy_on_orbit`), and delayed feedback with delay p
  (:class:`PeriodDelayedFeedback`).

Period 1 is the paper's method itself: :func:`train_orbit` with ``period=1`` runs the registry's
fixed-point task (:func:`chaos_naf.ours.systems_registry.build_task`), unchanged.

The true orbit (:func:`~chaos_naf.paper.region.true_orbit`, Newton on F^p with the map's
Jacobian) is ground truth for checking; the method never reads it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple, Sequence

import numpy as np
from numpy.typing import ArrayLike

from ..paper.algorithm import LearnerStreams, TrainingResult, greedy_metrics, value_extremes
from ..paper.evaluation import GreedyPolicy, closed_loop, random_starts
from ..paper.region import CycleRegion, cluster_states, true_orbit
from ..paper.systems import ControlledMap
from ..paper.task import Task
from .bias_removal import (RETRAIN_SEED_STRIDE, SELF_CHECK_MAX_INPUT, recorded_values, replace_learners,
                           result_from_stage)

if TYPE_CHECKING:
    from ..paper.algorithm import BehaviourHook
    from ..paper.env import ControlledMapEnv
    from ..paper.evaluation import EnsembleAct
    from ..paper.network import NAFEnsemble
    from ..paper.region import BoxRegion
    from .methods import Config

__all__ = ["OrbitEstimate", "collect_near_returns", "estimate_orbit", "true_orbit", "orbit_multipliers",
           "CycleRegion", "CycleReward", "make_cycle_task", "CycleProbe", "cycle_bias", "cycle_act",
           "cycle_self_check", "CycleResult", "train_cycle", "make_orbit_env", "default_config", "estimate_of", "train_orbit", "orbit_metrics",
           "periodic_lqr_gains", "ogy_on_orbit", "PeriodicOGY", "PeriodDelayedFeedback", "dfc_gain",
           "dfc_radius", "ORBIT_SETTINGS", "NEWTON_STEPS", "NEWTON_SPACINGS", "NEWTON_DONE",
           "SETTLE_ROUNDS", "HALVINGS"]

#: Newton stages of the cycle's bias removal at most, and the offset of each stage's probes (input
#: units; the last one for every later stage). A learner stops once its settled inputs are below
#: NEWTON_DONE.
NEWTON_STEPS = 8
NEWTON_SPACINGS = (0.01, 1e-3, 1e-4, 1e-5, 1e-6)
NEWTON_DONE = 1e-15
#: A probe that has not settled after ``probe_steps`` steps runs on, up to this many times as long.
SETTLE_ROUNDS = 4
#: How often in a row a Newton step after which the probes do not settle is halved.
HALVINGS = 6


_NORMS = {1: 1, 2: 2, np.inf: np.inf, "inf": np.inf}


def _proper_divisors(period: int) -> list[int]:
    return [d for d in range(1, period) if period % d == 0]


def _check_period(period) -> int:
    if not isinstance(period, (int, np.integer)) or isinstance(period, bool) or period < 1:
        raise ValueError(f"the period must be an integer >= 1; got {period!r}")
    return int(period)


# ------------------------------------------------------------------------------ Sec. II, period p
class OrbitEstimate(NamedTuple):
    """What :func:`estimate_orbit` found."""

    points: np.ndarray         #: (p, n) x_hat_1..x_hat_p, in the map's order: F(x_hat_i) ~ x_hat_{i+1}
    period: int
    samples: np.ndarray        #: kept states, (L, n)
    cluster_labels: np.ndarray #: (L,)
    cluster_means: np.ndarray  #: (C, n), most populous first
    cluster_sizes: np.ndarray  #: (C,)
    successors: np.ndarray     #: (C,) the cluster most successors of a cluster's states lie in (-1: none)
    orbit_clusters: np.ndarray #: (p,) the clusters of x_hat_1..x_hat_p
    n_observed: int            #: uncontrolled state updates observed


def collect_near_returns(system: ControlledMap, period: int, *, n_initial: int, n_steps: int, eps: float,
                         p: float = 1, rng: np.random.Generator, init_low: ArrayLike,
                         init_high: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (2) for F^p: uncontrolled states with ``||x_{k+p} - x_k||_p < eps`` and
    ``||x_{k+d} - x_k||_p >= eps`` for every proper divisor d of the period. Returns the kept states
    and their successors ``x_{k+1}`` (both (L, n)), read from the same uncontrolled runs."""
    period = _check_period(period)
    if p not in _NORMS:
        raise ValueError(f"p must be 1, 2 or inf (the l_p norm of Eq. 2); got {p!r}")
    norm = _NORMS[p]
    if not (np.isfinite(eps) and eps > 0):
        raise ValueError(f"eps must be a positive number; got {eps!r}")
    x = rng.uniform(np.asarray(init_low, float), np.asarray(init_high, float),
                    size=(int(n_initial), system.state_dim))
    window = [x]
    for _ in range(period):
        window.append(system.step(window[-1]))
    divisors = _proper_divisors(period)
    kept, after = [], []
    for _ in range(int(n_steps)):
        now = window[0]
        with np.errstate(invalid="ignore", over="ignore"):
            keep = np.linalg.norm(window[period] - now, ord=norm, axis=1) < eps
            for d in divisors:
                keep &= ~(np.linalg.norm(window[d] - now, ord=norm, axis=1) < eps)
        if keep.any():
            kept.append(now[keep])
            after.append(window[1][keep])
        window = window[1:] + [system.step(window[-1])]
    if not kept:
        return np.empty((0, system.state_dim)), np.empty((0, system.state_dim))
    return np.concatenate(kept), np.concatenate(after)


def estimate_orbit(system: ControlledMap, period: int, *, n_initial: int = 500, n_steps: int = 500,
                   eps: float = 0.02, p: float = 1, seed: int = 0, init_low: ArrayLike, init_high: ArrayLike,
                   link_distance: float) -> OrbitEstimate:
    """Sec. II for a period-p orbit, from uncontrolled data only (see the module's text).

    The kept states (:func:`collect_near_returns`) are clustered with single linkage at
    ``link_distance``; each cluster's successor is the cluster nearest to most of its states'
    successors (within ``link_distance``). Starting from the most populous cluster, the first
    chain of ``period`` distinct clusters that returns to its start is the orbit. Raises
    ValueError where the data hold none."""
    period = _check_period(period)
    rng = np.random.default_rng(seed)
    samples, after = collect_near_returns(system, period, n_initial=n_initial, n_steps=n_steps, eps=eps, p=p,
                                          rng=rng, init_low=init_low, init_high=init_high)
    if len(samples) == 0:
        raise ValueError(f"no uncontrolled state returned within eps = {eps} after {period} steps; "
                         "observe longer or raise eps")
    labels, means, sizes = cluster_states(samples, link_distance)
    C = len(means)
    distance = np.linalg.norm(after[:, None, :] - means[None, :, :], axis=-1)
    target = np.where(distance.min(axis=1) < link_distance, distance.argmin(axis=1), -1)
    successors = np.full(C, -1)
    for c in range(C):
        votes = target[(labels == c) & (target >= 0)]
        if votes.size:
            successors[c] = int(np.bincount(votes, minlength=C).argmax())
    for start in range(C):
        chain = [start]
        while len(chain) <= period and successors[chain[-1]] >= 0:
            chain.append(int(successors[chain[-1]]))
        if len(chain) == period + 1 and chain[-1] == start and len(set(chain[:-1])) == period:
            clusters = np.array(chain[:-1])
            return OrbitEstimate(means[clusters], period, samples, labels, means, sizes, successors, clusters,
                                 int(n_initial) * int(n_steps))
    raise ValueError(f"the {C} clusters of near-returns hold no chain of {period} distinct clusters that closes "
                     f"(successors {successors.tolist()}): the data find no period-{period} orbit")


def orbit_multipliers(system: ControlledMap, orbit: ArrayLike) -> np.ndarray:
    """Ground truth: the eigenvalues of D(F^p) along ``orbit`` (p, n), the orbit's multipliers."""
    J = np.eye(system.state_dim)
    for x in np.asarray(orbit, dtype=float):
        J = system.jacobian(x) @ J
    return np.linalg.eigvals(J)


@dataclass(frozen=True)
class CycleReward:
    """Eq. (6) on the orbit: ``-(d' - d)^T M1 (d' - d) - u^T M2 u`` with ``d = (x - x_hat_i)/h`` and
    ``d' = (x' - x_hat_{i+1})/h`` the deviation from the orbit's next point; ``-q`` where ``x'`` is
    outside D. For p = 1 it is Eq. (6) in units of D."""

    region: CycleRegion
    M1: np.ndarray
    M2: np.ndarray
    q: float

    def __call__(self, s: ArrayLike, u: ArrayLike, s_next: ArrayLike, next_inside: ArrayLike) -> np.ndarray:
        region = self.region
        s, s_next, u = (np.asarray(a, dtype=float) for a in (s, s_next, u))
        n = region.dim
        deviation_next = s_next[..., :n]
        if region.period > 1:
            here, there = region.index_of(s), region.index_of(s_next)
            following = (here + 1) % region.period
            deviation_next = deviation_next + (region.points[there] - region.points[following]) / region.half
        ds = deviation_next - s[..., :n]
        quadratic = -np.add.reduce((ds @ self.M1) * ds, axis=-1) - np.add.reduce((u @ self.M2) * u, axis=-1)
        return np.where(next_inside, quadratic, -self.q)


def make_cycle_task(system: ControlledMap, config: Config, period: int) -> Task:
    """The task of Algorithm 1 on a period-p orbit: the plant in its own units, D the union of boxes
    of half-width ``config.region_half_width`` around the orbit estimated from uncontrolled data
    (``config``'s amount of data, eps and norm; the clusters linked within that half-width), and
    :class:`CycleReward`."""
    estimate = estimate_orbit(system, period, n_initial=config.observe_initial, n_steps=config.observe_steps,
                              eps=config.eps, p=config.p, seed=config.region_seed, init_low=config.init_low,
                              init_high=config.init_high, link_distance=float(config.region_half_width))
    region = CycleRegion(estimate.points, config.region_half_width)
    reward = CycleReward(region, config.m1 * np.eye(system.state_dim), config.m2 * np.eye(system.input_dim),
                         config.q)
    return Task(system, region, reward, estimate)


# --------------------------------------------------------------------------- bias removal, cycle
def cycle_act(network: NAFEnsemble, region: CycleRegion, bias: np.ndarray, precision: str = "float64") -> EnsembleAct:
    """The policy ``mu(obs) - b_i`` of E learners, ``b_i`` the offset of the orbit point the
    observation refers to: ``bias`` (E, p, m), or (E, J, p, m) for J probes of each learner (the
    blocks of a :class:`GreedyPolicy` over E·J starts, one per probe)."""
    per_probe = bias.ndim == 4

    def act(s, learners=None):
        mu = network.act(s, precision) if learners is None else network.act(s, precision, learners=learners)
        own = bias if learners is None else bias[learners]
        index = region.index_of(s)                                   # (E', B)
        if per_probe:                                                # block row j is probe j
            chosen = np.take_along_axis(own, index[:, :, None, None], axis=2)[:, :, 0, :]
        else:
            chosen = own[np.arange(len(own))[:, None], index]
        return mu - chosen
    return act


class CycleProbe(NamedTuple):
    """What :func:`cycle_bias` found, per learner."""

    bias: np.ndarray          #: (E, p, m) the offsets for which the settled cycle needs no input (0: failed)
    cycle: np.ndarray         #: (E, p, n) the settled cycle of the last base probe (NaN: did not settle)
    inputs: np.ndarray        #: (E, p, m) its inputs
    sensitivity: np.ndarray   #: (E,) ||dX/dV||_2, settled states per settled input, from the probes (inf: unknown)
    found: np.ndarray         #: (E,) every Newton stage settled


def _settle(task, network, bias, starts, steps, tolerance, precision):
    """Run the loops ``u = mu(obs) - b`` for offsets ``bias`` (E, J, p, m) from ``starts`` (E, n),
    then p more steps: the settled cycles (E, J, p, n) in orbit order, their inputs (E, J, p, m) and
    whether each settled (a p-cycle within ``tolerance``, one state in every box)."""
    system, region = task.system, task.region
    E, J, period, m = bias.shape
    n = system.state_dim
    policy = GreedyPolicy(cycle_act(network, region, bias, precision), region, E, m)
    x = np.repeat(starts, J, axis=0)
    for _ in range(SETTLE_ROUNDS):
        if steps > 0:
            x = closed_loop(system, policy, x, steps).final_state
        loop = closed_loop(system, policy, x, period, record=True)
        states, inputs = loop.trajectory[:period], loop.inputs        # (p, E·J, n), (p, E·J, m)
        with np.errstate(invalid="ignore"):
            moved = np.abs(loop.trajectory[period] - states[0]).max(axis=-1)
        if not np.any(region.contains(states[0]) & ~(moved < tolerance)):
            break                                                    # settled, or gone from D for good
        x = loop.trajectory[period]
    index, _ = region.scaled(states)                                  # (p, E·J)
    inside = region.contains(states).all(axis=0)
    order = np.argsort(index, axis=0)
    complete = np.all(np.sort(index, axis=0) == np.arange(period)[:, None], axis=0)
    cycle = np.take_along_axis(states, order[:, :, None], axis=0).transpose(1, 0, 2).reshape(E, J, period, n)
    applied = np.take_along_axis(inputs, order[:, :, None], axis=0).transpose(1, 0, 2).reshape(E, J, period, m)
    settled = ((moved < tolerance) & inside & complete).reshape(E, J)
    return cycle, applied, settled


def cycle_bias(task: Task, network: NAFEnsemble, config: Config) -> CycleProbe:
    """Bias removal on the cycle, for E learners (see the module's text): Newton's method on the
    settled inputs ``V(b)`` (p·m numbers) as a function of the offsets ``b``, with the Jacobian
    from p·m probes whose offsets differ by ``NEWTON_SPACINGS[stage]`` in one entry; the policy is
    evaluated in ``config.probe_precision``, every probe runs ``config.probe_steps`` steps from
    ``x_hat_1`` (on, up to ``SETTLE_ROUNDS`` times as long, while it is in D and has not settled)
    and has settled when its p-cycle closes within ``config.probe_tolerance``; a learner stops once
    its settled inputs are below ``NEWTON_DONE``. A step after which the probes no longer settle is
    halved, up to ``HALVINGS`` times in a row (damped Newton)."""
    system, region = task.system, task.region
    E, period, m, n = network.n_learners, region.period, system.input_dim, system.state_dim
    width = period * m
    bias = np.zeros((E, period, m))
    found = np.ones(E, dtype=bool)
    starts = np.broadcast_to(region.points[0], (E, n)).copy()
    sensitivity = np.full(E, np.inf)
    cycle, inputs = np.full((E, period, n), np.nan), np.full((E, period, m), np.nan)
    done = np.zeros(E, dtype=bool)
    last_step = np.zeros((E, period, m))
    halvings = np.zeros(E, dtype=int)
    stages = np.zeros(E, dtype=int)                     # Newton steps taken, per learner
    spacings = np.asarray(NEWTON_SPACINGS, dtype=float)
    for _ in range(NEWTON_STEPS * (1 + HALVINGS)):
        active = found & ~done & (stages < NEWTON_STEPS)
        if not active.any():
            break
        h = spacings[np.minimum(stages, len(spacings) - 1)]                      # (E,)
        shifts = np.concatenate([np.zeros((E, 1, width)), h[:, None, None] * np.eye(width)], axis=1)
        probes = bias[:, None] + shifts.reshape(E, width + 1, period, m)
        states, applied, settled = _settle(task, network, probes, starts, config.probe_steps,
                                           config.probe_tolerance, config.probe_precision)
        ok = settled.all(axis=1) & active
        # a Newton step after which the probes no longer settle is halved (damped Newton), at most
        # HALVINGS times in a row; a learner whose first probes do not settle has no estimate
        retry = active & ~ok & (halvings < HALVINGS) & np.any(last_step != 0, axis=(1, 2))
        last_step[retry] /= 2
        bias[retry] -= last_step[retry]
        halvings[retry] += 1
        found &= ok | ~active | retry
        halvings[ok] = 0
        V = applied.reshape(E, width + 1, width)
        X = states.reshape(E, width + 1, period * n)
        for i in np.flatnonzero(ok):
            stages[i] += 1
            S = (V[i, 1:] - V[i, 0]).T / h[i]                  # dV/db, (p·m, p·m)
            T = (X[i, 1:] - X[i, 0]).T / h[i]                  # dX/db, (p·n, p·m)
            try:
                step = np.linalg.solve(S, -V[i, 0])
                sensitivity[i] = np.linalg.norm(T @ np.linalg.inv(S), 2)
            except np.linalg.LinAlgError:
                found[i] = False
                continue
            cycle[i], inputs[i] = states[i, 0], applied[i, 0]
            done[i] = np.abs(V[i, 0]).max() < NEWTON_DONE
            last_step[i] = 0.0 if done[i] else step.reshape(period, m)
            bias[i] += last_step[i]
            starts[i] = states[i, 0, 0]
    bias[~found] = 0.0
    sensitivity[~found] = np.inf
    return CycleProbe(bias, cycle, inputs, sensitivity, found)


def cycle_self_check(task: Task, network: NAFEnsemble, bias: np.ndarray, sensitivity: np.ndarray, config: Config,
                     streams: Sequence[LearnerStreams]) -> tuple[np.ndarray, np.ndarray]:
    """Truth-free check per learner: in ``config.self_check_runs`` greedy runs of the bias-removed
    controller from random starts (the learners' ``check`` streams), does every run settle on a
    p-cycle in D with ``|u| < SELF_CHECK_MAX_INPUT`` and a certified distance to the orbit,
    ``2 ||dX/dV|| max|u|`` over its last p steps, below ``config.self_check_distance`` (1e-6 if
    None)? Returns ``(passed (E,), certified distance (E,))``."""
    system, region = task.system, task.region
    E, n, m, period = len(streams), system.state_dim, system.input_dim, region.period
    starts = random_starts(system, [s.check for s in streams], config.self_check_runs, config.init_low,
                           config.init_high, config.start_burn_in)
    policy = GreedyPolicy(cycle_act(network, region, bias, config.probe_precision), region, E, m)
    loop = closed_loop(system, policy, starts.reshape(-1, n), config.steps_per_behaviour)
    tail = closed_loop(system, policy, loop.final_state, period, record=True)
    steady = np.abs(tail.inputs).max(axis=(0, 2)).reshape(E, -1)
    held = (region.contains(tail.trajectory).all(axis=0).reshape(E, -1)
            & (np.abs(tail.trajectory[period] - tail.trajectory[0]).max(axis=-1).reshape(E, -1) < 1e-9)
            & (steady < SELF_CHECK_MAX_INPUT))
    with np.errstate(invalid="ignore"):
        bound = np.where(steady == 0, 0.0, 2 * sensitivity[:, None] * steady)
    limit = 1e-6 if config.self_check_distance is None else config.self_check_distance
    certified = np.where(held.all(axis=1), bound.max(axis=1), np.inf)
    return held.all(axis=1) & (certified < limit), certified


@dataclass
class CycleResult(TrainingResult):
    """A training on a period-p orbit: ``bias`` is (E, p, m) (zeros for the paper's method), with
    what the bias removal adds per learner (arrays (E,) unless said)."""

    period: int = 1
    settled_cycles: np.ndarray | None = None      #: (E, p, n) the probes' settled cycles
    sensitivity: np.ndarray | None = None         #: ||dX/dV|| from the probes
    self_check_passed: np.ndarray | None = None
    certified_distance: np.ndarray | None = None
    attempts: np.ndarray | None = None            #: trainings per learner (1 + retrainings)
    restarts: np.ndarray | None = None
    first_attempt_policy_capture: np.ndarray | None = None  #: mu(obs) itself, after the first training

    @property
    def controller_precision(self) -> str:
        return self.config.probe_precision if _removes_bias(self.config) else "float32"

    def learner_record(self, i: int) -> dict:
        return {**super().learner_record(i), "period": int(self.period),
                **recorded_values(self, i, (("attempts", "attempts", int),
                                            ("self_check_passed", "self_check_passed", bool),
                                            ("certified_distance", "certified_distance", float)))}

    def act(self) -> EnsembleAct:
        """The learners' controllers as one policy on observations (E, B, obs_dim)."""
        return cycle_act(self.network, self.task.region, self.bias, self.controller_precision)


def _remove_cycle_bias(result: CycleResult) -> None:
    config, task = result.config, result.task
    probe = cycle_bias(task, result.network, config)
    result.bias, result.settled_cycles, result.sensitivity = probe.bias, probe.cycle, probe.sensitivity
    streams = [LearnerStreams(seed) for seed in result.trained_seeds]
    result.self_check_passed, result.certified_distance = cycle_self_check(
        task, result.network, result.bias, result.sensitivity, config, streams)
    metrics = greedy_metrics(config, task, result.act(), [s.eval for s in streams], config.final_eval_starts)
    metrics.update(value_extremes(result.network, task.region, config.eval_grid))
    result.final = metrics


def _first_stage(config, seeds, task, progress, hooks=()) -> CycleResult:
    from ..paper.algorithm import train
    from .restarts import CaptureCheckRestarts

    period = task.region.period
    m = task.system.input_dim
    if _removes_bias(config):
        restarts = CaptureCheckRestarts(config.restart_checks, config.behaviours)
        stage = train(config, seeds, task=task, progress=progress, hooks=[restarts, *hooks])
        counts = restarts.counts
    else:
        stage = train(config, seeds, task=task, progress=progress, hooks=list(hooks))
        counts = np.zeros(len(seeds), dtype=np.int64)
    result = result_from_stage(CycleResult, stage, period=period, restarts=counts,
                               attempts=np.ones(len(seeds), dtype=np.int64))
    result.bias = np.zeros((len(seeds), period, m))
    return result


def train_cycle(config: Config, seeds: Sequence[int], task: Task, *, progress: bool = False,
                hooks: Sequence[BehaviourHook] = ()) -> CycleResult:
    """Algorithm 1 on the cycle of ``task`` (:func:`make_cycle_task`); for ``bias-removal`` also
    the cycle's bias removal, its self-check and up to ``config.retrain_attempts`` retrainings
    from fresh seeds of the learners that fail it. ``hooks`` see every behaviour of every stage
    (a progress log: the retrainings are its later stages)."""
    result = _first_stage(config, seeds, task, progress, hooks)
    if not _removes_bias(config):
        return result
    result.first_attempt_policy_capture = result.final["capture_fraction"].copy()
    _remove_cycle_bias(result)
    for attempt in range(1, config.retrain_attempts + 1):
        failed = np.flatnonzero(~result.self_check_passed)
        if failed.size == 0:
            break
        retry = _first_stage(config, [result.seeds[i] + RETRAIN_SEED_STRIDE * attempt for i in failed], task,
                             progress, hooks)
        _remove_cycle_bias(retry)
        replace_learners(result, failed, retry, ("bias", "settled_cycles", "sensitivity", "self_check_passed",
                                                 "certified_distance", "restarts"))
    return result


def _removes_bias(config: Config) -> bool:
    """Whether ``config``'s method removes the learned policy's bias (asked of its registered
    :class:`~chaos_naf.ours.methods.Method`)."""
    from .methods import METHODS

    return METHODS[config.method].calibrate is not None


# ------------------------------------------------------------------------------ the CLI's entry
#: The book's settings of an orbit beyond its map's (chapter 8's for Hénon and the logistic map).
#: Hénon, p = 2: boxes of half-width 0.1 and the paper's sigma = 0.2 (with 0.2 and 0.5, kicks
#: near the box around (0.98, -0.14) threw training runs out of the basin). Logistic, p = 2: the box
#: around 0.359 maps to at most 0.918 with half-width 0.02, so kicks g (|mu| + |delta|) <= 0.074
#: (|mu| <= 2, sigma = 0.2) keep the state below 1, above which the map diverges (with chapter 8's
#: 0.05 and sigma = 0.5 a training run diverged). Logistic, p = 3: its two
#: period-3 orbits have points 0.0135 apart (0.951 and 0.965), so the boxes are 0.005 wide and
#: Eq. (2) uses eps = 0.005, which keeps the near-returns of the two orbits in separate clusters;
#: the kicks g (|mu| + |delta|) from the box whose image is 0.951 must stay below 1 - 0.956 (above 1
#: the map diverges), so mu is bounded by 1 and sigma = 0.1. Gumowski–Mira: chapter 8's schedule.
ORBIT_SETTINGS = {("logistic", 2): dict(region_half_width=0.02, ou_sigma=0.2),
                  ("logistic", 3): dict(region_half_width=0.005, eps=0.005, mu_scale=1.0, ou_sigma=0.1),
                  ("henon", 2): dict(region_half_width=0.1, ou_sigma=0.2),
                  ("gumowski-mira", 2): dict(behaviours=8, steps_per_behaviour=1500, update_interval=15)}


def default_config(system_name: str, period: int = 1, method: str = "paper", **overrides: Any) -> Config:
    """The :class:`~chaos_naf.ours.methods.Config` of a run of ``method`` on the period-``period``
    orbit of map ``system_name``, in the plant's own units: the map's book settings
    (:func:`chaos_naf.ours.systems_registry.default_config`; chapter 8's for Hénon and the logistic
    map), then ``overrides``. The half-width of each box of D is the map's ``region_half_width``."""
    from . import systems_registry

    _check_period(period)
    spec = systems_registry.resolve(system_name)
    extra = ORBIT_SETTINGS.get((spec.name, period), {})
    return systems_registry.default_config(spec.name, method, **{**extra, **overrides})


def estimate_of(system_name: str, period: int, **overrides: Any) -> OrbitEstimate:
    """Sec. II for the period-``period`` orbit of map ``system_name`` with the book's settings for it
    (:func:`default_config`, ``overrides`` changing single fields), in the plant's own units, as
    :func:`make_cycle_task` does it. Raises ValueError where the data hold no such orbit."""
    from . import systems_registry

    config = default_config(system_name, period, "paper", **overrides)
    plant = systems_registry.resolve(system_name).build(config)
    return estimate_orbit(plant, period, n_initial=config.observe_initial, n_steps=config.observe_steps,
                          eps=config.eps, p=config.p, seed=config.region_seed, init_low=config.init_low,
                          init_high=config.init_high, link_distance=float(config.region_half_width))


def train_orbit(system_name: str, period: int = 1, method: str = "paper", seeds: Sequence[int] = (0,), *,
                config: Config | None = None, progress: bool = False, **overrides: Any) -> TrainingResult:
    """Train ``len(seeds)`` learners of ``method`` ("paper" or "bias-removal") on the period-p orbit
    of map ``system_name`` with the book's settings for it (:func:`default_config`; ``config``
    replaces them, ``overrides`` change single fields).

    Period 1 is the fixed point: the registry's task (units of D where the map's are) and the
    method's own training (:func:`chaos_naf.ours.methods.train`), unchanged. Period p > 1 trains on
    :func:`make_cycle_task` (plant units; the observation in units of D) and returns a
    :class:`CycleResult`; its controllers (:meth:`chaos_naf.paper.controller.Controller.from_training`)
    record the period and the estimated orbit."""
    from ..paper.algorithm import torch_threads_for
    from ..base.validation import check_seeds
    from . import systems_registry
    from .methods import train

    period = _check_period(period)
    config = default_config(system_name, period, method, **overrides) if config is None else config.replace(
        **overrides)
    seeds = check_seeds(seeds)
    if period == 1:
        learner_config, task = systems_registry.build_task(system_name, config)
        return train(learner_config, seeds, task=task, progress=progress)
    plant = systems_registry.resolve(system_name).build(config)
    with torch_threads_for(config):
        task = make_cycle_task(plant, config, period)
        return train_cycle(config, seeds, task, progress=progress)


def make_orbit_env(system: str, period: int, config: Config | None = None, task: Task | None = None,
                   **kwargs: Any) -> ControlledMapEnv:
    """The gymnasium environment of the period-``period`` orbit of map ``system`` (the entry point
    of its registered id, ``chaos_naf/Henon-P2-v0`` and the others of
    :data:`~chaos_naf.ours.systems_registry.ORBIT_ENVS`): the task :func:`make_cycle_task` builds
    from ``config`` (default: the book's settings for that orbit, :func:`default_config`), once
    per process and config; the observation is the learner's (the deviation from the nearest
    orbit point in units of D, and that point's one-hot code), the reward Eq. (6) against the
    orbit's next point. Other arguments go to :class:`~chaos_naf.paper.env.ControlledMapEnv`."""
    from ..paper.env import ControlledMapEnv, task_once
    from . import systems_registry

    period = _check_period(period)
    config = default_config(system, period) if config is None else config
    if task is None:
        spec = systems_registry.resolve(system)
        task = task_once(("make_cycle_task", spec.name, period, config.fingerprint()),
                         lambda: make_cycle_task(spec.build(config), config, period))
    return ControlledMapEnv(config, task, **kwargs)


def orbit_metrics(system: ControlledMap, act: EnsembleAct, region: CycleRegion, n_learners: int, starts: np.ndarray,
                  steps: int, orbit: np.ndarray) -> dict:
    """Greedy closed loops of E learners' policy ``act`` (an :class:`EnsembleAct` on observations)
    from ``starts`` (E, B, n) for ``steps`` steps, then p more: per start (E, B) whether the state is
    in D, the largest distance of the last p states to the nearest point of ``orbit`` (ground truth),
    and the largest |u| over those p steps."""
    E, B, n = starts.shape
    policy = GreedyPolicy(act, region, n_learners, system.input_dim)
    loop = closed_loop(system, policy, starts.reshape(-1, n), steps)
    tail = closed_loop(system, policy, loop.final_state, region.period, record=True)
    states = tail.trajectory[:region.period]                              # (p, N, n)
    with np.errstate(invalid="ignore"):
        distance = np.linalg.norm(states[:, :, None, :] - orbit, axis=-1).min(axis=-1).max(axis=0)
    distance = np.where(np.isfinite(distance), distance, np.inf)
    return {"captured": region.contains(tail.trajectory[-1]).reshape(E, B),
            "distance": distance.reshape(E, B),
            "abs_u": np.abs(tail.inputs).max(axis=(0, 2)).reshape(E, B)}


# ------------------------------------------------------------------------------------ baselines
def periodic_lqr_gains(As: ArrayLike, Bs: ArrayLike, Q: ArrayLike | None = None, R: ArrayLike | None = None,
                       sweeps: int = 500) -> np.ndarray:
    """The periodic LQR gains ``K_i`` (p, m, n) of the periodic linear system
    ``e_{i+1} = A_i e_i + B_i u_i`` (the linearisation along an orbit), ``u_i = -K_i e_i``: the
    backward Riccati recursion around the cycle, repeated until it is periodic."""
    As, Bs = np.asarray(As, float), np.asarray(Bs, float)
    period, n, _ = As.shape
    m = Bs.shape[2]
    Q = np.eye(n) if Q is None else np.asarray(Q, float)
    R = np.eye(m) if R is None else np.asarray(R, float) * (np.eye(m) if np.ndim(R) == 0 else 1.0)
    P = np.eye(n)
    K = np.zeros((period, m, n))
    for _ in range(sweeps):
        for i in reversed(range(period)):
            A, B = As[i], Bs[i]
            K[i] = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
            P = Q + A.T @ P @ (A - B @ K[i])
    return K


class PeriodicOGY:
    """OGY on the orbit with its model: ``u = clip(-K_i (x - x*_i))`` where ``x`` is within
    ``radius`` (infinity norm) of the true orbit point ``x*_i``, else 0; ``K_i`` the periodic LQR
    gains of the linearisation of F along the orbit (:func:`ogy_on_orbit`)."""

    stateful = False

    def __init__(self, K: ArrayLike, orbit: ArrayLike, radius: float, u_max: float = 2.0):
        self.K, self.orbit = np.asarray(K, float), np.asarray(orbit, float)
        self.period, self.input_dim, self.state_dim = self.K.shape
        self.radius, self.u_max = float(radius), float(u_max)

    def reset(self, x0: ArrayLike) -> None:
        """Nothing to forget: the input depends on the current state only."""

    def __call__(self, x: ArrayLike) -> np.ndarray:
        x = np.asarray(x, float)
        e = x[:, None, :] - self.orbit
        with np.errstate(invalid="ignore"):
            size = np.abs(e).max(axis=-1)
        size = np.where(np.isfinite(size), size, np.inf)
        i = size.argmin(axis=1)
        near = size[np.arange(len(x)), i] < self.radius
        deviation = e[np.arange(len(x)), i]
        u = -np.einsum("nmk,nk->nm", self.K[i], deviation)
        u = np.clip(u, -self.u_max, self.u_max)
        u[~near] = 0.0
        return u


def ogy_on_orbit(system: ControlledMap, orbit: ArrayLike, radius: float, u_max: float = 2.0) -> PeriodicOGY:
    """The OGY baseline on a period-p orbit: the map linearised at every true orbit point
    (:func:`chaos_naf.ours.baselines.linearize`; the model is the baseline's, never the learner's),
    the periodic LQR gains of that linearisation, which stabilise the linearised F^p."""
    from .baselines import linearize

    pairs = [linearize(system, x) for x in np.asarray(orbit, float)]
    K = periodic_lqr_gains([A for A, _ in pairs], [B for _, B in pairs])
    return PeriodicOGY(K, orbit, radius, u_max)


class PeriodDelayedFeedback:
    """Delayed feedback with delay p (Pyragas 1992, for maps): ``u_k = clip(K (x_{k-p} - x_k))``
    inside ``region`` (D), else 0. The difference vanishes on every period-p orbit; the gain ``K``
    (m, n) is the model's part (:func:`dfc_gain`). Stateful: it keeps the last p states."""

    stateful = True

    def __init__(self, K: ArrayLike, period: int, region: BoxRegion | CycleRegion | None = None, u_max: float = 2.0):
        self.K = np.atleast_2d(np.asarray(K, float))
        self.input_dim, self.state_dim = self.K.shape
        self.period, self.region, self.u_max = _check_period(period), region, float(u_max)
        self._past: list | None = None

    def reset(self, x0: ArrayLike) -> None:
        x0 = np.asarray(x0, float)
        self._past = [x0.copy() for _ in range(self.period)]

    def __call__(self, x: ArrayLike) -> np.ndarray:
        x = np.asarray(x, float)
        past = self._past if self._past is not None else [x.copy() for _ in range(self.period)]
        with np.errstate(invalid="ignore", over="ignore"):
            u = np.clip((past[0] - x) @ self.K.T, -self.u_max, self.u_max)
        if self.region is not None:
            u[~self.region.contains(x)] = 0.0
        u[~np.isfinite(u)] = 0.0
        self._past = past[1:] + [x.copy()]
        return u


def dfc_radius(system: ControlledMap, orbit: ArrayLike, K: ArrayLike) -> float:
    """The spectral radius of the delayed-feedback loop linearised along ``orbit`` over one period
    (the state ``[e_k, e_{k-1}, ..., e_{k-p}]``, ground truth for choosing the gain)."""
    from .baselines import linearize

    orbit = np.asarray(orbit, float)
    period, n = orbit.shape
    K = np.atleast_2d(np.asarray(K, float))
    size = n * (period + 1)
    monodromy = np.eye(size)
    for x in orbit:
        A, B = linearize(system, x)
        step = np.zeros((size, size))
        step[:n, :n] = A - B @ K
        step[:n, n * period:] = B @ K
        step[n:, :n * period] = np.eye(n * period)
        monodromy = step @ monodromy
    return float(np.abs(np.linalg.eigvals(monodromy)).max())


def dfc_gain(system: ControlledMap, orbit: ArrayLike, gains: np.ndarray) -> tuple[np.ndarray, float]:
    """The gain among ``gains`` (G, m, n) with the smallest :func:`dfc_radius` along the true orbit,
    and that radius (below 1: the linearised delayed loop is stable)."""
    radii = [dfc_radius(system, orbit, K) for K in gains]
    best = int(np.argmin(radii))
    return np.asarray(gains[best]), float(radii[best])
