"""chaos_naf: model-free control of chaos with continuous deep Q-learning (Ikemoto & Ushio).

The names below are imported on first use, so ``import chaos_naf`` stays light (no torch until a
name that needs it is touched). Importing the package registers the gymnasium environment
``"chaos_naf/GumowskiMira-v0"`` (:class:`chaos_naf.env.GumowskiMiraEnv`).
"""
from __future__ import annotations

import importlib

__version__ = "0.1.0"

#: Public name → the module that defines it.
_EXPORTS = {
    "Config": "config",
    "METHODS": "config",
    "train": "trainer",
    "TrainingResult": "trainer",
    "Controller": "controller",
    "ControllerFileError": "controller",
    "GumowskiMira": "systems",
    "Henon": "systems",
    "Logistic": "systems",
    "Rescaled": "systems",
    "RosslerReturnMap": "flows",
    "ControlledMap": "systems",
    "BoxRegion": "region",
    "estimate_fixed_points": "region",
    "QuadraticReward": "reward",
    "NAFEnsemble": "network",
    "make_task": "task",
    "GumowskiMiraEnv": "env",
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
    import gymnasium

    env_id = "chaos_naf/GumowskiMira-v0"
    if env_id not in gymnasium.registry:
        gymnasium.register(id=env_id, entry_point="chaos_naf.env:GumowskiMiraEnv")


_register_env()
