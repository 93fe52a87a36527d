"""Fixed-point estimation (Eq. 2-3) and the region D with its transform phi (Eq. 4-5, Eq. 18)."""
from __future__ import annotations

import numpy as np
import pytest

from chaos_naf.paper.region import (BoxRegion, cluster_states, collect_near_fixed_states,
                              estimate_fixed_points)
from chaos_naf.paper.systems import ControlledMap, GumowskiMira

from conftest import PAPER_ESTIMATE, TRUE_FIXED_POINT


class _Opaque(ControlledMap):
    """The same map seen only through step(): forces the generic (non-fast) path of Eq. (2)."""

    state_dim, input_dim = 2, 1

    def __init__(self):
        self.inner = GumowskiMira()

    def _step(self, x, u):
        return self.inner._step(x, u)


# ------------------------------------------------------------------------------- the estimate
def test_paper_estimate_with_default_settings(paper_estimate):
    x_hat = paper_estimate.fixed_point
    assert np.abs(x_hat - PAPER_ESTIMATE).max() < 0.01, x_hat
    assert np.abs(x_hat - TRUE_FIXED_POINT).max() < 0.01, x_hat
    assert 200 <= len(paper_estimate.samples) <= 3000
    assert paper_estimate.n_observed == 20000 * 4000
    # one cluster around (1, 0) holds nearly all kept states; (0, 0) lies off the attractor
    assert paper_estimate.cluster_sizes[0] >= 0.9 * len(paper_estimate.samples)
    assert paper_estimate.cluster_sizes.sum() == len(paper_estimate.samples)
    np.testing.assert_allclose(paper_estimate.cluster_means[0], x_hat)


def test_estimate_is_the_mean_of_its_cluster(paper_estimate):
    """Eq. (3): x_hat_f is the plain mean of the kept states of its cluster."""
    labels, samples = paper_estimate.cluster_labels, paper_estimate.samples
    np.testing.assert_allclose(paper_estimate.fixed_point, samples[labels == 0].mean(axis=0), atol=1e-12)


def test_kept_states_satisfy_eq_2(gm, paper_estimate):
    """Every kept state moves less than eps = 0.02 in the l_1 norm under u = 0."""
    samples = paper_estimate.samples
    moved = np.abs(gm.step(samples) - samples).sum(axis=1)
    assert np.all(moved < 0.02 + 1e-12)


def test_estimate_is_reproducible(gm):
    a = estimate_fixed_points(gm, n_initial=2000, n_steps=2000, seed=3)
    b = estimate_fixed_points(gm, n_initial=2000, n_steps=2000, seed=3)
    assert len(a.samples) > 0
    np.testing.assert_array_equal(a.samples, b.samples)


def test_fast_l1_path_agrees_with_generic_path_statistically(gm):
    """The in-place l_1 iteration keeps the same kind of states as the plain step() loop.

    The two differ in rounding, which the chaotic map amplifies, so states are not identical."""
    kw = dict(n_initial=4000, n_steps=2000, eps=0.02, p=1, init_low=(-3, -3), init_high=(3, 3))
    fast = collect_near_fixed_states(gm, rng=np.random.default_rng(5), **kw)
    slow = collect_near_fixed_states(_Opaque(), rng=np.random.default_rng(5), **kw)
    assert len(fast) > 40 and len(slow) > 40  # 90 and 80 when written
    assert abs(len(fast) - len(slow)) < 0.5 * max(len(fast), len(slow))
    assert np.abs(fast.mean(axis=0) - TRUE_FIXED_POINT).max() < 0.03
    assert np.abs(slow.mean(axis=0) - TRUE_FIXED_POINT).max() < 0.03
    # the first steps agree to rounding: with a single step, both keep exactly the same states
    kw1 = dict(kw, n_initial=50000, n_steps=1, eps=0.1)  # ~80 kept states
    np.testing.assert_allclose(collect_near_fixed_states(gm, rng=np.random.default_rng(6), **kw1),
                               collect_near_fixed_states(_Opaque(), rng=np.random.default_rng(6), **kw1))


@pytest.mark.parametrize("p", [1, 2, np.inf, "inf"])
def test_norms_1_2_inf_accepted(gm, p):
    rng = np.random.default_rng(0)
    kept = collect_near_fixed_states(gm, n_initial=300, n_steps=300, eps=0.02, p=p, rng=rng,
                                     init_low=(-3, -3), init_high=(3, 3))
    assert kept.ndim == 2 and kept.shape[1] == 2
    if len(kept):
        norm = {1: 1, 2: 2}.get(p, np.inf)
        assert np.all(np.linalg.norm(gm.step(kept) - kept, ord=norm, axis=1) < 0.02 + 1e-12)


def test_larger_norm_order_keeps_more_states(gm):
    """||.||_inf <= ||.||_2 <= ||.||_1, so with the same data and eps the kept sets are nested."""
    counts = []
    for p in (1, 2, np.inf):
        kept = collect_near_fixed_states(_Opaque(), n_initial=1000, n_steps=300, eps=0.1, p=p,
                                         rng=np.random.default_rng(9), init_low=(-3, -3), init_high=(3, 3))
        counts.append(len(kept))
    assert 20 < counts[0] < counts[1] < counts[2], counts  # 84, 113, 129 when written


@pytest.mark.parametrize("p", [3, 0, -1, "l1", None])
def test_other_norms_rejected(gm, p):
    with pytest.raises(ValueError, match="p must be 1, 2 or inf"):
        estimate_fixed_points(gm, n_initial=10, n_steps=10, p=p)


@pytest.mark.parametrize("eps", [0.0, -0.02, np.nan, np.inf])
def test_non_positive_eps_rejected(gm, eps):
    with pytest.raises(ValueError, match="eps must be a positive number"):
        estimate_fixed_points(gm, n_initial=10, n_steps=10, eps=eps)


def test_no_kept_state_is_a_clear_error(gm):
    with pytest.raises(ValueError, match="no state satisfied Eq. \\(2\\)"):
        estimate_fixed_points(gm, n_initial=5, n_steps=2, eps=1e-12)


# ------------------------------------------------------------------------------- clustering
def test_cluster_states_splits_two_blobs_bigger_first():
    rng = np.random.default_rng(0)
    small = rng.normal([0.0, 0.0], 0.01, (40, 2))
    big = rng.normal([1.0, 0.0], 0.01, (100, 2))
    samples = np.concatenate([small, big])  # the smaller blob first, so the order must be sorted
    labels, means, sizes = cluster_states(samples, link_distance=0.3)
    np.testing.assert_array_equal(sizes, [100, 40])
    np.testing.assert_allclose(means[0], big.mean(axis=0), atol=1e-12)
    np.testing.assert_allclose(means[1], small.mean(axis=0), atol=1e-12)
    np.testing.assert_array_equal(labels[:40], 1)
    np.testing.assert_array_equal(labels[40:], 0)


def test_cluster_single_sample_and_empty():
    labels, means, sizes = cluster_states(np.array([[1.0, 2.0]]), 0.3)
    np.testing.assert_array_equal(labels, [0])
    np.testing.assert_array_equal(means, [[1.0, 2.0]])
    np.testing.assert_array_equal(sizes, [1])
    with pytest.raises(ValueError):
        cluster_states(np.empty((0, 2)), 0.3)


def test_nearest_cluster():
    rng = np.random.default_rng(1)
    samples = np.concatenate([rng.normal([1, 0], 0.01, (30, 2)), rng.normal([0, 0], 0.01, (10, 2))])
    labels, means, sizes = cluster_states(samples, 0.3)
    from chaos_naf.paper.region import RegionEstimate
    est = RegionEstimate(samples, labels, means, sizes, 0)
    assert np.abs(est.nearest_cluster([0.1, 0.1]) - [0, 0]).max() < 0.02
    assert np.abs(est.fixed_point - [1, 0]).max() < 0.02


# ------------------------------------------------------------------------------- the region D
def test_box_around_paper_estimate_is_eq_18():
    D = BoxRegion.around([0.994, 0.001], 1)
    np.testing.assert_allclose(D.low, [-0.006, -0.999], atol=1e-12)
    np.testing.assert_allclose(D.high, [1.994, 1.001], atol=1e-12)
    np.testing.assert_allclose(D.center, [0.994, 0.001])
    np.testing.assert_allclose(D.half_width, [1.0, 1.0], atol=1e-12)
    assert D.dim == 2


def test_phi_inside_is_shift_by_estimate():
    D = BoxRegion.around([0.994, 0.001], 1)
    rng = np.random.default_rng(0)
    x = rng.uniform(D.low, D.high, (200, 2))
    s, inside = D.phi(x)
    assert inside.all()
    np.testing.assert_allclose(s, x - [0.994, 0.001], atol=1e-15)
    # Sec. IV: s = [x - 0.994, y - 0.001]; the paper's converged state x = (1, 0) is s = (0.006, -0.001)
    s, inside = D.phi(np.array([[1.0, 0.0]]))
    assert inside[0]
    np.testing.assert_allclose(s[0], [0.006, -0.001], atol=1e-15)


def test_phi_outside_flags_and_zeros():
    D = BoxRegion.around([0.994, 0.001], 1)
    x = np.array([[0.2, 1.8], [-0.1, 0.0], [2.0, 0.0], [1.0, -1.0], [1.0, 1.01], [-5.0, 9.0]])
    s, inside = D.phi(x)
    np.testing.assert_array_equal(inside, [False] * 6)
    np.testing.assert_array_equal(s, np.zeros_like(x))


def test_boundary_counts_inside():
    """D is closed (<= in Eq. 18): its corners and edges are inside, for any box."""
    rng = np.random.default_rng(0)
    for _ in range(500):
        D = BoxRegion.around(rng.uniform(-5, 5, 2), rng.uniform(0.01, 3))
        lo, hi = np.array(D.low), np.array(D.high)
        corners = np.array([[lo[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]], [hi[0], lo[1]]])
        edges = np.array([[lo[0], D.center[1]], [hi[0], D.center[1]], [D.center[0], lo[1]], [D.center[0], hi[1]]])
        assert D.contains(corners).all() and D.contains(edges).all(), D
        # and one ulp beyond is outside
        beyond = np.array([[np.nextafter(lo[0], -np.inf), lo[1]], [hi[0], np.nextafter(hi[1], np.inf)]])
        assert not D.contains(beyond).any(), D


def test_non_finite_states_are_outside():
    D = BoxRegion.around([0.994, 0.001], 1)
    x = np.array([[np.nan, 0.0], [1.0, np.nan], [np.inf, 0.0], [1.0, -np.inf], [1.0, 0.0]])
    s, inside = D.phi(x)
    np.testing.assert_array_equal(inside, [False, False, False, False, True])
    assert np.all(np.isfinite(s))


def test_contains_works_on_stacked_batches():
    D = BoxRegion.around([1.0, 0.0], 1)
    x = np.zeros((3, 4, 2)) + [1.0, 0.0]
    x[1, 2] = [5.0, 5.0]
    inside = D.contains(x)
    assert inside.shape == (3, 4)
    assert inside.sum() == 11 and not inside[1, 2]


@pytest.mark.parametrize("center, half", [([np.nan, 0.0], 1.0), ([1.0, 0.0], 0.0), ([1.0, 0.0], -1.0),
                                          ([1.0, 0.0], np.inf)])
def test_bad_region_rejected(center, half):
    with pytest.raises(ValueError):
        BoxRegion.around(center, half)


def test_region_dict_round_trip():
    D = BoxRegion.around([0.994, 0.001], 1)
    assert BoxRegion.from_dict(D.to_dict()) == D
    with pytest.raises(ValueError):
        BoxRegion.from_dict({"center": [1, 0]})
