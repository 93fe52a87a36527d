"""Training results are bitwise those recorded at revision fa2c3fb (see ``tests/reference_runs.py``)."""
from __future__ import annotations

import numpy as np
import pytest

from reference_runs import REFERENCE_FILE, cases, run_case

CASES = cases()


@pytest.fixture(scope="module")
def reference():
    with np.load(REFERENCE_FILE) as data:
        return {key: data[key] for key in data.files}


@pytest.mark.parametrize("name", list(CASES))
def test_training_is_bitwise_the_recorded_one(name, reference):
    config, seeds, system = CASES[name]
    arrays = run_case(config, seeds, system)
    expected = {key.split(":", 1)[1]: value for key, value in reference.items() if key.startswith(f"{name}:")}
    assert set(arrays) <= set(expected), f"outputs not recorded at fa2c3fb: {sorted(set(arrays) - set(expected))}"
    # At fa2c3fb every result carried attempts (ones) and restarts (zeros); the paper's method no
    # longer records what it never does.
    for key in set(expected) - set(arrays):
        assert key in ("attempts", "restarts"), f"{name}: {key} is no longer computed"
        assert np.all(expected[key] == (1 if key == "attempts" else 0))
    for key, value in arrays.items():
        np.testing.assert_array_equal(value, expected[key], err_msg=f"{name}: {key} differs from fa2c3fb")
