"""The book's result cache (chaos_naf.runs.cache): keys that follow what makes a result, and a
faithful round trip for both methods."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import chaos_naf
from chaos_naf import Config
from chaos_naf.ours.bias_removal import BiasRemovalResult
from chaos_naf.paper.algorithm import TrainingResult
from chaos_naf.base.files import dumps_json
from chaos_naf.paper.systems import GumowskiMira
from chaos_naf.runs.cache import TRAINING_SOURCES, cache_key, cached_train

from conftest import TINY

PACKAGE = Path(chaos_naf.__file__).resolve().parent


def test_training_sources_are_both_method_wings_and_the_cache():
    wings = {p.relative_to(PACKAGE).as_posix() for wing in ("base", "paper", "ours")
             for p in (PACKAGE / wing).glob("*.py")}
    runs = {"runs/cache.py", "runs/parallel.py", "runs/provenance.py", "runs/result_arrays.py", "runs/store.py"}
    assert set(TRAINING_SOURCES) == (wings - {"ours/sb3.py"}) | runs


def test_training_runs_import_only_hashed_modules(tmp_path):
    """A cached training run of each method, in a fresh interpreter (this process has imported every
    module already), loads no package module whose source is not in the key. The package root
    (its version is in the key) and the ``runs`` package (a docstring) are all else it may load."""
    code = textwrap.dedent(f"""
        import sys
        import chaos_naf
        from chaos_naf import Config
        from chaos_naf.runs.cache import cached_train
        tiny = {TINY!r}
        cached_train(Config.for_method("paper", **tiny), [0], {str(tmp_path)!r}, progress=False)
        cached_train(Config.for_method("bias-removal", **tiny, retrain_attempts=0, probe_steps=20,
                                       self_check_runs=1), [0], {str(tmp_path)!r}, progress=False)
        print(chaos_naf.__file__)
        print(" ".join(sorted(m for m in sys.modules if m.startswith("chaos_naf."))))
    """)
    # the package this process imported, whatever is installed
    path = [str(PACKAGE.parent), *filter(None, os.environ.get("PYTHONPATH", "").split(os.pathsep))]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(path)}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                          cwd=Path(__file__).parent, env=env)
    assert done.returncode == 0, done.stderr
    imported, modules = done.stdout.strip().splitlines()[-2:]
    assert Path(imported).resolve() == PACKAGE / "__init__.py"
    loaded = modules.split()
    assert "chaos_naf.ours.bias_removal" in loaded and "chaos_naf.paper.algorithm" in loaded

    def source(module: str) -> str:
        parts = module.split(".")[1:]
        path = PACKAGE.joinpath(*parts)
        return (path / "__init__.py" if path.is_dir() else path.with_suffix(".py")).relative_to(PACKAGE).as_posix()

    unhashed = {source(m) for m in loaded} - set(TRAINING_SOURCES) - {"runs/__init__.py"}
    assert not unhashed, f"hash these modules too: {sorted(unhashed)}"


def test_key_follows_config_seeds_and_system(tiny_config):
    key = cache_key(tiny_config, [0, 1])
    assert key == cache_key(tiny_config, [0, 1])
    assert key != cache_key(tiny_config, [0, 2])
    assert key != cache_key(tiny_config.replace(ou_sigma=0.3), [0, 1])
    assert key != cache_key(tiny_config.replace(method="bias-removal"), [0, 1])
    assert key != cache_key(tiny_config, [0, 1], GumowskiMira())
    assert cache_key(tiny_config, [0, 1], GumowskiMira(b=0.009)) != cache_key(tiny_config, [0, 1], GumowskiMira())


def test_round_trip_gives_the_same_learners(tiny_config, tmp_path):
    first = cached_train(tiny_config, [3], tmp_path, progress=False)
    assert len(list(tmp_path.glob("train-*.npz"))) == 1
    again = cached_train(tiny_config, [3], tmp_path, progress=False)
    assert type(first) is type(again) is TrainingResult
    for a, b in zip(first.network.params, again.network.params):
        np.testing.assert_array_equal(a.detach().numpy(), b.detach().numpy())
    for name, values in first.history.items():
        np.testing.assert_array_equal(values, again.history[name])
    for name, values in first.final.items():
        np.testing.assert_array_equal(values, again.final[name])
    assert again.task.region == first.task.region
    assert again.bias is None and again.trained_seeds == [3]
    assert not list(tmp_path.glob("*.tmp")), "no temporary file may be left behind"


def test_round_trip_of_the_bias_removal_method_keeps_its_records(tmp_path):
    config = Config.for_method("bias-removal", **TINY, retrain_attempts=0, probe_steps=50, self_check_runs=1)
    first = cached_train(config, [1, 2], tmp_path, progress=False)
    again = cached_train(config, [1, 2], tmp_path, progress=False)
    assert type(first) is type(again) is BiasRemovalResult
    for name in ("bias", "restarts", "fixed_point_estimates", "self_check_passed", "attempts",
                 "first_attempt_capture", "first_attempt_policy_capture"):
        np.testing.assert_array_equal(getattr(again, name), getattr(first, name), err_msg=name)
    records = [[result.learner_record(i) for i in range(2)] for result in (first, again)]
    assert dumps_json(records[0]) == dumps_json(records[1])      # NaN estimates compare as null


def test_a_custom_system_is_cached_under_its_own_key(tiny_config, tmp_path):
    system = GumowskiMira(b=0.009)
    result = cached_train(tiny_config, [0], tmp_path, progress=False, system=system)
    assert result.task.system.b == pytest.approx(0.009)
    loaded = cached_train(tiny_config, [0], tmp_path, progress=False, system=system)
    assert loaded.task.system.b == pytest.approx(0.009)
