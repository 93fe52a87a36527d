"""The discrete Ornstein-Uhlenbeck exploration noise (Eq. 14, Sec. IV)."""
from __future__ import annotations

import numpy as np
import pytest

from chaos_naf.paper.noise import ou_paths


def gens(*seeds):
    return [np.random.default_rng(s) for s in seeds]


def test_shape_and_start_at_zero():
    path = ou_paths(gens(0, 1, 2), 500, 2, 0.15, 0.2)
    assert path.shape == (500, 3, 2)
    np.testing.assert_array_equal(path[0], 0.0)


@pytest.mark.parametrize("theta, sigma", [(0.15, 0.2), (0.15, 0.5), (1.0, 0.3), (0.01, 1.0)])
def test_follows_the_recursion_exactly(theta, sigma):
    """delta_0 = 0 and delta_{k+1} = (1 - theta) delta_k + sigma xi_k with xi_k from each learner's generator."""
    seeds = (3, 4)
    steps, dim = 1000, 2
    path = ou_paths(gens(*seeds), steps, dim, theta, sigma)
    for e, seed in enumerate(seeds):
        xi = np.random.default_rng(seed).standard_normal((steps, dim))
        delta = np.zeros((steps, dim))
        for k in range(steps - 1):
            delta[k + 1] = (1 - theta) * delta[k] + sigma * xi[k]
        np.testing.assert_allclose(path[:, e], delta, rtol=1e-10, atol=1e-12)


def test_long_run_standard_deviation():
    theta, sigma = 0.15, 0.3
    path = ou_paths(gens(0), 200_000, 1, theta, sigma)[1000:, 0, 0]
    expected = sigma / np.sqrt(1 - (1 - theta) ** 2)  # 0.5695...
    assert abs(path.std() / expected - 1) < 0.05
    assert abs(path.mean()) < 0.05
    # lag-1 autocorrelation of the AR(1) process is 1 - theta
    lag1 = np.corrcoef(path[:-1], path[1:])[0, 1]
    assert abs(lag1 - (1 - theta)) < 0.01


def test_zero_sigma_is_no_noise():
    np.testing.assert_array_equal(ou_paths(gens(0), 100, 1, 0.15, 0.0), 0.0)


def test_each_learner_depends_only_on_its_generator():
    alone = ou_paths(gens(7), 300, 1, 0.15, 0.2)
    together = ou_paths(gens(5, 7, 9), 300, 1, 0.15, 0.2)
    np.testing.assert_array_equal(together[:, 1], alone[:, 0])
    assert not np.allclose(together[:, 0], together[:, 2])


def test_consumes_generator_reproducibly():
    g1, g2 = np.random.default_rng(1), np.random.default_rng(1)
    a = ou_paths([g1], 50, 1, 0.15, 0.2)
    b = ou_paths([g2], 50, 1, 0.15, 0.2)
    np.testing.assert_array_equal(a, b)
    # a second call continues the stream: a different path
    assert not np.allclose(ou_paths([g1], 50, 1, 0.15, 0.2), a)


@pytest.mark.parametrize("theta", [0.0, -0.1, 1.5, np.nan])
def test_bad_theta_rejected(theta):
    with pytest.raises(ValueError, match="theta"):
        ou_paths(gens(0), 10, 1, theta, 0.2)


@pytest.mark.parametrize("sigma", [-0.1, np.nan, np.inf])
def test_bad_sigma_rejected(sigma):
    with pytest.raises(ValueError, match="sigma"):
        ou_paths(gens(0), 10, 1, 0.15, sigma)
