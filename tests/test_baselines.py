"""Classical baselines (chaos_naf.ours.baselines, ours): linearisation, identification, LQR, OGY,
delayed feedback; banks of controllers (chaos_naf.ours.bank); their closed loop."""
from __future__ import annotations

import numpy as np
import pytest

from chaos_naf.ours.bank import ControllerBank, bank_over_starts
from chaos_naf.ours.baselines import (DelayedFeedbackController, OGYController, dfc_eigenvalues, dfc_rest_radius,
                                      dfc_spectral_radius, dlqr_gain, identify_affine_model, linearize)
from chaos_naf.paper.controller import Controller
from chaos_naf.paper.evaluation import ControlLaw, SelectableControlLaw, closed_loop
from chaos_naf.paper.region import BoxRegion
from chaos_naf.paper.systems import ControlledMap, GumowskiMira

from conftest import TRUE_FIXED_POINT


class LinearMap(ControlledMap):
    """``x' = A x + B u + d``: a test plant whose affine model is known exactly."""

    def __init__(self, A, B, d):
        self.A, self.B, self.d = np.asarray(A, float), np.asarray(B, float), np.asarray(d, float)
        self.state_dim, self.input_dim = self.B.shape

    def _step(self, x, u):
        return x @ self.A.T + u @ self.B.T + self.d


def _df1(gm: GumowskiMira, x: float) -> float:
    c = 2.0 * (1.0 - gm.eta)
    return gm.eta + 2.0 * c * x / (1.0 + x * x) ** 2


@pytest.fixture(scope="module")
def true_model():
    gm = GumowskiMira()
    A, B = linearize(gm, TRUE_FIXED_POINT)
    return gm, A, B


# ------------------------------------------------------------------------------------- models
def test_linearize_matches_the_jacobian_and_the_input_gain(true_model):
    gm, A, B = true_model
    np.testing.assert_allclose(A, gm.jacobian(TRUE_FIXED_POINT), atol=1e-7)
    np.testing.assert_allclose(B[:, 0], [0.1, 0.1 * _df1(gm, 1.0)], atol=1e-7)
    # the degenerate point: eigenvalues 1 and 1 + b
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(A).real), [1.0, 1.0 + gm.b], atol=1e-6)


def test_linearize_elsewhere_and_with_an_input():
    gm = GumowskiMira()
    point, u0 = np.array([0.3, -0.2]), 0.4
    A, B = linearize(gm, point, u0)
    x_next = gm.step(point[None, :], [[u0]])[0, 0]
    np.testing.assert_allclose(B[:, 0], [0.1, 0.1 * _df1(gm, x_next)], atol=1e-7)
    np.testing.assert_allclose(A[0], gm.jacobian(point)[0], atol=1e-7)  # row 1 does not depend on u


def test_identify_affine_model_is_exact_on_a_linear_map():
    A = np.array([[0.9, 0.3], [-0.2, 1.1]])
    B = np.array([[0.5], [-1.0]])
    d = np.array([0.05, -0.02])
    plant, center = LinearMap(A, B, d), np.array([1.0, 2.0])
    A_hat, B_hat, c_hat = identify_affine_model(plant, center, 0.1, 20, 0.05, np.random.default_rng(0))
    np.testing.assert_allclose(A_hat, A, atol=1e-10)
    np.testing.assert_allclose(B_hat, B, atol=1e-10)
    np.testing.assert_allclose(c_hat, A @ center + d - center, atol=1e-10)


def test_identified_model_near_the_gumowski_mira_point(true_model):
    gm, A, B = true_model
    A_hat, B_hat, _ = identify_affine_model(gm, TRUE_FIXED_POINT, 0.01, 50, 0.01, np.random.default_rng(1))
    assert np.abs(A_hat - A).max() < 0.01 and np.abs(B_hat - B).max() < 0.01


def test_dlqr_gain_stabilises_the_true_linearisation(true_model):
    _, A, B = true_model
    K = dlqr_gain(A, B)
    assert K.shape == (1, 2)
    assert np.abs(np.linalg.eigvals(A - B @ K)).max() < 1
    # Q and R change the gain but not stability
    K2 = dlqr_gain(A, B, Q=np.diag([10.0, 1.0]), R=0.1)
    assert not np.allclose(K, K2) and np.abs(np.linalg.eigvals(A - B @ K2)).max() < 1


def test_dlqr_gain_of_a_scalar_system():
    """x' = 2x + u, Q = R = 1: P = 2 + sqrt(5), K = 2P / (1 + P)."""
    K = dlqr_gain([[2.0]], [[1.0]])
    P = 2.0 + np.sqrt(5.0)
    np.testing.assert_allclose(K, [[2.0 * P / (1.0 + P)]], rtol=1e-10)


# --------------------------------------------------------------------------------- controllers
def test_ogy_true_model_brings_a_nearby_start_to_the_fixed_point(true_model):
    gm, A, B = true_model
    ogy = OGYController(dlqr_gain(A, B), TRUE_FIXED_POINT, radius=0.05)
    out = closed_loop(gm, ogy, [[1.02, 0.01], [0.99, -0.02]], 400, target=TRUE_FIXED_POINT)
    assert np.all(out["final_error"] < 1e-6)
    assert np.all(out["reached_step"] > 0) and np.all(out["final_abs_u"] < 1e-6)


def test_ogy_acts_only_near_its_target_and_clips():
    ogy = OGYController([[100.0, 0.0]], [1.0, 0.0], radius=0.05, u_max=2.0)
    u = ogy(np.array([[1.04, 0.0], [1.06, 0.0], [1.0, 0.0], [0.97, 0.0]]))
    np.testing.assert_allclose(u[:, 0], [-2.0, 0.0, 0.0, 2.0])


def test_delayed_feedback_law_region_and_reset():
    region = BoxRegion.around([1.0, 0.0], 1.0)
    dfc = DelayedFeedbackController([2.0, 1.0], region, u_max=10.0)
    x0 = np.array([[1.0, 0.0], [5.0, 0.0]])
    dfc.reset(x0)
    x1 = np.array([[1.1, 0.2], [5.1, 0.0]])
    u = dfc(x1)
    np.testing.assert_allclose(u[0], [2.0 * (-0.1) + 1.0 * (-0.2)])
    assert u[1, 0] == 0.0                      # outside D: no input
    np.testing.assert_allclose(dfc(x1)[0], [0.0])  # no change since the last step: no input
    fresh = DelayedFeedbackController([2.0, 1.0], region)
    np.testing.assert_allclose(fresh(x1), 0.0)  # without reset the first step has x_{k-1} = x_k


def test_dfc_cannot_move_the_eigenvalue_one(true_model):
    _, A, B = true_model
    grid = np.linspace(-30, 30, 25)
    radii = [dfc_spectral_radius(A, B, [k1, k2]) for k1 in grid for k2 in grid]
    assert min(radii) >= 1 - 1e-9
    # ... while on a flip-unstable scalar map it can stabilise (the function is not trivially >= 1)
    assert dfc_spectral_radius([[-1.5]], [[1.0]], [[-0.8]]) < 1


def test_bank_matches_its_members():
    rng = np.random.default_rng(0)
    region = BoxRegion.around([1.0, 0.0], 1.0)
    x = rng.uniform(-0.5, 2.5, size=(3 * 40, 2))
    blocks = x.reshape(3, 40, 2)
    ogys = [OGYController(rng.normal(size=(1, 2)), [1.0, 0.0], 0.3 + 0.2 * i) for i in range(3)]
    np.testing.assert_allclose(ControllerBank(ogys)(x), np.concatenate([c(b) for c, b in zip(ogys, blocks)]),
                               atol=1e-12)
    dfcs = [DelayedFeedbackController(rng.normal(size=2), region) for _ in range(3)]
    bank = ControllerBank(dfcs)
    bank.reset(x)
    for c, b in zip(dfcs, blocks):
        c.reset(b)
    y = x + 0.01
    np.testing.assert_allclose(bank(y), np.concatenate([c(b) for c, b in zip(dfcs, y.reshape(3, 40, 2))]))
    nafs = []
    for i in range(3):
        widths = [2, 8, 8, 3]
        params = []
        for a, b in zip(widths[:-1], widths[1:]):
            params += [rng.normal(size=(a, b)).astype(np.float32), rng.normal(size=b).astype(np.float32)]
        nafs.append(Controller(params, 2.0, region, bias=[0.1 * i]))
    bank = ControllerBank(nafs)
    expected = np.concatenate([c.inputs(b) for c, b in zip(nafs, blocks)])
    np.testing.assert_allclose(bank(x), expected, atol=1e-6)
    rows = np.array([0, 5, 41, 42, 119])
    np.testing.assert_allclose(bank.select(rows, len(x))(x[rows]), expected[rows], atol=1e-6)
    mixed = ControllerBank([nafs[0], ogys[0]])  # called member by member
    np.testing.assert_allclose(mixed(x[:80]), np.concatenate([nafs[0].inputs(x[:40]), ogys[0](x[40:80])]),
                               atol=1e-12)


# --------------------------------------------------------------------------------- closed loop
def test_closed_loop_counts_steps_effort_and_accepts_controllers_returning_n():
    plant = LinearMap([[0.5]], [[1.0]], [0.0])

    class Zero:  # returns shape (N,), as a Controller does for m = 1
        stateful, state_dim, input_dim = False, 1, 1

        def reset(self, x0):
            pass

        def __call__(self, x):
            return np.zeros(len(x))

    out = closed_loop(plant, Zero(), [[1.0], [0.0005]], 20, target=[0.0])
    # 0.5^k < 1e-3 first at k = 10; the second start is already there
    np.testing.assert_array_equal(out["reached_step"], [10, 0])
    np.testing.assert_allclose(out["final_error"], [0.5 ** 20, 0.0005 * 0.5 ** 20])
    assert np.all(out["effort"] == 0)
    const = OGYController([[0.0]], [0.0], radius=10.0)
    assert closed_loop(plant, const, [[1.0]], 5, target=[0.0])["effort"][0] == 0.0


def test_settle_window_agrees_with_the_exact_loop(true_model):
    gm, A, B = true_model
    ogy = OGYController(dlqr_gain(A, B), TRUE_FIXED_POINT, radius=0.05)
    starts = TRUE_FIXED_POINT + np.random.default_rng(2).uniform(-0.04, 0.04, size=(30, 2))
    exact = closed_loop(gm, ogy, starts, 1000, target=TRUE_FIXED_POINT)
    fast = closed_loop(gm, ogy, starts, 1000, target=TRUE_FIXED_POINT, settle_window=100)
    assert np.mean(fast["settled_step"] > 0) > 0.5   # the captured starts (a few escape and wander)
    np.testing.assert_array_equal(fast["reached_step"], exact["reached_step"])
    np.testing.assert_allclose(fast["final_error"], exact["final_error"], atol=1e-9)
    np.testing.assert_allclose(fast["effort"], exact["effort"], atol=1e-6)


def test_delayed_feedback_closed_loop_resets_and_converges(true_model):
    gm, _, _ = true_model
    region = BoxRegion.around(TRUE_FIXED_POINT, 1.0)
    dfc = DelayedFeedbackController([10.0, 0.0], region)
    # from above, the slow drift along the eigenvalue-1 direction points towards (1, 0) ...
    out = closed_loop(gm, dfc, [[1.01, 0.0], [0.99, 0.0]], 3000, target=TRUE_FIXED_POINT)
    assert out["final_error"][0] < 1e-3 and 0 < out["reached_step"][0] < 3000
    # ... and from below, away from it: the linearised loop's eigenvalue 1 is only marginal
    assert out["final_error"][1] > 0.1


# ---------------------------------------------------------------------------------- bad input
def test_bad_inputs_raise_value_error(true_model):
    gm, A, B = true_model
    rng = np.random.default_rng(0)
    region = BoxRegion.around(TRUE_FIXED_POINT, 1.0)
    ogy = OGYController(dlqr_gain(A, B), TRUE_FIXED_POINT, 0.05)

    class ThreeInputs:  # claims the plant's one input, answers three
        stateful, state_dim, input_dim = False, 2, 1

        def reset(self, x0):
            pass

        def __call__(self, x):
            return np.zeros((len(x), 3))

    bad_calls = [
        lambda: linearize(gm, [1.0, 0.0, 0.0]),
        lambda: linearize(gm, [np.nan, 0.0]),
        lambda: linearize(gm, [1.0, 0.0], h=0.0),
        lambda: identify_affine_model(gm, [1.0, 0.0], 0.05, 3, 0.05, rng),
        lambda: identify_affine_model(gm, [1.0, 0.0], -0.05, 50, 0.05, rng),
        lambda: identify_affine_model(gm, [1.0, 0.0], 0.05, 50, 0.0, rng),
        lambda: identify_affine_model(gm, [1.0, 0.0], 0.05, 50, 0.05, 0),
        lambda: dlqr_gain(A, np.ones((3, 1))),
        lambda: dlqr_gain(A, B, R=0.0),
        lambda: dlqr_gain(A, B, Q=-np.eye(2)),
        lambda: dlqr_gain(np.diag([2.0, 0.5]), [[0.0], [1.0]]),   # unstable mode not controllable
        lambda: dfc_spectral_radius(A, B, [1.0, 2.0, 3.0]),
        lambda: OGYController([[1.0, 2.0]], [1.0, 0.0], radius=0.0),
        lambda: OGYController([[1.0, 2.0]], [1.0, 0.0, 0.0], radius=0.1),
        lambda: OGYController([[np.inf, 2.0]], [1.0, 0.0], radius=0.1),
        lambda: ogy(np.ones((4, 3))),
        lambda: DelayedFeedbackController([1.0, 0.0], region, u_max=-1.0),
        lambda: DelayedFeedbackController([1.0, 0.0, 0.0], region),
        lambda: closed_loop(gm, ogy, [[1.0, 0.0]], 0, target=TRUE_FIXED_POINT),
        lambda: closed_loop(gm, ogy, [[1.0, 0.0, 0.0]], 10, target=TRUE_FIXED_POINT),
        lambda: closed_loop(gm, ogy, [[np.nan, 0.0]], 10, target=TRUE_FIXED_POINT),
        lambda: closed_loop(gm, ogy, [[1.0, 0.0]], 10, target=[1.0]),
        lambda: closed_loop(gm, ogy, [[1.0, 0.0]], 10, target=TRUE_FIXED_POINT, tolerance=0),
        lambda: closed_loop(gm, DelayedFeedbackController([1.0, 0.0], region), [[1.0, 0.0]], 10,
                            target=TRUE_FIXED_POINT, settle_window=5),
        lambda: closed_loop(gm, ThreeInputs(), [[1.0, 0.0]], 10, target=TRUE_FIXED_POINT),
        lambda: closed_loop(gm, lambda x: np.zeros((len(x), 1)), [[1.0, 0.0]], 10, target=TRUE_FIXED_POINT),
        lambda: closed_loop(gm, OGYController([[1.0]], [1.0], 0.1), [[1.0, 0.0]], 10, target=TRUE_FIXED_POINT),
        lambda: ControllerBank([]),
        lambda: ControllerBank([ogy])(np.ones((3, 3))),
        lambda: ControllerBank([ogy, ogy])(np.ones((3, 2))),
        lambda: ControllerBank([ogy, OGYController([[1.0, 0.0, 0.0]], [0.0, 0.0, 0.0], 1.0)]),
    ]
    for call in bad_calls:
        with pytest.raises(ValueError):
            call()


def test_dfc_rest_radius_drops_only_the_constant_mode(gm):
    A, B = linearize(gm, [1.0, 0.0])
    gain = [10.0, 4.0]                       # chapter 7's working gain
    values = dfc_eigenvalues(A, B, gain)
    assert values.shape == (4,) and np.min(np.abs(values - 1.0)) < 1e-9   # the constant mode stays at 1
    assert dfc_spectral_radius(A, B, gain) == pytest.approx(np.abs(values).max())
    assert dfc_rest_radius(A, B, gain) < 1.0 <= dfc_spectral_radius(A, B, gain)


# ---------------------------------------------------------------------------------- control laws
def test_every_controller_follows_the_control_law_protocol():
    region = BoxRegion.around(TRUE_FIXED_POINT, 1.0)
    ogy = OGYController([[1.0, 0.5]], TRUE_FIXED_POINT, 0.05)
    dfc = DelayedFeedbackController([1.0, 0.5], region)
    params = [np.zeros((2, 4), np.float32), np.zeros(4, np.float32), np.zeros((4, 3), np.float32),
              np.zeros(3, np.float32)]
    naf = Controller(params, 2.0, region)
    for law, stateful in ((ogy, False), (dfc, True), (naf, False), (ControllerBank([ogy, ogy]), False),
                          (ControllerBank([ogy, dfc]), True)):
        assert isinstance(law, ControlLaw), law
        assert law.stateful is stateful and (law.state_dim, law.input_dim) == (2, 1)
    assert isinstance(ControllerBank([ogy]), SelectableControlLaw)
    assert not isinstance(ogy, SelectableControlLaw) and not isinstance(naf, SelectableControlLaw)
    ogy.reset(np.zeros((3, 2)))            # stateless: nothing to forget
    naf.reset(np.zeros((3, 2)))


def test_bank_over_starts_is_every_member_alone(true_model):
    """One batched loop of a bank from the same starts: each member's rows are its own closed loop."""
    gm, A, B = true_model
    region = BoxRegion.around(TRUE_FIXED_POINT, 1.0)
    K = dlqr_gain(A, B)
    members = [OGYController(K, TRUE_FIXED_POINT, 0.05), OGYController(0.5 * K, TRUE_FIXED_POINT, 0.03)]
    x0 = TRUE_FIXED_POINT + np.random.default_rng(4).uniform(-0.03, 0.03, size=(6, 2))
    bank = bank_over_starts(gm, members, x0, 300, target=TRUE_FIXED_POINT)
    assert bank["final_state"].shape == (2, 6, 2) and bank["reached_step"].shape == (2, 6)
    for i, member in enumerate(members):
        alone = closed_loop(gm, member, x0, 300, target=TRUE_FIXED_POINT)
        for key, value in alone.items():
            np.testing.assert_allclose(bank[key][i], value, rtol=0, atol=1e-12, err_msg=f"member {i}: {key}")
    # with a stateful member the bank runs every step (no settle window) and resets each member
    dfcs = [DelayedFeedbackController([10.0, 4.0], region), DelayedFeedbackController([5.0, 2.0], region)]
    stateful = bank_over_starts(gm, dfcs, x0, 200, target=TRUE_FIXED_POINT, settle_window=50)
    assert np.all(stateful["settled_step"] == -1)
    for i, member in enumerate(dfcs):
        alone = closed_loop(gm, member, x0, 200, target=TRUE_FIXED_POINT)
        np.testing.assert_allclose(stateful["final_state"][i], alone.final_state, rtol=0, atol=1e-12)
        np.testing.assert_allclose(stateful["effort"][i], alone.effort, rtol=1e-12)
