"""The one closed-loop engine (chaos_naf.paper.evaluation): the greedy policy, control laws, starts,
the grid over D' and the metrics."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from chaos_naf.ours.maps import Henon
from chaos_naf.paper.evaluation import (PAPER_START, ClosedLoop, ControlLaw, GreedyPolicy, SelectableControlLaw,
                                        as_input_columns, closed_loop, closed_loop_metrics, grid_over_region,
                                        inputs_of, random_starts, simulate, true_fixed_points_or_none)
from chaos_naf.paper.network import NAFEnsemble
from chaos_naf.paper.region import BoxRegion
from chaos_naf.paper.reward import QuadraticReward
from chaos_naf.paper.systems import GumowskiMira

D = BoxRegion.around([0.994, 0.001], 1)
R = QuadraticReward(0.08 * np.eye(2), 0.18, 20.0)


def zero_policy(s, learners=None):
    return np.zeros((*s.shape[:-1], 1))


def greedy_loop(system, act, x0, steps, **options):
    """The greedy closed loop ``u = act(phi(x))`` in D, 0 outside, of E learners from starts x0 (E, B, n),
    with the rewards of Eq. (6)."""
    E, B, n = x0.shape
    policy = GreedyPolicy(act, D, E, system.input_dim)
    return closed_loop(system, policy, x0.reshape(E * B, n), steps, region=D, reward=R, **options)


class Law:
    """A stateless ControlLaw of n states and m inputs: ``u = function(x)``."""

    stateful = False

    def __init__(self, function, n=2, m=1):
        self.function, self.state_dim, self.input_dim = function, n, m

    def reset(self, x0):
        pass

    def __call__(self, x):
        return self.function(x)


# --------------------------------------------------------------------------- the greedy policy
def test_zero_policy_greedy_loop_is_the_uncontrolled_map(gm):
    rng = np.random.default_rng(0)
    x0 = rng.uniform(-3, 3, (2, 3, 2))
    steps = 300
    result = greedy_loop(gm, zero_policy, x0, steps, record=True)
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
    np.testing.assert_array_equal(result.trajectory, np.stack(trajectory))
    np.testing.assert_array_equal(result.final_state, x)
    np.testing.assert_array_equal(result.inputs, 0.0)
    np.testing.assert_allclose(result.reward_sum, expected_reward, rtol=1e-12)
    np.testing.assert_array_equal(result.transitions, expected_count)
    assert result.transitions.sum() > 0  # the chaotic orbit does visit D


def test_no_input_outside_d(gm):
    """Algorithm 1 line 26 / Sec. II: the input is 0 wherever x_k lies outside D."""
    x0 = np.array([[[0.2, 1.8], [1.0, 0.0]]])  # Fig. 7's start (outside D) and the fixed point
    constant = lambda s, learners=None: np.full((*s.shape[:-1], 1), 0.3)  # noqa: E731
    result = greedy_loop(gm, constant, x0, 50, record=True)
    inside = D.contains(result.trajectory[:-1])
    assert inside.any() and (~inside).any()
    np.testing.assert_array_equal(result.inputs[..., 0], np.where(inside, 0.3, 0.0))
    # without recording the summary is the same
    brief = greedy_loop(gm, constant, x0, 50)
    np.testing.assert_array_equal(brief.final_state, result.final_state)
    np.testing.assert_array_equal(brief.reward_sum, result.reward_sum)
    assert brief.trajectory is None and brief.inputs is None


def test_policy_sees_transformed_states(gm):
    seen = []

    def policy(s, learners=None):
        seen.append(s.copy())
        return np.zeros((*s.shape[:-1], 1))

    greedy_loop(gm, policy, np.array([[[1.0, 0.0]]]), 3)
    np.testing.assert_allclose(seen[0], [[[0.006, -0.001]]], atol=1e-15)  # s = x - x_hat_f, per learner block


def test_greedy_policy_gives_each_learner_its_block():
    """E learners on E blocks of B states: learner i's act sees block i (and zeros outside D)."""
    asked = []

    def act(s, learners=None):  # learner i answers i + s^x
        rows = np.arange(s.shape[0]) if learners is None else learners
        asked.append(None if learners is None else list(learners))
        return rows.astype(float)[:, None, None] + s[..., :1]

    policy = GreedyPolicy(act, D, 3, 1)
    x = np.array([[1.0, 0.0], [5.0, 5.0], [0.994, 0.001], [1.1, 0.2], [9.0, 0.0], [0.5, 0.5]])
    u = policy(x)
    assert u.shape == (6, 1) and asked == [None]   # every learner has a state in D: all at once
    np.testing.assert_allclose(u[:, 0], [0.006, 0.0, 1.0, 1.0 + 0.106, 0.0, 2.0 - 0.494], atol=1e-15)
    # learner 1's block wholly outside D: the policy is asked for learners 0 and 2 only
    x[2:4] = [[7.0, 0.0], [-3.0, 1.0]]
    u = policy(x)
    assert asked[-1] == [0, 2]
    np.testing.assert_allclose(u[:, 0], [0.006, 0.0, 0.0, 0.0, 0.0, 2.0 - 0.494], atol=1e-15)
    # no state in D at all: the policy is not asked
    u = policy(np.full((6, 2), 9.0))
    assert len(asked) == 2 and not u.any()
    assert isinstance(policy, ControlLaw) and not policy.stateful
    assert (policy.state_dim, policy.input_dim, policy.n_learners) == (2, 1, 3)
    with pytest.raises(ValueError, match="n_learners"):
        GreedyPolicy(act, D, 0, 1)


def test_fixed_point_greedy_loop_reward_is_zero(gm):
    result = greedy_loop(gm, zero_policy, np.array([[[1.0, 0.0]]]), 100)
    # (1, 0) is weakly unstable and f1(1) = 1 only to rounding, so it drifts by ~1e-12 in 100 steps
    np.testing.assert_allclose(result.final_state, [[1.0, 0.0]], atol=1e-10)
    assert -1e-20 < result.reward_sum[0] <= 0.0 and result.transitions[0] == 100


def test_non_finite_start_rejected(gm):
    with pytest.raises(ValueError, match="finite"):
        greedy_loop(gm, zero_policy, np.array([[[np.nan, 0.0]]]), 5)


@pytest.mark.parametrize("B", [5, 40])  # act's numpy path (B < 32) and its torch path (B >= 32)
def test_greedy_policy_through_closed_loop_is_the_plain_loop_bitwise(gm, B):
    """The engine against Algorithm 1's evaluation written out: every step, the network's act on all
    states (E, B, n) transformed by phi, u = 0 outside D, one system.step for all E·B states.

    The engine applies the network only to learners with a state in D; the four learners cover
    each case: held in D from every start (learner 0: at (1, 0), a policy of 0 there), from
    some starts (learner 1), and orbits on the attractor that visit D now and then (2 and 3)."""
    E, steps = 4, 250
    network = NAFEnsemble([np.random.default_rng(s) for s in (20, 21, 22, 23)], 2, 1, hidden=(16, 16))
    with torch.no_grad():   # learners 0 and 1 answer u = 0, so the fixed point (1, 0) holds them
        network.params[-2][:2] = 0.0
        network.params[-1][:2] = 0.0
    network.weights_changed()
    x0 = random_starts(gm, [np.random.default_rng(s) for s in (30, 31, 32, 33)], B, (-3, -3), (3, 3), 50)
    x0[0] = [1.0, 0.0]
    x0[1, : B // 2] = [1.0, 0.0]

    x = x0.copy()
    reward_total, transitions = np.zeros(E), np.zeros(E, dtype=np.int64)
    u, acted = np.zeros((E, B, 1)), False
    for _ in range(steps):
        s, inside = D.phi(x)
        u = network.act(s)
        u[~inside] = 0.0
        acted |= bool(np.any(u != 0))
        x_next = gm.step(x.reshape(E * B, 2), u.reshape(E * B, 1)).reshape(E, B, 2)
        s_next, inside_next = D.phi(x_next)
        r = R(s.reshape(-1, 2), u.reshape(-1, 1), s_next.reshape(-1, 2), inside_next.ravel()).reshape(E, B)
        reward_total += np.where(inside, r, 0.0).sum(axis=1)
        transitions += inside.sum(axis=1)
        x = x_next
    assert np.all(transitions > 0) and acted  # the loop did act inside D
    assert transitions[0] == B * steps and (B // 2) * steps <= transitions[1] < B * steps   # held, partly
    assert transitions[2:].max() < B * steps / 4                                        # mostly outside

    loop = closed_loop(gm, GreedyPolicy(network.act, D, E, 1), x0.reshape(E * B, 2), steps, region=D, reward=R)
    np.testing.assert_array_equal(loop.final_state, x.reshape(E * B, 2))
    np.testing.assert_array_equal(loop.final_input, u.reshape(E * B, 1))
    metrics = closed_loop_metrics(loop, D, gm.true_fixed_points(), E)
    np.testing.assert_allclose(metrics["mean_reward"], reward_total / transitions, rtol=1e-12, atol=0)
    np.testing.assert_array_equal(loop.transitions.reshape(E, B).sum(axis=1), transitions)


def test_the_loop_with_a_target_runs_the_same_arithmetic(gm):
    """The two branches of the engine (rewards, or distances to a target) step the same loop."""
    network = NAFEnsemble([np.random.default_rng(5), np.random.default_rng(6)], 2, 1, hidden=(8,))
    policy = GreedyPolicy(network.act, D, 2, 1)
    x0 = random_starts(gm, [np.random.default_rng(1), np.random.default_rng(2)], 4, (-3, -3), (3, 3), 20)
    x0 = x0.reshape(8, 2)
    plain = closed_loop(gm, policy, x0, 200, record=True)
    rewarded = closed_loop(gm, policy, x0, 200, region=D, reward=R)
    target = closed_loop(gm, policy, x0, 200, target=[1.0, 0.0], record=True)
    for other in (rewarded, target):
        np.testing.assert_array_equal(other.final_state, plain.final_state)
        np.testing.assert_array_equal(other.final_input, plain.final_input)
        np.testing.assert_array_equal(other.last_move, plain.last_move)
    np.testing.assert_array_equal(target.trajectory, plain.trajectory)
    np.testing.assert_array_equal(target.inputs, plain.inputs)
    # the distances by hand from the recorded trajectory
    distance = np.linalg.norm(plain.trajectory - [1.0, 0.0], axis=-1)
    np.testing.assert_allclose(target.final_error, distance[-1], rtol=1e-15)
    reached = np.where((distance < 1e-3).any(axis=0), (distance < 1e-3).argmax(axis=0), -1)
    np.testing.assert_array_equal(target.reached_step, reached)
    np.testing.assert_allclose(target.effort, np.abs(plain.inputs).sum(axis=(0, 2)), rtol=1e-12)
    np.testing.assert_array_equal(plain.last_move, np.abs(plain.trajectory[-1] - plain.trajectory[-2]).max(axis=1))


# ------------------------------------------------------------------------------ control laws
def test_plain_functions_are_refused_as_controllers(gm):
    with pytest.raises(ValueError, match="ControlLaw"):
        closed_loop(gm, lambda x: np.zeros((len(x), 1)), [[1.0, 0.0]], 5)
    with pytest.raises(ValueError, match="ControlLaw"):
        simulate(lambda x: np.zeros((len(x), 1)), gm, [1.0, 0.0], 5)
    assert isinstance(Law(lambda x: np.zeros((len(x), 1))), ControlLaw)
    assert not isinstance(Law(lambda x: x), SelectableControlLaw)


def test_a_controller_must_fit_the_system(gm):
    with pytest.raises(ValueError, match="does not fit"):
        closed_loop(gm, Law(lambda x: np.zeros((len(x), 1)), n=3), [[1.0, 0.0]], 5)
    with pytest.raises(ValueError, match="does not fit"):
        closed_loop(gm, Law(lambda x: np.zeros((len(x), 2)), m=2), [[1.0, 0.0]], 5)
    # a law that answers the wrong shape at run time
    with pytest.raises(ValueError, match="shape"):
        closed_loop(gm, Law(lambda x: np.zeros((len(x), 3))), [[1.0, 0.0]], 5)


def test_inputs_of_accepts_n_for_one_input_and_refuses_other_shapes():
    x = np.zeros((4, 2))
    np.testing.assert_array_equal(inputs_of(Law(lambda x: np.arange(4.0)), x), np.arange(4.0)[:, None])
    assert inputs_of(Law(lambda x: np.ones((4, 1))), x).shape == (4, 1)
    with pytest.raises(ValueError, match="expected \\(4, 1\\)"):
        inputs_of(Law(lambda x: np.ones(3)), x)
    with pytest.raises(ValueError, match="expected \\(4, 2\\)"):
        inputs_of(Law(lambda x: np.ones(4), m=2), x)   # (N,) only for m = 1
    np.testing.assert_array_equal(as_input_columns(np.arange(3.0), 3, 1), [[0.0], [1.0], [2.0]])
    assert as_input_columns(np.ones((3, 2)), 3, 2).shape == (3, 2)


def test_non_finite_inputs_reach_the_plant_as_zero(gm):
    x0 = np.array([[0.3, 0.4], [1.2, -0.5]])
    nan = closed_loop(gm, Law(lambda x: np.full((len(x), 1), np.nan)), x0, 30, record=True)
    free = closed_loop(gm, Law(lambda x: np.zeros((len(x), 1))), x0, 30, record=True)
    np.testing.assert_array_equal(nan.trajectory, free.trajectory)
    np.testing.assert_array_equal(nan.inputs, 0.0)


def test_a_diverging_orbit_is_reported_not_raised():
    """From Fig. 7's start the uncontrolled Hénon orbit escapes to infinity."""
    henon, zero = Henon(), Law(lambda x: np.zeros((len(x), 1)))
    x0 = np.array([[0.2, 1.8], [0.6, 0.2]])
    loop = closed_loop(henon, zero, x0, 40)
    np.testing.assert_array_equal(loop.diverged, [True, False])
    assert loop.last_move[0] == np.inf and np.isfinite(loop.last_move[1])
    toward = closed_loop(henon, zero, x0, 40, target=henon.true_fixed_points()[0])
    np.testing.assert_array_equal(toward.diverged, [True, False])
    assert toward.final_error[0] == np.inf and np.isfinite(toward.final_error[1])


def test_closed_loop_is_a_mapping_of_what_was_measured(gm):
    zero = Law(lambda x: np.zeros((len(x), 1)))
    loop = closed_loop(gm, zero, [[0.3, 0.4]], 10)
    assert isinstance(loop, ClosedLoop)
    assert set(loop) == {"final_state", "final_input", "last_move", "diverged", "final_abs_u"} == set(loop.keys())
    assert len(loop) == 5 and loop["final_state"] is loop.final_state
    assert loop.reward_sum is None and "reward_sum" not in loop          # a field, not measured
    for key in ("reward_sum", "nonsense"):
        with pytest.raises(KeyError):
            loop[key]
    assert loop.get("reward_sum", "absent") == "absent"
    measured = closed_loop(gm, zero, [[0.3, 0.4]], 10, target=[1.0, 0.0], record=True)
    assert {"effort", "reached_step", "final_error", "settled_step", "trajectory", "inputs"} <= set(measured)
    assert "reward_sum" not in set(measured)
    assert {"reward_sum", "transitions"} <= set(closed_loop(gm, zero, [[0.3, 0.4]], 10, region=D, reward=R))


@pytest.mark.parametrize("options, message", [
    (dict(region=D), "region and reward"),
    (dict(reward=R), "region and reward"),
    (dict(settle_window=5), "target"),
    (dict(settle_window=5, target=[1.0, 0.0], record=True), "record"),
    (dict(settle_window=5, region=D, reward=R, target=[1.0, 0.0]), "reward"),
    (dict(settle_window=0, target=[1.0, 0.0]), "settle_window"),
    (dict(target=[1.0, 0.0], tolerance=0.0), "tolerance"),
    (dict(target=[1.0]), "target"),
])
def test_bad_options_are_refused(gm, options, message):
    zero = Law(lambda x: np.zeros((len(x), 1)))
    with pytest.raises(ValueError, match=message):
        closed_loop(gm, zero, [[1.0, 0.0]], 10, **options)


def test_simulate_is_the_recorded_loop(gm):
    law = Law(lambda x: 0.2 * (1.0 - x[:, :1]))
    trajectory, inputs = simulate(law, gm, [0.2, 1.8], 30)
    assert trajectory.shape == (31, 2) and inputs.shape == (30, 1)
    loop = closed_loop(gm, law, [[0.2, 1.8]], 30, record=True)
    np.testing.assert_array_equal(trajectory, loop.trajectory[:, 0])
    np.testing.assert_array_equal(inputs, loop.inputs[:, 0])
    still, none = simulate(law, gm, [[0.2, 1.8], [1.0, 0.0]], 0)
    assert still.shape == (1, 2, 2) and none.shape == (0, 2, 1)
    with pytest.raises(ValueError, match="x0"):
        simulate(law, gm, [0.2, 1.8, 0.0], 3)


# ------------------------------------------------------------------------------ starts and grids
def test_paper_start():
    np.testing.assert_array_equal(PAPER_START, [0.2, 1.8])
    assert not D.contains(PAPER_START)


def test_true_fixed_points_or_none(gm):
    np.testing.assert_array_equal(true_fixed_points_or_none(gm), [[0.0, 0.0], [1.0, 0.0]])

    class Unknown(GumowskiMira):
        def true_fixed_points(self):
            raise NotImplementedError

    assert true_fixed_points_or_none(Unknown()) is None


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


# ------------------------------------------------------------------------------------ metrics
def _loop(final_state, final_input, reward_sum=None, transitions=None) -> ClosedLoop:
    """A ClosedLoop of given final states (N, n) and inputs (N, m), and rewards if given."""
    final_state, final_input = np.asarray(final_state, float), np.asarray(final_input, float)
    N = len(final_state)
    return ClosedLoop(final_state, final_input, np.zeros(N), np.zeros(N, bool), np.abs(final_input).max(axis=1),
                      reward_sum=None if reward_sum is None else np.asarray(reward_sum, float),
                      transitions=None if transitions is None else np.asarray(transitions))


def test_closed_loop_metrics_by_hand():
    # two learners, three starts each (block i of the six starts is learner i)
    final_state = [[1.0, 0.0], [0.994, 0.001], [5.0, 5.0],    # captured, captured, out
                   [9.0, 0.0], [-3.0, 0.0], [0.0, 8.0]]       # nothing captured
    final_input = [[0.0], [-0.2], [0.7], [0.0], [0.0], [0.0]]
    reward_sum = [-1.0, -2.0, -3.0, -20.0, 0.0, -40.0]
    transitions = [10, 20, 30, 1, 0, 3]
    metrics = closed_loop_metrics(_loop(final_state, final_input, reward_sum, transitions), D,
                                  np.array([[0.0, 0.0], [1.0, 0.0]]), n_learners=2)
    np.testing.assert_allclose(metrics["capture_fraction"], [2 / 3, 0.0])
    np.testing.assert_allclose(metrics["mean_reward"], [-6.0 / 60, -60.0 / 4])
    d_est = np.linalg.norm([1.0 - 0.994, -0.001])  # start 0; start 1 sits on the estimate
    np.testing.assert_allclose(metrics["final_distance_to_estimate"][0], d_est / 2, rtol=1e-12)
    d_true = np.linalg.norm([0.994 - 1.0, 0.001])
    np.testing.assert_allclose(metrics["final_distance_to_true_fixed_point"][0], d_true / 2, rtol=1e-12)
    np.testing.assert_allclose(metrics["steady_abs_u"][0], 0.1)
    for key in ("final_distance_to_estimate", "final_distance_to_true_fixed_point", "steady_abs_u"):
        assert np.isnan(metrics[key][1]), key
    # one learner of all six starts: the pooled figures
    pooled = closed_loop_metrics(_loop(final_state, final_input, reward_sum, transitions), D, None)
    np.testing.assert_allclose(pooled["capture_fraction"], [2 / 6])
    np.testing.assert_allclose(pooled["mean_reward"], [-66.0 / 64])


def test_closed_loop_metrics_without_ground_truth():
    metrics = closed_loop_metrics(_loop([[1.0, 0.0]], [[0.0]], [0.0], [1]), D, None)
    assert "final_distance_to_true_fixed_point" not in metrics
    np.testing.assert_array_equal(metrics["capture_fraction"], [1.0])


def test_closed_loop_metrics_without_rewards_has_no_mean_reward():
    metrics = closed_loop_metrics(_loop([[1.0, 0.0], [9.0, 9.0]], [[0.1], [0.0]]), D, None)
    assert "mean_reward" not in metrics
    np.testing.assert_array_equal(metrics["capture_fraction"], [0.5])
    np.testing.assert_allclose(metrics["steady_abs_u"], [0.1])


def test_mean_reward_without_transitions_is_nan():
    metrics = closed_loop_metrics(_loop([[9.0, 9.0]], [[0.0]], [0.0], [0]), D, None)
    assert np.isnan(metrics["mean_reward"][0])
