"""Property tests of the bias-removal method's two truth-free steps (chaos_naf.ours.forced_equilibria,
chaos_naf.ours.bias_removal):

* :func:`fixed_point_from_settled`, the fit of step 2, on settled points whose answer is known: the
  states lie on a line ``x(t) = x* + (t - t0) v`` (a random unit ``v`` and a random ``x*``), the inputs
  on a parabola ``u = a (t - t0)^2`` that only touches zero (the degenerate fixed point of the
  Gumowski–Mira map) or on a line ``u = a (t - t0)`` that crosses it, so the input vanishes at ``x*``;
  fewer than three distinct points give no estimate;
* :func:`self_check`, on a plant and a policy whose steady input is known in closed form.
"""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from chaos_naf import Config
from chaos_naf.ours.bias_removal import SELF_CHECK_MAX_INPUT, self_check
from chaos_naf.ours.forced_equilibria import fixed_point_from_settled
from chaos_naf.paper.region import BoxRegion
from chaos_naf.paper.reward import QuadraticReward
from chaos_naf.paper.systems import ControlledMap
from chaos_naf.paper.task import Task

EPS = np.finfo(float).eps


# --------------------------------------------------------------------------- the fit of step 2
@st.composite
def curves(draw, touching: bool):
    """(states (J, n), inputs (J, 1), x*, span, where the zero lies in units of the span)."""
    n = draw(st.integers(1, 3))
    J = draw(st.integers(3, 9))
    x_star = np.array(draw(st.lists(st.floats(-10, 10), min_size=n, max_size=n)))
    direction = np.array(draw(st.lists(st.floats(-1, 1), min_size=n, max_size=n)))
    assume(np.linalg.norm(direction) > 0.1)
    v = direction / np.linalg.norm(direction)
    span = 10.0 ** draw(st.floats(-4, 1))                          # from the re-probes' 1e-3 to 10
    jitter = np.array(draw(st.lists(st.floats(-0.3, 0.3), min_size=J, max_size=J)))
    t = span * (np.arange(J) + jitter) / (J - 1)       # distinct: neighbours >= 0.4 span / (J - 1) apart
    t = t[np.array(draw(st.permutations(range(J))))]   # in any order
    # Where the input vanishes, in units of the span from the first point: a crossing between or
    # near the probes (as the re-probes straddle the fixed point); a touching parabola anywhere
    # from well before to well after them (its vertex then lies outside the probes).
    where = draw(st.floats(-0.5, 1.5) if not touching else st.floats(-3.0, 4.0))
    t0 = t.min() + where * span
    a = draw(st.sampled_from([-1.0, 1.0])) * 10.0 ** draw(st.floats(-3, 3))
    tau = t - t0
    inputs = (a * tau ** 2 if touching else a * tau)[:, None]
    states = x_star + tau[:, None] * v
    return states, inputs, x_star, span, where


@settings(max_examples=300, deadline=None, database=None)
@given(curves(touching=False))
def test_a_crossing_curve_gives_the_state_where_the_input_vanishes(curve):
    """A simple root is well conditioned: the estimate is as good as the data's own rounding.

    The fit works in t normalised to a unit spread, where the three-column Vandermonde matrix of
    3-9 well separated points has a condition number below ~1e2, so the fitted coefficients and a
    simple root carry relative errors of ~1e2 eps; the states themselves are rounded to eps |x*|.
    1e-10 (|x*| + span + 1) leaves a margin of about 1e4 over both."""
    states, inputs, x_star, span, _ = curve
    estimate = fixed_point_from_settled(states, inputs)
    assert estimate is not None and estimate.shape == x_star.shape
    np.testing.assert_allclose(estimate, x_star, rtol=0, atol=1e-10 * (np.abs(x_star).max() + span + 1))


@settings(max_examples=300, deadline=None, database=None)
@given(curves(touching=True))
def test_a_touching_parabola_gives_its_vertex(curve):
    """A double root is ill conditioned: a relative perturbation d of the fitted coefficients
    moves it by ~sqrt(d) (the parabola's two roots split, or turn complex and the vertex is used).
    The data are perturbed by rounding the states to eps |x*|, i.e. d ~ eps (|x*| + span) / span
    in the normalised t, amplified by the fit's conditioning (<= ~1e2): the root moves by
    ~sqrt(1e2 eps (|x*| + span + 1) / span) in units of the span, times (1 + |where|) for a zero
    away from the probes. The tolerance is 10 times that, plus the crossing's tolerance: below
    1e-9 for the re-probes' spans of 1e-3 around |x*| ~ 1, well below the method's 1e-3 goal."""
    states, inputs, x_star, span, where = curve
    estimate = fixed_point_from_settled(states, inputs)
    assert estimate is not None
    scale = np.abs(x_star).max() + span + 1
    tolerance = 10 * np.sqrt(1e2 * EPS * scale / span) * span * (1 + abs(where)) + 1e-10 * scale
    np.testing.assert_allclose(estimate, x_star, rtol=0, atol=tolerance)


@settings(max_examples=100, deadline=None, database=None)
@given(n=st.integers(1, 3), J=st.integers(0, 2), seed=st.integers(0, 2 ** 32 - 1))
def test_fewer_than_three_points_give_no_estimate(n, J, seed):
    rng = np.random.default_rng(seed)
    assert fixed_point_from_settled(rng.normal(size=(J, n)), rng.normal(size=(J, 1))) is None


@settings(max_examples=200, deadline=None, database=None)
@given(n=st.integers(1, 3), distinct=st.integers(1, 2), copies=st.lists(st.integers(1, 4), min_size=2, max_size=2),
       seed=st.integers(0, 2 ** 32 - 1), scale=st.floats(-4, 1))
def test_repeated_points_give_no_estimate(n, distinct, copies, seed, scale):
    """Probes that settled on one or two points, each several times: three or more rows but fewer
    than three distinct ones leave the quadratic undetermined."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(-10, 10, size=(1, n)) + 10.0 ** scale * rng.normal(size=(distinct, n))
    inputs = rng.normal(size=(distinct, 1))
    counts = copies[:distinct] if distinct == 2 else [max(3, copies[0])]
    assume(sum(counts) >= 3)
    rows = np.repeat(np.arange(distinct), counts)
    rows = rows[rng.permutation(len(rows))]
    assert fixed_point_from_settled(points[rows], inputs[rows]) is None


# --------------------------------------------------------------------------- the self-check
class LinearPlant(ControlledMap):
    """``x' = lam x + g u``: for lam > 1 the state leaves any box without input."""

    state_dim, input_dim = 1, 1

    def __init__(self, lam: float, g: float):
        self.lam, self.g = lam, g

    def _step(self, x, u):
        return self.lam * x + self.g * u


class LinearFeedbackNetwork:
    """A stand-in for the learners' network: learner i's policy is ``mu_i(s) = -k s + c_i``."""

    def __init__(self, k: float, c):
        self.k, self.c = k, np.asarray(c, dtype=float)
        self.n_learners = len(self.c)

    def act(self, s, precision="float32", learners=None):
        s = np.asarray(s, dtype=float)
        own = self.c if learners is None else self.c[learners]
        c = own[:, None] if s.ndim == 2 else own[:, None, None]
        return -self.k * s + c


REGION = BoxRegion.around([0.0], 1.0)


def checked_result(lam, g, k, c, bias, runs=3, steps=200, seeds=None):
    """A result of the bias-removal method as self_check reads it: starts uniform in [-0.5, 0.5]
    (inside D, no burn-in), the controller u = mu(s) - bias inside D and 0 outside."""
    config = Config.for_method("bias-removal", init_low=(-0.5,), init_high=(0.5,), start_burn_in=0,
                               steps_per_behaviour=steps, self_check_runs=runs)
    task = Task(LinearPlant(lam, g), REGION, QuadraticReward(np.eye(1), np.eye(1), 20.0), None)
    E = len(c)
    return SimpleNamespace(config=config, task=task, network=LinearFeedbackNetwork(k, c),
                           bias=np.asarray(bias, dtype=float).reshape(E, 1),
                           trained_seeds=list(range(E)) if seeds is None else list(seeds),
                           curve_curvature=None, curve_slope=None, certified_distance=None)


def steady_state(lam, g, k, offset):
    """The closed loop inside D, x' = (lam - g k) x + g d with d = c - bias, settles where
    x = g d / (1 - lam + g k), with the input u = -k x + d = d (1 - lam) / (1 - lam + g k)."""
    x = g * offset / (1 - lam + g * k)
    return x, -k * x + offset


def test_the_self_check_by_hand_at_its_limit():
    """lam = 1.5, g = k = 1: the loop contracts by 0.5 a step to x = 2 d with the input -d, so a
    learner passes exactly when |c - bias| < SELF_CHECK_MAX_INPUT (and its state stays in D)."""
    limit = SELF_CHECK_MAX_INPUT
    offsets = np.array([0.0, 0.999 * limit, -0.999 * limit, 1.001 * limit, -1.001 * limit, 0.3, 0.6])
    c = np.full(len(offsets), 0.25)
    result = checked_result(1.5, 1.0, 1.0, c, c - offsets)
    assert self_check(result).tolist() == [True, True, True, False, False, False, False]
    # x = 2 d: the offset 0.6 settles outside D, leaves it and diverges; 0.3 settles inside, with |u| 0.3
    assert steady_state(1.5, 1.0, 1.0, 0.6)[0] > 1 > steady_state(1.5, 1.0, 1.0, 0.3)[0]
    # the bias is what is checked: the same policies without their bias removed fail
    assert not self_check(checked_result(1.5, 1.0, 1.0, c, np.zeros(len(c)))).any()


@settings(max_examples=40, deadline=None, database=None)
@given(lam=st.floats(1.1, 2.5), g=st.floats(0.2, 2.0), contraction=st.floats(-0.8, 0.8),
       offsets=st.lists(st.floats(-0.05, 0.05), min_size=1, max_size=4), c=st.floats(-1.0, 1.0))
def test_the_self_check_passes_exactly_the_learners_whose_steady_input_is_small(lam, g, contraction, offsets, c):
    """Random unstable plants and stabilising gains k = (lam - contraction) / g: the verdict is
    |steady input| < SELF_CHECK_MAX_INPUT with the steady state in D (away from both limits)."""
    k = (lam - contraction) / g
    offsets = np.array(offsets)
    x, u = steady_state(lam, g, k, offsets)
    assume(np.all(np.abs(np.abs(u) - SELF_CHECK_MAX_INPUT) > 1e-6 * SELF_CHECK_MAX_INPUT))
    # |x| <= g 0.05 / (1 - contraction): at most 0.5, and 0.1 where the loop alternates
    # (contraction < 0), so from a start in [-0.5, 0.5] every state of the loop stays in D
    assert np.all(np.abs(x) <= 0.5 + 1e-12)
    c = np.full(len(offsets), c)
    result = checked_result(lam, g, k, c, c - offsets, steps=200)
    expected = np.abs(u) < SELF_CHECK_MAX_INPUT
    np.testing.assert_array_equal(self_check(result), expected)


def test_the_self_check_of_a_learner_does_not_depend_on_the_others():
    limit = SELF_CHECK_MAX_INPUT
    c = np.array([0.1, 0.2, -0.3])
    offsets = np.array([0.5 * limit, 2 * limit, -0.2 * limit])
    seeds = [11, 12, 13]
    together = self_check(checked_result(1.5, 1.0, 1.0, c, c - offsets, seeds=seeds))
    alone = [self_check(checked_result(1.5, 1.0, 1.0, c[i:i + 1], c[i:i + 1] - offsets[i:i + 1],
                                       seeds=seeds[i:i + 1]))[0] for i in range(3)]
    assert together.tolist() == alone == [True, False, True]
