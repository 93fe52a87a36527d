"""The runs the book shows, defined once so that every chapter reads the same cached results.
They train on every core available (:func:`~chaos_naf.runs.parallel.train_in_parallel`).

The book has two sizes. The full run (the default) is the one the rendered book shows: 100 learners
of the paper's protocol and each chapter's own sizes. The short run, chosen by setting the
environment variable ``CHAOS_NAF_SHORT=1`` before the book is built or a notebook is started, trains
fewer learners for fewer behaviours, so that every chapter executes in about a minute for a class:
each chapter takes its sizes through :func:`sized`, and :class:`ChapterClock` puts a note at the top
of every page of a short run that says so. The short run's numbers are its own."""
from __future__ import annotations

import json
import os
import re
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..ours.methods import Config
from ..paper.algorithm import TrainingResult
from ..paper.region import RegionEstimate, estimate_fixed_points
from .cache import cached_train
from .memo import computation, compute_all, key_value, made_by_package
from .store import CACHE_LOG, UncacheableSystem, fingerprint, warn
from .tables import counted

if TYPE_CHECKING:
    from ..paper.systems import ControlledMap

__all__ = ["SHORT", "short_mode", "sized", "BOOK_SEEDS", "SHORT_BEHAVIOURS", "paper_config", "improved_config",
           "paper_run", "improved_run", "cached_estimate", "ChapterClock", "what_we_found"]


def short_mode(environ: dict | None = None) -> bool:
    """True when ``CHAOS_NAF_SHORT`` is set to anything but empty, ``0``, ``false`` or ``no``."""
    value = (os.environ if environ is None else environ).get("CHAOS_NAF_SHORT", "")
    return value.strip().lower() not in ("", "0", "false", "no")


#: Whether this process builds the short run (read once, at import).
SHORT = short_mode()


def sized(full, short):
    """``short`` in the short run, ``full`` otherwise: the one way a chapter chooses a size."""
    return short if SHORT else full


#: 100 learners, as the paper's learning curve (Fig. 6); 8 in the short run.
BOOK_SEEDS = tuple(range(sized(100, 8)))

#: Behaviours per learner of the short run, for both methods (the full run keeps each method's own).
SHORT_BEHAVIOURS = 6


def paper_config() -> Config:
    """The paper's Algorithm 1 with its defaults, M = 60 behaviours (M is not in the paper); the
    short run trains :data:`SHORT_BEHAVIOURS`."""
    return Config.for_method("paper", **sized({}, {"behaviours": SHORT_BEHAVIOURS}))


def improved_config() -> Config:
    """Our model-free improvement (``bias-removal``) with its 20 behaviours; the short run trains
    :data:`SHORT_BEHAVIOURS` and retrains a learner that fails the self-check once, not twice."""
    return Config.for_method("bias-removal", **sized({}, {"behaviours": SHORT_BEHAVIOURS, "retrain_attempts": 1}))


def paper_run(cache_dir: str | os.PathLike | None = "_cache", progress: bool = False) -> TrainingResult:
    """The paper's method for the 100 book learners (no progress output: the book's pages stay clean)."""
    return cached_train(paper_config(), BOOK_SEEDS, cache_dir, progress, workers=None)


def improved_run(cache_dir: str | os.PathLike | None = "_cache", progress: bool = False) -> TrainingResult:
    """Our ``bias-removal`` method for the 100 book learners."""
    return cached_train(improved_config(), BOOK_SEEDS, cache_dir, progress, workers=None)


def cached_estimate(system: ControlledMap, cache_dir: str | os.PathLike = "_cache", **options: Any) -> RegionEstimate:
    """:func:`~chaos_naf.paper.region.estimate_fixed_points` ``(system, **options)``, stored as
    ``{cache_dir}/estimate-{key}.npz`` (:mod:`chaos_naf.runs.memo`; the key: the plant's
    :func:`~chaos_naf.runs.store.fingerprint` and the options): chapter 2 estimates the fixed
    point some ninety times, from up to 8·10^7 updates each, and reads them on every later
    execution. The same arrays as the function's."""
    if not made_by_package(system):     # code no key covers: computed, not stored
        return estimate_fixed_points(system, **options)
    try:
        key = key_value({"system": fingerprint(system), "options": options})
    except UncacheableSystem as error:
        warn(f"cached_estimate: the plant cannot be part of a cache key ({error}); computing without the cache")
        return estimate_fixed_points(system, **options)

    def compute() -> dict:
        estimate = estimate_fixed_points(system, **options)
        return {name: np.asarray(value) for name, value in estimate._asdict().items()}

    [(arrays, _)] = compute_all([computation("estimate", key, compute, cache_dir, required=RegionEstimate._fields)])
    return RegionEstimate(**{name: arrays[name] for name in RegionEstimate._fields[:-1]},
                          n_observed=int(arrays["n_observed"]))


#: A glue role of MyST-NB in a chapter's text: its kind (text, md, ...), key and format.
_GLUE_ROLE = re.compile(r"\{glue(?::(?P<kind>[a-z]*))?\}`(?P<key>[^`:]+)(?::(?P<format>[^`]*))?`")


def what_we_found(notebook: str | os.PathLike) -> str:
    """The bullets of a chapter's "What we found" section (the Markdown cell that opens with that
    heading, up to its next heading; the chapter's clock line left out), with every glue role made
    to paste from that chapter (MyST-NB's ``{glue:text}`chapter.ipynb::key:format```): the closing
    chapter shows each chapter's findings in the chapter's own words, with the numbers of the same
    build. Raises ``LookupError`` when the notebook has no such section."""
    path = Path(notebook)
    cells = json.loads(path.read_text(encoding="utf-8"))["cells"]
    for cell in cells:
        text = "".join(cell["source"]) if cell["cell_type"] == "markdown" else ""
        match = re.search(r"^## What we found[^\n]*\n(.*?)(?=^#|\Z)", text, re.M | re.S)
        if match:
            lines = [line for line in match.group(1).strip().splitlines() if "_clock`" not in line]
            return _GLUE_ROLE.sub(lambda role: _pasted_from(path.name, role), "\n".join(lines).strip())
    raise LookupError(f"{path} has no \"## What we found\" section")


def _pasted_from(notebook: str, role: re.Match) -> str:
    """The role pasting the same glue from ``notebook``: MyST-NB pastes from another document with
    ``{glue:text}`` (which then needs a format) and ``{glue}`` (its Markdown, for ``{glue:md}``)."""
    kind, key, form = role.group("kind"), role.group("key"), role.group("format")
    if kind == "text":
        return f"{{glue:text}}`{notebook}::{key}:{form or 's'}`"
    return f"{{glue}}`{notebook}::{key}`"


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
        words.append(counted(n, one, many))
    return ", ".join(words)


#: The note at the top of every page of a short run.
SHORT_NOTE = (":::{note}\nThis page is the **short run** (`CHAOS_NAF_SHORT=1`): fewer learners and behaviours "
              f"than the book's full run ({len(BOOK_SEEDS)} learners of the book's runs, {SHORT_BEHAVIOURS} "
              "behaviours each), so that the chapter executes in about a minute. Every number on it is this "
              "run's own; the sentences that state a finding were written for the full run and checked "
              "against it, and a short run may not bear them out. Build without `CHAOS_NAF_SHORT` for the "
              "book's numbers.\n:::")


class ChapterClock:
    """Started at a chapter's first cell; :meth:`summary` is the chapter's one line on how long its
    computation took and how much of it came from the result caches (training runs, re-learning
    stages and the computations of :mod:`chaos_naf.runs.memo`: every entry of ``CACHE_LOG``)."""

    def __init__(self):
        self.started = time.perf_counter()
        self._first = len(CACHE_LOG)
        if SHORT:
            from IPython.display import Markdown, display
            display(Markdown(SHORT_NOTE))

    def summary(self) -> str:
        seconds = time.perf_counter() - self.started
        calls = CACHE_LOG[self._first:]
        read = [kind for kind, hit in calls if hit]
        computed = [kind for kind, hit in calls if not hit]
        if not calls:
            where = "nothing in it is cached, all of it was computed"
        elif not computed:
            where = (f"its cached result ({_counted(read)}) was read from the cache" if len(read) == 1 else
                     f"its cached results ({_counted(read)}) were all read from the cache")
        elif not read:
            where = (f"its cached result ({_counted(computed)}) was computed, it was not in the cache yet"
                     if len(computed) == 1 else
                     f"its cached results ({_counted(computed)}) were all computed, none was in the cache yet")
        else:
            verb = "was" if len(read) == 1 else "were"
            where = f"{_counted(read)} {verb} read from the cache and {_counted(computed)} computed"
        return f"This chapter's computation took {seconds:.0f} s on the machine that built this page; {where}."
