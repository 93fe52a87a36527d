"""chaos_naf: model-free control of chaos with continuous deep Q-learning (Ikemoto & Ushio).

The package stands on four floors, and imports run one way, down (``runs`` → ``ours`` → ``paper``
→ ``base``): a floor imports its own modules and those of the floors below it, never one above.

* :mod:`chaos_naf.base` — the ground floor, what every wing may import: the version, the argument
  checks, atomic files and their ownership; it imports nothing of the package;
* :mod:`chaos_naf.paper` — the paper's method and nothing else: the controlled map, region
  estimation (Sec. II), reward, NAF network, replay buffer, noise, Algorithm 1, the greedy
  closed-loop engine, the controller file and the gymnasium environment;
* :mod:`chaos_naf.ours` — our additions: the method registry and :class:`Config`, bias removal and
  restarts, classical baselines, more maps, a Poincaré map of a flow, robustness, re-learning;
* :mod:`chaos_naf.runs` — run infrastructure: the result cache, the book's runs, ablations, the
  run folder, outcome criteria and intervals, plotting and the command line.

The root itself imports only :mod:`chaos_naf.base` at module level; the names below are imported
on first use, so ``import chaos_naf`` stays light (no torch until a name that needs it is touched).
Importing the package registers a gymnasium environment for every map
(:func:`chaos_naf.ours.systems_registry.register_envs`, numpy only): ``"chaos_naf/GumowskiMira-v0"``
(:class:`chaos_naf.paper.env.GumowskiMiraEnv`), ``"chaos_naf/Henon-v0"``, ``"chaos_naf/Logistic-v0"``
and ``"chaos_naf/RosslerReturnMap-v0"``, each with ``max_episode_steps`` = K of its runs, and the
periodic orbits ``"chaos_naf/Henon-P2-v0"``, ``"chaos_naf/Logistic-P2-v0"`` and
``"chaos_naf/Logistic-P3-v0"``. In the ``chaos-naf`` command the import first guards the command's
start (:func:`_guard_the_command_start`).
"""
from __future__ import annotations

import importlib

from .base.version import __version__


def _is_the_command() -> bool:
    """True when this process is the ``chaos-naf`` command: its console script, or
    ``python -m chaos_naf`` (or ``-m chaos_naf.runs.cli``), read from ``sys.orig_argv``, so that a
    child process is never taken for it."""
    import os
    import sys

    words = list(getattr(sys, "orig_argv", ()))[1:]
    while words and words[0].startswith("-") and words[0] != "-":
        option = words.pop(0)
        if option.startswith("-m"):
            module = option[2:] or (words[0] if words else "")
            return module in ("chaos_naf", "chaos_naf.runs.cli")
        if option.startswith("-c"):
            return False
        if option in ("-X", "-W") and words:
            words.pop(0)
    return bool(words) and os.path.basename(words[0]) == "chaos-naf"


def _guard_the_command_start() -> None:
    """In the ``chaos-naf`` command only, the first thing the package does: a closed standard file
    descriptor (0, 1 or 2) is opened on the null device, so that no file the command opens takes
    its number; and Ctrl-C, SIGTERM or SIGHUP ends the process at once with one line
    (``chaos-naf: interrupted``, ``chaos-naf: terminated by signal N``) and status 128 + N, until
    ``chaos_naf.runs.cli.main`` handles them itself (nothing is written before). A signal that is
    ignored (``nohup``) or has a handler of its own stays as it is."""
    if not _is_the_command():
        return
    import os
    import signal

    for descriptor in (0, 1, 2):
        try:
            os.fstat(descriptor)
        except OSError:
            try:
                null = os.open(os.devnull, os.O_RDWR)   # the lowest free number: this one, as the lower are open
                if null != descriptor:
                    os.dup2(null, descriptor)
                    os.close(null)
            except OSError:
                pass

    def stop(signum, frame):
        line = "interrupted" if signum == signal.SIGINT else f"terminated by signal {signum}"
        try:
            os.write(2, f"chaos-naf: {line}\n".encode())
        except OSError:
            pass
        os._exit(128 + signum)

    stop.chaos_naf_start_up = True
    for name, default in (("SIGINT", signal.default_int_handler), ("SIGTERM", signal.SIG_DFL),
                          ("SIGHUP", signal.SIG_DFL)):
        signum = getattr(signal, name, None)
        try:
            if signum is not None and signal.getsignal(signum) is default:
                signal.signal(signum, stop)
        except (ValueError, OSError):   # not the main thread
            pass


_guard_the_command_start()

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
    "evaluate": "runs.run_evaluation",
    "train_run": "runs.run_folder",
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
