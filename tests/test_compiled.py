"""The compiled engine against the torch reference (the engine contract), and its own guarantees.

* in float64 one update (TD targets, the hand-written gradient, Adam, the soft target update)
  equals the reference's (torch autograd, ``BatchedAdam``) to ~1e-12, for m = 1 and m = 2, with
  and without clipped targets and terminal transitions;
* the compiled plants step exactly as the numpy maps;
* a rollout without updates (acting, plant, phi, reward, buffer) and the greedy closed loop agree
  with the reference engine's to float32 rounding over a few steps;
* a run is bitwise reproducible for any number of threads, and a learner's run does not depend on
  the learners trained with it;
* the engine is chosen as documented (``resolve_engine``) and the reference engine stays selectable.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

import chaos_naf
from chaos_naf import Config, train
from chaos_naf.paper import kernels
from chaos_naf.paper.algorithm import BatchedAdam, LearnerStreams, Learners, flatten, make_learners, td_targets
from chaos_naf.paper.compiled import CompiledLearners, kernel_threads, param_layout, resolve_engine
from chaos_naf.paper.evaluation import GreedyPolicy, closed_loop, closed_loop_metrics, random_starts
from chaos_naf.paper.network import NAFEnsemble
from chaos_naf.paper.systems import GumowskiMira

from conftest import TINY


def _hp(dtype, clip=None, gamma=0.99, beta=0.01, lr=1.25e-3):
    hp = [gamma, np.inf if clip is None else clip, 2.0, lr, 0.9, 0.999, 1e-8, beta, 1 - 0.9, 1 - 0.999, 1 - beta]
    return np.array(hp, dtype=dtype), np.array([0.9, 0.999])


@pytest.mark.parametrize("m", [1, 2])
@pytest.mark.parametrize("clip", [None, 0.0])
def test_a_float64_update_is_the_torch_reference_to_1e12(m, clip):
    E, B, n, rounds = 3, 64, 2, 4
    rng = np.random.default_rng(10 * m + (clip is None))
    network = NAFEnsemble([np.random.default_rng(i) for i in range(E)], n, m)
    params = [p.detach().double().clone().requires_grad_(True) for p in network.params]
    target = [(p.detach().double() * 1.05).clone() for p in network.params]
    theta = flatten([p.detach() for p in params]).numpy().copy()
    theta_minus = flatten(target).numpy().copy()
    adam_m, adam_v, steps = np.zeros_like(theta), np.zeros_like(theta), np.zeros(E)
    layout = param_layout([n, 32, 32, 32, 1 + m + m * (m + 1) // 2])
    hp, hp64 = _hp(np.float64, clip)
    optimiser = BatchedAdam(params, 1.25e-3)
    for _ in range(rounds):
        S, S2 = rng.normal(size=(E, B, n)), rng.normal(size=(E, B, n))
        U, R = rng.normal(size=(E, B, m)) * 2, -rng.random((E, B)) * 3
        T = rng.random((E, B)) < 0.25
        with torch.no_grad():
            target_values = td_targets(torch.tensor(R), network.value(torch.tensor(S2), target), torch.tensor(T),
                                       0.99, clip)
        q = network.forward(torch.tensor(S), params).q_value(torch.tensor(U))
        loss = ((q - target_values) ** 2).mean(dim=1)
        optimiser.step(torch.autograd.grad(loss.sum(), params), torch.ones(E, dtype=torch.bool))
        with torch.no_grad():
            for p, t in zip(params, target):
                t.copy_(0.01 * p + (1 - 0.01) * t)
        losses = kernels.updates(theta, theta_minus, adam_m, adam_v, steps, layout, m, S, U, R, S2, T, hp, hp64,
                                 clip is not None)
        np.testing.assert_allclose(losses, loss.detach().numpy(), rtol=1e-12)
    for mine, reference in ((theta, flatten([p.detach() for p in params])), (theta_minus, flatten(target)),
                            (adam_m, optimiser._flat_exp_avg), (adam_v, optimiser._flat_exp_avg_sq)):
        reference = reference.numpy()
        assert np.abs(mine - reference).max() <= 1e-12 * np.abs(reference).max()
    np.testing.assert_array_equal(steps, rounds)


@pytest.mark.parametrize("system", [GumowskiMira(), chaos_naf.Henon(), chaos_naf.Logistic(),
                                    chaos_naf.Rescaled(chaos_naf.Henon(), [0.63, 0.19], 0.2),
                                    GumowskiMira(b=0.02, eta=-0.7, input_gain=0.3)])
def test_the_compiled_plants_step_as_the_numpy_maps(system):
    from chaos_naf.paper.compiled import _plant_arguments

    rng = np.random.default_rng(0)
    x = rng.uniform(-0.5, 0.5, (257, system.state_dim)) + (0.5 if system.state_dim == 1 else 0.0)
    u = rng.normal(size=(257, system.input_dim))
    kind, params, rescaled, scale, center = _plant_arguments(system.compiled_form(), system.state_dim)
    np.testing.assert_array_equal(kernels.plant_steps(kind, params, rescaled, center, scale, x, u), system.step(x, u))


def test_a_rollout_without_updates_is_the_reference_ones_to_float32_rounding(tiny_task):
    config = Config(**{**TINY, "steps_per_behaviour": 60, "learning_starts": 10 ** 6})
    seeds = [0, 1, 2, 3]
    reference = Learners(config, tiny_task, [LearnerStreams(s) for s in seeds])
    compiled = CompiledLearners(config, tiny_task, [LearnerStreams(s) for s in seeds])
    np.testing.assert_array_equal(compiled.theta, flatten(reference.network.params).detach().numpy())
    reward_ref, stored_ref, _ = reference.behaviour()
    reward_new, stored_new, loss_new = compiled.behaviour()
    np.testing.assert_array_equal(stored_new, stored_ref)
    np.testing.assert_allclose(reward_new, reward_ref, rtol=1e-5, atol=1e-9)
    assert np.all(np.isnan(loss_new))
    rows = int(stored_ref.max())
    np.testing.assert_allclose(compiled.buffer[:, :rows], reference.buffers.storage[:, :rows], rtol=1e-4, atol=1e-6)


def test_the_greedy_closed_loop_is_the_reference_ones_to_float32_rounding(tiny_task):
    config = Config(**TINY)
    learners = CompiledLearners(config, tiny_task, [LearnerStreams(s) for s in (0, 1, 2)])
    starts = random_starts(tiny_task.system, [np.random.default_rng(s) for s in range(3)], 5, config.init_low,
                           config.init_high, 0)
    # starts in D, so the policy acts from the first step
    starts[:, :3] = np.asarray(tiny_task.region.center) + np.random.default_rng(9).uniform(-0.5, 0.5, (3, 3, 2))
    mine = learners.closed_loops(starts, 12)
    policy = GreedyPolicy(learners.network.act, tiny_task.region, 3, 1)
    theirs = closed_loop(tiny_task.system, policy, starts.reshape(-1, 2), 12, region=tiny_task.region,
                         reward=tiny_task.reward)
    np.testing.assert_allclose(mine.final_state, theirs.final_state, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(mine.reward_sum, theirs.reward_sum, rtol=1e-4, atol=1e-6)
    np.testing.assert_array_equal(mine.transitions, theirs.transitions)
    ours = closed_loop_metrics(mine, tiny_task.region, tiny_task.system.true_fixed_points(), 3)
    assert set(ours) == set(closed_loop_metrics(theirs, tiny_task.region, tiny_task.system.true_fixed_points(), 3))


def test_a_closed_loop_of_the_results_policy_repeats_the_engines_evaluation_bitwise(tiny_task):
    """The result's network acts as the engine evaluated: the final evaluation's loop from the
    reference start is repeated bit for bit by closed_loop(GreedyPolicy(result.network.act))."""
    config = Config(**{**TINY, "behaviours": 3})
    result = train(config, [0, 1, 2], task=tiny_task, progress=False)
    start = np.tile(tiny_task.system.reference_start, (3, 1))
    policy = GreedyPolicy(result.network.act, tiny_task.region, 3, 1)
    loop = closed_loop(tiny_task.system, policy, start, config.steps_per_behaviour)
    np.testing.assert_array_equal(loop.final_state, result.final["paper_start_final_state"])
    np.testing.assert_array_equal(loop.final_input, result.final["paper_start_final_input"])
    # one learner's inputs do not depend on the learners or states evaluated with it
    s = np.random.default_rng(0).uniform(-1, 1, (3, 7, 2))
    together = result.network.act(s)
    np.testing.assert_array_equal(result.network.act(s[1:2, 2:5], learners=np.array([1])), together[1:2, 2:5])


def test_value_extremes_are_the_reference_ones(tiny_task):
    from chaos_naf.paper.algorithm import value_extremes

    learners = CompiledLearners(Config(**TINY), tiny_task, [LearnerStreams(s) for s in (0, 1)])
    mine = learners.value_extremes(11)
    theirs = value_extremes(learners.network, tiny_task.region, 11)
    for key in ("max_value", "max_P"):
        np.testing.assert_allclose(mine[key], theirs[key], rtol=1e-5)


def _arrays(result) -> dict:
    out = {f"h/{k}": v for k, v in result.history.items()}
    out.update({f"f/{k}": np.asarray(v) for k, v in result.final.items()})
    out.update({f"p/{i}": p.detach().numpy() for i, p in enumerate(result.network.params)})
    return out


def _assert_same(a: dict, b: dict, rows=None) -> None:
    assert set(a) == set(b)
    for key in a:
        x, y = a[key], b[key]
        if rows is not None:
            y = y[:, rows] if key.startswith("h/") else y[rows]
        np.testing.assert_array_equal(x, y, err_msg=key)


def test_a_run_is_bitwise_reproducible_for_any_thread_count_and_its_neighbours(tiny_task):
    config = Config(**TINY)
    with kernel_threads(1):
        one = _arrays(train(config, [3, 4, 5, 6], task=tiny_task, progress=False))
    with kernel_threads(2):
        two = _arrays(train(config, [3, 4, 5, 6], task=tiny_task, progress=False))
    _assert_same(one, two)
    alone = _arrays(train(config, [5], task=tiny_task, progress=False))
    _assert_same(alone, one, rows=[2])


def test_restarts_and_warm_starts_give_the_learners_of_those_seeds(tiny_task):
    config = Config(**TINY)
    learners = CompiledLearners(config, tiny_task, [LearnerStreams(s) for s in (0, 1)])
    learners.behaviour()
    learners.restart(np.array([1]), [7])
    fresh = CompiledLearners(config, tiny_task, [LearnerStreams(7)])
    np.testing.assert_array_equal(learners.theta[1], fresh.theta[0])
    np.testing.assert_array_equal(learners.target[1], fresh.theta[0])
    assert learners.seeds == [0, 7] and learners.size[1] == 0 and learners.steps[1] == 0


def test_warm_start_refuses_weights_of_other_shapes(tiny_task):
    config = Config(**TINY)
    learners = CompiledLearners(config, tiny_task, [LearnerStreams(s) for s in (0, 1)])
    other = CompiledLearners(config, tiny_task, [LearnerStreams(s) for s in (5,)])
    with pytest.raises(ValueError, match="does not fit"):
        learners.warm_start(other.params())
    with pytest.raises(ValueError, match="weight tensors"):
        learners.warm_start(other.params()[:-1])
    two = CompiledLearners(config, tiny_task, [LearnerStreams(s) for s in (5, 6)])
    learners.warm_start(two.network.params)
    np.testing.assert_array_equal(learners.theta, two.theta)
    np.testing.assert_array_equal(learners.target, two.theta)


class _OwnDynamics(GumowskiMira):
    def _step(self, x, u):
        return super()._step(x, u) * 0.5


def test_the_engine_is_chosen_as_documented(tiny_task):
    config = Config(**TINY)
    assert resolve_engine(config, GumowskiMira()) == ("compiled", None)
    assert resolve_engine(config.replace(engine="reference"), GumowskiMira()) == ("reference", None)
    engine, why = resolve_engine(config, _OwnDynamics())
    assert engine == "reference" and "no compiled form" in why
    engine, why = resolve_engine(config, chaos_naf.RosslerReturnMap())
    assert engine == "reference" and "no compiled form" in why
    assert resolve_engine(config, chaos_naf.Rescaled(chaos_naf.Logistic(), [0.74], 0.05))[0] == "compiled"
    assert isinstance(make_learners(config, tiny_task, [LearnerStreams(0)]), CompiledLearners)
    assert isinstance(make_learners(config.replace(engine="reference"), tiny_task, [LearnerStreams(0)]), Learners)


def test_a_config_of_a_run_recorded_before_the_engine_means_the_reference():
    data = Config().to_dict()
    del data["engine"]
    assert Config.from_dict(data).engine == "reference"
    assert Config.from_dict(Config().to_dict()).engine == "compiled"
    with pytest.raises(ValueError, match="engine must be one of"):
        Config(engine="fast")


def test_both_engines_learn_the_paper_task_alike(paper_task):
    """A coarse check of the contract (benchmarks/equivalence.py measures it over 100 x 60): eight
    learners of each engine, four short behaviours, reach capture fractions of the same order."""
    config = Config(behaviours=4, steps_per_behaviour=3000, eval_starts=8, final_eval_starts=16)
    fractions = {engine: train(config.replace(engine=engine), range(8), task=paper_task, progress=False)
                 .history["capture_fraction"][-1].mean() for engine in ("reference", "compiled")}
    assert abs(fractions["reference"] - fractions["compiled"]) < 0.5, fractions
