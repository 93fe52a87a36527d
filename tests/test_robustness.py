"""Perturbed closed loops (chaos_naf.ours.robustness: drift, observation noise, saturation) and
re-learning on a changed plant (chaos_naf.ours.relearning, cached by chaos_naf.runs.cache)."""
from __future__ import annotations

import numpy as np
import pytest

from chaos_naf import Config, train
from chaos_naf.ours.bank import ControllerBank
from chaos_naf.ours.baselines import DelayedFeedbackController, OGYController, dlqr_gain, linearize
from chaos_naf.ours.relearning import relearn, relearn_arrays, relearning_plan
from chaos_naf.ours.robustness import NoisyObservation, SaturatedInput, drifted_map, perturbed_closed_loop
from chaos_naf.paper.controller import Controller
from chaos_naf.paper.evaluation import ControlLaw, SelectableControlLaw, closed_loop
from chaos_naf.paper.region import BoxRegion
from chaos_naf.paper.systems import ControlledMap, GumowskiMira
from chaos_naf.runs.cache import cached_relearn

from conftest import TINY

TARGET = np.array([1.0, 0.0])
REGION = BoxRegion.around(TARGET, 1.0)


class RecordingMap(ControlledMap):
    """A plant that remembers the states and inputs it was stepped with."""

    def __init__(self, plant):
        self.plant, self.state_dim, self.input_dim = plant, plant.state_dim, plant.input_dim
        self.states, self.inputs = [], []

    def _step(self, x, u):
        self.states.append(x.copy())
        self.inputs.append(u.copy())
        return self.plant.step(x, u)


class RecordingController:
    """u = -k (x - target) everywhere (large inputs), remembering the states it was shown."""

    stateful = False
    state_dim, input_dim = 2, 1

    def __init__(self, k=5.0):
        self.k, self.seen = k, []

    def reset(self, x0):
        pass

    def __call__(self, x):
        self.seen.append(np.array(x, copy=True))
        return -self.k * (x[:, :1] - TARGET[0])


@pytest.fixture(scope="module")
def gm():
    return GumowskiMira()


@pytest.fixture(scope="module")
def ogy(gm):
    return OGYController(dlqr_gain(*linearize(gm, TARGET)), TARGET, 0.05)


@pytest.fixture(scope="module")
def naf():
    rng = np.random.default_rng(3)
    widths = [2, 8, 8, 3]
    params = []
    for fan_in, fan_out in zip(widths[:-1], widths[1:]):
        params += [rng.uniform(-0.5, 0.5, (fan_in, fan_out)).astype(np.float32),
                   rng.uniform(-0.5, 0.5, fan_out).astype(np.float32)]
    return Controller(params, 2.0, REGION)


def starts(count=12, seed=0):
    return TARGET + np.random.default_rng(seed).uniform(-0.3, 0.3, (count, 2))


def assert_same(a, b):
    """Two closed loops (or dicts of their arrays) that measured the same, bitwise."""
    assert set(a) == set(b)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


# ------------------------------------------------------------------------------------ unperturbed
def test_no_noise_and_no_saturation_is_the_unperturbed_loop(gm, ogy, naf):
    x0 = starts()
    for controller, options in ((ogy, dict(settle_window=50)), (naf, {}), (ControllerBank([naf, naf]), {}),
                                (DelayedFeedbackController([4.0, 2.0], REGION), {})):
        batch = np.tile(x0, (2, 1)) if isinstance(controller, ControllerBank) else x0
        expected = closed_loop(gm, controller, batch, 300, target=TARGET, **options)
        got = perturbed_closed_loop(gm, controller, batch, 300, target=TARGET, **options)
        assert_same(expected, got)
        # zero noise through the wrapper draws but does not perturb: the same loop
        noisy = perturbed_closed_loop(gm, controller, batch, 300, target=TARGET, noise_sigma=0.0,
                                      rng=np.random.default_rng(0), **options)
        assert_same(expected, noisy)


def test_saturation_above_every_input_changes_nothing(gm, ogy):
    x0 = starts()
    expected = closed_loop(gm, ogy, x0, 300, target=TARGET, settle_window=50)
    assert_same(expected, perturbed_closed_loop(gm, ogy, x0, 300, target=TARGET, u_max=100.0, settle_window=50))


# ------------------------------------------------------------------------------------ saturation
@pytest.mark.parametrize("u_max", [0.5, 0.02])
def test_saturation_bounds_every_input_the_plant_receives(gm, u_max):
    plant = RecordingMap(gm)
    out = perturbed_closed_loop(plant, RecordingController(), starts(), 200, target=TARGET, u_max=u_max)
    inputs = np.concatenate(plant.inputs)
    assert np.abs(inputs).max() <= u_max and np.isclose(np.abs(inputs).max(), u_max)  # it did saturate
    assert np.all(out["final_abs_u"] <= u_max)
    assert np.all(out["effort"] <= 200 * u_max + 1e-12)


def test_the_wrappers_are_control_laws(ogy, naf):
    noisy = NoisyObservation(ogy, 1e-3, np.random.default_rng(0))
    for law, stateful in ((SaturatedInput(ogy, 1.0), False), (noisy, True),
                          (SaturatedInput(DelayedFeedbackController([4.0, 2.0], REGION), 1.0), True)):
        assert isinstance(law, ControlLaw) and law.stateful is stateful
        assert (law.state_dim, law.input_dim) == (2, 1)
    assert isinstance(SaturatedInput(ControllerBank([naf]), 1.0), SelectableControlLaw)


def test_saturated_bank_select_is_the_clipped_rows(naf):
    bank = SaturatedInput(ControllerBank([naf, naf]), 0.05)
    x = np.tile(starts(6), (2, 1))
    rows = np.array([1, 4, 7, 11])
    np.testing.assert_allclose(bank.select(rows, len(x))(x[rows]), bank(x)[rows], rtol=0, atol=1e-6)
    assert not bank.stateful


# ------------------------------------------------------------------------------------ noise
def test_controller_sees_noisy_states_while_the_plant_evolves_with_the_true_ones(gm):
    sigma, seed = 1e-3, 7
    plant, controller = RecordingMap(gm), RecordingController(k=0.5)
    perturbed_closed_loop(plant, controller, starts(), 50, target=TARGET, noise_sigma=sigma,
                          rng=np.random.default_rng(seed))
    draws = np.random.default_rng(seed)
    for true_state, seen in zip(plant.states, controller.seen):
        np.testing.assert_allclose(seen, true_state + sigma * draws.standard_normal(true_state.shape), rtol=0,
                                   atol=1e-15)
    # the plant's own path: x_{k+1} = F(x_k, u_k) with the true x_k
    for k in range(len(plant.states) - 1):
        np.testing.assert_array_equal(plant.states[k + 1], gm.step(plant.states[k], plant.inputs[k]))


def test_noise_is_reproducible_from_its_seed(gm, naf):
    x0 = starts()
    runs = [perturbed_closed_loop(gm, naf, x0, 300, target=TARGET, noise_sigma=1e-2, rng=np.random.default_rng(s))
            for s in (5, 5, 6)]
    assert_same(runs[0], runs[1])
    assert not np.array_equal(runs[0]["final_state"], runs[2]["final_state"])


def test_noisy_delayed_feedback_is_reset_and_sees_noisy_past(gm):
    controller = NoisyObservation(DelayedFeedbackController([4.0, 2.0], REGION), 1e-3, np.random.default_rng(0))
    x0 = starts(4)
    controller.reset(x0)
    u = controller(x0)
    assert np.all(u != 0)  # the noisy x_0 differs from the reset's x_{-1} = x_0
    assert controller.stateful


# ------------------------------------------------------------------------------------ drift
def test_drifted_map_scales_b_and_eta_and_keeps_the_fixed_point(gm):
    drifted = drifted_map(gm, b_change=0.05, eta_change=-0.02)
    assert drifted.b == pytest.approx(gm.b * 1.05) and drifted.eta == pytest.approx(gm.eta * 0.98)
    assert drifted.input_gain == gm.input_gain
    np.testing.assert_allclose(drifted.step(TARGET), [TARGET], atol=1e-15)
    assert drifted_map(gm).parameters() == gm.parameters()


# ------------------------------------------------------------------------------------ arguments
def test_bad_arguments_raise(gm, ogy):
    x0 = starts(2)
    with pytest.raises(ValueError, match="needs rng"):
        perturbed_closed_loop(gm, ogy, x0, 10, target=TARGET, noise_sigma=1e-3)
    with pytest.raises(ValueError, match="settle_window"):
        perturbed_closed_loop(gm, ogy, x0, 10, target=TARGET, noise_sigma=1e-3, rng=np.random.default_rng(0),
                              settle_window=5)
    for sigma in (-1e-3, np.nan, np.inf, "a"):
        with pytest.raises(ValueError, match="noise_sigma"):
            perturbed_closed_loop(gm, ogy, x0, 10, target=TARGET, noise_sigma=sigma, rng=np.random.default_rng(0))
    for u_max in (0.0, -1.0, np.inf, "a"):
        with pytest.raises(ValueError, match="u_max"):
            perturbed_closed_loop(gm, ogy, x0, 10, target=TARGET, u_max=u_max)
    with pytest.raises(ValueError, match="Generator"):
        NoisyObservation(ogy, 1e-3, np.random.RandomState(0))
    with pytest.raises(ValueError, match="sigma"):
        NoisyObservation(ogy, -1.0, np.random.default_rng(0))
    with pytest.raises(ValueError, match="GumowskiMira"):
        drifted_map(RecordingMap(gm), 0.05)
    for change in (-1.0, -2.0, np.nan, "x"):
        with pytest.raises(ValueError, match="eta_change"):
            drifted_map(gm, eta_change=change)


# ------------------------------------------------------------------------------------ re-learning
@pytest.fixture(scope="module")
def tiny_runs():
    """Tiny trained runs of both methods (a few seconds)."""
    tiny = dict(TINY, probe_steps=300, self_check_runs=2)
    return {method: train(Config.for_method(method, **tiny), [0, 1, 2], progress=False)
            for method in ("paper", "bias-removal")}


def test_relearn_stages_cache_and_stage_zero(tiny_runs, tmp_path):
    for method, result in tiny_runs.items():
        plant = drifted_map(result.task.system, 0.05, 0.05)
        stages = cached_relearn(result, [2, 0], plant, 2, seed_offset=1000, cache_dir=tmp_path)
        assert [s.behaviours for s in stages] == [0, 1, 2]
        assert all(len(s.controllers) == 2 for s in stages)
        again = cached_relearn(result, [2, 0], plant, 2, seed_offset=1000, cache_dir=tmp_path)  # from the cache
        uncached = relearn(result, [2, 0], plant, 2, seed_offset=1000)                         # computed again
        x = np.array([[1.0, 0.0], [0.8, 0.3]])
        for a, b, c in zip(stages, again, uncached):
            assert a.region == b.region == c.region
            for ca, cb, cc in zip(a.controllers, b.controllers, c.controllers):
                np.testing.assert_array_equal(ca.inputs(x), cb.inputs(x))
                np.testing.assert_array_equal(ca.inputs(x), cc.inputs(x))
        # stage 0 holds the trained weights of the selected rows, in order
        s = np.array([[0.01, -0.02]])
        trained = Controller.from_training(result, 2)
        stage0 = stages[0].controllers[0]
        np.testing.assert_allclose(stage0.policy(s) + stage0.bias, trained.policy(s) + trained.bias, atol=1e-6)
        assert (stages[1].fixed_point_estimates is not None) == (method == "bias-removal")
    assert len(list(tmp_path.glob("relearn-*.npz"))) == 2


def test_relearning_stages_evaluate_in_the_methods_precision(tiny_runs, tmp_path):
    # a stage's controllers are the method's: float32 for the paper, the bias removal's
    # probe_precision (float64 in the book) for it, from the cache as when computed
    float64 = train(Config.for_method("bias-removal", **dict(TINY, probe_steps=300, self_check_runs=2,
                                                             probe_precision="float64")), [0, 1], progress=False)
    for result in (tiny_runs["paper"], tiny_runs["bias-removal"], float64):
        expected = Controller.from_training(result, 0).precision
        plant = drifted_map(result.task.system, 0.05, 0.05)
        for cache_dir in (tmp_path, tmp_path, None):          # computed and stored, read, uncached
            stages = cached_relearn(result, [0], plant, 1, seed_offset=1000, cache_dir=cache_dir)
            assert [c.precision for s in stages for c in s.controllers] == [expected, expected]
    assert Controller.from_training(float64, 0).precision == "float64"


def test_each_relearning_stage_is_its_own_run_of_m_behaviours(tiny_runs):
    # The stages are snapshots of one continuing run; the oracle is the definition: the method run
    # for m behaviours from the trained weights (restarts and retraining off), bitwise.
    for method, result in tiny_runs.items():
        plan = relearning_plan(result, [2, 0], drifted_map(result.task.system, 0.05, 0.05), 2, seed_offset=1000)
        arrays = relearn_arrays(plan)
        for m in (1, 2):
            own = train(plan.config.replace(behaviours=m), plan.seeds, initial_params=plan.initial, progress=False)
            for k, p in enumerate(own.network.params):
                np.testing.assert_array_equal(arrays[f"{m}/param/{k}"], p.detach().numpy())
            for name in ("bias", "fixed_point_estimates", "self_check_passed"):
                assert (f"{m}/{name}" in arrays) == (getattr(own, name, None) is not None)
                if f"{m}/{name}" in arrays:
                    np.testing.assert_array_equal(arrays[f"{m}/{name}"], np.asarray(getattr(own, name)))
        assert ("2/bias" in arrays) == (method == "bias-removal")


def test_relearn_rejects_bad_arguments(tiny_runs):
    result = tiny_runs["paper"]
    with pytest.raises(ValueError, match="rows"):
        relearn(result, [0, 0], result.task.system, 1, seed_offset=1)
    with pytest.raises(ValueError, match="rows"):
        relearn(result, [3], result.task.system, 1, seed_offset=1)
    with pytest.raises(ValueError, match="behaviours"):
        relearn(result, [0], result.task.system, 0, seed_offset=1)
    with pytest.raises(ValueError, match="input gain"):
        relearn(result, [0], GumowskiMira(input_gain=0.2), 1, seed_offset=1)
    with pytest.raises(ValueError, match="rows"):
        cached_relearn(result, [0, 0], result.task.system, 1, seed_offset=1, cache_dir=None)
