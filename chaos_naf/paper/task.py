"""The paper's task assembled from a :class:`~chaos_naf.paper.config.AlgorithmConfig`: system, region D, reward."""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .config import AlgorithmConfig
from .region import BoxRegion, RegionEstimate, estimate_fixed_points
from .reward import QuadraticReward
from .systems import ControlledMap, GumowskiMira

__all__ = ["Task", "make_task"]


class Task(NamedTuple):
    """What Algorithm 1 needs before its first behaviour (lines 1–4)."""

    system: ControlledMap
    region: BoxRegion
    reward: QuadraticReward
    estimate: RegionEstimate | None


def make_task(config: AlgorithmConfig, system: ControlledMap | None = None, region: BoxRegion | None = None) -> Task:
    """Build the task: the Gumowski–Mira map with the config's b and eta (unless ``system`` is
    given), the region D around the estimated fixed point (unless ``region`` is given; Sec. II),
    and the reward of Eq. (6) with ``M1 = m1 I``, ``M2 = m2 I``."""
    system = system if system is not None else GumowskiMira(b=config.b, eta=config.eta)
    estimate = None
    if region is None:
        estimate = estimate_fixed_points(system, n_initial=config.observe_initial, n_steps=config.observe_steps,
                                         eps=config.eps, p=config.p, seed=config.region_seed,
                                         init_low=config.init_low, init_high=config.init_high)
        region = BoxRegion.around(estimate.fixed_point, config.region_half_width)
    reward = QuadraticReward(config.m1 * np.eye(system.state_dim), config.m2 * np.eye(system.input_dim), config.q)
    return Task(system, region, reward, estimate)
