"""The runs the book shows, defined once so that every chapter reads the same cached results.
They train on every core available (:func:`~chaos_naf.runs.parallel.train_in_parallel`)."""
from __future__ import annotations

import time

from ..ours.methods import Config
from ..paper.algorithm import TrainingResult
from .cache import CACHE_LOG, cached_train

__all__ = ["BOOK_SEEDS", "paper_config", "improved_config", "paper_run", "improved_run", "ChapterClock"]

#: 100 learners, as the paper's learning curve (Fig. 6).
BOOK_SEEDS = tuple(range(100))


def paper_config() -> Config:
    """The paper's Algorithm 1 with its defaults, M = 60 behaviours (M is not in the paper)."""
    return Config.for_method("paper")


def improved_config() -> Config:
    """Our model-free improvement (``bias-removal``) with its 20 behaviours."""
    return Config.for_method("bias-removal")


def paper_run(cache_dir="_cache", progress: bool = False) -> TrainingResult:
    """The paper's method for the 100 book learners (no progress output: the book's pages stay clean)."""
    return cached_train(paper_config(), BOOK_SEEDS, cache_dir, progress, workers=None)


def improved_run(cache_dir="_cache", progress: bool = False) -> TrainingResult:
    """Our ``bias-removal`` method for the 100 book learners."""
    return cached_train(improved_config(), BOOK_SEEDS, cache_dir, progress, workers=None)


class ChapterClock:
    """Started at a chapter's first cell; :meth:`summary` is the chapter's one line on how long its
    computation took and how much of it came from the result cache."""

    def __init__(self):
        self.started = time.perf_counter()
        self._first = len(CACHE_LOG)

    def summary(self) -> str:
        seconds = time.perf_counter() - self.started
        calls = CACHE_LOG[self._first:]
        read = sum(1 for _, hit in calls if hit)
        if not calls:
            where = "nothing in it is cached"
        elif read == len(calls):
            where = f"its {len(calls)} training run(s) were read from the result cache"
        elif read == 0:
            where = f"its {len(calls)} training run(s) were computed (nothing was in the result cache)"
        else:
            where = f"{read} of its {len(calls)} training runs were read from the result cache, the others computed"
        return f"This chapter's computation took {seconds:.0f} s on the machine that built this page; {where}."

