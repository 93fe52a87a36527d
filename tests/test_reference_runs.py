"""Training results are bitwise those recorded (see ``tests/reference_runs.py``): on the reference
engine those of revision fa2c3fb, on the compiled engine those recorded with it.

The map is chaotic, so a run's numbers depend on how the machine rounds: CPUs whose BLAS and libm
kernels differ (AVX-512 against AVX2, say) give runs that differ from the first steps on, with the
same code. Every reference set of ``REFERENCE_FILES`` was recorded on one such kind of CPU:

* ``reference_fa2c3fb.npz``: at revision fa2c3fb itself, on the machines the project was built on
  until 2026-12-15;
* ``reference_fa2c3fb_amd_avx2.npz``: on an AMD EPYC with AVX2 and no AVX-512 (2026-12-17), at
  revision a728bee, whose training arithmetic is fa2c3fb's (bitwise, on the first kind of CPU).

and for the compiled engine ``reference_compiled_amd_avx2.npz`` (``COMPILED_FILE``), on the second
kind. A case passes when its run equals, bitwise and in every array, the set of its engine that its
first recorded array agrees with; a run that agrees with no set (a change of the arithmetic, or
another kind of CPU) fails and says which.
"""
from __future__ import annotations

import numpy as np
import pytest

from reference_runs import COMPILED_FILE, REFERENCE_FILE, cases, run_case

CASES = cases()
REFERENCE_FILES = {"reference": (REFERENCE_FILE, REFERENCE_FILE.with_name("reference_fa2c3fb_amd_avx2.npz")),
                   "compiled": (COMPILED_FILE,)}


@pytest.fixture(scope="module")
def references():
    sets = {}
    for engine, paths in REFERENCE_FILES.items():
        sets[engine] = {}
        for path in paths:
            with np.load(path) as data:
                sets[engine][path.name] = {key: data[key] for key in data.files}
    return sets


def _recorded(reference: dict, name: str) -> dict:
    return {key.split(":", 1)[1]: value for key, value in reference.items() if key.startswith(f"{name}:")}


@pytest.mark.parametrize("engine", list(REFERENCE_FILES))
@pytest.mark.parametrize("name", list(CASES))
def test_training_is_bitwise_the_recorded_one(name, engine, references):
    config, seeds, system = CASES[name]
    arrays = run_case(config, seeds, system, engine)
    references = references[engine]
    first = "history/learning_curve"
    matching = [label for label, reference in references.items()
                if np.array_equal(arrays[first], _recorded(reference, name).get(first), equal_nan=True)]
    assert matching, (f"{name}: the learning curve equals none of the recorded ones ({', '.join(references)}): "
                      "the arithmetic changed, or this CPU rounds like none of the recorded kinds")
    expected = _recorded(references[matching[0]], name)
    assert set(arrays) <= set(expected), f"outputs not recorded ({matching[0]}): {sorted(set(arrays) - set(expected))}"
    # At fa2c3fb every result carried attempts (ones) and restarts (zeros); the paper's method no
    # longer records what it never does.
    for key in set(expected) - set(arrays):
        assert key in ("attempts", "restarts"), f"{name}: {key} is no longer computed"
        assert np.all(expected[key] == (1 if key == "attempts" else 0))
    for key, value in arrays.items():
        np.testing.assert_array_equal(value, expected[key], err_msg=f"{name}: {key} differs from the recorded "
                                                                    f"({matching[0]})")
