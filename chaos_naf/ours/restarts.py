"""Ours, not the paper's: restart learners that fail a truth-free capture check during training.

A learner whose critic values every state as an immediate exit (V ~ -q over D) stores only exits
and never learns that staying pays (chapter 4). After the behaviours ``config.restart_checks``,
:class:`CaptureCheckRestarts` replaces every learner whose greedy policy keeps the state in the
*estimated* D from fewer than :data:`RESTART_BELOW` of its evaluation starts by a fresh learner.
It enters Algorithm 1 as a :class:`~chaos_naf.paper.algorithm.BehaviourHook`; the loop itself is
the paper's.
"""
from __future__ import annotations

from typing import Iterable

import numpy as np

from ..paper.algorithm import BehaviourEnd, BehaviourHook

__all__ = ["CaptureCheckRestarts", "RESTART_SEED_STRIDE", "RESTART_BELOW"]

#: A restarted learner continues from seed ``seed + RESTART_SEED_STRIDE`` (its current seed plus the
#: stride, once per restart). The stride differs from the bias-removal method's retraining stride,
#: so a restart and a retraining never repeat the same learner.
RESTART_SEED_STRIDE = 100003

#: A learner whose greedy policy ends in D from fewer than this share of its evaluation starts is
#: restarted (one that holds the state from half of its starts is learning).
RESTART_BELOW = 0.5


class CaptureCheckRestarts(BehaviourHook):
    """The hook: after each behaviour in ``checks`` (1-based, before the last of ``behaviours``),
    restart the learners that fail the check. ``counts`` (E,) says how often each was restarted."""

    def __init__(self, checks: Iterable[int], behaviours: int):
        self.checks, self.behaviours = tuple(checks), int(behaviours)
        self.counts: np.ndarray | None = None

    def may_change_learners(self, index: int) -> bool:
        return index + 1 in self.checks and index + 1 < self.behaviours

    def __call__(self, end: BehaviourEnd) -> None:
        if self.counts is None:
            self.counts = np.zeros(len(end.learners.seeds), dtype=np.int64)
        if not self.may_change_learners(end.index):
            return  # not a check, or no behaviour left for a restarted learner
        failed = np.flatnonzero(end.metrics["capture_fraction"] < RESTART_BELOW)
        if failed.size:
            end.learners.restart(failed, [end.learners.seeds[row] + RESTART_SEED_STRIDE for row in failed])
            self.counts[failed] += 1
