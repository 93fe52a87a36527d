"""The dysts catalogue's maps as plants (chaos_naf.ours.catalogue) and their registry entries."""
import warnings

import numpy as np
import pytest

pytest.importorskip("dysts")

from chaos_naf import Henon
from chaos_naf.ours import catalogue, systems_registry as registry
from chaos_naf.ours.catalogue import MAP_NAMES, DystsMap
from chaos_naf.runs.catalogue_study import catalogue_row


def test_the_catalogue_is_dysts_maps():
    import inspect

    import dysts.base
    import dysts.maps

    classes = {name for name, cls in inspect.getmembers(dysts.maps, inspect.isclass)
               if issubclass(cls, dysts.base.DynMap) and cls is not dysts.base.DynMap}
    assert set(MAP_NAMES) == classes and len(MAP_NAMES) == 23
    assert set(catalogue.ACTUATORS) == set(MAP_NAMES)


@pytest.mark.parametrize("name", MAP_NAMES)
def test_every_map_adapts_and_steps(name):
    plant = DystsMap(name)
    settings = catalogue.map_settings(name)
    assert plant.name == f"dysts:{name}" and plant.compiled_form() is None and plant.input_dim == 1
    assert plant.input_gain == pytest.approx(catalogue.GAIN_PER_HALF_WIDTH * settings["region_half_width"])
    x = np.random.default_rng(0).uniform(settings["init_low"], settings["init_high"], (7, plant.state_dim))
    free, kicked = plant.step(x), plant.step(x, np.full((7, 1), 2.0))
    assert free.shape == (7, plant.state_dim) and np.all(np.isfinite(free))
    shift = kicked - free
    assert np.allclose(shift[:, plant.coordinate], 2.0 * plant.input_gain)
    assert np.all(np.delete(shift, plant.coordinate, axis=1) == 0)
    # each row steps as it would alone
    assert np.array_equal(plant.step(x[3:4]), free[3:4])


@pytest.mark.parametrize("name", ["Henon", "Ikeda", "Logistic", "Bogdanov", "Tinkerbell", "BlinkingVortexMap"])
def test_the_plant_is_dysts_rhs(name):
    plant, dysts_map = DystsMap(name), catalogue._dysts_map(name)
    x = catalogue.attractor(name, starts=4, burn_in=20, steps=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        expected = np.reshape(dysts_map.rhs(x), (-1, plant.state_dim))   # a 1-D map's rhs is (1, N)
    assert np.allclose(plant.step(x), expected, rtol=1e-12, atol=1e-12)


def test_henon_is_the_package_henon():
    x = np.random.default_rng(1).uniform(-1, 1, (5, 2))
    u = np.random.default_rng(2).normal(size=(5, 1))
    ours = Henon(input_gain=0.04)
    assert np.allclose(DystsMap("Henon", input_gain=0.04).step(x, u), ours.step(x, u), rtol=0, atol=1e-15)
    assert np.allclose(catalogue.true_fixed_points("Henon")[0], ours.true_fixed_points()[0], atol=1e-12)
    assert np.allclose(np.sort(catalogue.multipliers("Henon", ours.true_fixed_points()[0]).real),
                       np.sort(np.linalg.eigvals(ours.jacobian(ours.true_fixed_points()[0])).real), atol=1e-7)


@pytest.mark.parametrize("name", MAP_NAMES)
def test_newton_fixed_points_are_fixed(name):
    points = catalogue.true_fixed_points(name)
    plant = DystsMap(name)
    if name == "Hopalong":
        assert len(points) == 0      # x = a - x - 2 - sqrt|b x - 1 - c| sign(x - 1) has no solution
        return
    assert len(points) > 0
    residual = np.abs(plant.uncontrolled(points) - points).max(axis=1)
    assert np.all(residual <= 1e-10 * np.maximum(1.0, np.abs(points).max(axis=1)))
    assert catalogue.multipliers(name, points[0]).shape == (plant.state_dim,)


def test_the_registry_resolves_dysts_names():
    spec = registry.resolve("dysts:Ikeda")
    assert spec.name == "dysts:Ikeda" and spec.units == "D" and registry.resolve("dysts:Ikeda") is spec
    assert "dysts:Ikeda" not in registry.SYSTEMS
    settings = catalogue.map_settings("Ikeda")
    config = registry.default_config("dysts:Ikeda", "bias-removal")
    assert config.region_half_width == settings["region_half_width"] and config.eps == settings["eps"]
    assert config.behaviours == 8 and config.steps_per_behaviour == 1500 and config.probe_steps == 1000
    assert registry.default_config("dysts:Ikeda", "paper", behaviours=2).behaviours == 2
    with pytest.raises(ValueError, match="unknown dysts map"):
        registry.resolve("dysts:Lorenz")
    plant = spec.build()
    assert isinstance(plant, DystsMap) and plant.map_name == "Ikeda"
    again = registry.system_from_record({"name": plant.name, "parameters": plant.parameters()})
    assert again.parameters() == plant.parameters()


def test_a_short_training_runs_on_a_dysts_map():
    from chaos_naf import train

    config = registry.default_config("dysts:Henon", "paper", behaviours=1, steps_per_behaviour=200,
                                     observe_initial=100, observe_steps=200, final_eval_starts=4, eval_starts=2)
    learner_config, task = registry.build_task("dysts:Henon", config)
    assert task.system.name == "dysts:Henon-rescaled"
    result = train(learner_config, seeds=[0, 1], task=task, progress=False)
    assert result.final["capture_fraction"].shape == (2,)
    record = {"name": task.system.name, "parameters": task.system.parameters()}
    rebuilt = registry.system_from_record(record)
    x = np.zeros((1, 2))
    assert np.array_equal(rebuilt.step(x), task.system.step(x))


def test_a_row_without_training_measures_the_map_and_the_baselines():
    row = catalogue_row("Tent", train=False, cache_dir=None, n_starts=16)
    assert row["dimension"] == 1 and row["x_star"] == pytest.approx([1.9 / 2.9], abs=1e-12)
    assert abs(row["x_hat"][0] - row["x_star"][0]) < row["half_width"] and 0 < row["in_D"] < 1
    assert abs(row["largest_multiplier"] - 1.9) < 1e-6 and not row["area_preserving"]
    assert row["methods"]["OGY"]["exact"]["share"] > 0.9
    area = catalogue_row("Gingerbreadman", train=False, cache_dir=None, n_starts=4)
    assert area["x_hat"] is None and "area-preserving" in area["reason"]
