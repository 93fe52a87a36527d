"""Cached closed-loop evaluations and fixed-point probes of trained controllers, for any method
(NAF learners of the book's runs, SB3 actors): computed once by a build, read by every later
execution (:mod:`chaos_naf.runs.memo`).

* :func:`evaluate_controllers` — per-learner outcomes of groups of stateless controllers from the
  same starts (the package's ``closed_loop`` on a :class:`~chaos_naf.ours.bank.ControllerBank`,
  summarised by ``closed_loop_metrics``), one ``.npz`` per group;
* :func:`probe_fixed_points` — the bias-removal method's closed-loop fixed-point probe
  (:func:`~chaos_naf.ours.fixed_point_probe.closed_loop_fixed_point`) of any policy ensemble with ``act``;
* :func:`cached_bank_over_starts`, :func:`cached_bank_loops` (many at once, on every core),
  :func:`cached_closed_loop` —
  :func:`~chaos_naf.ours.bank.bank_over_starts` and ``closed_loop`` (any of the package's
  controllers and plants, perturbations included), stored whole;
* :func:`evaluation_starts`, :func:`with_bias` — the same starts for every learner; the same
  controllers with a bias removed.

An evaluation's key hashes the controllers themselves (weights, bias, precision, region), the
plant, the starts, the steps, the target and the settle settings; a probe's key the weights, the
plant, the region and the probe settings; a bank loop's the plant and controllers (their code and
whole state), the starts, the steps and every option; all of them this module's source besides
what :mod:`~chaos_naf.runs.memo` always covers.
"""
from __future__ import annotations

import copy
import dataclasses
import functools
import json
import os
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np
import torch

from ..ours.bank import ControllerBank, bank_over_starts
from ..ours.fixed_point_probe import FixedPointProbe, closed_loop_fixed_point
from ..paper.controller import Controller
from ..paper.evaluation import ClosedLoop, closed_loop, closed_loop_metrics, random_starts, true_fixed_points_or_none
from .memo import array_digest, compute_all, computation, key_value, made_by_package
from .parallel import default_workers
from .store import fingerprint

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

    from ..ours.methods import Config
    from ..paper.config import AlgorithmConfig
    from ..paper.evaluation import ControlLaw
    from ..paper.systems import ControlledMap
    from ..paper.task import Task

__all__ = ["SETTLE_WINDOW", "SETTLE_TOL", "evaluate_controllers", "probe_fixed_points", "cached_bank_over_starts",
           "cached_bank_loops", "cached_closed_loop", "evaluation_starts", "with_bias", "controllers_digest"]

#: Evaluations hold a start whose state moved less than SETTLE_TOL over SETTLE_WINDOW steps
#: (:func:`~chaos_naf.paper.evaluation.closed_loop`): x_K of K = 10800 steps misplaced by at most
#: 5.4e-11, below "exact" (1e-9).
SETTLE_WINDOW, SETTLE_TOL = 200, 1e-12

#: What computes an evaluation or a probe beyond the method wings (runs.memo only stores results).
_SOURCES = ("runs/evaluations.py",)


def controllers_digest(controllers: Sequence[Controller]) -> str:
    """sha256 of a group of controllers: every weight, bias, precision, region and ``mu_scale``."""
    arrays = []
    for c in controllers:
        arrays += list(c.params) + [np.asarray(c.bias, dtype=float), np.frombuffer(c.precision.encode(), np.uint8),
                                    np.asarray(c.region.low), np.asarray(c.region.high), np.asarray([c.mu_scale])]
    return array_digest(arrays)


def _evaluate(system, controllers, starts, steps, target) -> dict:
    truth = true_fixed_points_or_none(system)
    E, B = len(controllers), len(starts)
    loop = closed_loop(system, ControllerBank(controllers), np.tile(starts, (E, 1)), int(steps), target=target,
                       settle_window=SETTLE_WINDOW, settle_tol=SETTLE_TOL)
    out = closed_loop_metrics(loop, controllers[0].region, truth, E)
    out.update(final_state=loop.final_state.reshape(E, B, -1), final_abs_u=loop.final_abs_u.reshape(E, B),
               final_error=loop.final_error.reshape(E, B))
    return out


def evaluate_controllers(system: ControlledMap, groups: dict, starts: ArrayLike, steps: int,
                         cache_dir: str | os.PathLike, *, target: ArrayLike, workers: int = 1) -> dict:
    """Per-learner outcomes of every group of stateless controllers in ``groups`` (name → E
    controllers, e.g. :meth:`SB3Actors.controllers` or :meth:`Controller.from_training`), each
    controller from the same ``starts`` (B, n) for ``steps`` steps: ``closed_loop_metrics``
    (arrays (E,): ``capture_fraction``, ``final_distance_to_true_fixed_point``, ``steady_abs_u``,
    ``final_distance_to_estimate``) of the package's ``closed_loop`` on a
    :class:`~chaos_naf.ours.bank.ControllerBank`, plus ``final_state`` (E, B, n), ``final_abs_u``
    (E, B) and ``final_error`` (E, B), the distance to ``target``. Each group is cached; the
    missing ones are computed in ``workers`` processes. Returns name → ``(arrays, from_cache)``."""
    starts = np.asarray(starts, dtype=float)
    target = np.asarray(target, dtype=float)
    computations = []
    for controllers in groups.values():
        key = {"controllers": controllers_digest(controllers), "system": fingerprint(system),
               "starts": array_digest([starts]), "steps": int(steps), "target": target.tolist(),
               "settle": [SETTLE_WINDOW, SETTLE_TOL]}
        compute = functools.partial(_evaluate, system, list(controllers), starts, steps, target)
        computations.append(computation("evaluation", key, compute, cache_dir, cost=len(controllers) * len(starts),
                                        required=("capture_fraction", "final_distance_to_true_fixed_point",
                                                  "steady_abs_u", "final_state", "final_abs_u", "final_error"),
                                        sources=_SOURCES))
    return dict(zip(groups, compute_all(computations, workers)))


def _probe(task, network, probe_config) -> dict:
    return closed_loop_fixed_point(task, network, probe_config)._asdict()


PROBE_SETTINGS = ("probe_offsets", "probe_spacings", "probe_steps", "probe_precision", "probe_tolerance",
                  "probe_refinements")


#: Learners per stored probe: a network's probe is computed (and cached) in pieces of this many
#: learners, so that the pieces of one large ensemble share the cores. A learner's probe is its own
#: (every learner's product is a matrix of its own), so the pieces give the numbers of the whole.
PROBE_PIECE = 25


def probe_fixed_points(networks: dict, task: Task, probe_config: Config, cache_dir: str | os.PathLike,
                       workers: int = 1) -> dict:
    """:func:`~chaos_naf.ours.fixed_point_probe.closed_loop_fixed_point` of every network of
    ``networks`` (name → an :class:`~chaos_naf.ours.sb3.SB3Actors` or a NAF's
    :class:`~chaos_naf.paper.network.NAFEnsemble`, each with ``of_learners``) with the probe
    settings of ``probe_config`` (the ``bias-removal`` method's: float64, tolerance 1e-13, three
    refinements). Each network is probed in pieces of :data:`PROBE_PIECE` learners, each piece
    cached (its key hashes the piece's weights ``params`` and ``mu_scale``), the missing ones
    computed in ``workers`` processes, dearest first; the same numbers as one probe of the whole
    network. Returns name → ``(FixedPointProbe, from_cache)``, ``from_cache`` True when every
    piece was read."""
    settings = {name: getattr(probe_config, name) for name in PROBE_SETTINGS}
    computations, pieces_of = [], {}
    for name, network in networks.items():
        pieces_of[name] = []
        for start in range(0, network.n_learners, PROBE_PIECE):
            rows = range(start, min(start + PROBE_PIECE, network.n_learners))
            piece = network if len(rows) == network.n_learners else network.of_learners(rows)
            weights = [p.detach().cpu().numpy() if isinstance(p, torch.Tensor) else np.asarray(p) for p in piece.params]
            key = {"network": array_digest(weights + [np.asarray([piece.mu_scale])]),
                   "system": fingerprint(task.system),
                   "region": [list(task.region.low), list(task.region.high)], "probe": settings}
            pieces_of[name].append(len(computations))
            computations.append(computation("probe", key, functools.partial(_probe, task, piece, probe_config),
                                            cache_dir, cost=piece.n_learners, required=FixedPointProbe._fields,
                                            sources=_SOURCES))
    done = compute_all(computations, workers)
    found = {}
    for name, indices in pieces_of.items():
        fields = {f: np.concatenate([done[i][0][f] for i in indices]) for f in FixedPointProbe._fields}
        found[name] = (FixedPointProbe(**fields), all(done[i][1] for i in indices))
    return found


def cached_bank_over_starts(system: ControlledMap, controllers: Sequence, starts: ArrayLike, steps: int,
                            cache_dir: str | os.PathLike | None, **options: Any) -> dict:
    """:func:`~chaos_naf.ours.bank.bank_over_starts` ``(system, controllers, starts, steps,
    **options)``, stored as ``{cache_dir}/bank-loop-{key}.npz``: the same arrays, computed once.

    The key holds the :func:`~chaos_naf.runs.store.fingerprint` of the plant and controllers
    (their code, every parameter and every piece of state they hold; a stateful one as the loop's
    reset leaves it), the starts, the steps and the options; an observation-noise generator
    (``rng``) enters by its state, and a stored result also holds the state the loop left it in,
    which the generator is given on a read: the next draw is the same, read or computed. A plant
    or controller of a class defined outside the package (a notebook's own) is computed, never
    stored; so is every loop with ``cache_dir=None``."""
    [arrays] = cached_bank_loops([dict(options, system=system, controllers=controllers, starts=starts, steps=steps)],
                                 cache_dir, workers=1)
    return arrays


def cached_bank_loops(loops: Sequence[dict], cache_dir: str | os.PathLike | None,
                      workers: int | None = None) -> list[dict]:
    """:func:`cached_bank_over_starts` of every loop of ``loops`` (each the dict of its arguments:
    ``system``, ``controllers``, ``starts``, ``steps`` and the options), in order; the missing ones
    are computed in ``workers`` forked processes (None: every core), dearest first. The same arrays
    as one call each. Each loop with observation noise needs a generator of its own."""
    generators = [id(loop["rng"]) for loop in loops if loop.get("rng") is not None]
    if len(set(generators)) != len(generators):
        raise ValueError("loops computed together need a generator (rng) each: the draws of one would depend "
                         "on the loops before it")
    requests = [(loop["system"], list(loop["controllers"]), loop["starts"], loop["steps"],
                 {k: v for k, v in loop.items() if k not in ("system", "controllers", "starts", "steps")})
                for loop in loops]
    return _stored_loops("bank-loop", bank_over_starts, requests, cache_dir,
                         ("final_state", "final_input", "last_move", "final_error"),
                         default_workers() if workers is None else workers)


def _one_loop(system, controllers, starts, steps, **options) -> dict:
    return dict(closed_loop(system, controllers[0], starts, steps, **options))


def cached_closed_loop(system: ControlledMap, controller: ControlLaw, starts: ArrayLike, steps: int,
                       cache_dir: str | os.PathLike | None, **options: Any) -> ClosedLoop:
    """:func:`~chaos_naf.paper.evaluation.closed_loop` ``(system, controller, starts, steps,
    **options)`` of one controller, stored as ``{cache_dir}/loop-{key}.npz`` with the key and the
    rules of :func:`cached_bank_over_starts`: the same :class:`ClosedLoop`, computed once."""
    [arrays] = _stored_loops("loop", _one_loop, [(system, [controller], starts, steps, options)], cache_dir,
                             ("final_state", "final_input", "last_move", "diverged", "final_abs_u"))
    return ClosedLoop(**{f.name: arrays.get(f.name) for f in dataclasses.fields(ClosedLoop)})


def _reset_copy(controller, starts: np.ndarray):
    twin = copy.deepcopy(controller)
    twin.reset(starts)
    return twin


def _stored_loops(kind: str, run, requests: list, cache_dir, required: tuple, workers: int = 1) -> list[dict]:
    """``run(system, controllers, starts, steps, **options)`` (a dict of arrays) of every request
    ``(system, controllers, starts, steps, options)`` through the store, the missing ones in
    ``workers`` processes."""
    results: list = [None] * len(requests)
    entries, stored = [], []
    for i, (system, controllers, starts, steps, options) in enumerate(requests):
        rng = options.get("rng")
        if cache_dir is None or not all(made_by_package(o) for o in (system, *controllers)):
            results[i] = run(system, controllers, starts, steps, **options)
            continue
        starts = np.asarray(starts, dtype=float)
        plain = {k: v for k, v in options.items() if k != "rng"}
        # A stateful controller (delayed feedback) enters as the loop starts it: reset on the starts.
        as_started = [_reset_copy(c, starts) if c.stateful else c for c in controllers]
        key = {"objects": fingerprint((system, as_started)),
               "starts": array_digest([starts]), "steps": int(steps), "options": plain,
               "rng": None if rng is None else rng.bit_generator.state}

        def compute(system=system, controllers=controllers, starts=starts, steps=steps, options=options) -> dict:
            arrays = dict(run(system, controllers, starts, steps, **options))
            if options.get("rng") is not None:
                arrays["rng_state_after"] = np.array(json.dumps(options["rng"].bit_generator.state))
            return arrays

        entries.append(computation(kind, key_value(key), compute, cache_dir,
                                   cost=len(controllers) * len(starts), sources=_SOURCES,
                                   required=required + (("rng_state_after",) if rng is not None else ())))
        stored.append(i)
    for i, (arrays, _) in zip(stored, compute_all(entries, workers)):
        arrays = dict(arrays)
        state = arrays.pop("rng_state_after", None)
        rng = requests[i][4].get("rng")
        if rng is not None:
            rng.bit_generator.state = json.loads(str(state))
        results[i] = arrays
    return results


def evaluation_starts(task: Task, config: AlgorithmConfig, count: int, seed: int) -> np.ndarray:
    """``count`` starts on the attractor (B, n) drawn as the trainer's evaluation draws them
    (:func:`~chaos_naf.paper.evaluation.random_starts`: uniform in the start box, ``start_burn_in``
    uncontrolled steps), from one generator of ``seed``: the same starts for every learner."""
    return random_starts(task.system, [np.random.default_rng(seed)], int(count), config.init_low, config.init_high,
                         config.start_burn_in)[0]


def with_bias(controllers: Sequence[Controller], bias: ArrayLike, precision: str) -> list[Controller]:
    """The same controllers with ``bias`` (E, m) subtracted, evaluated in ``precision``."""
    return [Controller(c.params, c.mu_scale, c.region, bias=b, precision=precision)
            for c, b in zip(controllers, np.asarray(bias, dtype=float))]
