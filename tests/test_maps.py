"""The Hénon and logistic maps and the rescaled plant (chaos_naf.ours.maps): ground truth,
region estimation and the unchanged pipeline."""
from __future__ import annotations

import numpy as np
import pytest

from chaos_naf import Config, train
from chaos_naf.ours.maps import Henon, Logistic, Rescaled
from chaos_naf.paper.region import estimate_fixed_points
from chaos_naf.paper.task import make_task
from chaos_naf.runs.cache import cache_key

from conftest import TINY

#: Starts inside each map's basin, and the region D of the book's chapter 8.
HENON_SETTINGS = dict(init_low=(-0.3, -0.1), init_high=(0.3, 0.1), region_half_width=0.2)
LOGISTIC_SETTINGS = dict(init_low=(0.1,), init_high=(0.9,), region_half_width=0.05)


def finite_difference_jacobian(system, x, h=1e-6):
    n = system.state_dim
    columns = [(system.step(x + h * e)[0] - system.step(x - h * e)[0]) / (2 * h) for e in np.eye(n)]
    return np.stack(columns, axis=1)


def test_henon_step_by_hand():
    # x' = 1 - 1.4 * 0.25 + 0.1 + 0.04 * 2 = 0.83, y' = 0.3 * 0.5 = 0.15
    np.testing.assert_allclose(Henon().step([[0.5, 0.1]], [[2.0]]), [[0.83, 0.15]], atol=1e-15)
    assert (Henon().state_dim, Henon().input_dim) == (2, 1)
    assert Henon().parameters() == {"a": 1.4, "b": 0.3, "input_gain": 0.04}


def test_logistic_step_by_hand():
    # x' = 3.9 * 0.5 * 0.5 - 0.02 = 0.955
    np.testing.assert_allclose(Logistic().step([[0.5]], [[-1.0]]), [[0.955]], atol=1e-15)
    assert (Logistic().state_dim, Logistic().input_dim) == (1, 1)
    assert Logistic().parameters() == {"r": 3.9, "input_gain": 0.02}


@pytest.mark.parametrize("system", [Henon(), Henon(a=1.2, b=-0.2), Logistic(), Logistic(r=2.5)],
                         ids=lambda s: f"{s.name}-{s.parameters()}")
def test_true_fixed_points_are_fixed(system):
    points = system.true_fixed_points()
    assert points.shape == (2, system.state_dim)
    np.testing.assert_allclose(system.step(points), points, atol=1e-14)


def test_henon_saddle_values():
    saddle = Henon().true_fixed_points()[0]
    np.testing.assert_allclose(saddle, [0.6314, 0.1894], atol=1e-4)
    eigenvalues = np.sort(np.linalg.eigvals(Henon().jacobian(saddle)).real)
    np.testing.assert_allclose(eigenvalues, [-1.924, 0.156], atol=1e-3)


def test_logistic_fixed_point_and_multiplier():
    system = Logistic()
    point = system.true_fixed_points()[1]
    assert point[0] == pytest.approx(1 - 1 / 3.9, abs=1e-15)
    assert system.jacobian(point)[0, 0] == pytest.approx(2 - 3.9, abs=1e-12)


@pytest.mark.parametrize("system, state", [(Henon(), (0.6, 0.2)), (Henon(), (-1.1, 0.35)),
                                           (Logistic(), (0.3,)), (Logistic(), (0.9,))])
def test_jacobian_matches_finite_differences(system, state):
    x = np.array(state)
    np.testing.assert_allclose(system.jacobian(x), finite_difference_jacobian(system, x), rtol=1e-7, atol=1e-8)


@pytest.mark.parametrize("make, name, value, message", [
    (Henon, "a", np.nan, "a must be a finite number"),
    (Henon, "b", np.inf, "b must be a finite number"),
    (Henon, "input_gain", -np.inf, "input_gain must be a finite number"),
    (Henon, "a", 0.0, "a must be positive"),
    (Logistic, "r", np.nan, "r must be a finite number"),
    (Logistic, "r", 4.5, r"r must lie in \(0, 4\]"),
    (Logistic, "r", 0.0, r"r must lie in \(0, 4\]"),
    (Logistic, "input_gain", np.inf, "input_gain must be a finite number"),
])
def test_bad_parameters_raise(make, name, value, message):
    with pytest.raises(ValueError, match=message):
        make(**{name: value})


@pytest.mark.parametrize("system, settings", [(Henon(), HENON_SETTINGS), (Logistic(), LOGISTIC_SETTINGS)],
                         ids=["henon", "logistic"])
def test_gain_keeps_kicked_orbits_in_the_basin(system, settings):
    """The input gain's promise (see the class docstrings): kicks of |u| = 7.5 (Hénon) or 8
    (logistic), the policy's bound plus the largest exploration noise, of random sign at every step
    inside D never throw the orbit out of the basin."""
    rng = np.random.default_rng(0)
    estimate = system.true_fixed_points()[0 if system.name == "henon" else 1]
    bound = 7.5 if system.name == "henon" else 8.0
    x = rng.uniform(settings["init_low"], settings["init_high"], size=(2000, system.state_dim))
    for _ in range(2000):
        inside = np.abs(x - estimate).max(axis=1) <= settings["region_half_width"]
        u = np.where(inside, rng.choice([-bound, bound], size=len(x)), 0.0)[:, None]
        x = system.step(x, u)
    assert np.all(np.isfinite(x))


@pytest.mark.parametrize("system, settings, tolerance", [(Henon(), HENON_SETTINGS, 0.01),
                                                         (Logistic(), LOGISTIC_SETTINGS, 0.002)],
                         ids=["henon", "logistic"])
def test_estimate_finds_the_unstable_fixed_point(system, settings, tolerance):
    """Sec. II from uncontrolled data only: the most populous cluster is the attractor's fixed point."""
    estimate = estimate_fixed_points(system, n_initial=500, n_steps=500, seed=0,
                                     init_low=settings["init_low"], init_high=settings["init_high"])
    truth = system.true_fixed_points()[0 if system.name == "henon" else 1]
    assert estimate.cluster_sizes[0] >= 50
    assert np.linalg.norm(estimate.fixed_point - truth) < tolerance


def tiny_config(settings, method="paper"):
    return Config.for_method(method, **{**TINY, "observe_initial": 300, "observe_steps": 300,
                                        "behaviours": 1, "retrain_attempts": 0, "probe_steps": 200},
                             **settings)


def test_tiny_training_on_the_logistic_map():
    """n = 1 through the unchanged trainer, both methods: finite results of the right shapes."""
    for method in ("paper", "bias-removal"):
        config = tiny_config(LOGISTIC_SETTINGS, method)
        result = train(config, [0, 1], task=make_task(config, system=Logistic()), progress=False)
        assert result.network.state_dim == 1
        assert abs(result.task.region.center[0] - (1 - 1 / 3.9)) < 0.002
        assert np.all(np.isfinite(result.history["learning_curve"]))
        assert np.all((result.final["capture_fraction"] >= 0) & (result.final["capture_fraction"] <= 1))
        assert np.all(np.isfinite(result.final["max_value"])) and np.all(result.final["max_P"] > 0)
    assert result.bias.shape == (2, 1) and result.self_check_passed.shape == (2,)


def test_tiny_training_on_the_henon_map():
    config = tiny_config(HENON_SETTINGS)
    result = train(config, [0, 1], task=make_task(config, system=Henon()), progress=False)
    assert np.all(np.isfinite(result.history["learning_curve"]))
    # The paper's Fig. 7 start is the Gumowski-Mira map's: the trainer does not run it here.
    assert "paper_start_final_state" not in result.final


def test_paper_start_diverges_under_henon():
    """Why the trainer runs the paper's start only on its own map: from (0.2, 1.8) the
    uncontrolled Hénon orbit escapes to infinity."""
    x = np.array([[0.2, 1.8]])
    with np.errstate(over="ignore", invalid="ignore"):
        for _ in range(20):
            x = Henon().step(x)
    assert not np.all(np.isfinite(x))


def test_rescaled_plant_is_the_same_plant_in_other_units():
    plant = Henon()
    scaled = Rescaled(plant, center=[0.6, 0.2], scale=0.3)
    rng = np.random.default_rng(4)
    z, u = rng.uniform(-1, 1, (50, 2)), rng.uniform(-2, 2, (50, 1))
    np.testing.assert_allclose(scaled.to_plant(scaled.step(z, u)), plant.step(scaled.to_plant(z), u), atol=1e-14)
    np.testing.assert_allclose(scaled.from_plant(scaled.to_plant(z)), z, atol=1e-14)
    np.testing.assert_allclose(scaled.step(scaled.true_fixed_points()), scaled.true_fixed_points(), atol=1e-13)
    assert (scaled.state_dim, scaled.input_dim, scaled.name) == (2, 1, "henon-rescaled")


def test_rescaled_parameters_name_the_plant_and_the_units():
    """They are part of the training cache's key: other units or another plant, another key."""
    parameters = Rescaled(Logistic(r=3.7), center=[0.7], scale=0.05).parameters()
    assert parameters == {"plant": "chaos_naf.ours.maps.Logistic", "plant_r": 3.7, "plant_input_gain": 0.02,
                          "center": [0.7], "scale": 0.05}
    config = tiny_config(LOGISTIC_SETTINGS)
    keys = {cache_key(config, [0], Rescaled(Logistic(), [0.7], scale)) for scale in (0.05, 0.1)}
    assert len(keys) == 2


@pytest.mark.parametrize("center, scale, message", [([0.7, 0.1], 0.05, "center must be 1 finite number"),
                                                    ([np.nan], 0.05, "center must be 1 finite number"),
                                                    ([0.7], 0.0, "scale must be a positive finite number"),
                                                    ([0.7], np.inf, "scale must be a positive finite number")])
def test_rescaled_bad_units_raise(center, scale, message):
    with pytest.raises(ValueError, match=message):
        Rescaled(Logistic(), center, scale)
