"""Restarts on the truth-free capture check (chaos_naf.ours.restarts, ``Config.restart_checks``; ours)."""
from __future__ import annotations

import numpy as np
import pytest

from chaos_naf import Config
from chaos_naf import train as train_method
from chaos_naf.ours.restarts import RESTART_BELOW, RESTART_SEED_STRIDE, CaptureCheckRestarts
from chaos_naf.paper.algorithm import BehaviourEnd, train

from conftest import TINY


def test_a_restarted_learner_is_a_fresh_learner_of_its_new_seed(tiny_config, tiny_task):
    # The tiny run never captures, so the check after behaviour 1 restarts every learner.
    config = tiny_config.replace(behaviours=3)
    hook = CaptureCheckRestarts((1,), config.behaviours)
    restarted = train(config, [4, 9], task=tiny_task, progress=False, hooks=[hook])
    assert hook.counts.tolist() == [1, 1]
    assert restarted.trained_seeds == [4 + RESTART_SEED_STRIDE, 9 + RESTART_SEED_STRIDE]
    assert restarted.seeds == [4, 9]
    fresh = train(tiny_config.replace(behaviours=2), [9 + RESTART_SEED_STRIDE], task=tiny_task, progress=False)
    for mine, theirs in zip(restarted.network.params, fresh.network.params):
        np.testing.assert_array_equal(mine.detach().numpy()[1:2], theirs.detach().numpy())
    np.testing.assert_array_equal(restarted.history["training_reward"][1:, 1], fresh.history["training_reward"][:, 0])
    for key, values in fresh.final.items():
        np.testing.assert_array_equal(np.asarray(restarted.final[key])[1], np.asarray(values)[0])


def test_the_bias_removal_method_restarts_and_records_it(tiny_task):
    """Through the method: its first stage is Algorithm 1 with the hook, and its result says how
    often each learner was restarted (bias removal changes no weight, only the input offset)."""
    config = Config.for_method("bias-removal", **{**TINY, "behaviours": 3}, restart_checks=(1,),
                               retrain_attempts=0, probe_steps=50, self_check_runs=1)
    result = train_method(config, [4, 9], task=tiny_task, progress=False)
    assert result.restarts.tolist() == [1, 1]
    assert result.trained_seeds == [4 + RESTART_SEED_STRIDE, 9 + RESTART_SEED_STRIDE]
    assert [result.learner_record(i)["restarts"] for i in range(2)] == [1, 1]
    fresh = train(config.replace(behaviours=2), [4 + RESTART_SEED_STRIDE], task=tiny_task, progress=False)
    for mine, theirs in zip(result.network.params, fresh.network.params):
        np.testing.assert_array_equal(mine.detach().numpy()[:1], theirs.detach().numpy())


def test_no_checks_no_restarts(tiny_config, tiny_task):
    hook = CaptureCheckRestarts((), tiny_config.behaviours)
    result = train(tiny_config, [0], task=tiny_task, progress=False, hooks=[hook])
    assert hook.counts.tolist() == [0]
    assert result.trained_seeds == [0]


class _FakeLearners:
    def __init__(self, seeds):
        self.seeds, self.calls = list(seeds), []

    def restart(self, rows, seeds):
        self.calls.append((list(rows), list(seeds)))
        for row, seed in zip(rows, seeds):
            self.seeds[row] = seed


def test_the_check_restarts_exactly_the_learners_below_half():
    learners = _FakeLearners([10, 11, 12, 13])
    hook = CaptureCheckRestarts((2, 3), behaviours=5)
    capture = np.array([RESTART_BELOW - 1e-9, RESTART_BELOW, 0.0, 1.0])
    for index in range(5):
        hook(BehaviourEnd(index, {}, {"capture_fraction": capture}, learners))
    stride = RESTART_SEED_STRIDE
    # after behaviours 2 and 3 (indices 1 and 2): learners 0 and 2, once each time, from their current seed
    assert learners.calls == [([0, 2], [10 + stride, 12 + stride]), ([0, 2], [10 + 2 * stride, 12 + 2 * stride])]
    assert hook.counts.tolist() == [2, 0, 2, 0]


def test_the_bias_removal_method_checks_twice_within_its_behaviours():
    config = Config.for_method("bias-removal")
    assert config.restart_checks and max(config.restart_checks) < config.behaviours
    assert Config.for_method("paper").restart_checks == ()


def test_the_papers_method_refuses_restart_checks():
    with pytest.raises(ValueError, match="restart_checks belong to the bias-removal method"):
        Config(method="paper", restart_checks=(6,))
    with pytest.raises(ValueError, match="restart_checks"):
        Config.for_method("paper", restart_checks=(6,))
    with pytest.raises(ValueError, match="restart_checks"):
        Config.for_method("bias-removal").replace(method="paper")


@pytest.mark.parametrize("bad", [(0,), (2.5,), [6, 12], (True,), ("6",)])
def test_bad_restart_checks_are_refused(bad):
    with pytest.raises(ValueError, match="restart_checks must be a tuple of behaviour numbers"):
        Config(method="bias-removal", restart_checks=bad)


def test_restart_checks_survive_a_round_trip():
    config = Config.for_method("bias-removal")
    assert Config.from_dict(config.to_dict()) == config


def test_a_check_at_the_last_behaviour_restarts_nothing(tiny_config, tiny_task):
    hook = CaptureCheckRestarts((tiny_config.behaviours,), tiny_config.behaviours)
    result = train(tiny_config, [0], task=tiny_task, progress=False, hooks=[hook])
    assert hook.counts.tolist() == [0] and result.trained_seeds == [0]
