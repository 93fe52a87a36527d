"""Greedy closed-loop evaluation (``u = mu(s)`` inside D, ``u = 0`` outside) and its metrics."""
from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np

from .region import BoxRegion
from .reward import QuadraticReward
from .systems import ControlledMap, GumowskiMira

__all__ = ["Rollout", "rollout", "random_starts", "closed_loop_metrics", "grid_over_region",
           "PAPER_START"]

#: The initial state of Fig. 7.
PAPER_START = GumowskiMira.reference_start

#: A policy maps transformed states of shape (E, B, n) to inputs of shape (E, B, m).
Policy = Callable[[np.ndarray], np.ndarray]


class Rollout(NamedTuple):
    """Summary of greedy behaviours of E learners from B starts each (arrays (E, B, ·))."""

    final_state: np.ndarray   #: x_K, shape (E, B, n)
    final_input: np.ndarray   #: u_{K-1}, shape (E, B, m) (0 where x_{K-1} was outside D)
    reward_sum: np.ndarray    #: sum of Eq. (6) rewards over transitions that start in D, (E, B)
    transitions: np.ndarray   #: number of such transitions, (E, B)
    trajectory: np.ndarray | None  #: states x_0..x_K, (K+1, E, B, n), when requested
    inputs: np.ndarray | None      #: inputs u_0..u_{K-1}, (K, E, B, m), when requested


def rollout(system: ControlledMap, region: BoxRegion, reward: QuadraticReward, policy: Policy,
            x0: np.ndarray, steps: int, record: bool = False) -> Rollout:
    """Run the closed loop of Algorithm 1 without exploration for ``steps`` steps from ``x0`` (E, B, n)."""
    x = np.array(x0, dtype=float)
    if not np.all(np.isfinite(x)):
        raise ValueError("initial states must be finite")
    E, B, n = x.shape
    m = system.input_dim
    reward_sum = np.zeros((E, B))
    transitions = np.zeros((E, B), dtype=np.int64)
    u = np.zeros((E, B, m))
    trajectory = np.empty((steps + 1, E, B, n)) if record else None
    inputs = np.empty((steps, E, B, m)) if record else None
    if record:
        trajectory[0] = x
    s, inside = region.phi(x)
    for k in range(steps):
        u = policy(s)
        u[~inside] = 0.0
        x_next = system.step(x.reshape(E * B, n), u.reshape(E * B, m)).reshape(E, B, n)
        s_next, inside_next = region.phi(x_next)
        r = reward(s.reshape(-1, n), u.reshape(-1, m), s_next.reshape(-1, n), inside_next.ravel()).reshape(E, B)
        reward_sum[inside] += r[inside]
        transitions += inside
        x, s, inside = x_next, s_next, inside_next
        if record:
            trajectory[k + 1] = x
            inputs[k] = u
    if not np.all(np.isfinite(x)):
        raise FloatingPointError("the closed loop produced a non-finite state")
    return Rollout(x, u, reward_sum, transitions, trajectory, inputs)


def random_starts(system: ControlledMap, generators, count: int, low, high, burn_in: int) -> np.ndarray:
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


def closed_loop_metrics(result: Rollout, region: BoxRegion, true_fixed_points: np.ndarray | None) -> dict:
    """Per learner (arrays of shape (E,)): capture fraction (x_K in D), mean reward per transition
    in D, and over captured starts the mean final distance to x_hat_f and to the nearest true fixed
    point (ground truth, for checking only) and the mean steady |u| (NaN where nothing is captured)."""
    captured = region.contains(result.final_state)
    count = captured.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        total = result.transitions.sum(axis=1)
        mean_reward = np.where(total > 0, result.reward_sum.sum(axis=1) / np.maximum(total, 1), np.nan)

        def over_captured(values):
            return np.where(count > 0, np.where(captured, values, 0.0).sum(axis=1) / np.maximum(count, 1), np.nan)

        metrics = {
            "capture_fraction": count / captured.shape[1],
            "mean_reward": mean_reward,
            "final_distance_to_estimate": over_captured(
                np.linalg.norm(result.final_state - np.asarray(region.center), axis=-1)),
            "steady_abs_u": over_captured(np.abs(result.final_input).max(axis=-1)),
        }
        if true_fixed_points is not None:
            d = np.linalg.norm(result.final_state[..., None, :] - true_fixed_points, axis=-1).min(axis=-1)
            metrics["final_distance_to_true_fixed_point"] = over_captured(d)
    return metrics
