"""Chapter 11's runs: Stable-Baselines3 learners (:mod:`chaos_naf.ours.sb3`) trained, evaluated and
bias-removed beside the book's NAF runs, every expensive result cached.

* :func:`train_rows` — the SB3 learners of several rows (agent, settings, seeds, budget), one
  ``.npz`` per learner;
* :func:`evaluate_controllers` — per-learner outcomes of groups of stateless controllers from the
  same starts (the package's ``closed_loop`` on a :class:`~chaos_naf.ours.bank.ControllerBank`,
  summarised by ``closed_loop_metrics``), one ``.npz`` per group;
* :func:`probe_fixed_points` — the bias-removal method's closed-loop fixed-point probe
  (:func:`~chaos_naf.ours.bias_removal.closed_loop_fixed_point`) of SB3 actors or NAF networks;
* :func:`outcome_row`, :func:`comparison_table` — the comparison: learners that capture, are
  precise and exact (:mod:`chaos_naf.runs.outcomes`), with Wilson intervals.

What is missing from the cache is computed in forked worker processes (``workers``), the dearest
computation first; a result does not depend on the number of workers.

Keys (sha256, 24 hex digits) hash everything that determines a result: a learner's agent,
settings, config, plant, region, seed, budget and checkpoints; an evaluation's controllers themselves (weights,
bias, precision, region), the plant, starts, steps and settle settings; a probe's actors, region
and probe settings; always the versions of Python, stable-baselines3, torch, gymnasium, numpy and
scipy and the source, as imported, of every module of ``chaos_naf/paper`` and ``chaos_naf/ours``
(:data:`METHOD_SOURCES`), and for evaluations and probes this module's too. A damaged entry is computed again.
"""
from __future__ import annotations

import functools
import hashlib
import json
import multiprocessing
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import numpy as np

from .. import __version__
from ..ours.bank import ControllerBank
from ..ours.bias_removal import FixedPointProbe, closed_loop_fixed_point
from ..ours.sb3 import SB3Actors, sb3_settings, train_learner
from ..paper.controller import Controller
from ..paper.evaluation import closed_loop, closed_loop_metrics, random_starts, true_fixed_points_or_none
from ..paper.files import write_npz_atomically
from .outcomes import captures, exact, precise, share_confidence_interval

__all__ = ["METHOD_SOURCES", "Row", "SB3Run", "learner_key", "train_rows", "evaluate_controllers",
           "probe_fixed_points", "outcome_row", "evaluation_starts", "with_bias", "comparison_table", "SETTLE_WINDOW",
           "SETTLE_TOL"]

_PACKAGE = Path(__file__).resolve().parent.parent

#: Evaluations hold a start whose state moved less than SETTLE_TOL over SETTLE_WINDOW steps
#: (:func:`~chaos_naf.paper.evaluation.closed_loop`): x_K of K = 10800 steps misplaced by at most
#: 5.4e-11, below "exact" (1e-9).
SETTLE_WINDOW, SETTLE_TOL = 200, 1e-12


def _digest(names: Sequence[str]) -> str:
    digest = hashlib.sha256()
    for name in names:
        digest.update(name.encode())
        digest.update((_PACKAGE / name).read_bytes())
    return digest.hexdigest()


#: The modules a learner's training or evaluation may execute: both method wings (the SB3 module
#: included), as imported; evaluations and probes add this module.
METHOD_SOURCES = tuple(sorted(p.relative_to(_PACKAGE).as_posix() for wing in ("paper", "ours")
                              for p in (_PACKAGE / wing).glob("*.py")))
_TRAINING_DIGEST = _digest(METHOD_SOURCES)
_EVALUATION_DIGEST = _digest(METHOD_SOURCES + ("runs/sb3_runs.py",))


def _versions() -> dict:
    import gymnasium
    import scipy
    import stable_baselines3
    import torch

    return {"chaos_naf": __version__, "python": platform.python_implementation() + " " + sys.version.split()[0],
            "machine": platform.machine(), "stable_baselines3": stable_baselines3.__version__,
            "torch": torch.__version__, "numpy": np.__version__, "scipy": scipy.__version__,
            "gymnasium": gymnasium.__version__}


def _hash(data) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:24]


def _array_digest(arrays) -> str:
    digest = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        digest.update(f"{a.dtype.str}{a.shape}".encode())
        digest.update(a.tobytes())
    return digest.hexdigest()


def _read(path: Path) -> dict | None:
    """The arrays of an entry, None when it is missing or damaged."""
    if not path.exists():
        return None
    try:
        with np.load(path) as data:
            return {k: data[k] for k in data.files}
    except Exception:   # noqa: BLE001 - damaged or truncated: computed again
        return None


class _Request(NamedTuple):
    path: Path
    compute: Callable[[], dict]
    cost: float
    required: tuple = ()     #: arrays a stored entry must have (else it is computed again)


#: The computations a pool's forked workers run (they inherit it; nothing is pickled but the index).
_PENDING: list = []


def _run_pending(index: int) -> dict:
    import warnings

    import torch

    warnings.filterwarnings("ignore")   # a worker's warnings would reach the page's stderr
    torch.set_num_threads(1)            # tiny networks: more threads only contend
    return _PENDING[index]()


def _cached_many(requests: Sequence[_Request], workers: int) -> list[tuple[dict, bool]]:
    """Every request's arrays: read from its file, or computed (the missing ones in ``workers``
    forked processes, dearest first) and written atomically. Returns ``(arrays, from_cache)``s."""
    global _PENDING
    found = [_read(r.path) for r in requests]
    found = [a if a is not None and all(k in a for k in r.required) else None for a, r in zip(found, requests)]
    missing = sorted((i for i, arrays in enumerate(found) if arrays is None), key=lambda i: -requests[i].cost)
    if len(missing) > 1 and workers > 1:
        _PENDING = [requests[i].compute for i in missing]
        try:   # fork, as runs.parallel: the workers need not import and set up everything again
            context = multiprocessing.get_context("fork")
            with ProcessPoolExecutor(min(workers, len(missing)), mp_context=context) as pool:
                computed = list(pool.map(_run_pending, range(len(missing))))
        finally:
            _PENDING = []
    else:
        computed = [requests[i].compute() for i in missing]
    for i, arrays in zip(missing, computed):
        found[i] = {k: np.asarray(v) for k, v in arrays.items()}
        write_npz_atomically(found[i], requests[i].path)
    return [(arrays, i not in missing) for i, arrays in enumerate(found)]


def _request(kind: str, key_data: dict, compute: Callable[[], dict], cache_dir, cost: float,
             required: tuple) -> _Request:
    """A computation stored as ``sb3-{kind}-{key}.npz``: ``key_data`` (JSON) plus the versions and
    the evaluation source digest make the key."""
    key = _hash({"kind": kind, "data": key_data, "versions": _versions(), "source": _EVALUATION_DIGEST})
    return _Request(Path(cache_dir) / f"sb3-{kind}-{key}.npz", compute, cost, tuple(required))


# -------------------------------------------------------------------------------------- training
class Row(NamedTuple):
    """One row of SB3 learners: an agent, its settings, the seeds, transitions per learner and
    actors kept for the learning curve."""

    algorithm: str
    settings: str
    seeds: tuple
    transitions: int
    checkpoints: int = 8


@dataclass
class SB3Run:
    """The E learners of a :class:`Row`, read from the cache or trained."""

    row: Row
    actors: SB3Actors               #: the final actors
    checkpoint_actors: SB3Actors    #: the kept actors, learner-major: E·C of them (learner i's c-th at i·C + c)
    checkpoint_steps: np.ndarray    #: (C,) transitions per learner at each checkpoint
    wall_s: np.ndarray              #: (E,) seconds each learner trained (when it was computed)
    cpu_s: np.ndarray               #: (E,) CPU seconds of that (the wall time of an idle core)
    episodes: np.ndarray            #: (E,) episodes each learner went through
    predict_error: np.ndarray       #: (E,) largest |SB3Actors.act - SB3's predict| on a grid over D'
    from_cache: np.ndarray          #: (E,) read from the cache

    @property
    def rate(self) -> float:
        """Transitions per CPU second of one learner, over the row."""
        return self.row.transitions * len(self.row.seeds) / float(self.cpu_s.sum())


def learner_key(algorithm: str, settings: str, config, task, seed: int, transitions: int, checkpoints: int) -> str:
    """The key of one cached learner."""
    return _hash({"algorithm": algorithm, "settings": settings, "config": config.fingerprint(),
                  "system": _system_description(task.system), "region": [list(task.region.low), list(task.region.high)],
                  "sb3": repr(sb3_settings(algorithm, settings, config)), "seed": int(seed),
                  "transitions": int(transitions), "checkpoints": int(checkpoints), "versions": _versions(),
                  "source": _TRAINING_DIGEST})


def _learner_path(cache_dir, algorithm, settings, config, task, seed, transitions, checkpoints) -> Path:
    key = learner_key(algorithm, settings, config, task, seed, transitions, checkpoints)
    return Path(cache_dir) / f"sb3-learner-{algorithm}-{settings}-{key}.npz"


def _train(algorithm, settings, config, task, seed, transitions, checkpoints) -> dict:
    started = time.process_time()
    arrays = train_learner(algorithm, settings, config, task, seed, transitions, checkpoints)
    arrays["cpu_s"] = np.array(time.process_time() - started)
    return arrays


def train_rows(rows: Sequence[Row], config, task, cache_dir, workers: int = 1) -> dict[Row, SB3Run]:
    """Every learner of ``rows``, read from ``cache_dir`` or trained (in ``workers`` processes, the
    dearest first: SB3's defaults update once per transition). A learner's result does not depend
    on ``workers``; ``cpu_s`` records its CPU seconds, the wall time of an idle core."""
    requests, where = [], []
    for row in rows:
        if len(set(row.seeds)) != len(row.seeds) or not row.seeds:
            raise ValueError(f"a row's seeds must be distinct and not empty; got {row.seeds}")
        for seed in row.seeds:
            compute = functools.partial(_train, row.algorithm, row.settings, config, task, int(seed),
                                        int(row.transitions), int(row.checkpoints))
            path = _learner_path(cache_dir, row.algorithm, row.settings, config, task, seed, row.transitions,
                                 row.checkpoints)
            requests.append(_Request(path, compute, row.transitions * (20 if row.settings == "default" else 1),
                                     ("p0", "c0", "checkpoint_steps", "wall_s", "cpu_s", "episodes", "predict_error")))
            where.append(row)
    done = _cached_many(requests, workers)
    runs = {}
    mu_scale, m = float(config.mu_scale), task.system.input_dim
    for row in rows:
        learners = [(arrays, hit) for (arrays, hit), r in zip(done, where) if r == row]
        arrays = [a for a, _ in learners]
        layers = sum(1 for k in arrays[0] if k[0] == "p" and k[1:].isdigit())
        final = SB3Actors([np.stack([a[f"p{i}"] for a in arrays]) for i in range(layers)], mu_scale, m)
        kept = SB3Actors([np.concatenate([a[f"c{i}"] for a in arrays]) for i in range(layers)], mu_scale, m)
        def column(name, kind=float):
            return np.array([kind(a[name]) for a in arrays])

        runs[row] = SB3Run(row, final, kept, arrays[0]["checkpoint_steps"], column("wall_s"), column("cpu_s"),
                           column("episodes", int), column("predict_error"), np.array([hit for _, hit in learners]))
    return runs


# ------------------------------------------------------------------------------------ evaluation
def _system_description(system) -> dict:
    return {"class": f"{type(system).__module__}.{type(system).__qualname__}", "parameters": system.parameters()}


def _controllers_digest(controllers) -> str:
    arrays = []
    for c in controllers:
        arrays += c.params + [np.asarray(c.bias, dtype=float), np.frombuffer(c.precision.encode(), np.uint8),
                              np.asarray(c.region.low), np.asarray(c.region.high), np.asarray([c.mu_scale])]
    return _array_digest(arrays)


def _evaluate(system, controllers, starts, steps, target) -> dict:
    truth = true_fixed_points_or_none(system)
    E, B = len(controllers), len(starts)
    loop = closed_loop(system, ControllerBank(controllers), np.tile(starts, (E, 1)), int(steps), target=target,
                       settle_window=SETTLE_WINDOW, settle_tol=SETTLE_TOL)
    out = closed_loop_metrics(loop, controllers[0].region, truth, E)
    out.update(final_state=loop.final_state.reshape(E, B, -1), final_abs_u=loop.final_abs_u.reshape(E, B),
               final_error=loop.final_error.reshape(E, B))
    return out


def evaluate_controllers(system, groups: dict, starts, steps: int, cache_dir, *, target,
                         workers: int = 1) -> dict:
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
    requests = []
    for controllers in groups.values():
        key = {"controllers": _controllers_digest(controllers), "system": _system_description(system),
               "starts": _array_digest([starts]), "steps": int(steps), "target": target.tolist(),
               "settle": [SETTLE_WINDOW, SETTLE_TOL]}
        compute = functools.partial(_evaluate, system, list(controllers), starts, steps, target)
        requests.append(_request("evaluation", key, compute, cache_dir, len(controllers) * len(starts),
                                 ("capture_fraction", "final_distance_to_true_fixed_point", "steady_abs_u",
                                  "final_state", "final_abs_u", "final_error")))
    return dict(zip(groups, _cached_many(requests, workers)))


def _probe(task, network, probe_config) -> dict:
    return closed_loop_fixed_point(task, network, probe_config)._asdict()


def probe_fixed_points(networks: dict, task, probe_config, cache_dir, workers: int = 1) -> dict:
    """:func:`~chaos_naf.ours.bias_removal.closed_loop_fixed_point` of every network of
    ``networks`` (name → an :class:`~chaos_naf.ours.sb3.SB3Actors` or a NAF's
    :class:`~chaos_naf.paper.network.NAFEnsemble`; the key hashes its weights ``params`` and
    ``mu_scale``) with the probe settings of ``probe_config`` (the ``bias-removal`` method's:
    float64, tolerance 1e-13, three refinements), each cached, the missing ones computed in
    ``workers`` processes. Returns name → ``(FixedPointProbe, from_cache)``."""
    settings = {name: getattr(probe_config, name) for name in ("probe_offsets", "probe_spacings", "probe_steps",
                                                               "probe_precision", "probe_tolerance",
                                                               "probe_refinements")}
    requests = []
    for network in networks.values():
        weights = [p.detach().cpu().numpy() if hasattr(p, "detach") else np.asarray(p) for p in network.params]
        key = {"network": _array_digest(weights + [np.asarray([network.mu_scale])]),
               "system": _system_description(task.system), "region": [list(task.region.low), list(task.region.high)],
               "probe": settings}
        requests.append(_request("probe", key, functools.partial(_probe, task, network, probe_config), cache_dir,
                                 network.n_learners, FixedPointProbe._fields))
    return {name: (FixedPointProbe(**{f: arrays[f] for f in FixedPointProbe._fields}), hit)
            for name, (arrays, hit) in zip(networks, _cached_many(requests, workers))}


# --------------------------------------------------------------------------------------- outcomes
def outcome_row(metrics: dict, confidence: float = 0.99) -> dict:
    """One row of the comparison from :func:`evaluate_controllers`' arrays: the learners, and per
    criterion of :mod:`chaos_naf.runs.outcomes` (``captures``: the loop ends in D from at least
    90 % of the starts; ``precise``: also within 1e-3 of (1, 0) with a steady |u| < 1e-3;
    ``exact``: 1e-9 and 1e-12) the number of learners meeting it, their share and its Wilson
    interval; the share of (learner, start) pairs that end in D; the medians over capturing
    learners of the mean final distance to the fixed point and of the steady |u|."""
    row = {"learners": int(len(metrics["capture_fraction"])),
           "pairs_captured": float(np.mean(metrics["capture_fraction"]))}
    for name, criterion in (("captures", captures), ("precise", precise), ("exact", exact)):
        flags = criterion(metrics)
        row[name] = int(flags.sum())
        row[f"{name}_share"], row[f"{name}_low"], row[f"{name}_high"] = share_confidence_interval(flags, confidence)
    held = captures(metrics)
    for name, key in (("distance", "final_distance_to_true_fixed_point"), ("steady_u", "steady_abs_u")):
        row[name] = float(np.median(metrics[key][held])) if held.any() else float("nan")
    return row


def evaluation_starts(task, config, count: int, seed: int) -> np.ndarray:
    """``count`` starts on the attractor (B, n) drawn as the trainer's evaluation draws them
    (:func:`~chaos_naf.paper.evaluation.random_starts`: uniform in the start box, ``start_burn_in``
    uncontrolled steps), from one generator of ``seed``: the same starts for every learner."""
    return random_starts(task.system, [np.random.default_rng(seed)], int(count), config.init_low, config.init_high,
                         config.start_burn_in)[0]


def with_bias(controllers: Sequence[Controller], bias, precision: str) -> list[Controller]:
    """The same controllers with ``bias`` (E, m) subtracted, evaluated in ``precision``."""
    return [Controller(c.params, c.mu_scale, c.region, bias=b, precision=precision)
            for c, b in zip(controllers, np.asarray(bias, dtype=float))]


def comparison_table(entries: dict, confidence: float = 0.99) -> str:
    """The comparison as a Markdown table of six columns: ``entries`` maps a label to
    ``(budget text, outcome_row(...))``."""
    def cell(row, name):
        return f"{row[name]}/{row['learners']} [{row[name + '_low']:.2f}, {row[name + '_high']:.2f}]"

    lines = [f"| controller | learners × budget | capture (≥ 90 % of starts) | precise (10⁻³) | exact (10⁻⁹) | "
             f"median distance to (1, 0) |", "|---|---|---|---|---|---:|"]
    for label, (budget, row) in entries.items():
        distance = "–" if not np.isfinite(row["distance"]) else f"{row['distance']:.1e}"
        lines.append(f"| {label} | {row['learners']} × {budget} | {cell(row, 'captures')} | {cell(row, 'precise')} | "
                     f"{cell(row, 'exact')} | {distance} |")
    return "\n".join(lines)
