"""Greedy closed-loop evaluation: rollouts, starts, the grid over D' and the metrics."""
from __future__ import annotations

import numpy as np
import pytest

from chaos_naf.evaluate import (PAPER_START, Rollout, closed_loop_metrics, grid_over_region,
                                random_starts, rollout)
from chaos_naf.region import BoxRegion
from chaos_naf.reward import QuadraticReward

D = BoxRegion.around([0.994, 0.001], 1)
R = QuadraticReward(0.08 * np.eye(2), 0.18, 20.0)


def zero_policy(s):
    return np.zeros((*s.shape[:-1], 1))


def test_zero_policy_rollout_is_the_uncontrolled_map(gm):
    rng = np.random.default_rng(0)
    x0 = rng.uniform(-3, 3, (2, 3, 2))
    steps = 300
    result = rollout(gm, D, R, zero_policy, x0, steps, record=True)
    x = x0.reshape(6, 2)
    expected_reward = np.zeros(6)
    expected_count = np.zeros(6, dtype=int)
    trajectory = [x]
    for _ in range(steps):
        x_next = gm.step(x)
        s, inside = D.phi(x)
        s_next, inside_next = D.phi(x_next)
        r = R(s, np.zeros((6, 1)), s_next, inside_next)
        expected_reward[inside] += r[inside]
        expected_count += inside
        trajectory.append(x_next)
        x = x_next
    np.testing.assert_array_equal(result.trajectory, np.stack(trajectory).reshape(steps + 1, 2, 3, 2))
    np.testing.assert_array_equal(result.final_state, x.reshape(2, 3, 2))
    np.testing.assert_array_equal(result.inputs, 0.0)
    np.testing.assert_allclose(result.reward_sum, expected_reward.reshape(2, 3), rtol=1e-12)
    np.testing.assert_array_equal(result.transitions, expected_count.reshape(2, 3))
    assert result.transitions.sum() > 0  # the chaotic orbit does visit D


def test_no_input_outside_d(gm):
    """Algorithm 1 line 27 / Sec. II: the input is 0 wherever x_k lies outside D."""
    x0 = np.array([[[0.2, 1.8], [1.0, 0.0]]])  # Fig. 7's start (outside D) and the fixed point
    result = rollout(gm, D, R, lambda s: np.full((*s.shape[:-1], 1), 0.3), x0, 50, record=True)
    inside = D.contains(result.trajectory[:-1])
    np.testing.assert_array_equal(result.inputs[..., 0], np.where(inside, 0.3, 0.0))
    # without recording the summary is the same
    brief = rollout(gm, D, R, lambda s: np.full((*s.shape[:-1], 1), 0.3), x0, 50)
    np.testing.assert_array_equal(brief.final_state, result.final_state)
    assert brief.trajectory is None and brief.inputs is None


def test_policy_sees_transformed_states(gm):
    seen = []

    def policy(s):
        seen.append(s.copy())
        return np.zeros((*s.shape[:-1], 1))

    rollout(gm, D, R, policy, np.array([[[1.0, 0.0]]]), 3)
    np.testing.assert_allclose(seen[0], [[[0.006, -0.001]]], atol=1e-15)  # s = x - x_hat_f


def test_fixed_point_rollout_reward_is_zero(gm):
    result = rollout(gm, D, R, zero_policy, np.array([[[1.0, 0.0]]]), 100)
    # (1, 0) is weakly unstable and f1(1) = 1 only to rounding, so it drifts by ~1e-12 in 100 steps
    np.testing.assert_allclose(result.final_state, [[[1.0, 0.0]]], atol=1e-10)
    assert -1e-20 < result.reward_sum[0, 0] <= 0.0 and result.transitions[0, 0] == 100


def test_non_finite_start_rejected(gm):
    with pytest.raises(ValueError, match="finite"):
        rollout(gm, D, R, zero_policy, np.array([[[np.nan, 0.0]]]), 5)


def test_paper_start():
    np.testing.assert_array_equal(PAPER_START, [0.2, 1.8])
    assert not D.contains(PAPER_START)


def test_random_starts_shape_and_independence(gm):
    starts = random_starts(gm, [np.random.default_rng(1), np.random.default_rng(2)], 5, (-3, -3), (3, 3), 100)
    assert starts.shape == (2, 5, 2)
    alone = random_starts(gm, [np.random.default_rng(2)], 5, (-3, -3), (3, 3), 100)
    np.testing.assert_array_equal(starts[1], alone[0])
    # burn-in: uncontrolled steps from the uniform draws
    raw = np.random.default_rng(2).uniform((-3, -3), (3, 3), size=(5, 2))
    for _ in range(100):
        raw = gm.step(raw)
    np.testing.assert_array_equal(alone[0], raw)


def test_random_starts_without_burn_in_lie_in_the_box(gm):
    starts = random_starts(gm, [np.random.default_rng(0)], 1000, (-1, 2), (0, 3), 0)
    assert np.all(starts[..., 0] >= -1) and np.all(starts[..., 0] <= 0)
    assert np.all(starts[..., 1] >= 2) and np.all(starts[..., 1] <= 3)


@pytest.mark.parametrize("points", [2, 5, 41])
def test_grid_covers_d_prime_corners(points):
    grid = grid_over_region(D, points)
    assert grid.shape == (points ** 2, 2)
    for corner in ([-1, -1], [-1, 1], [1, -1], [1, 1]):
        assert np.any(np.all(np.isclose(grid, corner, atol=1e-12), axis=1)), corner
    np.testing.assert_allclose(grid.min(axis=0), [-1, -1], atol=1e-12)
    np.testing.assert_allclose(grid.max(axis=0), [1, 1], atol=1e-12)
    assert D.contains(grid + np.asarray(D.center)).all()
    assert len(np.unique(grid, axis=0)) == points ** 2
    if points % 2:
        assert np.any(np.all(np.abs(grid) < 1e-12, axis=1))  # the origin s = 0 (x = x_hat_f)


def test_grid_of_non_square_box():
    box = BoxRegion((0.0, 0.0), (-2.0, -0.5), (2.0, 0.5))
    grid = grid_over_region(box, 3)
    np.testing.assert_allclose(np.unique(grid[:, 0]), [-2, 0, 2])
    np.testing.assert_allclose(np.unique(grid[:, 1]), [-0.5, 0, 0.5])


def test_closed_loop_metrics_by_hand():
    # two learners, three starts each
    final_state = np.array([[[1.0, 0.0], [0.994, 0.001], [5.0, 5.0]],    # captured, captured, out
                            [[9.0, 0.0], [-3.0, 0.0], [0.0, 8.0]]])      # nothing captured
    final_input = np.array([[[0.0], [-0.2], [0.7]], [[0.0], [0.0], [0.0]]])
    reward_sum = np.array([[-1.0, -2.0, -3.0], [-20.0, 0.0, -40.0]])
    transitions = np.array([[10, 20, 30], [1, 0, 3]])
    result = Rollout(final_state, final_input, reward_sum, transitions, None, None)
    metrics = closed_loop_metrics(result, D, np.array([[0.0, 0.0], [1.0, 0.0]]))
    np.testing.assert_allclose(metrics["capture_fraction"], [2 / 3, 0.0])
    np.testing.assert_allclose(metrics["mean_reward"], [-6.0 / 60, -60.0 / 4])
    d_est = np.linalg.norm([1.0 - 0.994, -0.001])  # start 0; start 1 sits on the estimate
    np.testing.assert_allclose(metrics["final_distance_to_estimate"][0], d_est / 2, rtol=1e-12)
    d_true = np.linalg.norm([0.994 - 1.0, 0.001])
    np.testing.assert_allclose(metrics["final_distance_to_true_fixed_point"][0], d_true / 2, rtol=1e-12)
    np.testing.assert_allclose(metrics["steady_abs_u"][0], 0.1)
    for key in ("final_distance_to_estimate", "final_distance_to_true_fixed_point", "steady_abs_u"):
        assert np.isnan(metrics[key][1]), key


def test_closed_loop_metrics_without_ground_truth():
    result = Rollout(np.array([[[1.0, 0.0]]]), np.zeros((1, 1, 1)), np.zeros((1, 1)), np.ones((1, 1), int),
                     None, None)
    metrics = closed_loop_metrics(result, D, None)
    assert "final_distance_to_true_fixed_point" not in metrics
    np.testing.assert_array_equal(metrics["capture_fraction"], [1.0])


def test_mean_reward_without_transitions_is_nan():
    result = Rollout(np.array([[[9.0, 9.0]]]), np.zeros((1, 1, 1)), np.zeros((1, 1)), np.zeros((1, 1), int),
                     None, None)
    assert np.isnan(closed_loop_metrics(result, D, None)["mean_reward"][0])
