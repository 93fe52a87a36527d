"""Period-p orbits (chaos_naf.ours.periodic): Sec. II for F^p, the cycle's region, reward and
training, its bias removal, the baselines and the controller files."""
import logging

import numpy as np
import pytest

from chaos_naf.ours import periodic, systems_registry
from chaos_naf.ours.maps import Logistic
from chaos_naf.ours.methods import train
from chaos_naf.paper.controller import Controller
from chaos_naf.paper.evaluation import closed_loop
from chaos_naf.paper.reward import QuadraticReward


def _estimate(name, period):
    config = periodic.default_config(name, period)
    plant = systems_registry.resolve(name).build(config)
    task = periodic.make_cycle_task(plant, config, period)
    return plant, config, task


@pytest.fixture(scope="module")
def henon2():
    return _estimate("henon", 2)


@pytest.mark.parametrize("name, period", [("henon", 2), ("logistic", 2), ("logistic", 3)])
def test_orbit_estimate_matches_newton_and_is_in_the_maps_order(name, period):
    plant, config, task = _estimate(name, period)
    points = task.estimate.points
    truth = periodic.true_orbit(plant, points)
    assert points.shape == (period, plant.state_dim)
    # the true orbit, found from the estimate, is one of minimal period p near every estimated point
    assert np.abs(plant.step(truth[-1][None])[0] - truth[0]).max() < 1e-12
    assert np.abs(truth - points).max() < 0.2 * config.region_half_width
    for d in range(1, period):
        assert np.abs(truth[d] - truth[0]).max() > config.region_half_width
    # the order read from the data is the map's: F(x_hat_i) lies nearest to x_hat_{i+1}
    images = plant.step(points)
    nearest = np.linalg.norm(images[:, None] - points[None], axis=-1).argmin(axis=1)
    assert nearest.tolist() == [(i + 1) % period for i in range(period)]
    assert task.region.contains(truth).all()


def test_near_returns_of_a_divisor_are_left_out():
    plant = Logistic()
    samples, after = periodic.collect_near_returns(plant, 2, n_initial=300, n_steps=300, eps=0.02,
                                                   rng=np.random.default_rng(0), init_low=(0.1,), init_high=(0.9,))
    assert len(samples) > 0 and samples.shape == after.shape
    assert np.all(np.abs(plant.step(samples) - samples)[:, 0] >= 0.02)
    np.testing.assert_array_equal(plant.step(samples), after)


def test_the_gumowski_mira_data_hold_no_period_2_orbit():
    config = periodic.default_config("gumowski-mira", 2)
    with pytest.raises(ValueError, match="no uncontrolled state|no chain"):
        periodic.estimate_orbit(systems_registry.resolve("gumowski-mira").build(config), 2, n_initial=200,
                                n_steps=200, eps=config.eps, init_low=config.init_low, init_high=config.init_high,
                                link_distance=config.region_half_width)


def test_cycle_region_and_reward_of_period_1_are_the_papers_in_units_of_d():
    center, h = np.array([0.63, 0.19]), 0.2
    region = periodic.CycleRegion(center[None], h)
    x = center + np.random.default_rng(1).uniform(-0.3, 0.3, size=(50, 2))
    obs, inside = region.phi(x)
    assert region.obs_dim == 2
    np.testing.assert_array_equal(inside, np.all(np.abs(x - center) <= h, axis=1))
    np.testing.assert_allclose(obs[inside], (x[inside] - center) / h, rtol=0, atol=1e-15)
    reward = periodic.CycleReward(region, np.eye(2), np.eye(1), 1.0)
    paper = QuadraticReward(np.eye(2), np.eye(1), 1.0)
    u = np.random.default_rng(2).normal(size=(50, 1))
    next_obs, next_inside = region.phi(x[::-1])
    np.testing.assert_allclose(reward(obs, u, next_obs, next_inside), paper(obs, u, next_obs, next_inside))


def test_cycle_observation_and_reward_follow_the_orbit(henon2):
    plant, _, task = henon2
    region, reward = task.region, task.reward
    truth = periodic.true_orbit(plant, region.points)
    obs, inside = region.phi(truth)
    assert inside.all() and region.obs_dim == 4
    np.testing.assert_array_equal(obs[:, 2:], np.eye(2))
    # the map carries the true orbit along itself: only the estimate's error is penalised
    next_obs, next_inside = region.phi(plant.step(truth))
    r = reward(obs, np.zeros((2, 1)), next_obs, next_inside)
    error = (truth - region.points) / region.half
    ds = error[[1, 0]] - error
    expected = -np.einsum("ij,jk,ik->i", ds, reward.M1, ds)
    np.testing.assert_allclose(r, expected, rtol=1e-12)


def test_period_1_is_the_registrys_fixed_point_run_bit_for_bit():
    for method in ("paper", "bias-removal"):
        assert periodic.default_config("henon", 1, method) == systems_registry.default_config("henon", method)
    tiny = dict(engine="reference", behaviours=1, steps_per_behaviour=200, eval_starts=2, final_eval_starts=2,
                learning_starts=16, batch_size=16)
    result = periodic.train_orbit("henon", 1, "paper", seeds=(3,), **tiny)
    config, task = systems_registry.build_task("henon", systems_registry.default_config("henon", "paper", **tiny))
    reference = train(config, (3,), task=task, progress=False)
    for key, values in reference.history.items():
        np.testing.assert_array_equal(result.history[key], values)
    for own, other in zip(result.network.params, reference.network.params):
        assert torch_equal(own, other)


def torch_equal(a, b) -> bool:
    return bool((a == b).all())


def test_a_short_training_on_the_cycle_runs_on_the_reference_engine(caplog):
    with caplog.at_level(logging.INFO, logger="chaos_naf"):
        result = periodic.train_orbit("henon", 2, "paper", seeds=(0,), behaviours=1, steps_per_behaviour=200,
                                      eval_starts=2, final_eval_starts=2, learning_starts=16, batch_size=16)
    assert any("CycleRegion trains on the reference engine" in r.message for r in caplog.records)
    assert isinstance(result, periodic.CycleResult) and result.period == 2
    assert result.network.params[0].shape[1] == 4          # (x - x_hat_i)/h and the one-hot of i
    assert result.bias.shape == (1, 2, 1)
    assert result.history["td_loss"].shape == (1, 1) and np.isfinite(result.history["training_transitions"]).all()
    assert set(result.final) >= {"capture_fraction", "final_distance_to_true_fixed_point"}


class _LinearPolicy:
    """A stabilising linear policy around the *estimated* orbit, with a constant offset per point:
    it holds a forced cycle near the true orbit with a nonzero input, as a learned policy does."""

    def __init__(self, region, K, offsets):
        self.region, self.K, self.offsets, self.n_learners = region, K, offsets, 1

    def act(self, s, precision="float64", learners=None):
        index = self.region.index_of(s)
        deviation = s[..., :self.region.dim] * self.region.half
        return -np.einsum("...mn,...n->...m", self.K[index], deviation) + self.offsets[index]


def test_cycle_bias_removal_finds_the_true_orbit_without_it(henon2):
    plant, config, task = henon2
    truth = periodic.true_orbit(plant, task.region.points)
    K = periodic.ogy_on_orbit(plant, task.region.points, 0.1).K      # gains of the estimate's linearisation
    policy = _LinearPolicy(task.region, K, np.array([[0.3], [-0.2]]))
    config = periodic.default_config("henon", 2, "bias-removal")
    probe = periodic.cycle_bias(task, policy, config)
    assert probe.found.all() and np.isfinite(probe.sensitivity).all()
    np.testing.assert_allclose(probe.cycle[0], truth, rtol=0, atol=1e-9)
    act = periodic.cycle_act(policy, task.region, probe.bias)
    from chaos_naf.paper.algorithm import LearnerStreams

    passed, certified = periodic.cycle_self_check(task, policy, probe.bias, probe.sensitivity, config,
                                                  [LearnerStreams(0)])
    assert passed.all() and certified[0] < 1e-9
    starts = np.repeat(truth[:1] + 0.01, 3, axis=0)[None]
    metrics = periodic.orbit_metrics(plant, act, task.region, 1, starts, 500, truth)
    assert metrics["captured"].all() and (metrics["distance"] < 1e-12).all() and (metrics["abs_u"] < 1e-12).all()


def test_controller_file_records_the_period_and_the_orbit(henon2, tmp_path):
    result = periodic.train_orbit("henon", 2, "paper", seeds=(0,), behaviours=1, steps_per_behaviour=200,
                                  eval_starts=2, final_eval_starts=2, learning_starts=16, batch_size=16)
    result.bias = np.array([[[0.25], [-0.5]]])
    controller = Controller.from_training(result, 0)
    path = controller.save(tmp_path / "c.pt")
    loaded = Controller.load(path)
    assert loaded.period == 2 and loaded.metadata["period"] == 2
    np.testing.assert_array_equal(np.array(loaded.metadata["orbit"]), result.task.region.points)
    np.testing.assert_array_equal(loaded.orbit, result.task.region.points)
    x = result.task.region.points + np.random.default_rng(0).uniform(-0.08, 0.08, size=(2, 2))
    x = np.concatenate([x, [[5.0, 5.0]]])
    obs, inside = result.task.region.phi(x)
    expected = result.network.act(obs[None], "float32")[0] - result.bias[0][result.task.region.index_of(obs)]
    expected[~inside] = 0.0
    np.testing.assert_allclose(loaded(x), expected[:, 0], rtol=1e-6, atol=1e-7)
    assert loaded(x)[-1] == 0.0


def test_ogy_and_delayed_feedback_on_the_orbit(henon2):
    plant, config, task = henon2
    truth = periodic.true_orbit(plant, task.region.points)
    ogy = periodic.ogy_on_orbit(plant, truth, radius=0.05)
    starts = truth[[0, 1, 0]] + np.array([[0.01, 0.0], [-0.01, 0.005], [0.0, -0.01]])
    loop = closed_loop(plant, ogy, starts, 200)
    distance = np.linalg.norm(loop.final_state[:, None] - truth, axis=-1).min(axis=1)
    assert (distance < 1e-12).all()
    gains = np.array([[[k1, k2]] for k1 in np.linspace(-40, 40, 9) for k2 in np.linspace(-40, 40, 9)])
    K, radius = periodic.dfc_gain(plant, truth, gains)
    assert K.shape == (1, 2) and np.isfinite(radius)
    dfc = periodic.PeriodDelayedFeedback(K, 2, task.region)
    u = dfc(starts)
    assert u.shape == (3, 1)


def test_estimate_of_is_the_tasks_estimate(henon2):
    _, _, task = henon2
    np.testing.assert_array_equal(periodic.estimate_of("henon", 2).points, task.estimate.points)
