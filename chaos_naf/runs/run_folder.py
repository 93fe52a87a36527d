"""The run folder that ``chaos-naf train`` writes and ``chaos-naf evaluate`` reads.

====================================  =======================================================
``summary.json``                      x̂_f, D, the config, the system, one object per learner,
                                      mean and 99 % t-interval over learners
``history.npz``                       every per-behaviour record, each an array (M, E)
``controllers/learner_XXX.pt``        one controller file per learner
====================================  =======================================================

A folder is written as a temporary sibling and renamed into place at the end (:func:`write_run`),
so an interrupted run leaves no half-written folder. :class:`RunFolderError` (a ``ValueError``)
reports a problem with a folder in one line.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from .. import __version__
from ..paper.algorithm import TrainingResult
from ..paper.controller import Controller
from ..paper.files import dumps_json, usual_mode, write_text_atomically
from .outcomes import mean_confidence_interval

__all__ = ["RunFolderError", "FINAL_METRICS", "check_out_dir", "write_run", "read_summary", "learner_rows",
           "aggregate", "SUMMARY_FORMAT"]

SUMMARY_FORMAT = "chaos_naf.training"

#: Final metrics of each learner that summary.json aggregates (mean and 99% t-interval).
FINAL_METRICS = ("capture_fraction", "mean_reward", "final_distance_to_true_fixed_point",
                 "final_distance_to_estimate", "steady_abs_u", "max_value", "max_P")


class RunFolderError(ValueError):
    """A run folder that cannot be written or read: one line naming it and what is expected."""


def mean_and_interval(values) -> tuple[float, list | None, int]:
    """NaN-aware mean and 99% t-interval of ``values``: (mean, [low, high] or None, count)."""
    values = np.asarray([np.nan if v is None else v for v in values], dtype=float)
    n = int(np.isfinite(values).sum())
    mean, low, high = mean_confidence_interval(values, 0.99)
    if n == 0:
        return float("nan"), None, 0
    return float(mean), (None if n < 2 else [float(low), float(high)]), n


def aggregate(rows: list[dict], keys) -> tuple[dict, dict, dict]:
    """Mean, 99 % t-interval and count of finite values of each of ``keys`` over ``rows``."""
    mean, ci, count = {}, {}, {}
    for key in keys:
        mean[key], ci[key], count[key] = mean_and_interval([row.get(key) for row in rows])
    return mean, ci, count


def check_out_dir(out: Path, overwrite: bool) -> None:
    """Refuse an output folder that exists and is not a folder, is not empty (without ``overwrite``)
    or cannot be created."""
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"--out {str(out)!r} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise RunFolderError(f"--out {str(out)!r} exists and is not empty; pass --overwrite to replace it")
    parent = out.resolve().parent
    probe = parent
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise RunFolderError(f"--out {str(out)!r}: cannot create it ({str(probe)!r} is not a folder)")
    if not os.access(probe, os.W_OK):
        raise RunFolderError(f"--out {str(out)!r}: cannot create it (no write permission in {str(probe)!r})")


def _publish(temporary: Path, out: Path) -> None:
    """Move the finished ``temporary`` folder to ``out`` (replacing an existing one)."""
    if out.exists():
        trash = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
        os.rename(out, trash / out.name)
        try:
            os.rename(temporary, out)
        except BaseException:
            os.rename(trash / out.name, out)
            raise
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.rename(temporary, out)


def learner_rows(result: TrainingResult, controllers: list[str]) -> list[dict]:
    """One summary object per learner: seed, controller path, final metrics, learning curve and
    what the method records about it (:meth:`TrainingResult.learner_record`)."""
    rows = []
    final, history = result.final, result.history
    for i, seed in enumerate(result.seeds):
        row = {"index": i, "seed": int(seed), "controller": controllers[i]}
        for key in FINAL_METRICS:
            row[key] = float(np.asarray(final[key])[i]) if key in final else None
        for key in ("paper_start_final_state", "paper_start_final_input"):
            if key in final:
                row[key] = np.asarray(final[key])[i].tolist()
        row["learning_curve"] = np.asarray(history["learning_curve"])[:, i].tolist()
        if result.bias is not None:
            row["bias"] = np.asarray(result.bias[i]).tolist()
        row.update(result.learner_record(i))
        rows.append(row)
    return rows


def write_run(result: TrainingResult, out: Path) -> dict:
    """Write ``result`` as a run folder ``out`` (through a temporary sibling renamed at the end).
    Returns the summary."""
    config, seeds = result.config, list(result.seeds)
    out.resolve().parent.mkdir(parents=True, exist_ok=True)
    temporary = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.resolve().parent))
    try:
        os.chmod(temporary, usual_mode(0o777))  # mkdtemp makes 0700; give DIR the usual permissions
        (temporary / "controllers").mkdir()
        np.savez(temporary / "history.npz", **{k: np.asarray(v) for k, v in result.history.items()})
        names = []
        width = max(3, len(str(len(seeds) - 1)))
        for i in range(len(seeds)):
            name = f"controllers/learner_{i:0{width}d}.pt"
            Controller.from_training(result, i).save(temporary / name)
            names.append(name)
        rows = learner_rows(result, names)
        mean, ci99, count = aggregate(rows, FINAL_METRICS)
        curve = np.asarray(result.history["learning_curve"], dtype=float)
        curve_stats = [mean_and_interval(curve[e]) for e in range(curve.shape[0])]
        estimate = result.task.estimate
        summary = {
            "format": SUMMARY_FORMAT, "format_version": 1,
            "package_version": __version__,
            "method": config.method,
            "fixed_point": list(result.task.region.center),
            "region": result.task.region.to_dict(),
            "region_estimate": None if estimate is None else {
                "n_kept": int(len(estimate.samples)), "n_observed": int(estimate.n_observed),
                "clusters": [{"mean": m_.tolist(), "size": int(s_)}
                             for m_, s_ in zip(estimate.cluster_means, estimate.cluster_sizes)]},
            "system": {"name": result.task.system.name, "parameters": result.task.system.parameters()},
            "config": config.to_dict(),
            "seeds": seeds,
            "n_learners": len(seeds),
            "episodes": config.behaviours,
            "wall_time_s": float(result.wall_time_s),
            "history": "history.npz",
            "learners": rows,
            "mean": mean,
            "ci99": ci99,
            "n_finite": count,
            "learning_curve": {"mean": [s[0] for s in curve_stats],
                               "ci99_low": [None if s[1] is None else s[1][0] for s in curve_stats],
                               "ci99_high": [None if s[1] is None else s[1][1] for s in curve_stats]},
        }
        write_text_atomically(temporary / "summary.json", dumps_json(summary, indent=2) + "\n")
        _publish(temporary, out)
    except BaseException:
        shutil.rmtree(temporary, ignore_errors=True)
        raise
    return summary


def read_summary(folder: Path) -> dict:
    """The ``summary.json`` of a run folder, checked for what ``evaluate`` needs."""
    path = folder / "summary.json"
    if not folder.is_dir():
        raise RunFolderError(f"DIR {str(folder)!r} is not a folder (expected one written by 'chaos-naf train')")
    if not path.is_file():
        raise RunFolderError(f"{str(path)!r} does not exist (expected a folder written by 'chaos-naf train')")
    try:
        summary = json.loads(path.read_text())
        learners = summary["learners"]
        if not isinstance(learners, list) or not learners:
            raise ValueError("no learners")
        for row in learners:
            if not isinstance(row.get("controller"), str):
                raise ValueError("a learner without a controller path")
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as error:
        raise RunFolderError(f"{str(path)!r} is not a valid training summary ({error})") from None
    return summary
