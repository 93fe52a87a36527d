"""The one closed-loop engine: every greedy run of a controller on a plant goes through here.

Algorithm 1's evaluation (``u = mu(s)`` inside D, ``u = 0`` outside; Sec. III), a trained
:class:`~chaos_naf.paper.controller.Controller`, the classical baselines, the perturbed loops of the
robustness chapter and the command line's ``evaluate`` all run :func:`closed_loop` and summarise it
with :func:`closed_loop_metrics`.

A controller is anything that follows :class:`ControlLaw`: it maps the plant's states ``x`` of shape
(N, n) to inputs of shape (N, m). Many learners are evaluated together as E blocks of B starts
(``N = E·B``, block i for learner i), as :class:`GreedyPolicy` and
:class:`~chaos_naf.ours.bank.ControllerBank` do.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Callable, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

from .region import BoxRegion
from .reward import QuadraticReward
from .systems import ControlledMap, GumowskiMira
from ..base.validation import check_integer, check_positive, check_states, check_vector

__all__ = ["ControlLaw", "SelectableControlLaw", "EnsembleAct", "GreedyPolicy", "greedy_inputs", "ClosedLoop", "closed_loop", "inputs_of",
           "as_input_columns", "closed_loop_metrics", "simulate", "random_starts", "grid_over_region", "true_fixed_points_or_none",
           "PAPER_START"]

#: The initial state of Fig. 7.
PAPER_START = GumowskiMira.reference_start


@runtime_checkable
class ControlLaw(Protocol):
    """What :func:`closed_loop` runs: a state-feedback law ``u_k = C(x_k)`` or, if ``stateful``, one
    with memory (delayed feedback keeps ``x_{k-1}``).

    * ``state_dim`` n and ``input_dim`` m;
    * ``stateful``: True when the input depends on more than the current state; such a law is
      ``reset`` with the starts before the first step, and its loop is never shortened;
    * ``reset(x0)``: forget the past (a stateless law does nothing);
    * ``__call__(x)``: inputs (N, m) for states (N, n); for m = 1 an array (N,) is accepted too.
    """

    state_dim: int
    input_dim: int
    stateful: bool

    def reset(self, x0: np.ndarray) -> None: ...

    def __call__(self, x: np.ndarray) -> np.ndarray: ...


@runtime_checkable
class SelectableControlLaw(ControlLaw, Protocol):
    """A stateless :class:`ControlLaw` that can compute the inputs of a subset of its rows alone
    (a bank of E controllers on E blocks: row r belongs to block ``r // B``). :func:`closed_loop`
    uses it to stop computing the inputs of starts that have settled (``settle_window``)."""

    def select(self, rows: np.ndarray, n_rows: int) -> Callable[[np.ndarray], np.ndarray]: ...


class EnsembleAct(Protocol):
    """The policy of E learners on blocks of transformed states, written down for
    :class:`GreedyPolicy`: ``act(s)`` maps (E, B, n) to inputs (E, B, m); ``act(s, learners=rows)``
    answers for the learners ``rows`` only (sorted indices, ``s`` then (E', B, n)), with the same
    numbers for each of them as ``act`` of all E gives: a learner's inputs depend on its own
    weights and states alone (:meth:`~chaos_naf.paper.network.NAFEnsemble.act` is one).
    ``learners`` is passed only when some learners, not all, have a state in D: for one learner
    (E = 1) any ``act(s)`` serves."""

    def __call__(self, s: np.ndarray, learners: np.ndarray | None = None) -> np.ndarray: ...


def greedy_inputs(act: EnsembleAct, s: np.ndarray, inside: np.ndarray, input_dim: int) -> np.ndarray:
    """``u = act(s)`` where ``inside`` and 0 elsewhere, for blocks ``s`` (E, B, n), ``inside`` (E, B):
    Algorithm 1's greedy input (line 26) and the mean of its exploratory one (line 19).

    The policy is applied only to the learners with a state in D, and not at all when none has
    one: outside D the input is 0 by definition, and each learner's inputs are the same numbers
    whichever learners are evaluated with it, so the result is bitwise that of ``act(s)`` on every
    state. (Early in training a learner's states are almost never in D: 0.7 % of the uncontrolled
    attractor lies in it.)"""
    E, B = inside.shape
    active = inside.any(axis=1)
    count = int(np.count_nonzero(active))
    if count == E:
        u = act(s)
    else:
        u = np.zeros((E, B, input_dim))
        if count:
            rows = np.flatnonzero(active)
            u[rows] = act(s[rows], learners=rows)
    u[~inside] = 0.0
    return u


class GreedyPolicy:
    """The greedy policy of E learners as one :class:`ControlLaw` on E blocks of states:
    ``u = act(phi(x))`` where ``x`` is in D and ``u = 0`` outside (Algorithm 1 line 26), computed by
    :func:`greedy_inputs` (the network only for learners with a state in D).

    ``act`` is an :class:`EnsembleAct`: a network's
    :meth:`~chaos_naf.paper.network.NAFEnsemble.act`, or a method's policy built on it."""

    stateful = False

    def __init__(self, act: EnsembleAct, region: BoxRegion, n_learners: int, input_dim: int):
        self.act, self.region = act, region
        self.n_learners = check_integer("n_learners", n_learners, 1)
        self.state_dim, self.input_dim = region.dim, int(input_dim)
        self.obs_dim = region.obs_dim   # what phi gives the policy (the state, for the box D)

    def reset(self, x0: ArrayLike) -> None:
        pass

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self.inputs_from(*self.region.phi(x))

    def inputs_from(self, s: np.ndarray, inside: np.ndarray) -> np.ndarray:
        """The inputs for states already transformed by ``region.phi``: ``s`` (N, n), ``inside`` (N,)."""
        E = self.n_learners
        u = greedy_inputs(self.act, s.reshape(E, -1, self.obs_dim), inside.reshape(E, -1), self.input_dim)
        return u.reshape(-1, self.input_dim)


def inputs_of(controller: ControlLaw, x: np.ndarray) -> np.ndarray:
    """``controller(x)`` as an array of shape (N, m) (a law may answer (N,) for m = 1)."""
    m = controller.input_dim
    u = np.asarray(controller(x), dtype=float)
    if u.shape == (len(x),) and m == 1:
        u = u[:, None]
    if u.shape != (len(x), m):
        raise ValueError(f"the controller returned inputs of shape {u.shape} for {len(x)} states; "
                         f"expected ({len(x)}, {m})")
    return u


def _check_control_law(controller, system: ControlledMap) -> None:
    if not isinstance(controller, ControlLaw):
        raise ValueError(f"a controller must follow chaos_naf.paper.evaluation.ControlLaw (state_dim, input_dim, "
                         f"stateful, reset, __call__); got {type(controller).__name__}")
    if (int(controller.state_dim), int(controller.input_dim)) != (system.state_dim, system.input_dim):
        raise ValueError(f"the controller ({controller.state_dim} states, {controller.input_dim} inputs) does not "
                         f"fit the system ({system.state_dim} states, {system.input_dim} inputs)")


@dataclass(frozen=True)
class ClosedLoop(Mapping):
    """What :func:`closed_loop` measured, per start (arrays over the N starts). Read as attributes
    or as a mapping (``loop["final_error"]``); fields that were not requested are None."""

    final_state: np.ndarray      #: x_K, (N, n)
    final_input: np.ndarray      #: u_{K-1}, (N, m) (0 where x_{K-1} was outside D for a policy in D)
    last_move: np.ndarray        #: ||x_K - x_{K-1}||_inf, (N,) (inf for a diverged orbit)
    diverged: np.ndarray         #: the state became non-finite, (N,)
    final_abs_u: np.ndarray      #: max_j |u_{K-1}^j|, (N,)
    effort: np.ndarray | None = None        #: sum_k sum_j |u_k^j|, (N,) (with ``target``)
    reached_step: np.ndarray | None = None  #: first k with ||x_k - target||_2 < tolerance, or -1 (with ``target``)
    final_error: np.ndarray | None = None   #: ||x_K - target||_2 (inf if diverged), (N,) (with ``target``)
    settled_step: np.ndarray | None = None  #: where ``settle_window`` held the start, or -1 (with ``target``)
    reward_sum: np.ndarray | None = None    #: sum of Eq. (6) over transitions that start in D (with ``reward``)
    transitions: np.ndarray | None = None   #: number of such transitions, (N,) (with ``reward``)
    trajectory: np.ndarray | None = None    #: x_0..x_K, (K+1, N, n) (with ``record``)
    inputs: np.ndarray | None = None        #: u_0..u_{K-1}, (K, N, m) (with ``record``)

    def __getitem__(self, key):
        if key not in self._names() or getattr(self, key) is None:
            raise KeyError(key)
        return getattr(self, key)

    def __iter__(self):
        return iter(name for name in self._names() if getattr(self, name) is not None)

    def __len__(self) -> int:
        return sum(1 for _ in self)

    @classmethod
    def _names(cls) -> tuple:
        return tuple(f.name for f in fields(cls))


def closed_loop(system: ControlledMap, controller: ControlLaw, starts: ArrayLike, steps: int, *,
                region: BoxRegion | None = None, reward: QuadraticReward | None = None,
                target: ArrayLike | None = None,
                tolerance: float = 1e-3, settle_window: int | None = None, settle_tol: float = 1e-7,
                record: bool = False) -> ClosedLoop:
    """The closed loop ``x_{k+1} = F(x_k, u_k)``, ``u_k = controller(x_k)``, for ``steps`` steps from
    N starts at once (``starts`` (N, n)). Non-finite inputs are replaced by 0 (the plant receives
    nothing it cannot take); a start whose orbit leaves a controller's neighbourhood runs on
    uncontrolled and may come back.

    What is measured besides the final state and input is what is asked for:

    * ``region`` and ``reward``: the sum of the rewards of Eq. (6) over the transitions that start
      in D and their count (the learning curve of Fig. 6);
    * ``target``: distances to it (``reached_step`` within ``tolerance``, ``final_error``) and the
      input effort;
    * ``record``: the whole trajectory and the inputs;
    * ``settle_window`` (with ``target``, stateless controllers; None: off, the exact loop): every
      ``settle_window`` steps, a start whose state stayed within ``settle_tol`` (infinity norm) of
      where the window began is held: its remaining steps repeat its last one (state and input),
      so its inputs are no longer computed. ``settled_step`` is that step (-1 where never). Holding
      misplaces x_K by at most about ``settle_tol · steps / settle_window`` even if it kept
      drifting at the rate allowed.
    """
    n, m = system.state_dim, system.input_dim
    _check_control_law(controller, system)
    x = check_states(np.array(starts, dtype=float), n)
    if not np.all(np.isfinite(x)):
        raise ValueError("starts must be finite")
    steps = check_integer("steps", steps, 1)
    if (region is None) != (reward is None):
        raise ValueError("the reward needs both region and reward (or neither)")
    stateful = bool(controller.stateful)
    if target is not None:
        target = check_vector("target", target, n)
        tolerance = check_positive("tolerance", tolerance)
    if settle_window is not None:
        settle_window = check_integer("settle_window", settle_window, 1)
        settle_tol = check_positive("settle_tol", settle_tol)
        if stateful:
            raise ValueError("settle_window needs a stateless controller (its input a function of x_k only)")
        if target is None or record or reward is not None:
            raise ValueError("settle_window goes with target, and without record or reward")
    if stateful:
        controller.reset(x)
    if target is not None:
        return _target_loop(system, controller, x, steps, target, tolerance, settle_window, settle_tol, record)
    return _plain_loop(system, controller, x, steps, region, reward, record)


def _plain_loop(system, controller, x, steps, region, reward, record) -> ClosedLoop:
    """The loop with rewards and records, no distances (Algorithm 1's greedy evaluation)."""
    N, n, m = len(x), system.state_dim, system.input_dim
    trajectory = np.empty((steps + 1, N, n)) if record else None
    inputs = np.empty((steps, N, m)) if record else None
    if record:
        trajectory[0] = x
    with_reward = reward is not None
    # A greedy policy on the loop's own region is given the transformed states the reward needs
    # anyway: phi once per step.
    fused = with_reward and isinstance(controller, GreedyPolicy) and controller.region == region
    if with_reward:
        reward_sum = np.zeros(N)
        transitions = np.zeros(N, dtype=np.int64)
        s, inside = region.phi(x)
    u = np.zeros((N, m))
    previous = x
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(steps):
            u = controller.inputs_from(s, inside) if fused else inputs_of(controller, x)
            u[~np.isfinite(u)] = 0.0
            previous = x
            x = system.step(x, u)
            if with_reward:
                s_next, inside_next = region.phi(x)
                if inside.any():
                    # only transitions that start in D count; the reward of a row does not depend
                    # on the others, so the rewards of those rows alone are the same numbers
                    reward_sum[inside] += reward(s[inside], u[inside], s_next[inside], inside_next[inside])
                transitions += inside
                s, inside = s_next, inside_next
            if record:
                trajectory[k + 1] = x
                inputs[k] = u
        last_move = np.abs(x - previous).max(axis=1)
    diverged = ~np.all(np.isfinite(x), axis=1)
    last_move[diverged] = np.inf
    return ClosedLoop(x, u, last_move, diverged, np.abs(u).max(axis=1),
                      reward_sum=reward_sum if with_reward else None,
                      transitions=transitions if with_reward else None, trajectory=trajectory, inputs=inputs)


def _target_loop(system, controller, x, steps, target, tolerance, settle_window, settle_tol, record) -> ClosedLoop:
    """The loop with distances to ``target`` and the input effort (the baselines' comparisons)."""
    N, n, m = len(x), system.state_dim, system.input_dim
    trajectory = np.empty((steps + 1, N, n)) if record else None
    inputs = np.empty((steps, N, m)) if record else None
    if record:
        trajectory[0] = x
    # Results of all starts; the working arrays below hold the starts still running.
    final_state, final_u = x.copy(), np.zeros((N, m))
    last_move = np.zeros(N)
    reached = np.full(N, -1, dtype=np.int64)
    settled_step = np.full(N, -1, dtype=np.int64)
    effort = np.zeros(N)
    rows = np.arange(N)
    policy = controller
    act_effort = effort
    tol2 = tolerance * tolerance

    def distance2(states):
        d2 = (states[:, 0] - target[0]) ** 2
        for i in range(1, n):
            d2 += (states[:, i] - target[i]) ** 2
        return d2

    def sup_norm(a, b):
        out = np.abs(a[:, 0] - b[:, 0])
        for i in range(1, n):
            np.maximum(out, np.abs(a[:, i] - b[:, i]), out=out)
        return out

    reached[distance2(x) < tol2] = 0
    act_reached = reached
    anchor, deviation = x, np.zeros(N)
    u = np.zeros((N, m))
    previous = x
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(steps):
            u = inputs_of(controller, x) if policy is controller else as_input_columns(policy(x), len(x), m)
            u[~np.isfinite(u)] = 0.0
            previous = x
            x = system.step(x, u)
            act_effort += np.abs(u[:, 0]) if m == 1 else np.abs(u).sum(axis=1)
            new = (distance2(x) < tol2) & (act_reached < 0)
            act_reached[new] = k + 1
            if record:
                trajectory[k + 1] = x
                inputs[k] = u
            if settle_window is None:
                continue
            np.maximum(deviation, sup_norm(x, anchor), out=deviation)
            if (k + 1) % settle_window or k + 1 == steps:
                continue
            done = deviation < settle_tol
            if done.any():
                # hold the settled starts: their remaining steps repeat this one
                where = rows[done]
                final_state[where] = x[done]
                final_u[where] = u[done]
                last_move[where] = sup_norm(x[done], previous[done])
                effort[where] = act_effort[done] + (np.abs(u[done]).sum(axis=1)) * (steps - k - 1)
                reached[where] = act_reached[done]
                settled_step[where] = k + 1
                keep = ~done
                rows, x, previous = rows[keep], x[keep], previous[keep]
                act_effort, act_reached = act_effort[keep], act_reached[keep]
                if len(rows) == 0:
                    break
                policy = controller.select(rows, N) if isinstance(controller, SelectableControlLaw) else controller
            anchor, deviation = x, np.zeros(len(rows))
        if len(rows):
            final_state[rows] = x
            final_u[rows] = u
            last_move[rows] = sup_norm(x, previous)
            effort[rows] = act_effort
            reached[rows] = act_reached
    diverged = ~np.all(np.isfinite(final_state), axis=1)
    with np.errstate(invalid="ignore", over="ignore"):
        final_error = np.sqrt(distance2(final_state))
    final_error[diverged] = np.inf
    last_move[diverged] = np.inf
    return ClosedLoop(final_state, final_u, last_move, diverged, np.abs(final_u).max(axis=1), effort=effort,
                      reached_step=reached, final_error=final_error, settled_step=settled_step,
                      trajectory=trajectory, inputs=inputs)


def as_input_columns(u: ArrayLike, count: int, m: int) -> np.ndarray:
    """Inputs ``u`` for ``count`` states as (count, m): an answer (count,) for m = 1 becomes a column."""
    u = np.asarray(u, dtype=float)
    return u[:, None] if u.shape == (count,) and m == 1 else u


def simulate(controller: ControlLaw, system: ControlledMap, x0: ArrayLike, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """The recorded closed loop of :func:`closed_loop`: ``x0`` of shape (n,) gives
    ``(trajectory (steps+1, n), inputs (steps, m))``; starts (B, n) give
    ``(trajectory (steps+1, B, n), inputs (steps, B, m))``."""
    steps = check_integer("steps", steps, 0)
    x = np.array(x0, dtype=float)
    single = x.ndim == 1
    x = x[None, :] if single else x
    if x.ndim != 2 or x.shape[1] != system.state_dim:
        raise ValueError(f"x0 must have shape ({system.state_dim},) or (B, {system.state_dim}); got {np.shape(x0)}")
    _check_control_law(controller, system)
    if steps == 0:
        trajectory, inputs = x[None].copy(), np.empty((0, len(x), system.input_dim))
    else:
        loop = closed_loop(system, controller, x, steps, record=True)
        trajectory, inputs = loop.trajectory, loop.inputs
    if single:
        return trajectory[:, 0], inputs[:, 0]
    return trajectory, inputs


def random_starts(system: ControlledMap, generators: Sequence[np.random.Generator], count: int, low: ArrayLike,
                  high: ArrayLike, burn_in: int) -> np.ndarray:
    """``count`` starts per generator on the attractor, shape (E, count, n): uniform in the box
    ``[low, high]``, then ``burn_in`` uncontrolled steps (the plant simply runs; no model is used)."""
    x = np.stack([g.uniform(low, high, size=(count, system.state_dim)) for g in generators])
    E = x.shape[0]
    flat = x.reshape(E * count, system.state_dim)
    for _ in range(burn_in):
        flat = system.step(flat)
    return flat.reshape(E, count, system.state_dim)


def grid_over_region(region: BoxRegion, points: int) -> np.ndarray:
    """A ``points`` × ``points`` grid over D' (transformed coordinates), shape (points², 2)."""
    half = region.half_width
    axes = [np.linspace(-h, h, points) for h in half]
    mesh = np.meshgrid(*axes, indexing="xy")
    return np.stack([g.ravel() for g in mesh], axis=1)


def true_fixed_points_or_none(system: ControlledMap) -> np.ndarray | None:
    """The system's true fixed points (ground truth for metrics only), or None where it does not know them."""
    try:
        return system.true_fixed_points()
    except NotImplementedError:
        return None


def closed_loop_metrics(loop: ClosedLoop, region: BoxRegion, true_fixed_points: np.ndarray | None,
                        n_learners: int = 1) -> dict:
    """Per learner (arrays of shape (E,), the N starts being E blocks of B): capture fraction (x_K in
    D), mean reward per transition in D (when the loop measured rewards), and over captured starts
    the mean final distance to x_hat_f and to the nearest true fixed point (ground truth, for
    checking only) and the mean steady |u| (NaN where nothing is captured)."""
    E = check_integer("n_learners", n_learners, 1)
    final_state = loop.final_state.reshape(E, -1, loop.final_state.shape[-1])
    final_input = loop.final_input.reshape(E, -1, loop.final_input.shape[-1])
    captured = region.contains(final_state)
    count = captured.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        def over_captured(values):
            return np.where(count > 0, np.where(captured, values, 0.0).sum(axis=1) / np.maximum(count, 1), np.nan)

        metrics = {"capture_fraction": count / captured.shape[1]}
        if loop.reward_sum is not None:
            total = loop.transitions.reshape(E, -1).sum(axis=1)
            metrics["mean_reward"] = np.where(total > 0, loop.reward_sum.reshape(E, -1).sum(axis=1)
                                              / np.maximum(total, 1), np.nan)
        if hasattr(region, "distance_to_estimate"):   # a region of several points (a periodic orbit's)
            to_estimate = region.distance_to_estimate(final_state)
        else:
            to_estimate = np.linalg.norm(final_state - np.asarray(region.center), axis=-1)
        metrics["final_distance_to_estimate"] = over_captured(to_estimate)
        metrics["steady_abs_u"] = over_captured(np.abs(final_input).max(axis=-1))
        if true_fixed_points is not None:
            d = np.linalg.norm(final_state[..., None, :] - true_fixed_points, axis=-1).min(axis=-1)
            metrics["final_distance_to_true_fixed_point"] = over_captured(d)
    return metrics
