"""Chapter 12's runs: Stable-Baselines3 learners (:mod:`chaos_naf.ours.sb3`) trained and cached,
and the comparison table beside the book's NAF runs.

* :func:`train_rows` — the SB3 learners of several rows (agent, settings, seeds, budget), one
  ``.npz`` per learner (:mod:`chaos_naf.runs.memo`; a learner's key hashes its agent, settings,
  config, plant, region, seed, budget and checkpoints, besides the sources and versions every
  cached computation's key covers);
* :func:`outcome_row`, :func:`comparison_table` — the comparison: learners that capture, are
  precise and exact (:mod:`chaos_naf.runs.outcomes`), with Wilson intervals.

Their evaluations and the bias-removal probe of their actors are :mod:`chaos_naf.runs.evaluations`'s,
the same as any NAF learner's. Missing learners are trained in forked worker processes
(``workers``), the dearest first; a result does not depend on the number of workers.
"""
from __future__ import annotations

import functools
import os
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple, Sequence

import numpy as np

from ..ours.sb3 import SB3Actors, sb3_settings, train_learner
from .memo import compute_all, computation
from .outcomes import captures, exact, precise, share_confidence_interval
from .store import fingerprint

if TYPE_CHECKING:
    from ..paper.config import AlgorithmConfig
    from ..paper.task import Task
    from .memo import Computation

__all__ = ["Row", "SB3Run", "learner_computation", "train_rows", "outcome_row", "comparison_table"]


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


def learner_computation(row: Row, seed: int, config: AlgorithmConfig, task: Task,
                        cache_dir: str | os.PathLike) -> Computation:
    """The cached computation of one SB3 learner of ``row`` with ``seed``."""
    key = {"algorithm": row.algorithm, "settings": row.settings, "config": config.fingerprint(),
           "system": fingerprint(task.system), "region": [list(task.region.low), list(task.region.high)],
           "sb3": repr(sb3_settings(row.algorithm, row.settings, config)), "seed": int(seed),
           "transitions": int(row.transitions), "checkpoints": int(row.checkpoints)}
    compute = functools.partial(_train, row.algorithm, row.settings, config, task, int(seed), int(row.transitions),
                                int(row.checkpoints))
    return computation("sb3-learner", key, compute, cache_dir,
                       cost=row.transitions * (20 if row.settings == "default" else 1),
                       required=("p0", "c0", "checkpoint_steps", "wall_s", "cpu_s", "episodes", "predict_error"))


def _train(algorithm, settings, config, task, seed, transitions, checkpoints) -> dict:
    started = time.process_time()
    arrays = train_learner(algorithm, settings, config, task, seed, transitions, checkpoints)
    arrays["cpu_s"] = np.array(time.process_time() - started)
    return arrays


def train_rows(rows: Sequence[Row], config: AlgorithmConfig, task: Task, cache_dir: str | os.PathLike,
               workers: int = 1) -> dict[Row, SB3Run]:
    """Every learner of ``rows``, read from ``cache_dir`` or trained (in ``workers`` processes, the
    dearest first: SB3's defaults update once per transition). A learner's result does not depend
    on ``workers``; ``cpu_s`` records its CPU seconds, the wall time of an idle core."""
    requests, where = [], []
    for row in rows:
        if len(set(row.seeds)) != len(row.seeds) or not row.seeds:
            raise ValueError(f"a row's seeds must be distinct and not empty; got {row.seeds}")
        for seed in row.seeds:
            requests.append(learner_computation(row, int(seed), config, task, cache_dir))
            where.append(row)
    done = compute_all(requests, workers)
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
