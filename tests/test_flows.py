"""The Rössler flow's controlled return map (chaos_naf.ours.flows): ours, not the paper's."""
from __future__ import annotations

import numpy as np
import pytest

from chaos_naf import Config
from chaos_naf.ours.flows import RosslerReturnMap
from chaos_naf.paper.algorithm import train
from chaos_naf.paper.task import make_task


@pytest.fixture(scope="module")
def rossler() -> RosslerReturnMap:
    return RosslerReturnMap()


@pytest.fixture(scope="module")
def fixed_point(rossler) -> np.ndarray:
    return rossler.true_fixed_points()[0]


def test_fixed_point_maps_to_itself(rossler, fixed_point):
    image = rossler.step(fixed_point)[0]
    np.testing.assert_allclose(image, fixed_point, rtol=0, atol=1e-8)
    # The period-1 orbit crosses the section's attractor band near x = -7.21, z = 0.0155.
    assert -7.3 < fixed_point[0] < -7.1 and 0.01 < fixed_point[1] < 0.02
    assert 5.5 < rossler.return_times(fixed_point)[0] < 6.5


def test_batched_step_equals_one_by_one(rossler, fixed_point):
    rng = np.random.default_rng(3)
    states = np.column_stack([rng.uniform(-9.0, -3.0, 6), rng.uniform(0.0, 0.05, 6)])
    states[0] = [1.5, 0.3]  # off the section (x > 0): read as a point of the plane y = 0
    inputs = rng.uniform(-2.0, 2.0, (6, 1))
    batched = rossler.step(states, inputs)
    one_by_one = np.concatenate([rossler.step(states[i], inputs[i]) for i in range(6)])
    # Shared step sizes make a state's image depend on its batch, at the tolerances' level only
    # (measured: a few rtol, the local errors stretched by the return).
    np.testing.assert_allclose(batched, one_by_one, rtol=30 * rossler.rtol, atol=30 * rossler.atol)
    assert np.all(batched[:, 0] < 0)


def test_vector_field_by_hand(rossler):
    # (x, y, z) = (1, 2, 3): (-y - z, x + a y, b + z (x - c)) = (-5, 1.4, 0.2 + 3 (1 - 5.7)) = (-5, 1.4, -13.9)
    np.testing.assert_allclose(rossler.vector_field(0.0, [1.0, 2.0, 3.0]), [-5.0, 1.4, -13.9], atol=1e-14)
    # Two points, one c each: the second, (2, 3, 4) with c = 6, gives (-7, 2.6, 0.2 + 4 (2 - 6)) = (-7, 2.6, -15.8).
    points = np.array([[1.0, 2.0], [2.0, 3.0], [3.0, 4.0]])
    np.testing.assert_allclose(rossler.vector_field(0.0, points, c=np.array([5.7, 6.0])),
                               [[-5.0, -7.0], [1.4, 2.6], [-13.9, -15.8]], atol=1e-14)


def test_crossing_on_the_section_downwards(rossler):
    start = np.array([-5.0, 0.02])
    times, orbit = rossler.return_trajectory(start, u=0.5, points=2000)
    crossing = rossler.step(start, [0.5])[0]
    np.testing.assert_allclose(orbit[-1, [0, 2]], crossing, atol=1e-7)
    assert abs(orbit[-1, 1]) < 1e-8                      # on y = 0
    velocity = rossler.vector_field(0.0, orbit[-1], c=rossler.c + rossler.input_gain * 0.5)
    assert velocity[1] < 0 and orbit[-1, 0] < 0          # crossed with dy/dt = x < 0
    # No earlier downward crossing: y stays below 0, then rises above it, then comes back once.
    y = orbit[1:-1, 1]
    downward = np.flatnonzero((y[:-1] > 0) & (y[1:] <= 0))
    assert downward.size == 0 and y.max() > 0
    assert times[-1] == pytest.approx(rossler.return_times(start, [[0.5]])[0])


def test_unstable_multiplier_of_the_period_one_orbit(rossler, fixed_point):
    multipliers = np.linalg.eigvals(rossler.jacobian(fixed_point))
    unstable = multipliers[np.argmax(np.abs(multipliers))]
    # Measured: -2.404 (a flip-unstable orbit); the other is below 1e-6, a strongly dissipative flow.
    assert unstable.real == pytest.approx(-2.404, abs=2e-3) and unstable.imag == 0
    assert np.abs(multipliers).min() < 1e-6


def test_the_input_moves_the_crossing(rossler, fixed_point):
    image = rossler.step(np.tile(fixed_point, (2, 1)), [[-0.1], [0.1]])
    sensitivity = (image[1] - image[0]) / 0.2
    assert sensitivity[0] == pytest.approx(-0.70, abs=0.02)


@pytest.mark.parametrize("kwargs, message", [
    (dict(a=float("nan")), "a must be a finite number"),
    (dict(c="5.7"), "c must be a finite number"),
    (dict(rtol=0.0), "rtol must be a number > 0; got 0.0"),
    (dict(atol=-1e-9), "atol must be a number > 0; got -1e-09"),
    (dict(method="LSODA"), "method must be one of RK23, RK45, DOP853; got 'LSODA'"),
    (dict(integration_chunk=float("inf")), "integration_chunk must be a finite number"),
])
def test_bad_parameters_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        RosslerReturnMap(**kwargs)


def test_bad_inputs_raise(rossler):
    with pytest.raises(ValueError, match="states must be finite"):
        rossler.step([[np.nan, 0.0]])
    with pytest.raises(ValueError, match="inputs must be finite"):
        rossler.step([[-5.0, 0.02]], [[np.inf]])
    with pytest.raises(ValueError, match=r"x must have shape \(N, 2\)"):
        rossler.step([[-5.0, 0.0, 0.02]])
    with pytest.raises(ValueError, match="x must be two finite numbers"):
        rossler.return_trajectory([-5.0, 0.0, 0.02])
    with pytest.raises(ValueError, match="points must be an integer >= 2; got 1"):
        rossler.return_trajectory([-5.0, 0.02], points=1)
    with pytest.raises(ValueError, match="h must be a number > 0; got 0.0"):
        rossler.jacobian([-5.0, 0.02], h=0.0)


def test_a_return_longer_than_allowed_raises():
    # A return on the attractor takes about 6 time units; allow 3, integrated in steps of 1.
    with pytest.raises(RuntimeError, match=r"1 state\(s\) did not return to the section within t = 3.0"):
        RosslerReturnMap(integration_chunk=1.0, max_return_time=3.0).step([[-5.0, 0.02]])


def test_parameters_name_the_dynamics(rossler):
    assert rossler.parameters() == {"a": 0.2, "b": 0.2, "c": 5.7, "input_gain": 0.2,
                                    "section": "y = 0, dy/dt < 0", "method": "DOP853", "rtol": 1e-7,
                                    "atol": 1e-10, "integration_chunk": 6.5, "max_return_time": 100.0}


def test_tiny_training_through_the_unchanged_trainer(rossler, fixed_point):
    config = Config(eps=0.05, observe_initial=50, observe_steps=20, init_low=(-9.0, 0.0), init_high=(-3.0, 0.05),
                    start_burn_in=3, region_half_width=0.4, steps_per_behaviour=15, update_interval=1,
                    behaviours=2, eval_starts=2, final_eval_starts=2, learning_starts=4, hidden=(8, 8))
    task = make_task(config, system=rossler)
    assert np.abs(np.asarray(task.region.center) - fixed_point).max() < 0.05
    result = train(config, [0, 1], task=task, progress=False)
    assert np.all(np.isfinite(result.history["capture_fraction"]))
    for key in ("capture_fraction", "max_value", "max_P"):
        assert np.all(np.isfinite(result.final[key])), key
