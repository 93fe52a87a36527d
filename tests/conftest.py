"""Shared fixtures: the paper's map, its estimated region, and a tiny training configuration."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from chaos_naf import Config
from chaos_naf.paper.region import estimate_fixed_points
from chaos_naf.paper.systems import GumowskiMira
from chaos_naf.paper.task import make_task

# The networks are tiny: on a shared 2-core machine torch's default intra-op threads oversubscribe
# the cores and make every small matmul and backward ~50x slower (measured: a 4-learner behaviour
# went from 78 s to 14 s under load). One thread keeps the suite fast and its timing predictable.
torch.set_num_threads(1)

#: The paper's estimated fixed point (Sec. IV) and the true one it approximates.
PAPER_ESTIMATE = np.array([0.994, 0.001])
TRUE_FIXED_POINT = np.array([1.0, 0.0])

#: A training run of well under a second per call (two short behaviours, small observation).
TINY = dict(behaviours=2, steps_per_behaviour=400, update_interval=20, observe_initial=2000,
            observe_steps=2000, eval_starts=2, final_eval_starts=4, learning_starts=8)


@pytest.fixture
def gm() -> GumowskiMira:
    """The controlled Gumowski-Mira map with the paper's b = 0.008, eta = -0.8, gain 0.1."""
    return GumowskiMira()


@pytest.fixture(scope="session")
def paper_estimate():
    """Sec. II with the paper's eps = 0.02, p = 1 and the package defaults, seed 0 (about 1 s)."""
    return estimate_fixed_points(GumowskiMira())


@pytest.fixture(scope="session")
def tiny_config() -> Config:
    return Config(**TINY)


@pytest.fixture(scope="session")
def tiny_task(tiny_config):
    """The task of ``tiny_config``, estimated once and shared (pass it as ``task=``)."""
    return make_task(tiny_config)


@pytest.fixture(scope="session")
def paper_task():
    """The task with the default (paper) configuration: D around the estimate of seed 0."""
    return make_task(Config())
