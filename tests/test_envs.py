"""Every map of the package as a registered gymnasium environment, its episode length in the spec."""
from __future__ import annotations

import subprocess
import sys
import textwrap
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import chaos_naf
from chaos_naf.ours import systems_registry as registry
from chaos_naf.paper.env import ControlledMapEnv, GumowskiMiraEnv

IDS = {"gumowski-mira": "chaos_naf/GumowskiMira-v0", "henon": "chaos_naf/Henon-v0",
       "logistic": "chaos_naf/Logistic-v0", "rossler": "chaos_naf/RosslerReturnMap-v0"}


def test_every_map_is_registered_with_its_episode_length():
    for name, env_id in IDS.items():
        spec = gymnasium.spec(env_id)
        assert registry.SYSTEMS[name].env_id == env_id
        assert spec.max_episode_steps == registry.default_config(name).steps_per_behaviour
    assert gymnasium.spec(IDS["gumowski-mira"]).max_episode_steps == chaos_naf.Config().steps_per_behaviour == 10800
    chaos_naf._register_env()          # a second registration changes nothing
    assert gymnasium.spec(IDS["henon"]).max_episode_steps == 1500


@pytest.mark.parametrize("name", ["henon", "logistic", "rossler"])
def test_each_registered_env_passes_the_checker_and_is_the_cli_s_task(name):
    env = gymnasium.make(IDS[name])
    inner = env.unwrapped
    assert isinstance(inner, ControlledMapEnv) and env.spec.max_episode_steps == inner.config.steps_per_behaviour
    config, task = registry.build_task(name, registry.default_config(name))
    assert inner.config == config and inner.region == task.region       # what `train --system` trains on
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # e.g. the advice to normalise the action range to [-1, 1]
        check_env(inner, skip_render_check=True)
    first, info = env.reset(seed=3)
    again, _ = env.reset(seed=3)
    np.testing.assert_array_equal(first, again)
    assert env.observation_space.contains(first) and info["inside"]
    observation, reward, terminated, truncated, info = env.step(np.zeros(1, dtype=np.float32))
    assert np.isfinite(reward) and reward <= 0 and env.observation_space.contains(observation)
    env.close()


def test_the_paper_s_env_with_its_spec(tiny_config, tiny_task):
    env = gymnasium.make(IDS["gumowski-mira"], config=tiny_config, task=tiny_task)
    assert isinstance(env.unwrapped, GumowskiMiraEnv)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_the_time_limit_truncates_at_the_spec_s_length():
    env = gymnasium.make(IDS["logistic"], max_episode_steps=3)
    centre = np.asarray(env.unwrapped.region.center)
    env.reset(seed=0, options={"x0": centre})      # at x_hat_f: three uncontrolled steps stay in D
    ends = [env.step(np.zeros(1, dtype=np.float32))[2:4] for _ in range(3)]
    assert ends == [(False, False), (False, False), (False, True)]


def test_a_general_env_needs_a_task_and_a_matching_config(tiny_config, tiny_task):
    with pytest.raises(TypeError, match="needs a task"):
        ControlledMapEnv(tiny_config)
    config, task = registry.build_task("logistic", registry.default_config("logistic"))
    env = ControlledMapEnv(config, task)
    assert env.observation_space.shape == (1,)
    with pytest.raises(ValueError, match="start box"):
        ControlledMapEnv(tiny_config, task)                       # a 2-D start box for a 1-D map
    with pytest.raises(ValueError, match="learner's config"):
        registry.make_env("henon", task=task)                     # units of D: the config must come along


def test_an_id_with_the_package_prefix_needs_no_import_of_the_package_first():
    """Gymnasium 1.x reads no plugin entry points: ``"chaos_naf:<id>"`` makes gymnasium import the
    package (which registers every map) before it looks the id up; a second registration, as a later
    ``import chaos_naf`` does, neither warns nor changes the registry."""
    code = textwrap.dedent("""
        import sys, warnings
        import gymnasium
        assert "chaos_naf" not in sys.modules
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")      # the env checker's advice on the action range
            env = gymnasium.make("chaos_naf:chaos_naf/Henon-v0")
            env.reset(seed=0)
        before = {key: str(spec) for key, spec in gymnasium.registry.items()}
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            import chaos_naf
            from chaos_naf.ours.systems_registry import register_envs
            register_envs()
            chaos_naf._register_env()
        assert {key: str(spec) for key, spec in gymnasium.registry.items()} == before
        gymnasium.make("chaos_naf/Henon-v0", disable_env_checker=True)
        print(type(env.unwrapped).__name__, env.spec.max_episode_steps)
    """)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["ControlledMapEnv", str(registry.resolve("henon").steps_per_behaviour)]


def test_the_registration_is_light():
    """In a fresh interpreter: gymnasium loads nothing of the package by itself (Gymnasium 1.x
    reads no plugin entry points); ``import chaos_naf`` registers every id without importing torch
    or numba (string entry points, numpy only), and the ids can then be made."""
    code = textwrap.dedent("""
        import sys, warnings
        import gymnasium
        assert "chaos_naf" not in sys.modules and "torch" not in sys.modules
        import chaos_naf
        ids = sorted(key for key in gymnasium.registry if key.startswith("chaos_naf/"))
        heavy = sorted(name for name in ("torch", "numba", "scipy", "matplotlib") if name in sys.modules)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")      # the env checker's advice on the action range
            env = gymnasium.make("chaos_naf/Henon-v0")
            env.reset(seed=0)
        print(" ".join(ids))
        print(" ".join(heavy) or "-")
    """)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    ids, heavy = done.stdout.splitlines()[-2:]
    expected = {spec.env_id for spec in registry.SYSTEMS.values()} | set(registry.ORBIT_ENVS.values())
    assert set(ids.split()) == expected and len(expected) == 7
    assert heavy == "-"
