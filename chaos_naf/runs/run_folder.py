"""The run folder that ``chaos-naf train`` writes and ``chaos-naf evaluate`` reads.

====================================  =======================================================
``summary.json``                      x̂_f, D, the config, the system, one object per learner,
                                      mean and 99 % t-interval over learners, and ``files``:
                                      every file of the run, by its path in the folder
``history.npz``                       every per-behaviour record, each an array (M, E)
``progress.csv``                      the progress log, as ``chaos-naf train`` wrote it while it
                                      trained (:mod:`chaos_naf.runs.progress_log`)
``controllers/learner_XXX.pt``        one controller file per learner
====================================  =======================================================

A run is made in a temporary sibling and renamed into place at the end (:func:`train_run`, which
trains and writes a folder as ``chaos-naf train`` does, progress log included; :func:`write_run`
for a result trained before, which has no progress log), so an interrupted run leaves no
half-written folder. :class:`RunFolderError`
(a ``ValueError``) reports a problem with a folder in one line. ``chaos-naf train`` hands its
flags, read and checked, to :func:`train_request` as one :class:`TrainRequest`: the checks of
``--out`` and of the free space, the training and the publishing are done there.

How a run reaches its folder (the lock, the temporary sibling, the checks of ``--out``, what is
kept when a run ends early) is :mod:`chaos_naf.runs.publishing`.
"""
from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import shutil
from pathlib import Path, PurePath
from typing import TYPE_CHECKING, Callable, NamedTuple, Sequence

import numpy as np

from ..base.version import __version__
from ..paper.algorithm import TrainingResult
from ..paper.controller import Controller
from ..base.files import dumps_json, write_text_atomically
from .outcomes import aggregate, mean_and_interval
from .publishing import (MAX_SUMMARY_BYTES, SUMMARY_FORMAT, RunFolderError, RunWriter, check_free_space,
                         check_out_dir, check_path_text, tree, keep_beside)

if TYPE_CHECKING:
    from ..ours.methods import Config
    from ..paper.algorithm import BehaviourHook
    from ..paper.config import AlgorithmConfig
    from ..paper.systems import ControlledMap
    from ..paper.task import Task

__all__ = ["RunFolderError", "FINAL_METRICS", "TrainRequest", "train_request", "write_run", "train_run", "train_into",
           "publish_result", "read_summary", "learner_rows",
           "path_inside", "load_controllers", "check_evaluation_fits", "check_consistent", "run_system_record",
           "run_size_estimate", "check_controllers_fit", "SHARED_RECORDS"]

#: The package's diagnostics (:data:`chaos_naf.runs.cli.LOGGER`).
_LOGGER = logging.getLogger("chaos_naf")

#: Final metrics of each learner that summary.json aggregates (mean and 99% interval).
FINAL_METRICS = ("capture_fraction", "mean_reward", "final_distance_to_true_fixed_point",
                 "final_distance_to_estimate", "steady_abs_u", "max_value", "max_P")


def _keep_learners(result: TrainingResult, temporary: Path, out: Path) -> Path | None:
    """After a failed write: the run's partial files removed (all but the progress log), then
    every learner written as a controller file, in the temporary folder renamed to a visible
    ``OUT.unwritten-TIME-PID`` sibling, or else in a new folder of the system's temporary folder.
    Returns the folder, or None when neither could hold them (it is removed)."""
    import tempfile

    for relative, entry in sorted(tree(temporary), reverse=True):
        if relative != "progress.csv":
            with contextlib.suppress(OSError):
                os.rmdir(entry.path) if entry.is_dir(follow_symlinks=False) else os.unlink(entry.path)

    def write_into(folder: Path) -> bool:
        try:
            (folder / "controllers").mkdir(exist_ok=True)
            width = max(3, len(str(len(result.seeds) - 1)))
            for i in range(len(result.seeds)):
                Controller.from_training(result, i).save(folder / f"controllers/learner_{i:0{width}d}.pt")
            return True
        except OSError:
            shutil.rmtree(folder / "controllers", ignore_errors=True)
            return False

    if write_into(temporary):
        kept = keep_beside(temporary, out, "unwritten")
        if kept is not None:
            return kept
    try:
        elsewhere = Path(tempfile.mkdtemp(prefix=f"chaos-naf-{out.name[:60]}-unwritten-"))
    except OSError:
        return None
    if write_into(elsewhere):
        return elsewhere
    shutil.rmtree(elsewhere, ignore_errors=True)
    return None


def run_size_estimate(config: AlgorithmConfig, n_learners: int, state_dim: int = 2, input_dim: int = 1) -> int:
    """Bytes a run folder of ``n_learners`` learners takes (an upper estimate): the controller
    files (weights and metadata), ``history.npz``, ``summary.json`` and the progress log."""
    widths = [state_dim, *config.hidden, 1 + input_dim + input_dim * (input_dim + 1) // 2]
    params = sum(a * b + b for a, b in zip(widths[:-1], widths[1:]))
    controller = params * 4 + 16 * 1024 + 40 * config.behaviours
    per_learner = controller + config.behaviours * (12 * 8 + 60 + 250) + 4 * 1024
    return int(n_learners * per_learner + 64 * 1024)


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


def write_run(result: TrainingResult, out: str | os.PathLike, *, overwrite: bool = True,
              progress_log: str | os.PathLike | None = None) -> dict:
    """Write ``result`` as a run folder ``out`` (through :class:`RunWriter`: the lock, a temporary
    sibling ``.OUT.tmp-HOST-PID-RANDOM`` renamed at the end, see :func:`_publish`); an existing
    ``out`` is replaced when ``overwrite`` and it is a run holding nothing else, else a non-empty
    one keeps the new run aside. ``progress_log``: the CSV a
    :class:`~chaos_naf.runs.progress_log.CsvProgressLog` wrote while ``result`` trained, copied in
    as ``progress.csv`` (a regular file, read without following a link), so that the folder holds
    what ``chaos-naf train`` writes (:func:`train_run` does both at once). Returns the summary."""
    from ..base.files import read_regular_file

    data = None
    if progress_log is not None:
        data = read_regular_file(progress_log, MAX_SUMMARY_BYTES)
        if data is None:
            raise RunFolderError(f"progress_log {os.fspath(progress_log)!r} is not a regular file of at most "
                                 f"{MAX_SUMMARY_BYTES // 2 ** 20} MiB")
    with RunWriter(out, overwrite=overwrite) as run:
        if data is not None:
            (run.folder / "progress.csv").write_bytes(data)
        return publish_result(run, result)


def train_run(config: Config, seeds: Sequence[int], out: str | os.PathLike, *, task: Task | None = None,
              overwrite: bool = False, progress: bool = True, hooks: Sequence[BehaviourHook] = ()) -> dict:
    """Train and write the run folder ``out`` as ``chaos-naf train`` does: the lock, the temporary
    folder with the live progress log, then ``summary.json``, ``history.npz``, ``progress.csv`` and
    the controllers, moved into place (:class:`RunWriter`, :func:`train_into`). ``task``: default
    the config's Gumowski-Mira map (:func:`~chaos_naf.paper.task.make_task`). Returns the summary."""
    from ..paper.task import make_task

    task = make_task(config) if task is None else task
    with RunWriter(out, overwrite=overwrite) as run:
        return train_into(run, config, seeds, task, progress=progress, hooks=hooks)[1]


class TrainRequest(NamedTuple):
    """One ``chaos-naf train``, its flags read and checked: ``config`` (plant units) trained for
    ``seeds`` into the run folder ``out`` (an existing run replaced when ``overwrite``);
    ``build()`` estimates the region and returns ``(learner config, task)``; ``progress``: the
    progress bar; ``tensorboard``: a LOGDIR that also gets the progress log's records
    (:class:`~chaos_naf.runs.progress_log.TensorBoardLog`); ``started(path)`` is called once the
    progress log exists, before training."""

    config: Config
    seeds: list[int]
    out: Path
    build: Callable[[], tuple]
    overwrite: bool = False
    progress: bool = False
    tensorboard: Path | None = None
    started: Callable[[Path], object] | None = None


def train_request(request: TrainRequest) -> tuple:
    """Do what ``request`` asks (what ``chaos-naf train`` does): refuse, before any work, an
    output folder that cannot take the run (:func:`check_out_dir`) or whose filesystem has no room
    for it (:func:`check_free_space`); then, holding the lock, estimate the region
    (``request.build()``), train with the progress log in the run's temporary folder and publish the
    run (:func:`train_into`): ``(result, summary)``. A run that ends early keeps its progress log
    and names it on the error (``kept_progress_log``)."""
    from .progress_log import TensorBoardLog

    size = run_size_estimate(request.config, len(request.seeds))
    out = check_out_dir(request.out, request.overwrite)
    check_free_space(out, size)
    run = RunWriter(out, overwrite=request.overwrite)
    try:
        with run:    # the lock beside OUT, then the temporary folder the run is made in
            config, task = request.build()
            _LOGGER.debug("config: %s", dumps_json(config.to_dict()))
            hooks = []
            if request.tensorboard is not None:
                try:
                    hooks.append(TensorBoardLog(request.tensorboard, request.seeds))
                except OSError as error:
                    raise RunFolderError(f"--tensorboard {str(request.tensorboard)!r}: cannot write there "
                                         f"({error})") from None
                _LOGGER.info("TensorBoard events in %s (tensorboard --logdir %s)", request.tensorboard,
                             request.tensorboard)
            try:
                return train_into(run, config, request.seeds, task, progress=request.progress, hooks=hooks,
                                  started=request.started)
            finally:
                for hook in hooks:
                    hook.close()
    except BaseException as error:
        if run.kept is not None:     # named in the one line of the command
            error.kept_progress_log = run.kept
        raise


def train_into(run: RunWriter, config: Config, seeds: Sequence[int], task: Task, *, progress: bool = False,
               hooks: Sequence[BehaviourHook] = (), started: Callable[[Path], object] | None = None) -> tuple:
    """Train ``config`` on ``task`` for ``seeds`` with the progress log in the temporary folder of
    ``run`` (``progress.csv``: :class:`~chaos_naf.runs.progress_log.CsvProgressLog`) and ``hooks``,
    the greedy evaluations where they run best (:func:`~chaos_naf.runs.parallel.evaluations_on_cores`),
    then publish the run (:func:`publish_result`): ``(result, summary)``. ``started(path)`` is
    called once the progress log exists, before training. What ``chaos-naf train`` and
    :func:`train_run` do."""
    from ..ours.methods import train
    from ..ours.periodic import train_cycle
    from .parallel import evaluations_on_cores
    from .progress_log import CsvProgressLog

    seeds = [int(seed) for seed in seeds]
    path = run.folder / "progress.csv"
    try:
        log = CsvProgressLog(path, seeds)
    except OSError as error:
        raise RunFolderError(f"cannot write the progress log {str(path)!r}: {error}") from None
    if started is not None:
        started(path)
    if getattr(task.region, "period", 1) > 1:      # a periodic orbit (ours): its own training, on one core
        result = train_cycle(config, seeds, task, progress=progress, hooks=[log, *hooks])
    else:
        result = train(config, seeds, task=task, progress=progress, hooks=[log, *hooks],
                       evaluations=evaluations_on_cores(config, task.system))
    return result, publish_result(run, result)


def publish_result(run: RunWriter, result: TrainingResult) -> dict:
    """Write ``result`` into the temporary folder of ``run`` and move it into place
    (:meth:`RunWriter.publish`); where it cannot be written, its learners are kept as controller
    files (:func:`_keep_learners`). Returns the summary."""
    return run.publish(lambda folder: _write_folder(result, result.config, list(result.seeds), folder),
                       lambda folder, out: _keep_learners(result, folder, out))


def _write_folder(result, config, seeds, folder: Path) -> dict:
    """Write the run into ``folder`` (the temporary folder of :class:`RunWriter`, which removes it
    on any failure); the summary lists every file in it as the run's."""
    (folder / "controllers").mkdir()
    np.savez(folder / "history.npz", **{k: np.asarray(v) for k, v in result.history.items()})
    names, first = [], None
    width = max(3, len(str(len(seeds) - 1)))
    for i in range(len(seeds)):
        name = f"controllers/learner_{i:0{width}d}.pt"
        controller = Controller.from_training(result, i)
        controller.save(folder / name)
        names.append(name)
        first = controller if first is None else first
    rows = learner_rows(result, names)
    mean, ci99, count = aggregate(rows, FINAL_METRICS, trials=config.final_eval_starts)
    curve = np.asarray(result.history["learning_curve"], dtype=float)
    curve_stats = [mean_and_interval(curve[e]) for e in range(curve.shape[0])]
    estimate = result.task.estimate
    summary = {
        "format": SUMMARY_FORMAT, "format_version": 1,
        "package_version": __version__,
        "method": config.method,
        "fixed_point": first.metadata["fixed_point"],
        "region": result.task.region.to_dict(),
        "period": first.period,
        "orbit": first.orbit.tolist(),
        "region_estimate": None if estimate is None else {
            "n_kept": int(len(estimate.samples)), "n_observed": int(estimate.n_observed),
            "clusters": [{"mean": m_.tolist(), "size": int(s_)}
                         for m_, s_ in zip(estimate.cluster_means, estimate.cluster_sizes)]},
        "system": {"name": result.task.system.name, "parameters": result.task.system.parameters()},
        "config": config.to_dict(),
        "seeds": seeds,
        "n_learners": len(seeds),
        "behaviours": config.behaviours,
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
    check_consistent(summary, [(row, Controller.load(folder / row["controller"]).metadata) for row in rows], folder)
    written = {relative for relative, entry in tree(folder) if not entry.is_dir(follow_symlinks=False)}
    summary["files"] = sorted({*written, "summary.json"})
    write_text_atomically(folder / "summary.json", dumps_json(summary, indent=2) + "\n")
    return summary


def path_inside(folder: str | os.PathLike, relative: str, what: str = "path") -> Path:
    """``folder / relative`` with every symbolic link resolved, refused (:class:`RunFolderError`)
    when ``relative`` is not a non-empty relative path or resolves outside ``folder``."""
    root = Path(folder).resolve()
    if not isinstance(relative, str) or not relative.strip() or "\0" in relative:
        raise RunFolderError(f"{what} {relative!r} in {str(folder)!r} is not a relative file path")
    if PurePath(relative).is_absolute() or relative.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", relative):
        raise RunFolderError(f"{what} {relative!r} in {str(folder)!r} is absolute; a run folder names only "
                             f"files inside itself")
    resolved = (root / relative).resolve()
    if resolved != root and root not in resolved.parents:
        raise RunFolderError(f"{what} {relative!r} leads outside the run folder {str(folder)!r} "
                             f"(to {str(resolved)!r}); a run folder names only files inside itself")
    return resolved


def read_summary(folder: str | os.PathLike) -> dict:
    """The ``summary.json`` of a run folder, checked for what ``evaluate`` needs: a JSON object
    (at most :data:`MAX_SUMMARY_BYTES`, inside the folder) with a non-empty list of learners, each
    naming its controller file by a relative path, and a ``config`` and ``system`` that are
    objects when present. The number of behaviours is ``behaviours`` (older summaries wrote it as
    ``episodes``, read as ``behaviours``)."""
    check_path_text(os.fspath(folder), "DIR")
    folder = Path(folder)
    if not folder.is_dir():
        raise RunFolderError(f"DIR {str(folder)!r} is not a folder (expected one written by 'chaos-naf train')")
    path = folder / "summary.json"
    if not os.path.lexists(path):
        raise RunFolderError(f"{str(path)!r} does not exist (expected a folder written by 'chaos-naf train')")
    real = path_inside(folder, "summary.json", "summary file")
    if not real.is_file():
        raise RunFolderError(f"{str(path)!r} is not a file (expected a folder written by 'chaos-naf train')")
    try:
        if real.stat().st_size > MAX_SUMMARY_BYTES:
            raise ValueError(f"larger than {MAX_SUMMARY_BYTES // 2 ** 20} MiB")
        summary = json.loads(real.read_text(encoding="utf-8"))
        if not isinstance(summary, dict):
            raise ValueError("not a JSON object")
        learners = summary["learners"]
        if not isinstance(learners, list) or not learners:
            raise ValueError("no learners")
        for row in learners:
            if not isinstance(row, dict) or not isinstance(row.get("controller"), str):
                raise ValueError("a learner without a controller path")
        for key in ("config", "system"):
            if summary.get(key) is not None and not isinstance(summary[key], dict):
                raise ValueError(f"{key!r} is not an object")
        system = summary.get("system") or {}
        if system.get("parameters") is not None and not isinstance(system["parameters"], dict):
            raise ValueError("the system's 'parameters' are not an object")
        if "episodes" in summary and "behaviours" not in summary:   # the key of the first summaries
            summary["behaviours"] = summary.pop("episodes")
    except (OSError, ValueError, KeyError, TypeError, AttributeError, RecursionError) as error:
        reason = " ".join(str(error).split())[:300]
        raise RunFolderError(f"{str(path)!r} is not a valid training summary ({reason})") from None
    return summary


#: What a summary and each of its controller files both record. They must agree; where they do
#: not, the controllers' metadata are the truth and the run folder is refused.
SHARED_RECORDS = ("system", "config", "region", "fixed_point", "period", "orbit")


def _canonical(value) -> str:
    return json.dumps(value, sort_keys=True, allow_nan=True, default=str)


def _short(value, limit: int = 120) -> str:
    text = _canonical(value)
    return text if len(text) <= limit else text[:limit] + "..."


def check_consistent(summary: dict, metadata: list, folder: str | os.PathLike) -> None:
    """Refuse (:class:`RunFolderError`, one line) a summary that contradicts the metadata of its
    controller files: ``metadata`` holds ``(row, controller metadata)`` for the learners of
    ``summary``, the truth for the system (name and parameters), the configuration, the region,
    the estimated fixed point, the period and the orbit (:data:`SHARED_RECORDS`) and the seed.
    A record that one side does not hold (an older file) is not compared. ``train`` runs this on
    the folder it writes, ``evaluate`` and ``train --config`` on the folder they read."""
    where = f"{str(Path(folder) / 'summary.json')!r}"
    for row, meta in metadata:
        what = f"controller file {row['controller']!r}"
        if not isinstance(meta, dict):
            raise RunFolderError(f"{what} in {str(folder)!r} has no metadata object")
        seed = meta.get("seed")
        if seed is not None and row.get("seed") is not None and _canonical(row["seed"]) != _canonical(seed):
            raise RunFolderError(f"{where} gives {what} the seed {_short(row['seed'])}, but the file was trained "
                                 f"with seed {_short(seed)}; the summary was edited or belongs to another run")
        for key in SHARED_RECORDS:
            if key not in meta or summary.get(key) is None:
                continue
            truth, told = meta[key], summary[key]
            if key == "system" and isinstance(truth, dict) and isinstance(told, dict):
                truth = {k: truth.get(k) for k in ("name", "parameters")}
                told = {k: told.get(k) for k in ("name", "parameters")}
            if _canonical(told) != _canonical(truth):
                raise RunFolderError(f"{where} contradicts {what}: {_difference(key, told, truth)}; the "
                                     f"controllers' metadata are the truth (the summary was edited or belongs to "
                                     f"another run)")


def _difference(key: str, told, truth) -> str:
    """The first entry where the summary's record ``told`` and the file's ``truth`` differ."""
    if isinstance(told, dict) and isinstance(truth, dict):
        for name in sorted(set(told) | set(truth), key=str):
            if _canonical(told.get(name)) != _canonical(truth.get(name)):
                return _difference(f"{key}.{name}", told.get(name), truth.get(name))
    return f"its {key} is {_short(told)}, the file's {_short(truth)}"


def run_system_record(summary: dict, metadata: list) -> dict:
    """The system record a run trained on: the controllers' (which :func:`check_consistent` has
    found to agree with the summary), else the summary's; the first summaries, which record
    none, trained the Gumowski-Mira map with the config's b and eta."""
    for _, meta in metadata:
        record = meta.get("system") if isinstance(meta, dict) else None
        if isinstance(record, dict) and "name" in record:
            return {"name": record["name"], "parameters": record.get("parameters") or {}}
    record = dict(summary.get("system") or {})
    record.setdefault("name", "gumowski-mira")
    if not record.get("parameters") and record["name"] == "gumowski-mira":
        config = summary.get("config") or {}
        from ..paper.config import AlgorithmConfig

        record["parameters"] = {"b": config.get("b", AlgorithmConfig.b), "eta": config.get("eta", AlgorithmConfig.eta)}
    return record


def load_controllers(folder: str | os.PathLike, summary: dict) -> list:
    """``(row, Controller)`` for every learner of ``summary``: each controller file read only from
    inside ``folder`` (:func:`path_inside`), checked by :meth:`Controller.load` and its recorded
    reward weights, and the summary checked against the files (:func:`check_consistent`).
    One-line :class:`RunFolderError` otherwise."""
    from ..paper.controller import ControllerFileError
    from ..base.validation import check_number

    loaded = []
    for row in summary["learners"]:
        path = path_inside(folder, row["controller"], "controller path")
        try:
            controller = Controller.load(path)
        except ControllerFileError as error:
            raise RunFolderError(str(error)) from None
        where = f"controller file {str(Path(folder) / row['controller'])!r}"
        config = controller.metadata.get("config")
        if config is not None:
            try:
                if not isinstance(config, dict):
                    raise ValueError("its 'config' is not an object")
                for key in ("m1", "m2", "q"):
                    if key in config:
                        check_number(key, config[key], low=0, low_open=True)
            except ValueError as error:
                raise RunFolderError(f"{where} has invalid metadata: {error}") from None
        loaded.append((row, controller))
    check_consistent(summary, [(row, controller.metadata) for row, controller in loaded], folder)
    return loaded


def check_controllers_fit(folder: str | os.PathLike, loaded: list, system: ControlledMap) -> None:
    """Refuse (:class:`RunFolderError`) a controller whose state and input dimensions are not
    ``system``'s."""
    for row, controller in loaded:
        if (controller.state_dim, controller.input_dim) != (system.state_dim, system.input_dim):
            where = f"controller file {str(Path(folder) / row['controller'])!r}"
            raise RunFolderError(f"{where} controls {controller.state_dim} state(s) with {controller.input_dim} "
                                 f"input(s), but the run's system {system.name!r} has {system.state_dim} and "
                                 f"{system.input_dim}")


def check_evaluation_fits(starts: int, system: ControlledMap, *, steps: int = 0, burn_in: int = 0,
                          controllers: int = 1) -> None:
    """Refuse (:class:`RunFolderError`) closed loops of ``starts`` starts whose arrays cannot fit in
    this machine's memory, or whose steps (``burn_in`` once, then ``steps`` per controller) exceed
    :data:`~chaos_naf.paper.config.MAX_WORK`, before any is allocated."""
    from ..paper.config import ConfigError, check_work, physical_memory_bytes

    available = physical_memory_bytes()
    needed = int(starts) * (system.state_dim + system.input_dim + 8) * 8 * 12
    if available is not None and needed > available:
        most = available // ((system.state_dim + system.input_dim + 8) * 8 * 12)
        raise RunFolderError(f"--starts {starts}: the closed loops need about {needed / 2 ** 30:.3g} GiB of memory, "
                             f"more than the {available / 2 ** 30:.3g} GiB this machine has; use at most {most}")
    try:
        check_work({"burn-in": int(starts) * int(burn_in), "closed loops": int(starts) * int(steps) * int(controllers)},
                   f"evaluating {controllers} controller(s) from {starts} starts for {steps} steps")
    except ConfigError as error:
        raise RunFolderError(str(error)) from None
