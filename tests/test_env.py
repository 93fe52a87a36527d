"""The gymnasium environment of the paper's task."""
from __future__ import annotations

import importlib
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import chaos_naf
from chaos_naf.paper.env import ENV_ID, GumowskiMiraEnv

FIXED_POINT = [1.0, 0.0]


@pytest.fixture
def env(tiny_config, tiny_task):
    return GumowskiMiraEnv(tiny_config, task=tiny_task)


def test_check_env_passes(env):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # e.g. the advice to normalise the action range to [-1, 1]
        check_env(env, skip_render_check=True)


def test_gymnasium_make(tiny_config, tiny_task):
    assert ENV_ID == "chaos_naf/GumowskiMira-v0" and ENV_ID in gymnasium.registry
    made = gymnasium.make(ENV_ID, config=tiny_config, task=tiny_task)
    observation, info = made.reset(seed=0)
    assert made.observation_space.contains(observation)
    made.step(np.zeros(1, dtype=np.float32))
    made.close()


def test_registration_is_idempotent():
    importlib.reload(chaos_naf)
    chaos_naf._register_env()
    assert ENV_ID in gymnasium.registry
    assert gymnasium.spec(ENV_ID).entry_point == "chaos_naf.paper.env:GumowskiMiraEnv"
    assert chaos_naf.GumowskiMiraEnv is GumowskiMiraEnv


def test_the_papers_own_configuration_is_enough(tiny_config, tiny_task):
    """The environment is the paper's task: Algorithm 1's configuration, without our methods' fields."""
    from chaos_naf.paper.config import AlgorithmConfig

    fields = {name: getattr(tiny_config, name) for name in ("steps_per_behaviour", "q", "m1", "m2")}
    env = GumowskiMiraEnv(AlgorithmConfig(**fields), task=tiny_task)
    observation, info = env.reset(seed=3)
    assert env.observation_space.contains(observation) and info["inside"]


def test_spaces(env, tiny_task):
    region = tiny_task.region
    centre = np.asarray(region.center)
    np.testing.assert_allclose(env.observation_space.low, np.asarray(region.low) - centre, rtol=1e-6)
    np.testing.assert_allclose(env.observation_space.high, np.asarray(region.high) - centre, rtol=1e-6)
    assert env.observation_space.dtype == np.float32
    assert env.action_space.shape == (1,) and env.action_space.dtype == np.float32
    assert env.action_space.low[0] == -2.0 and env.action_space.high[0] == 2.0


def test_reset_starts_inside_D_and_is_seeded(env, tiny_task):
    first, info = env.reset(seed=7)
    again, _ = env.reset(seed=7)
    np.testing.assert_array_equal(first, again)
    assert info["inside"] and tiny_task.region.contains(info["x"])
    np.testing.assert_allclose(first, info["x"] - np.asarray(tiny_task.region.center), atol=1e-6)
    other, _ = env.reset(seed=8)
    assert not np.array_equal(first, other)


def test_reward_is_eq6(env, tiny_task, tiny_config):
    observation, info = env.reset(seed=1)
    x = info["x"]
    u = np.array([0.3], dtype=np.float32)
    next_observation, reward, terminated, truncated, next_info = env.step(u)
    np.testing.assert_allclose(next_info["x"], tiny_task.system.step(x[None], u[None].astype(float))[0])
    if terminated:
        assert reward == -tiny_config.q
    else:
        ds = next_info["x"] - x          # s' - s = x' - x inside D
        expected = -tiny_config.m1 * ds @ ds - tiny_config.m2 * float(u[0]) ** 2
        assert reward == pytest.approx(expected, rel=1e-9, abs=1e-12)


def test_leaving_D_terminates_with_the_penalty(env, tiny_config):
    env.reset(seed=2)
    for _ in range(tiny_config.steps_per_behaviour):
        observation, reward, terminated, truncated, info = env.step(np.array([2.0], dtype=np.float32))
        if terminated:
            break
    assert terminated and not truncated
    assert reward == -tiny_config.q and not info["inside"]
    assert env.observation_space.contains(observation)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(1, dtype=np.float32))


def test_truncated_after_K_steps(tiny_task, tiny_config):
    env = GumowskiMiraEnv(tiny_config.replace(steps_per_behaviour=5), task=tiny_task)
    env.reset(seed=0, options={"x0": FIXED_POINT})          # the true fixed point: u = 0 holds it
    for k in range(5):
        observation, reward, terminated, truncated, info = env.step(np.zeros(1, dtype=np.float32))
        assert reward == pytest.approx(0.0, abs=1e-20) and not terminated
        assert truncated == (k == 4)


def test_reset_runs_the_uncontrolled_map_until_D(env, tiny_task):
    observation, info = env.reset(seed=0, options={"x0": [0.2, 1.8]})   # Fig. 7's start, outside D
    assert info["uncontrolled_steps"] > 0 and tiny_task.region.contains(info["x"])


def test_reset_gives_up_when_D_is_never_entered(tiny_config, tiny_task):
    env = GumowskiMiraEnv(tiny_config, task=tiny_task, max_entry_steps=3)
    with pytest.raises(RuntimeError, match="did not enter D"):
        env.reset(seed=0, options={"x0": [0.2, 1.8]})


def test_bad_use(env, tiny_config, tiny_task):
    with pytest.raises(RuntimeError, match="reset"):
        GumowskiMiraEnv(tiny_config, task=tiny_task).step(np.zeros(1, dtype=np.float32))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan], dtype=np.float32))
    with pytest.raises(ValueError, match="x0"):
        env.reset(options={"x0": [1.0]})
    with pytest.raises(TypeError, match="Config"):
        GumowskiMiraEnv({"b": 0.008})
    with pytest.raises(ValueError, match="render"):
        GumowskiMiraEnv(tiny_config, task=tiny_task, render_mode="human")
