"""Algorithm 1 (chaos_naf.paper.algorithm): TD targets, the batched optimiser, soft updates,
reproducibility, the ensemble, warm starts and the behaviour hooks."""
from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from chaos_naf import Config
from chaos_naf.paper.compiled import CompiledLearners
from chaos_naf.paper.algorithm import (HISTORY_KEYS, BatchedAdam, BehaviourEnd, LearnerStreams, Learners,
                                       TrainingResult, behaviour_bar, greedy_metrics, td_targets,
                                       torch_threads_for, train, value_extremes)
from chaos_naf.paper.evaluation import grid_over_region

from conftest import TINY

#: One behaviour long enough that every learner visits D and makes a few hundred updates (~2 s a run).
ENSEMBLE = dict(TINY, behaviours=1, steps_per_behaviour=3000)


# ------------------------------------------------------------------------------------ TD targets
def test_td_targets_with_terminals():
    r = torch.tensor([[-1.0, -2.0, -3.0]])
    v = torch.tensor([[5.0, 1e6, 10.0]])  # V at s_out must not leak into t (the placeholder is arbitrary)
    terminal = torch.tensor([[False, True, False]])
    t = td_targets(r, v, terminal, 0.9)
    torch.testing.assert_close(t, torch.tensor([[-1.0 + 4.5, -2.0, -3.0 + 9.0]]))


def test_td_targets_all_terminal_is_reward():
    r = torch.tensor([[-20.0, -20.0]])
    t = td_targets(r, torch.tensor([[3.0, -7.0]]), torch.tensor([[True, True]]), 0.99)
    torch.testing.assert_close(t, r)


def test_td_targets_clip():
    r = torch.tensor([[-1.0, -2.0, -0.1]])
    v = torch.tensor([[5.0, -1.0, 0.05]])
    terminal = torch.tensor([[False, False, False]])
    t = td_targets(r, v, terminal, 0.5, clip=0.0)
    torch.testing.assert_close(t, torch.tensor([[0.0, -2.5, -0.075]]))
    # no clip: the raw targets (the paper)
    torch.testing.assert_close(td_targets(r, v, terminal, 0.5), torch.tensor([[1.5, -2.5, -0.075]]))


# ------------------------------------------------------------------------------------ BatchedAdam
def test_batched_adam_matches_torch_adam_and_masks_learners():
    rng = np.random.default_rng(0)
    E, lr = 3, 1.25e-3
    init = [torch.tensor(rng.normal(size=(E, 4, 5)), dtype=torch.float32),
            torch.tensor(rng.normal(size=(E, 1, 5)), dtype=torch.float32)]
    params = [p.clone() for p in init]
    opt = BatchedAdam(params, lr)
    # one torch.optim.Adam per learner, stepped only when the learner is active
    refs = [[torch.nn.Parameter(p[i].clone()) for p in init] for i in range(E)]
    ref_opts = [torch.optim.Adam(ref, lr=lr, betas=(0.9, 0.999), eps=1e-8) for ref in refs]
    masks = [[True, False, True], [True, True, False], [True, True, True], [False, True, True], [True, False, True]]
    for step, mask in enumerate(masks):
        grads = [torch.tensor(rng.normal(size=p.shape), dtype=torch.float32) for p in params]
        before = [p.clone() for p in params]
        m_before = [m.clone() for m in opt.exp_avg]
        v_before = [v.clone() for v in opt.exp_avg_sq]
        opt.step(grads, torch.tensor(mask))
        for i in range(E):
            if not mask[i]:  # weights and both moments untouched
                for p, b, m, mb, v, vb in zip(params, before, opt.exp_avg, m_before, opt.exp_avg_sq, v_before):
                    assert torch.equal(p[i], b[i]) and torch.equal(m[i], mb[i]) and torch.equal(v[i], vb[i])
                continue
            for ref, g in zip(refs[i], grads):
                ref.grad = g[i].clone()
            ref_opts[i].step()
            for p, ref in zip(params, refs[i]):
                torch.testing.assert_close(p[i], ref.detach(), rtol=1e-5, atol=1e-6,
                                           msg=lambda text: f"step {step}, learner {i}: {text}")
            for m, v, ref in zip(opt.exp_avg, opt.exp_avg_sq, refs[i]):
                state = ref_opts[i].state[ref]
                torch.testing.assert_close(m[i], state["exp_avg"], rtol=1e-5, atol=1e-7)
                torch.testing.assert_close(v[i], state["exp_avg_sq"], rtol=1e-5, atol=1e-7)
    # per-learner step counts (learner 1 was inactive twice)
    np.testing.assert_array_equal(opt.steps.numpy(), [4, 3, 4])


def test_batched_adam_first_step_size_is_lr():
    """Adam's first step is lr * g / (|g| + eps) elementwise: about lr in every coordinate."""
    p = torch.zeros(2, 3, 3)
    opt = BatchedAdam([p], 0.01)
    opt.step([torch.full((2, 3, 3), -4.0)], torch.tensor([True, False]))
    torch.testing.assert_close(p[0], torch.full((3, 3), 0.01), rtol=1e-5, atol=0)
    assert torch.all(p[1] == 0)


# ------------------------------------------------------------------------------------ streams
def test_learner_streams_are_reproducible_and_independent():
    a, b, c = LearnerStreams(3), LearnerStreams(3), LearnerStreams(4)
    for name in LearnerStreams.NAMES:
        x = getattr(a, name).random(5)
        np.testing.assert_array_equal(x, getattr(b, name).random(5))
        assert not np.allclose(x, getattr(c, name).random(5))
    draws = [getattr(LearnerStreams(3), name).random(5) for name in LearnerStreams.NAMES]
    assert len({tuple(d) for d in draws}) == len(LearnerStreams.NAMES)


@pytest.mark.parametrize("seed", [-1, 1.5, "3", None])
def test_bad_seed_rejected(seed):
    with pytest.raises(ValueError, match="a seed must be an integer >= 0"):
        LearnerStreams(seed)


def test_train_rejects_bad_seed_lists(tiny_config, tiny_task):
    with pytest.raises(ValueError, match="at least one seed"):
        train(tiny_config, [], task=tiny_task, progress=False)
    with pytest.raises(ValueError, match="distinct"):
        train(tiny_config, [3, 4, 3], task=tiny_task, progress=False)
    with pytest.raises(ValueError, match="integer >= 0"):
        train(tiny_config, [1, -2], task=tiny_task, progress=False)


# ------------------------------------------------------------------------------------ updates
def _filled_learners(config, task, seeds, counts, seed=0):
    """Learners whose learner i holds counts[i] random transitions (a fifth of them terminal)."""
    learners = Learners(config, task, [LearnerStreams(s) for s in seeds])
    rng = np.random.default_rng(seed)
    E = len(seeds)
    for k in range(max(counts)):
        s = rng.uniform(-1, 1, (E, 2))
        u = rng.normal(size=(E, 1))
        s_next = rng.uniform(-1, 1, (E, 2))
        terminal = rng.random(E) < 0.2
        r = task.reward(s, u, s_next, ~terminal)
        learners.buffers.add(np.array([k < c for c in counts]), s, u, r, s_next, terminal)
    return learners


def test_target_starts_equal_to_the_network(tiny_config, tiny_task):
    learners = Learners(tiny_config, tiny_task, [LearnerStreams(0), LearnerStreams(1)])
    for theta, theta_minus in zip(learners.network.params, learners.target):
        assert torch.equal(theta.detach(), theta_minus)


def test_soft_update_and_inactive_learner(tiny_config, tiny_task):
    """Line 14 / Eq. (13): theta_minus <- beta theta + (1 - beta) theta_minus after the step, only for
    learners with ``learning_starts`` transitions; the others keep both networks unchanged."""
    config = tiny_config  # learning_starts = 8
    learners = _filled_learners(config, tiny_task, [0, 1, 2], counts=[30, 3, 8])
    # make the target differ from the network so that the mix is visible
    with torch.no_grad():
        for t in learners.target:
            t.add_(0.05)
    theta_old = [p.detach().clone() for p in learners.network.params]
    target_old = [t.clone() for t in learners.target]
    loss = learners.update()
    np.testing.assert_array_equal(np.isfinite(loss), [True, False, True])
    beta = config.beta
    for theta, theta_prev, target, target_prev in zip(learners.network.params, theta_old, learners.target, target_old):
        theta = theta.detach()
        # learner 1 (3 transitions < 8) is inactive
        assert torch.equal(theta[1], theta_prev[1]) and torch.equal(target[1], target_prev[1])
        for i in (0, 2):
            assert not torch.equal(theta[i], theta_prev[i])
            torch.testing.assert_close(target[i], beta * theta[i] + (1 - beta) * target_prev[i], rtol=0, atol=1e-7)
    # the numpy policy follows the optimiser step
    s = np.zeros((3, 2))
    torch.testing.assert_close(torch.tensor(learners.network.act(s), dtype=torch.float32),
                               learners.network(torch.zeros(3, 1, 2)).mu[:, 0].detach(), rtol=1e-5, atol=1e-6)


def test_update_minimises_algorithm_1_td_error_with_target_network(tiny_config, tiny_task):
    """Lines 11-13: the loss is J = 1/N sum (Q(s,u;theta) - t)^2 with t from the *target* network
    (t = r where s' = s_out), and theta takes one Adam step on it."""
    config = tiny_config
    learners = _filled_learners(config, tiny_task, [5], counts=[50], seed=1)
    with torch.no_grad():
        for t in learners.target:
            t.mul_(1.5)  # a target network clearly different from theta
    replay = copy.deepcopy(learners.streams[0].replay)
    theta_old = [p.detach().clone() for p in learners.network.params]
    target = [t.clone() for t in learners.target]
    loss = learners.update()

    batch = learners.buffers.sample([replay], config.batch_size)  # the same minibatch
    s, u, s_next = (torch.tensor(a) for a in (batch.s, batch.u, batch.s_next))
    r, terminal = torch.tensor(batch.r), torch.tensor(batch.terminal)
    assert terminal.any() and not terminal.all()
    with torch.no_grad():
        v_next = learners.network.forward(s_next, target).value
        t = torch.where(terminal, r, r + config.gamma * v_next)
    params = [torch.nn.Parameter(p.clone()) for p in theta_old]
    q = learners.network.forward(s, params).q_value(u)
    J = ((q - t) ** 2).mean()
    assert loss == pytest.approx(float(J.detach()), rel=1e-5)
    J.backward()
    reference = torch.optim.Adam(params, lr=config.learning_rate)
    reference.step()
    for new, ref in zip(learners.network.params, params):
        torch.testing.assert_close(new.detach(), ref.detach(), rtol=1e-5, atol=1e-6)


def test_no_active_learner_is_a_no_op(tiny_config, tiny_task):
    learners = _filled_learners(tiny_config, tiny_task, [0, 1], counts=[2, 0])
    before = [p.detach().clone() for p in learners.network.params]
    assert np.all(np.isnan(learners.update()))
    for p, b in zip(learners.network.params, before):
        assert torch.equal(p.detach(), b)


def test_behaviour_stores_only_transitions_from_d(tiny_task):
    """Lines 17-27: only transitions that start in D are stored; r = -q exactly where s' = s_out."""
    config = Config(**dict(TINY, steps_per_behaviour=3000))
    learners = Learners(config, tiny_task, [LearnerStreams(s) for s in (0, 1)])
    reward_sum, stored, _ = learners.behaviour()
    np.testing.assert_array_equal(learners.buffers.size, stored)
    assert np.all(stored > 0)
    half = tiny_task.region.half_width
    for i in range(2):
        rows = learners.buffers._data[i, :stored[i]]
        s, u, r, s_next, terminal = rows[:, :2], rows[:, 2:3], rows[:, 3], rows[:, 4:6], rows[:, 6] > 0.5
        assert np.all(np.abs(s) <= half + 1e-6)                       # s in D'
        np.testing.assert_array_equal(r[terminal], -config.q)
        recomputed = tiny_task.reward(s, u, s_next, ~terminal)
        np.testing.assert_allclose(r, recomputed, rtol=1e-4, atol=1e-6)
        assert reward_sum[i] == pytest.approx(r.astype(float).sum(), rel=1e-5)
        assert np.any(u != 0)


# ------------------------------------------------------------------------------------ runs
def _assert_same_history(a, b, keys=HISTORY_KEYS, column_a=slice(None), column_b=slice(None)):
    for key in keys:
        np.testing.assert_array_equal(a.history[key][:, column_a], b.history[key][:, column_b], err_msg=key)


def test_same_seed_twice_is_identical(tiny_config, tiny_task):
    a = train(tiny_config, [0, 1], task=tiny_task, progress=False)
    b = train(tiny_config, [0, 1], task=tiny_task, progress=False)
    _assert_same_history(a, b)
    for pa, pb in zip(a.network.params, b.network.params):
        assert torch.equal(pa.detach(), pb.detach())
    for key in a.final:
        np.testing.assert_array_equal(a.final[key], b.final[key], err_msg=key)
    assert a.seeds == [0, 1]
    for key in HISTORY_KEYS:
        assert a.history[key].shape == (tiny_config.behaviours, 2)
    # a different seed gives a different run
    c = train(tiny_config, [2, 1], task=tiny_task, progress=False)
    assert not torch.equal(a.network.params[0][0], c.network.params[0][0])


@pytest.fixture(scope="module")
def ensemble_runs(tiny_task):
    """One behaviour of seeds 10..13 as an ensemble of E = 4, and each seed alone (E = 1)."""
    config = Config(**ENSEMBLE)
    seeds = [10, 11, 12, 13]
    together = train(config, seeds, task=tiny_task, progress=False)
    alone = [train(config, [seed], task=tiny_task, progress=False) for seed in seeds]
    initial = Learners(config, tiny_task, [LearnerStreams(s) for s in seeds]).network
    return together, alone, initial


def test_ensemble_learner_equals_learner_alone(ensemble_runs):
    """THE ensemble property: learner i of E = 4 is the same run as its seed trained alone."""
    together, alone, initial = ensemble_runs
    changed = 0
    for i, single in enumerate(alone):
        for p_ens, p_one in zip(together.network.learner_params(i), single.network.params):
            torch.testing.assert_close(p_ens, p_one.detach(), rtol=0, atol=1e-5)
        changed += any(not torch.equal(p.detach()[i], q.detach()[i])
                       for p, q in zip(together.network.params, initial.params))
    assert changed >= 3, "the learners should have made updates during the behaviour"


def test_ensemble_histories_equal_learner_alone(ensemble_runs):
    together, alone, _ = ensemble_runs
    assert np.all(together.history["training_transitions"][0] > 0)
    keys = [k for k in HISTORY_KEYS if k != "td_loss"]
    for i, single in enumerate(alone):
        for key in keys:
            np.testing.assert_allclose(together.history[key][:, i], single.history[key][:, 0],
                                       rtol=1e-6, atol=1e-9, equal_nan=True, err_msg=key)
        for key, value in together.final.items():
            np.testing.assert_allclose(value[i], single.final[key][0], rtol=1e-6, atol=1e-9,
                                       equal_nan=True, err_msg=key)


def test_ensemble_td_loss_per_learner(ensemble_runs):
    together, alone, _ = ensemble_runs
    for i, single in enumerate(alone):
        np.testing.assert_allclose(together.history["td_loss"][:, i], single.history["td_loss"][:, 0],
                                   rtol=1e-6, equal_nan=True)


@pytest.mark.slow
def test_short_training_beats_untrained_controller(paper_task):
    """8 behaviours of the paper's K = 10800 for 6 learners (~30 s on 2 busy cores).

    Measured with seeds 0-5 (and for robustness 100-105 and 200-205): the untrained controller keeps
    ~0 captures and a mean reward of about -6 per transition in D; after 8 behaviours 2-6 of 6
    learners hold x_K in D from most starts with a reward of about -0.05, and the mean learning curve
    rises by 3-5. On an AMD EPYC with AVX2 (2026-12-17), whose rounding makes other runs of the
    chaotic map, 2 of the 6 learned and the mean curve rose by 0.9. On the compiled engine (this
    machine, AVX2), 5 of 6 learned, one of them within the first behaviour (its curve -0.22 there,
    -0.019 at the end), and the mean curve rose by 1.7: what is checked is what holds for the
    learners that learn, at least 2 of 6, and for the mean curve.
    """
    config = Config(behaviours=8, eval_starts=2, final_eval_starts=8)
    seeds = list(range(6))
    untrained = Learners(config, paper_task, [LearnerStreams(s) for s in seeds])
    baseline = untrained.greedy_metrics(config.final_eval_starts, [LearnerStreams(s).eval for s in seeds])
    assert baseline["capture_fraction"].mean() <= 0.1
    assert baseline["mean_reward"].max() < -3.0

    result = train(config, seeds, task=paper_task, progress=False)
    curve = result.history["learning_curve"]
    good = (result.final["capture_fraction"] >= 0.75) & (result.final["mean_reward"] > -0.5)
    assert good.sum() >= 2, result.final
    assert np.all(curve[-1][good] > curve[0][good]), curve
    assert curve[-1].mean() > curve[0].mean() + 1.0, curve
    assert np.all(result.final["mean_reward"][good] > baseline["mean_reward"].mean() + 1.0)
    # a learner that captures stays in D during its exploring behaviours: many more stored transitions
    transitions = result.history["training_transitions"]
    assert transitions[-1].max() > 10 * transitions[0].max()
    # captured states end near (1, 0), the fixed point the reward (stationarity) points to
    assert np.nanmax(result.final["final_distance_to_true_fixed_point"][good]) < 0.3


# ------------------------------------------------------------------------------------ warm start
def test_warm_start_from_the_seeds_own_initial_weights_is_the_default_run(tiny_config, tiny_task):
    """Only the weights are replaced: starting from the weights a seed would draw anyway gives the
    default run bit for bit (fresh optimiser, buffers and streams in both)."""
    seeds = [0, 1]
    initial = Learners(tiny_config, tiny_task, [LearnerStreams(s) for s in seeds]).network.clone_params()
    cold = train(tiny_config, seeds, task=tiny_task, progress=False)
    warm = train(tiny_config, seeds, task=tiny_task, progress=False, initial_params=initial)
    _assert_same_history(cold, warm)
    for pa, pb in zip(cold.network.params, warm.network.params):
        assert torch.equal(pa.detach(), pb.detach())


def test_warm_start_with_negligible_learning_rate_keeps_the_weights(tiny_config, tiny_task):
    """Network and target both start from ``initial_params``: with a step size far below float32
    resolution a behaviour of updates (and soft updates) leaves the given weights as they were."""
    trained = train(tiny_config, [5, 6], task=tiny_task, progress=False)
    given = [p.detach().clone() for p in trained.network.params]
    still = Config(**{**ENSEMBLE, "learning_rate": 1e-30})
    warm = train(still, [7, 8], task=tiny_task, progress=False, initial_params=given)
    assert np.all(np.isfinite(warm.history["td_loss"][0]))  # every learner made updates
    for p, q in zip(warm.network.params, given):
        assert torch.equal(p.detach(), q)
    cold = train(still, [7, 8], task=tiny_task, progress=False)
    assert not torch.equal(cold.network.params[0].detach(), given[0])


def test_warm_start_rejects_mismatched_weights(tiny_config, tiny_task):
    trained = train(tiny_config, [0, 1], task=tiny_task, progress=False)
    one_learner = [p.detach()[:1] for p in trained.network.params]
    with pytest.raises(ValueError, match="does not fit"):
        train(tiny_config, [0, 1], task=tiny_task, progress=False, initial_params=one_learner)
    with pytest.raises(ValueError, match="weight tensors"):
        train(tiny_config, [0, 1], task=tiny_task, progress=False, initial_params=trained.network.params[:-1])


# ------------------------------------------------------------------------------------ the result
def test_the_papers_result_records_only_what_the_paper_does(tiny_config, tiny_task):
    result = train(tiny_config, [3, 8], task=tiny_task, progress=False)
    assert type(result) is TrainingResult
    for name in ("attempts", "restarts", "fixed_point_estimates", "self_check_passed"):
        assert not hasattr(result, name), name
    assert result.bias is None and result.trained_seeds == [3, 8]
    assert [result.learner_record(i) for i in range(2)] == [{"trained_seed": 3}, {"trained_seed": 8}]
    assert set(result.final) >= {"capture_fraction", "mean_reward", "paper_start_final_state", "max_value"}


# ------------------------------------------------------------------------------------ hooks
def test_hooks_see_the_end_of_every_behaviour_and_change_nothing(tiny_config, tiny_task):
    seen = []

    def hook(end: BehaviourEnd):
        assert isinstance(end.learners, (Learners, CompiledLearners)) and end.learners.seeds == [0, 1]
        filled = np.isfinite(end.history["training_transitions"]).all(axis=1)
        seen.append((end.index, {k: v.copy() for k, v in end.metrics.items()}, filled.copy()))

    config = tiny_config.replace(behaviours=3)
    hooked = train(config, [0, 1], task=tiny_task, progress=False, hooks=[hook])
    plain = train(config, [0, 1], task=tiny_task, progress=False)
    assert [index for index, _, _ in seen] == [0, 1, 2]
    for index, metrics, filled in seen:
        np.testing.assert_array_equal(filled, np.arange(3) <= index)        # rows 0..index filled
        np.testing.assert_array_equal(metrics["capture_fraction"], hooked.history["capture_fraction"][index])
        np.testing.assert_array_equal(metrics["mean_reward"], hooked.history["learning_curve"][index])
    _assert_same_history(hooked, plain)
    for a, b in zip(hooked.network.params, plain.network.params):
        assert torch.equal(a.detach(), b.detach())


# ------------------------------------------------------------------------------------ greedy metrics
def test_greedy_metrics_are_the_closed_loop_of_the_networks_policy(tiny_config, tiny_task):
    """Learners.greedy_metrics is greedy_metrics of the network's act plus value_extremes; the
    reference start's final state is the plain greedy loop from Fig. 7's x0, learner by learner."""
    seeds = [2, 5]
    learners = Learners(tiny_config, tiny_task, [LearnerStreams(s) for s in seeds])
    metrics = learners.greedy_metrics(3, [LearnerStreams(s).eval for s in seeds], with_paper_start=True)
    direct = greedy_metrics(tiny_config, tiny_task, learners.network.act, [LearnerStreams(s).eval for s in seeds],
                            3, with_reference_start=True)
    direct.update(value_extremes(learners.network, tiny_task.region, tiny_config.eval_grid))
    assert metrics.keys() == direct.keys()
    for key in metrics:
        np.testing.assert_array_equal(metrics[key], direct[key], err_msg=key)
    system, region = tiny_task.system, tiny_task.region
    x = np.broadcast_to(system.reference_start, (2, 2)).copy()
    for _ in range(tiny_config.steps_per_behaviour):
        s, inside = region.phi(x)
        u = learners.network.act(s)
        u[~inside] = 0.0
        x = system.step(x, u)
    np.testing.assert_array_equal(metrics["paper_start_final_state"], x)
    np.testing.assert_array_equal(metrics["paper_start_final_input"], u)


def test_greedy_metrics_refuse_a_diverging_loop(tiny_config):
    """A closed loop that leaves the plant's basin is an error of the run, not a metric."""
    from chaos_naf.ours.maps import Henon
    from chaos_naf.paper.region import BoxRegion
    from chaos_naf.paper.task import make_task

    henon = Henon()
    task = make_task(tiny_config, system=henon, region=BoxRegion.around(henon.true_fixed_points()[0], 0.2))
    config = tiny_config.replace(start_burn_in=0)   # uniform starts in [-3, 3]^2: most escape to infinity
    with pytest.raises(FloatingPointError, match="non-finite"):
        greedy_metrics(config, task, lambda s, learners=None: np.zeros((*s.shape[:-1], 1)),
                       [np.random.default_rng(0)], 4)


def test_value_extremes_by_hand(tiny_config, tiny_task):
    network = Learners(tiny_config, tiny_task, [LearnerStreams(s) for s in (0, 1)]).network
    extremes = value_extremes(network, tiny_task.region, 7)
    grid = torch.tensor(grid_over_region(tiny_task.region, 7), dtype=torch.float32)
    with torch.no_grad():
        out = network(grid.expand(2, -1, -1))
    np.testing.assert_allclose(extremes["max_value"], out.value.max(dim=1).values.numpy(), rtol=1e-6)
    # m = 1: P is the 1 x 1 matrix P_L^2, its eigenvalue itself
    np.testing.assert_allclose(extremes["max_P"], out.P[..., 0, 0].max(dim=1).values.numpy(), rtol=1e-5)


def test_torch_threads_for_runs_on_one_thread_and_restores_the_count(tiny_config):
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with torch_threads_for(tiny_config):
            assert torch.get_num_threads() == 1
        assert torch.get_num_threads() == 2
        with pytest.raises(RuntimeError, match="inside"):
            with torch_threads_for(tiny_config):
                raise RuntimeError("inside")
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_the_progress_bar_says_it_counts_behaviours(capsys):
    assert list(behaviour_bar(range(3), "training", 2)) == [0, 1, 2]
    shown = capsys.readouterr().err.replace("\r", "\n")
    assert "training 2 learner(s), behaviours: " in shown and "3/3" in shown and "behaviour/s" in shown
    assert list(behaviour_bar(range(1, 3), "re-learning", 4, progress=False)) == [1, 2]
    assert capsys.readouterr().err == ""
