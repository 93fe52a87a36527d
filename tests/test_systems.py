"""The controlled Gumowski-Mira map of Eq. (15)-(17)."""
from __future__ import annotations

import numpy as np
import pytest

from chaos_naf.paper.systems import GumowskiMira


def f1_paper(x, eta=-0.8):
    """Eq. (17) exactly as printed: eta x + 2 (1 - eta) x^2 / (1 + x^2)."""
    return eta * x + 2.0 * (1.0 - eta) * x ** 2 / (1.0 + x ** 2)


def step_paper(x, y, u, b=0.008, eta=-0.8):
    """Eq. (15)-(16) exactly as printed (independent of the package's rearranged arithmetic)."""
    x_next = y + b * (1.0 - 0.05 * y ** 2) * y + f1_paper(x, eta) + 0.1 * u
    return x_next, -x + f1_paper(x_next, eta)


def test_paper_parameters(gm):
    assert (gm.b, gm.eta, gm.input_gain) == (0.008, -0.8, 0.1)
    assert (gm.state_dim, gm.input_dim) == (2, 1)
    assert gm.parameters() == {"b": 0.008, "eta": -0.8, "input_gain": 0.1}


def test_f1_by_hand(gm):
    # f1(0.5) = -0.8 * 0.5 + 3.6 * 0.25 / 1.25 = -0.4 + 0.72 = 0.32
    assert gm.f1(0.5) == pytest.approx(0.32, abs=1e-15)
    # f1(0) = 0 and f1(1) = -0.8 + 3.6 / 2 = 1: why (0, 0) and (1, 0) are fixed.
    assert gm.f1(0.0) == 0.0
    assert gm.f1(1.0) == pytest.approx(1.0, abs=1e-15)
    z = np.linspace(-4, 4, 101)
    np.testing.assert_allclose(gm.f1(z), f1_paper(z), rtol=1e-13, atol=1e-14)


def test_two_steps_by_hand(gm):
    # Step 1 from x = (0.5, 0.3), u = 0.7:
    #   x1 = 0.3 + 0.008 (1 - 0.05 * 0.09) 0.3 + f1(0.5) + 0.1 * 0.7
    #      = 0.3 + 0.0023892 + 0.32 + 0.07 = 0.6923892
    #   y1 = -0.5 + f1(0.6923892) = -0.5 + (-0.55391136 + 3.6 * 0.4794028.../1.4794028...)
    #      = 0.11267429902865...
    first = gm.step(np.array([[0.5, 0.3]]), np.array([[0.7]]))
    np.testing.assert_allclose(first, [[0.6923892, 0.11267429902865474]], rtol=0, atol=1e-14)
    # Step 2 with u = 0: x2 = y1 + b (1 - 0.05 y1^2) y1 + f1(x1), y2 = -x1 + f1(x2)
    second = gm.step(first)
    np.testing.assert_allclose(second, [[0.7262494202670188, -0.030276204282377234]], rtol=0, atol=1e-14)
    # and the printed equations give the same numbers
    np.testing.assert_allclose(first[0], step_paper(0.5, 0.3, 0.7), atol=1e-15)
    np.testing.assert_allclose(second[0], step_paper(*first[0], 0.0), atol=1e-15)


def test_step_matches_printed_equations_on_random_states(gm):
    rng = np.random.default_rng(1)
    x = rng.uniform(-5, 5, (500, 2))
    u = rng.uniform(-2, 2, (500, 1))
    expected = np.stack(step_paper(x[:, 0], x[:, 1], u[:, 0]), axis=1)
    np.testing.assert_allclose(gm.step(x, u), expected, rtol=1e-12, atol=1e-12)


def test_input_enters_x_with_gain_0_1_only(gm):
    x = np.array([[0.3, -0.7]])
    du = gm.step(x, [[1.0]])[0, 0] - gm.step(x, [[0.0]])[0, 0]
    assert du == pytest.approx(0.1, abs=1e-14)


def test_none_input_is_zero_input(gm):
    x = np.array([[0.2, 1.8], [-1.0, 0.5]])
    np.testing.assert_array_equal(gm.step(x), gm.step(x, np.zeros((2, 1))))


@pytest.mark.parametrize("b, eta", [(0.008, -0.8), (0.05, -0.5), (0.0, 0.3)])
def test_true_fixed_points_map_to_themselves(b, eta):
    system = GumowskiMira(b=b, eta=eta)
    points = system.true_fixed_points()
    np.testing.assert_array_equal(points, [[0.0, 0.0], [1.0, 0.0]])
    np.testing.assert_allclose(system.step(points), points, atol=1e-15)


def test_jacobian_at_fixed_point_has_eigenvalues_1_and_1_008(gm):
    J = gm.jacobian(np.array([1.0, 0.0]))
    np.testing.assert_allclose(J, [[1.0, 1.008], [0.0, 1.008]], atol=1e-14)
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(J).real), [1.0, 1.008], atol=1e-12)


@pytest.mark.parametrize("state", [(1.0, 0.0), (0.0, 0.0), (0.5, 0.3), (-1.3, 2.1), (2.5, -0.4)])
def test_jacobian_matches_finite_differences(gm, state):
    x = np.array(state, dtype=float)
    h = 1e-6
    numeric = np.empty((2, 2))
    for j in range(2):
        e = np.zeros(2)
        e[j] = h
        numeric[:, j] = (gm.step(x + e)[0] - gm.step(x - e)[0]) / (2 * h)
    np.testing.assert_allclose(gm.jacobian(x), numeric, rtol=1e-6, atol=1e-7)


def test_iterate_uncontrolled_agrees_with_repeated_step(gm):
    rng = np.random.default_rng(2)
    x0 = rng.uniform(-3, 3, (300, 2))
    seen = []

    def on_step(x, y, x_next, y_next):
        seen.append((np.stack([x, y], axis=1).copy(), np.stack([x_next, y_next], axis=1).copy()))

    steps = 12  # chaos amplifies rounding differences of the rearranged arithmetic: ~1e-11 by 10 steps
    gm.iterate_uncontrolled(x0[:, 0].copy(), x0[:, 1].copy(), steps, on_step)
    assert len(seen) == steps
    state = x0
    for k, (before, after) in enumerate(seen):
        np.testing.assert_allclose(before, state, rtol=0, atol=1e-9, err_msg=f"x_k at step {k}")
        state = gm.step(state)
        np.testing.assert_allclose(after, state, rtol=0, atol=1e-9, err_msg=f"x_k+1 at step {k}")
    # the first step agrees to rounding
    np.testing.assert_allclose(seen[0][1], gm.step(x0), rtol=0, atol=1e-14)


def test_vectorised_equals_per_state(gm):
    rng = np.random.default_rng(3)
    x = rng.uniform(-3, 3, (64, 2))
    u = rng.normal(size=(64, 1))
    batch = gm.step(x, u)
    for i in range(len(x)):
        np.testing.assert_array_equal(batch[i], gm.step(x[i], u[i])[0])
    # a single state of shape (n,) is a batch of one
    assert gm.step(x[0], u[0]).shape == (1, 2)


def test_step_does_not_modify_its_inputs(gm):
    x = np.array([[0.5, 0.3], [1.0, 0.0]])
    u = np.array([[0.7], [0.0]])
    x_copy, u_copy = x.copy(), u.copy()
    gm.step(x, u)
    np.testing.assert_array_equal(x, x_copy)
    np.testing.assert_array_equal(u, u_copy)


@pytest.mark.parametrize("bad", [np.zeros((4, 3)), np.zeros(3), np.zeros((2, 2, 2)), [[1.0]]])
def test_bad_state_shape_raises(gm, bad):
    with pytest.raises(ValueError, match=r"x must have shape \(N, 2\)"):
        gm.step(bad)


def test_bad_input_shape_raises(gm):
    with pytest.raises(ValueError):
        gm.step(np.zeros((4, 2)), np.zeros((3, 1)))


@pytest.mark.parametrize("name", ["b", "eta", "input_gain"])
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_parameters_raise(name, value):
    with pytest.raises(ValueError, match=f"{name} must be a finite number"):
        GumowskiMira(**{name: value})


def test_uncontrolled_orbit_is_chaotic_and_bounded(gm):
    """Sanity check of the attractor: bounded, not settling, visiting D around (1, 0)."""
    x = np.array([[0.2, 1.8]])
    orbit = []
    for _ in range(5000):
        x = gm.step(x)
        orbit.append(x[0])
    orbit = np.array(orbit)
    assert np.all(np.isfinite(orbit)) and np.abs(orbit).max() < 50
    assert orbit[-1000:].std(axis=0).min() > 0.5
    near = np.abs(orbit - [1.0, 0.0]).max(axis=1) <= 1
    assert 0 < near.mean() < 1


def test_only_the_papers_map_carries_the_fig7_start():
    from chaos_naf.ours.maps import Henon, Logistic

    np.testing.assert_array_equal(GumowskiMira().reference_start, [0.2, 1.8])
    assert not GumowskiMira.reference_start.flags.writeable
    assert Henon().reference_start is None and Logistic().reference_start is None
