"""Restarts on the truth-free capture check (``Config.restart_checks``, ours)."""
from __future__ import annotations

import numpy as np
import pytest

from chaos_naf.config import Config
from chaos_naf.trainer import RESTART_SEED_STRIDE, train


def test_a_restarted_learner_is_a_fresh_learner_of_its_new_seed(tiny_config, tiny_task):
    # The tiny run never captures, so the check after behaviour 1 restarts every learner.
    config = tiny_config.replace(behaviours=3, restart_checks=(1,))
    restarted = train(config, [4, 9], task=tiny_task, progress=False)
    assert restarted.restarts.tolist() == [1, 1]
    assert restarted.trained_seeds == [4 + RESTART_SEED_STRIDE, 9 + RESTART_SEED_STRIDE]
    fresh = train(tiny_config.replace(behaviours=2), [9 + RESTART_SEED_STRIDE], task=tiny_task, progress=False)
    for mine, theirs in zip(restarted.network.params, fresh.network.params):
        np.testing.assert_array_equal(mine.detach().numpy()[1:2], theirs.detach().numpy())
    np.testing.assert_array_equal(restarted.history["training_reward"][1:, 1], fresh.history["training_reward"][:, 0])
    for key, values in fresh.final.items():
        np.testing.assert_array_equal(np.asarray(restarted.final[key])[1], np.asarray(values)[0])


def test_no_checks_no_restarts(tiny_config, tiny_task):
    result = train(tiny_config, [0], task=tiny_task, progress=False)
    assert result.restarts.tolist() == [0]
    assert result.trained_seeds == [0]


def test_the_bias_removal_method_checks_twice_within_its_behaviours():
    config = Config.for_method("bias-removal")
    assert config.restart_checks and max(config.restart_checks) < config.behaviours
    assert Config.for_method("paper").restart_checks == ()


@pytest.mark.parametrize("bad", [(0,), (2.5,), [6, 12], (True,), ("6",)])
def test_bad_restart_checks_are_refused(bad):
    with pytest.raises(ValueError, match="restart_checks"):
        Config(restart_checks=bad)


def test_restart_checks_survive_a_round_trip():
    config = Config.for_method("bias-removal")
    assert Config.from_dict(config.to_dict()) == config


def test_a_check_at_the_last_behaviour_restarts_nothing(tiny_config, tiny_task):
    result = train(tiny_config.replace(restart_checks=(tiny_config.behaviours,)), [0], task=tiny_task, progress=False)
    assert result.restarts.tolist() == [0]
