"""The reward of Eq. (6) with the paper's M1 = 0.08 I, M2 = 0.18, q = 20 (Eq. 19-21)."""
from __future__ import annotations

import numpy as np
import pytest

from chaos_naf.paper.reward import QuadraticReward


@pytest.fixture
def paper_reward():
    return QuadraticReward(0.08 * np.eye(2), 0.18, 20.0)


def test_by_hand(paper_reward):
    s = np.array([[0.1, -0.2], [0.0, 0.0], [0.5, 0.5], [-0.3, 0.4]])
    s_next = np.array([[0.4, 0.2], [0.0, 0.0], [0.5, 0.5], [-0.3, 0.1]])
    u = np.array([[0.5], [1.0], [0.0], [-2.0]])
    inside = np.array([True, True, True, True])
    r = paper_reward(s, u, s_next, inside)
    # ds = (0.3, 0.4): -0.08 (0.09 + 0.16) - 0.18 * 0.25 = -0.02 - 0.045 = -0.065
    # ds = 0, u = 1:   -0.18
    # ds = 0, u = 0:    0 (the best reward: a stationary state without input)
    # ds = (0, -0.3), u = -2: -0.08 * 0.09 - 0.18 * 4 = -0.0072 - 0.72 = -0.7272
    np.testing.assert_allclose(r, [-0.065, -0.18, 0.0, -0.7272], rtol=0, atol=1e-15)


def test_exit_gives_minus_q(paper_reward):
    s = np.array([[0.1, -0.2], [0.1, -0.2]])
    s_next = np.zeros((2, 2))  # phi's placeholder for s_out must not matter where s' = s_out
    u = np.array([[0.5], [0.5]])
    r = paper_reward(s, u, s_next, np.array([False, True]))
    np.testing.assert_allclose(r, [-20.0, -0.08 * 0.05 - 0.18 * 0.25], atol=1e-15)


def test_stationary_state_without_input_is_zero(paper_reward):
    s = np.random.default_rng(0).uniform(-1, 1, (10, 2))
    r = paper_reward(s, np.zeros((10, 1)), s, np.ones(10, bool))
    np.testing.assert_array_equal(r, np.zeros(10))


def test_non_diagonal_m1_is_the_quadratic_form():
    M1 = np.array([[0.3, 0.1], [0.1, 0.2]])
    M2 = np.array([[0.5, 0.0], [0.0, 2.0]])
    reward = QuadraticReward(M1, M2, 5.0)
    rng = np.random.default_rng(1)
    s, s_next, u = rng.normal(size=(20, 2)), rng.normal(size=(20, 2)), rng.normal(size=(20, 2))
    ds = s_next - s
    expected = -np.einsum("ni,ij,nj->n", ds, M1, ds) - np.einsum("ni,ij,nj->n", u, M2, u)
    np.testing.assert_allclose(reward(s, u, s_next, np.ones(20, bool)), expected, rtol=1e-12)


def test_reward_is_never_positive(paper_reward):
    rng = np.random.default_rng(2)
    s = rng.uniform(-1, 1, (10000, 2))
    s_next = rng.uniform(-1, 1, (10000, 2))
    u = rng.normal(0, 2, (10000, 1))
    inside = rng.random(10000) < 0.7
    r = paper_reward(s, u, s_next, inside)
    assert r.shape == (10000,)
    assert np.all(r <= 0)
    assert np.all(r[~inside] == -20.0)
    assert np.all(r[inside] > -20.0)  # moves within D cost less than leaving it (for |u| <= ~10)


def test_scalar_m2_accepted(paper_reward):
    assert paper_reward.M2.shape == (1, 1) and paper_reward.M2[0, 0] == 0.18
    assert paper_reward.M1.shape == (2, 2)


@pytest.mark.parametrize("M1", [np.diag([0.08, 0.0]), np.diag([0.08, -0.1]), np.array([[0.1, 0.2], [0.0, 0.1]]),
                                np.ones((2, 3)), [[1.0, 2.0], [2.0, 1.0]]])
def test_non_positive_definite_m1_rejected(M1):
    with pytest.raises(ValueError, match="M1 must be a symmetric positive definite"):
        QuadraticReward(M1, 0.18, 20.0)


@pytest.mark.parametrize("M2", [0.0, -0.18])
def test_non_positive_definite_m2_rejected(M2):
    with pytest.raises(ValueError, match="M2 must be a symmetric positive definite"):
        QuadraticReward(0.08 * np.eye(2), M2, 20.0)


@pytest.mark.parametrize("q", [0.0, -20.0, np.nan, np.inf])
def test_bad_q_rejected(q):
    with pytest.raises(ValueError, match="q must be a positive number"):
        QuadraticReward(0.08 * np.eye(2), 0.18, q)
