"""chaos_naf: model-free control of chaos with continuous deep Q-learning (Ikemoto & Ushio).

The package has three wings, and imports run one way (``runs`` → ``ours`` → ``paper``):

* :mod:`chaos_naf.paper` — the paper's method and nothing else: the controlled map, region
  estimation (Sec. II), reward, NAF network, replay buffer, noise, Algorithm 1, the greedy
  closed-loop engine, the controller file and the gymnasium environment;
* :mod:`chaos_naf.ours` — our additions: the method registry and :class:`Config`, bias removal and
  restarts, classical baselines, more maps, a Poincaré map of a flow, robustness, re-learning;
* :mod:`chaos_naf.runs` — run infrastructure: the result cache, the book's runs, ablations, the
  run folder, outcome criteria and intervals, plotting and the command line.

The names below are imported on first use, so ``import chaos_naf`` stays light (no torch until a
name that needs it is touched). Importing the package registers a gymnasium environment for every
map (:mod:`chaos_naf.ours.systems_registry`): ``"chaos_naf/GumowskiMira-v0"``
(:class:`chaos_naf.paper.env.GumowskiMiraEnv`), ``"chaos_naf/Henon-v0"``, ``"chaos_naf/Logistic-v0"``
and ``"chaos_naf/RosslerReturnMap-v0"``, each with ``max_episode_steps`` = K of its runs.
"""
from __future__ import annotations

import importlib

__version__ = "0.1.0"

#: Public name → the module that defines it.
_EXPORTS = {
    # the paper's method (chaos_naf.paper)
    "AlgorithmConfig": "paper.config",
    "TrainingResult": "paper.algorithm",
    "Controller": "paper.controller",
    "ControllerFileError": "paper.controller",
    "ControlledMap": "paper.systems",
    "GumowskiMira": "paper.systems",
    "BoxRegion": "paper.region",
    "estimate_fixed_points": "paper.region",
    "QuadraticReward": "paper.reward",
    "NAFEnsemble": "paper.network",
    "make_task": "paper.task",
    "ControlLaw": "paper.evaluation",
    "closed_loop": "paper.evaluation",
    "simulate": "paper.evaluation",
    "ControlledMapEnv": "paper.env",
    "GumowskiMiraEnv": "paper.env",
    # the methods and our additions (chaos_naf.ours)
    "Config": "ours.methods",
    "METHODS": "ours.methods",
    "train": "ours.methods",
    "Henon": "ours.maps",
    "Logistic": "ours.maps",
    "Rescaled": "ours.maps",
    "RosslerReturnMap": "ours.flows",
    "SYSTEMS": "ours.systems_registry",
    # run infrastructure (chaos_naf.runs)
    "cached_train": "runs.cache",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'chaos_naf' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))


def _register_env() -> None:
    """Register every map's gymnasium id (light: the maps are imported when an env is made)."""
    from .ours.systems_registry import register_envs

    register_envs()


_register_env()
