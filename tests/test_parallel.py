"""Training on several processes (chaos_naf.runs.parallel): bitwise the one-process run, and kept in
one process for a plant whose rows step together."""
from __future__ import annotations

import numpy as np

from chaos_naf import train
from chaos_naf.paper.systems import GumowskiMira
from chaos_naf.paper.task import make_task
from chaos_naf.runs.parallel import train_in_parallel


def _same(a, b) -> bool:
    return all(np.array_equal(np.asarray(a.history[k]), np.asarray(b.history[k]), equal_nan=True) for k in a.history) \
        and all(np.array_equal(np.asarray(a.final[k]), np.asarray(b.final[k]), equal_nan=True) for k in a.final)


class CoupledMap(GumowskiMira):
    """The Gumowski–Mira map with a rounding-level pull towards the batch mean: a row's next state
    depends on the rows stepped with it, as in a batch integrated by one adaptive ODE solve."""

    rows_independent = False

    def _step(self, x, u):
        return super()._step(x, u) + 1e-12 * x.mean(axis=0)


class CoupledButClaimsIndependence(CoupledMap):
    rows_independent = True


def test_two_processes_give_the_one_process_run_bitwise(tiny_config, tiny_task):
    seeds = [0, 1, 2, 3]
    alone = train(tiny_config, seeds, task=tiny_task, progress=False)
    assert _same(train_in_parallel(tiny_config, seeds, workers=2, task=tiny_task), alone)


def test_a_plant_whose_rows_step_together_trains_in_one_process(tiny_config):
    seeds = [0, 1, 2, 3]
    config = tiny_config.replace(behaviours=1)
    coupled = make_task(config, system=CoupledMap())
    alone = train(config, seeds, task=coupled, progress=False)
    assert _same(train_in_parallel(config, seeds, workers=2, task=coupled), alone)
    # the coupling is real: split over two processes, the same plant gives another run
    claims = make_task(config, system=CoupledButClaimsIndependence())
    assert not _same(train_in_parallel(config, seeds, workers=2, task=claims),
                     train(config, seeds, task=claims, progress=False))
