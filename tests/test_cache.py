"""The book's result cache: keys that follow what makes a result, and a faithful round trip."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from chaos_naf.cache import TRAINING_MODULES, cache_key, cached_train
from chaos_naf.systems import GumowskiMira


def test_training_path_imports_only_hashed_modules():
    # Run in a fresh interpreter: this process has imported every module of the package already.
    # The bias-removal method imports chaos_naf.improvement lazily, so it is imported here too.
    code = ("import sys, chaos_naf.experiments, chaos_naf.improvement, chaos_naf.trainer\n"
            "print(' '.join(sorted(m.split('.', 1)[1] for m in sys.modules if m.startswith('chaos_naf.'))))")
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert set(loaded) <= set(TRAINING_MODULES), f"hash these modules too: {set(loaded) - set(TRAINING_MODULES)}"


def test_key_follows_config_seeds_and_system(tiny_config):
    key = cache_key(tiny_config, [0, 1])
    assert key == cache_key(tiny_config, [0, 1])
    assert key != cache_key(tiny_config, [0, 2])
    assert key != cache_key(tiny_config.replace(ou_sigma=0.3), [0, 1])
    assert key != cache_key(tiny_config, [0, 1], GumowskiMira())
    assert cache_key(tiny_config, [0, 1], GumowskiMira(b=0.009)) != cache_key(tiny_config, [0, 1], GumowskiMira())


def test_round_trip_gives_the_same_learners(tiny_config, tmp_path):
    first = cached_train(tiny_config, [3], tmp_path, progress=False)
    assert len(list(tmp_path.glob("train-*.npz"))) == 1
    again = cached_train(tiny_config, [3], tmp_path, progress=False)
    for a, b in zip(first.network.params, again.network.params):
        np.testing.assert_array_equal(a.detach().numpy(), b.detach().numpy())
    for name, values in first.history.items():
        np.testing.assert_array_equal(values, again.history[name])
    assert again.task.region == first.task.region
    assert not list(tmp_path.glob("*.tmp")), "no temporary file may be left behind"


def test_a_custom_system_is_cached_under_its_own_key(tiny_config, tmp_path):
    system = GumowskiMira(b=0.009)
    result = cached_train(tiny_config, [0], tmp_path, progress=False, system=system)
    assert result.task.system.b == pytest.approx(0.009)
    loaded = cached_train(tiny_config, [0], tmp_path, progress=False, system=system)
    assert loaded.task.system.b == pytest.approx(0.009)
