"""The runs the book shows, defined once so that every chapter reads the same cached results.
They train on every core available (:func:`~chaos_naf.runs.parallel.train_in_parallel`)."""
from __future__ import annotations

import os
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from ..ours.methods import Config
from ..paper.algorithm import TrainingResult
from ..paper.region import RegionEstimate, estimate_fixed_points
from .cache import CACHE_LOG, cached_train
from .memo import computation, compute_all, key_value, made_by_package, pickled_digest

if TYPE_CHECKING:
    from ..paper.systems import ControlledMap

__all__ = ["BOOK_SEEDS", "paper_config", "improved_config", "paper_run", "improved_run", "cached_estimate",
           "ChapterClock"]

#: 100 learners, as the paper's learning curve (Fig. 6).
BOOK_SEEDS = tuple(range(100))


def paper_config() -> Config:
    """The paper's Algorithm 1 with its defaults, M = 60 behaviours (M is not in the paper)."""
    return Config.for_method("paper")


def improved_config() -> Config:
    """Our model-free improvement (``bias-removal``) with its 20 behaviours."""
    return Config.for_method("bias-removal")


def paper_run(cache_dir: str | os.PathLike | None = "_cache", progress: bool = False) -> TrainingResult:
    """The paper's method for the 100 book learners (no progress output: the book's pages stay clean)."""
    return cached_train(paper_config(), BOOK_SEEDS, cache_dir, progress, workers=None)


def improved_run(cache_dir: str | os.PathLike | None = "_cache", progress: bool = False) -> TrainingResult:
    """Our ``bias-removal`` method for the 100 book learners."""
    return cached_train(improved_config(), BOOK_SEEDS, cache_dir, progress, workers=None)


def cached_estimate(system: ControlledMap, cache_dir: str | os.PathLike = "_cache", **options: Any) -> RegionEstimate:
    """:func:`~chaos_naf.paper.region.estimate_fixed_points` ``(system, **options)``, stored as
    ``{cache_dir}/estimate-{key}.npz`` (:mod:`chaos_naf.runs.memo`; the key: the pickled plant and
    the options): chapter 2 estimates the fixed point some ninety times, from up to 8·10^7 updates
    each, and reads them on every later execution. The same arrays as the function's."""
    if not made_by_package(system):     # code no key covers: computed, not stored
        return estimate_fixed_points(system, **options)
    key = key_value({"system": pickled_digest(system), "options": options})

    def compute() -> dict:
        estimate = estimate_fixed_points(system, **options)
        return {name: np.asarray(value) for name, value in estimate._asdict().items()}

    [(arrays, _)] = compute_all([computation("estimate", key, compute, cache_dir, required=RegionEstimate._fields)])
    return RegionEstimate(**{name: arrays[name] for name in RegionEstimate._fields[:-1]},
                          n_observed=int(arrays["n_observed"]))


#: How the cache log's kinds read in a chapter's summary (singular, plural).
_KINDS = {"train": ("training run", "training runs"), "relearn": ("re-learning stage", "re-learning stages"),
          "evaluation": ("closed-loop evaluation", "closed-loop evaluations"),
          "probe": ("fixed-point probe", "fixed-point probes"), "sb3-learner": ("SB3 learner", "SB3 learners"),
          "ablation-row": ("ablation variant", "ablation variants"),
          "bank-loop": ("batched closed loop", "batched closed loops"), "loop": ("closed loop", "closed loops"),
          "estimate": ("region estimate", "region estimates")}


def _counted(kinds: list[str]) -> str:
    counts: dict[str, int] = {}
    for kind in kinds:
        counts[kind] = counts.get(kind, 0) + 1
    words = []
    for kind, n in counts.items():
        one, many = _KINDS.get(kind, (kind, kind))
        words.append(f"{n} {one if n == 1 else many}")
    return ", ".join(words)


class ChapterClock:
    """Started at a chapter's first cell; :meth:`summary` is the chapter's one line on how long its
    computation took and how much of it came from the result caches (training runs, re-learning
    stages and the computations of :mod:`chaos_naf.runs.memo`: every entry of ``CACHE_LOG``)."""

    def __init__(self):
        self.started = time.perf_counter()
        self._first = len(CACHE_LOG)

    def summary(self) -> str:
        seconds = time.perf_counter() - self.started
        calls = CACHE_LOG[self._first:]
        read = [kind for kind, hit in calls if hit]
        computed = [kind for kind, hit in calls if not hit]
        if not calls:
            where = "nothing in it is cached, all of it was computed"
        elif not computed:
            where = f"its cached results ({_counted(read)}) were all read from the cache"
        elif not read:
            where = f"its cached results ({_counted(computed)}) were all computed, none was in the cache yet"
        else:
            where = f"{_counted(read)} were read from the cache and {_counted(computed)} computed"
        return f"This chapter's computation took {seconds:.0f} s on the machine that built this page; {where}."
