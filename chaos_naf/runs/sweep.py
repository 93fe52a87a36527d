"""``chaos-naf sweep``: a grid of ``Config`` fields, each point trained as ``chaos-naf train`` does.

A sweep is a list of :class:`SweepPoint` (a name, the values that make it, its config and its
plant) trained on the same seeds into one run folder each, ``OUT/point-NAME``, through the
pipeline of ``chaos-naf train`` (:class:`~chaos_naf.runs.publishing.RunWriter` and
:func:`~chaos_naf.runs.run_folder.train_into`: the lock, the temporary folder with the live
progress log, the summary), so a point's folder is bitwise the folder ``chaos-naf train`` writes
with its settings and seeds (but for the wall times). Then one table of all points:
``OUT/sweep.json``, ``OUT/sweep.csv`` and ``OUT/sweep.md``, per point the values, the learners,
and each metric of ``summary.json`` (:data:`~chaos_naf.runs.run_folder.FINAL_METRICS`) with its
99 % interval as :func:`~chaos_naf.runs.outcomes.aggregate` gives it (for the capture share,
Wilson's interval over the learner–start pairs).

Where the points run: one after the other in this process (each on every core, as ``train``),
``workers`` of them side by side in local processes, or as the tasks of a Ray cluster
(``ray_address``; ``pip install chaos_naf[ray]``; ``local`` starts a Ray instance on this machine,
``auto`` joins a running cluster; the nodes must see OUT, a shared folder, and have the package).
A point whose folder already holds its complete run (the same settings, seeds and plant) is read,
not trained again, so a sweep that stopped is resumed by running it again.

:func:`run_sweep` is the Python function (``experiments/ablations.py`` runs the ablations through
it); the command line (:mod:`chaos_naf.runs.cli`) parses the grid with the flags of ``train`` and
builds each point's config as ``train`` builds its own.
"""
from __future__ import annotations

import csv
import io
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

from .publishing import RunFolderError
from .tables import counted

if TYPE_CHECKING:
    from ..ours.methods import Config

__all__ = ["SweepPoint", "run_sweep", "grid_points", "point_folder", "sweep_rows", "ray_missing", "value_text",
           "markdown_table", "write_tables", "SWEEP_FORMAT", "SWEEP_FILES"]

#: The ``format`` of ``sweep.json``.
SWEEP_FORMAT = "chaos_naf-sweep"

#: The files of the table, in OUT beside the point folders.
SWEEP_FILES = ("sweep.json", "sweep.csv", "sweep.md")

#: The prefix of a point's run folder in OUT.
POINT_PREFIX = "point-"

#: The fields that a learner config in units of D has rescaled from the plant config it was given
#: (:func:`~chaos_naf.ours.systems_registry.rescaled_task_parts`).
_RESCALED_FIELDS = ("init_low", "init_high", "region_half_width", "eps")


@dataclass(frozen=True)
class SweepPoint:
    """One point of a sweep: ``name`` (its folder is ``OUT/point-NAME``), the ``values`` that make
    it (field or label → value, the table's columns), its ``config`` (in the plant's units, as
    ``chaos-naf train`` builds it from its flags) and the plant it trains on (``system``, a name of
    :mod:`~chaos_naf.ours.systems_registry`; ``units``: None for the system's; ``period``)."""

    name: str
    values: dict
    config: Config
    system: str = "gumowski-mira"
    units: str | None = None
    period: int = 1
    table: dict = field(default_factory=dict, compare=False)   #: filled in by run_sweep: the point's row


def point_folder(out: str | os.PathLike, point: SweepPoint) -> Path:
    return Path(out) / f"{POINT_PREFIX}{point.name}"


def value_text(value) -> str:
    """A value as it appears in a point's name: the shortest text that reads back as it."""
    if value is None:
        return "none"
    if isinstance(value, float):
        return "inf" if value == math.inf else "-inf" if value == -math.inf else repr(value)
    if isinstance(value, tuple):
        return ",".join(value_text(v) for v in value)
    return str(value)


def grid_points(grid: dict, make_point) -> list[SweepPoint]:
    """Every combination of ``grid`` (field → values, the first field varying slowest), each made
    by ``make_point(name, values)`` with ``name`` ``field=value,field=value``."""
    import itertools

    fields = list(grid)
    points = []
    for combination in itertools.product(*(grid[f] for f in fields)):
        values = dict(zip(fields, combination))
        name = ",".join(f"{f}={value_text(v)}" for f, v in values.items())
        points.append(make_point(name, values))
    return points


# ------------------------------------------------------------------------------------------- checks
def ray_missing() -> str | None:
    """None where the ray package can be imported, else why not."""
    import importlib.util

    try:
        found = importlib.util.find_spec("ray") is not None
    except (ImportError, ValueError) as error:
        return str(error)
    return None if found else "No module named 'ray'"


def _check_name(point: SweepPoint) -> None:
    name = point.name
    if (not isinstance(name, str) or not name or name.strip() != name or "/" in name or "\\" in name
            or "\0" in name or name in (".", "..") or any(not c.isprintable() for c in name) or len(name) > 200):
        raise RunFolderError(f"point name {name!r} cannot name a folder: use printable characters without '/' "
                             "or '\\', at most 200")


def _same_run(summary: dict, point: SweepPoint, seeds: list[int]) -> str | None:
    """None when ``summary`` records the run of ``point`` on ``seeds``, else the first difference."""
    from ..ours import systems_registry as registry
    from ..ours.methods import Config

    if summary.get("seeds") != seeds:
        return f"its seeds are {_short(summary.get('seeds'))}, the point's {_short(seeds)}"
    try:
        spec, units = registry.spec_for_record(summary.get("system") or {})
    except ValueError:
        return "its system is not one of the package's"
    wanted = registry.resolve(point.system)
    wanted_units = wanted.units if point.units is None else point.units
    if int(point.period) > 1:
        wanted_units = "own"
    if (spec.name, units, int(summary.get("period") or 1)) != (wanted.name, wanted_units, int(point.period)):
        return (f"it trained {spec.name} in units {units} (period {summary.get('period') or 1}), the point "
                f"{wanted.name} in units {wanted_units} (period {point.period})")
    try:
        recorded = Config.from_dict(summary.get("config") or {}).to_dict()
    except (TypeError, ValueError) as error:
        return f"its config cannot be read ({error})"
    expected = point.config.to_dict()
    for name in expected:
        if units == "D" and name in _RESCALED_FIELDS:
            continue
        if recorded.get(name) != expected[name]:
            return f"its {name} is {_short(recorded.get(name))}, the point's {_short(expected[name])}"
    return None


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _complete_summary(folder: Path) -> dict | None:
    """The summary of the complete run in ``folder`` (every file its summary lists there, nothing
    else), or None when it holds none."""
    from .publishing import foreign_content, recorded_files
    from .run_folder import read_summary

    files = recorded_files(folder)
    if files is None or foreign_content(folder) is not None:
        return None
    if not all((folder / name).is_file() and not (folder / name).is_symlink() for name in files):
        return None
    try:
        return read_summary(folder)
    except RunFolderError:
        return None


def _check_out(out: Path) -> None:
    """Refuse an OUT that is not a folder, or holds what no sweep writes."""
    from .publishing import check_path_text

    check_path_text(os.fspath(out), "--out")
    if not os.path.lexists(out):
        return
    if out.is_symlink() or not out.is_dir():
        raise RunFolderError(f"--out {str(out)!r} exists and is not a folder")
    entries = sorted(os.listdir(out))
    if any(entry in SWEEP_FILES for entry in entries) and not _is_sweep_record(out / "sweep.json"):
        raise RunFolderError(f"--out {str(out)!r} holds {', '.join(e for e in entries if e in SWEEP_FILES)} "
                             "but no sweep.json a sweep wrote; choose another --out")
    for entry in entries:
        plain = entry.lstrip(".")
        if entry in SWEEP_FILES and (out / entry).is_file() and not (out / entry).is_symlink():
            continue
        if entry.startswith(POINT_PREFIX) and (out / entry).is_dir() and not (out / entry).is_symlink():
            continue
        if entry.startswith(".") and plain.startswith(POINT_PREFIX):   # a point's lock or temporary folder
            continue
        raise RunFolderError(f"--out {str(out)!r} holds {entry!r}, which no sweep wrote; a sweep folder holds "
                             f"only point-NAME run folders and {', '.join(SWEEP_FILES)}: choose another --out")


def _is_sweep_record(path: Path) -> bool:
    """Whether ``path`` is a regular file holding the JSON record :func:`write_tables` writes."""
    import json

    from ..base.files import read_regular_file

    data = read_regular_file(path, 1 << 26)
    try:
        return data is not None and json.loads(data.decode("utf-8")).get("format") == SWEEP_FORMAT
    except (ValueError, AttributeError):
        return False


def _plan(points: Sequence[SweepPoint], seeds: list[int], out: Path, overwrite: bool) -> tuple[list, dict]:
    """Check every point before any training: ``(points to train, name → summary of a point done)``."""
    from ..paper.config import ConfigError
    from .publishing import check_free_space, check_out_dir
    from .run_folder import run_size_estimate

    if not points:
        raise RunFolderError("a sweep needs at least one point")
    names = [point.name for point in points]
    for point in points:
        _check_name(point)
    repeated = sorted({name for name in names if names.count(name) > 1})
    if repeated:
        raise RunFolderError(f"point {repeated[0]!r} is given more than once; each point needs its own name")
    _check_out(out)
    todo, done = [], {}
    needed = 0
    for point in points:
        folder = point_folder(out, point)
        try:
            point.config.check_fits(len(seeds), name="--learners")
        except (ConfigError, ValueError) as error:
            raise RunFolderError(f"point {point.name}: {error}") from None
        summary = _complete_summary(folder) if folder.is_dir() and not folder.is_symlink() else None
        if summary is not None:
            difference = _same_run(summary, point, seeds)
            if difference is None:
                done[point.name] = summary
                continue
            if not overwrite:
                raise RunFolderError(f"{str(folder)!r} holds a run of other settings ({difference}); pass "
                                     "--overwrite to train the point again, or choose another --out")
        try:
            check_out_dir(folder, overwrite)
        except RunFolderError as error:
            raise RunFolderError(f"point {point.name}: {error}") from None
        todo.append(point)
        needed += run_size_estimate(point.config, len(seeds))
    if todo:
        check_free_space(out, needed)
    return todo, done


# ----------------------------------------------------------------------------------------- training
def _build(point: SweepPoint):
    """``(learner config, task)`` of a point, as ``chaos-naf train`` builds them from its flags."""
    from ..ours import systems_registry as registry

    try:
        if int(point.period) > 1:
            from ..ours.periodic import make_cycle_task

            spec = registry.resolve(point.system)
            return point.config, make_cycle_task(spec.build(point.config), point.config, int(point.period))
        return registry.build_task(point.system, point.config, point.units)
    except ValueError as error:     # e.g. no state satisfied Eq. (2)
        raise RunFolderError(f"point {point.name}: invalid configuration: {error}") from None


def train_point(point: SweepPoint, seeds: Sequence[int], folder: str | os.PathLike, overwrite: bool = False,
                progress: bool = False, threads: int | None = None, announce: bool = False) -> dict:
    """Train ``point`` on ``seeds`` into the run folder ``folder`` as ``chaos-naf train`` does
    (:class:`RunWriter`, :func:`train_into`); ``threads``: the compiled kernels' threads (None:
    every core). Returns the summary."""
    from ..paper.compiled import kernel_threads
    from .publishing import RunWriter
    from .run_folder import train_into

    seeds = [int(seed) for seed in seeds]

    def started(path) -> None:
        if announce:
            print(f"point {point.name}: training {len(seeds)} learner(s); progress: {os.path.relpath(path)}",
                  flush=True)

    with kernel_threads(threads):
        config, task = _build(point)
        with RunWriter(folder, overwrite=overwrite) as run:
            return train_into(run, config, seeds, task, progress=progress, started=started)[1]


def _train_in_worker(point: SweepPoint, seeds: list, folder: str, overwrite: bool, threads: int | None) -> dict:
    """:func:`train_point` in a worker process or a Ray task (one line on stdout when it starts)."""
    import torch

    torch.set_num_threads(1)
    return train_point(point, seeds, folder, overwrite, progress=False, threads=threads, announce=True)


def _on_processes(jobs: list, workers: int) -> list:
    """Each job's summary, ``workers`` jobs side by side in fresh (spawned) processes."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(_train_in_worker, *job) for job in jobs]
        try:
            return [future.result() for future in futures]
        except BaseException:
            for future in futures:
                future.cancel()
            raise


def _on_ray(jobs: list, address: str, cpus_per_point: float) -> list:
    """Each job's summary, as the tasks of the Ray cluster at ``address`` (``local``: a new local
    instance; a cluster this process has joined already is used as it is)."""
    import ray

    started = False
    if not ray.is_initialized():
        ray.init(address=address, include_dashboard=False, log_to_driver=True)
        started = True
    try:
        remote = ray.remote(num_cpus=cpus_per_point)(_train_in_worker)
        return ray.get([remote.remote(*job) for job in jobs])
    finally:
        if started:
            ray.shutdown()


def run_sweep(points: Sequence[SweepPoint], seeds: Sequence[int], out: str | os.PathLike, *,
              overwrite: bool = False, workers: int = 1, ray_address: str | None = None,
              cpus_per_point: float = 1, progress: bool = False, record: dict | None = None) -> list[dict]:
    """Train every point of ``points`` on ``seeds`` into ``OUT/point-NAME`` (a point whose folder
    holds its complete run already is read instead) and write the table (:data:`SWEEP_FILES`).
    Every point is checked before any is trained (:class:`RunFolderError`, one line): its name, its
    config's fit, its folder (a run of other settings is replaced only with ``overwrite``), OUT
    (missing, or a sweep's folder), the free space. ``workers``: points side by side in local
    processes (1: one after the other in this process); ``ray_address``: as the tasks of a Ray
    cluster instead (``cpus_per_point`` CPUs each). ``record``: more to write in ``sweep.json``
    (the grid, the command's settings). Returns the table's rows, in the order of ``points``."""
    from ..base.validation import check_integer, check_seeds
    from .parallel import default_workers

    out = Path(out)
    seeds = check_seeds([int(seed) for seed in seeds])
    workers = check_integer("workers", workers, 1)
    if ray_address is not None and ray_missing() is not None:
        raise RunFolderError(f"--ray-address needs the ray package ({ray_missing()}): pip install ray (or the "
                             "extra: pip install chaos_naf[ray])")
    todo, done = _plan(points, seeds, out, overwrite)
    out.mkdir(parents=True, exist_ok=True)
    threads = max(1, default_workers() // min(workers, len(todo))) if workers > 1 and todo else None
    jobs = [(point, seeds, os.fspath(point_folder(out, point)), overwrite, threads) for point in todo]
    if not todo:
        summaries = []
    elif ray_address is not None:
        summaries = _on_ray(jobs, ray_address, cpus_per_point)
    elif workers > 1 and len(todo) > 1:
        summaries = _on_processes(jobs, workers)
    else:
        summaries = [train_point(point, seeds, folder, overwrite, progress=progress, announce=True)
                     for point, seeds, folder, overwrite, _ in jobs]
    trained = {point.name: summary for point, summary in zip(todo, summaries)}
    rows = sweep_rows(points, {**done, **trained}, resumed=set(done))
    write_tables(out, rows, seeds, record or {})
    return rows


# ------------------------------------------------------------------------------------------- tables
def sweep_rows(points: Sequence[SweepPoint], summaries: dict, resumed: set = frozenset()) -> list[dict]:
    """One row per point: its name, folder, values, learners, wall time, and the summary's
    ``mean``, ``ci99`` and ``n_finite`` of every metric (the capture share also as ``capture``:
    mean and 99 % Wilson interval)."""
    from .run_folder import FINAL_METRICS

    rows = []
    for point in points:
        summary = summaries[point.name]
        mean, ci99, count = summary.get("mean") or {}, summary.get("ci99") or {}, summary.get("n_finite") or {}
        rows.append({
            "name": point.name, "folder": f"{POINT_PREFIX}{point.name}", "values": dict(point.values),
            "learners": int(summary.get("n_learners") or len(summary.get("learners") or ())),
            "resumed": point.name in resumed, "wall_time_s": summary.get("wall_time_s"),
            "capture": {"share": mean.get("capture_fraction"), "wilson99": ci99.get("capture_fraction")},
            "mean": {key: mean.get(key) for key in FINAL_METRICS},
            "ci99": {key: ci99.get(key) for key in FINAL_METRICS},
            "n_finite": {key: count.get(key) for key in FINAL_METRICS},
        })
    return rows


def _columns(rows: list[dict]) -> list[str]:
    return list(dict.fromkeys(key for row in rows for key in row["values"]))


def _cell(value) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return ""
    return value_text(value) if not isinstance(value, float) else repr(value)


def _csv_text(rows: list[dict]) -> str:
    from .run_folder import FINAL_METRICS

    columns = _columns(rows)
    stream = io.StringIO()
    writer = csv.writer(stream, lineterminator="\n")
    writer.writerow(["point", *columns, "learners",
                     *[f"{key}{part}" for key in FINAL_METRICS for part in ("", "_ci99_low", "_ci99_high")],
                     "wall_time_s"])
    for row in rows:
        cells = [row["name"], *[_cell(row["values"].get(c)) for c in columns], row["learners"]]
        for key in FINAL_METRICS:
            interval = row["ci99"][key] or (None, None)
            cells += [_cell(row["mean"][key]), _cell(interval[0]), _cell(interval[1])]
        writer.writerow([*cells, _cell(row["wall_time_s"])])
    return stream.getvalue()


def _number(value, spec: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return format(value, spec)


def markdown_table(rows: list[dict]) -> str:
    """The table of ``sweep.md`` (also what ``chaos-naf sweep`` prints)."""
    columns = _columns(rows)

    def with_interval(row, key, spec):
        interval = row["ci99"][key]
        text = _number(row["mean"][key], spec)
        return text + (f" [{_number(interval[0], spec)}, {_number(interval[1], spec)}]" if interval else "")

    header = [*columns, "learners", "capture share [99 % Wilson]", "final distance to the true fixed point [99 %]",
              "steady abs(u) [99 %]", "wall s"]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(" --- " for _ in header) + "|"]
    for row in rows:
        cells = [value_text(row["values"].get(c)) if c in row["values"] else "" for c in columns]
        cells += [str(row["learners"]), with_interval(row, "capture_fraction", ".3f"),
                  with_interval(row, "final_distance_to_true_fixed_point", ".3g"),
                  with_interval(row, "steady_abs_u", ".3g"), _number(row["wall_time_s"], ".1f")]
        lines.append("| " + " | ".join(cell.replace("|", "\\|") for cell in cells) + " |")
    return "\n".join(lines) + "\n"


def write_tables(out: Path, rows: list[dict], seeds: list[int], record: dict) -> None:
    """``sweep.json``, ``sweep.csv`` and ``sweep.md`` in ``out``, each written whole or not at all."""
    from ..base.version import __version__
    from ..base.files import dumps_json, write_text_atomically

    data = {"format": SWEEP_FORMAT, "format_version": 1, "package_version": __version__, **record,
            "seeds": seeds, "n_points": len(rows), "points": rows}
    write_text_atomically(out / "sweep.json", dumps_json(data, indent=2) + "\n")
    write_text_atomically(out / "sweep.csv", _csv_text(rows))
    points = counted(len(rows), "point")
    write_text_atomically(out / "sweep.md", f"{points}, seeds {seeds[0]}..{seeds[-1]}; mean over "
                                            f"learners with its 99 % interval\n\n" + markdown_table(rows))


# ------------------------------------------------------------------------------------- command line
