"""The ``chaos-naf`` command line (also ``python -m chaos_naf``).

Subcommands:

* ``estimate``  — Sec. II: estimate x_hat_f from uncontrolled data and print the region D.
* ``train``     — Algorithm 1 for E learners; writes history.npz, controllers/ and summary.json.
* ``evaluate``  — load the controllers of a training folder and run them greedily.
* ``plot``      — draw a training folder's figures (learning curve, time response, input over D', capture map).
* ``sweep``     — train every point of a grid of Config fields as ``train`` would, one folder each, and
  tabulate them with their intervals (:mod:`chaos_naf.runs.sweep`; local processes or a Ray cluster).

A bad flag or value exits with status 2 and one line ``chaos-naf: error: ...`` on stderr. Results go
to stdout; diagnostics go through the ``chaos_naf`` logger to stderr as ``chaos-naf: ...`` lines:
notes (INFO) by default, also details (DEBUG) with ``-v``, warnings and errors only with ``-q``.
"""
from __future__ import annotations

import argparse
import functools
import contextlib
import logging
import math
import os
import re
import sys
import time
import warnings
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import numpy as np

from ..ours.methods import METHOD_SETTINGS, METHODS, Config
from ..paper.config import ENGINES
from ..base.files import dumps_json
from .publishing import RunFolderError, check_path_text
from .tables import counted
from .run_folder import TrainRequest, load_controllers, path_inside, read_summary, train_request

__all__ = ["main", "build_parser"]

PROG = "chaos-naf"

#: The package's diagnostics (the engine's notes, the command's warnings and details).
LOGGER = logging.getLogger("chaos_naf")


_UNSET = object()  # a flag that was not given


class CliError(Exception):
    """A problem with the user's input: reported as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    """argparse that raises :class:`CliError` instead of printing usage and exiting."""

    def error(self, message):
        raise CliError(message)


# ------------------------------------------------------------------------------------- value types
def _finite(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a finite number; got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number; got {text!r}")
    return value


def _positive(text: str) -> float:
    value = _finite(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive number; got {text!r}")
    return value


def _nonnegative(text: str) -> float:
    value = _finite(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0; got {text!r}")
    return value


def _integer(text: str, minimum: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}; got {text!r}") from None
    if value < minimum:
        raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}; got {text!r}")
    return value


def _positive_int(text: str) -> int:
    return _integer(text, 1)


def _nonnegative_int(text: str) -> int:
    return _integer(text, 0)


def _clip(text: str):
    if text.strip().lower() == "none":
        return None
    try:
        return _finite(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected a finite number or 'none'; got {text!r}") from None


def _norm(text: str):
    table = {"1": 1, "2": 2, "inf": np.inf}
    if text.strip().lower() not in table:
        raise argparse.ArgumentTypeError(f"expected 1, 2 or inf (the l_p norm of Eq. 2); got {text!r}")
    return table[text.strip().lower()]


_FORMATS = ("png", "pdf", "svg")


def _formats(text: str) -> tuple[str, ...]:
    names = [part.strip().lower().lstrip(".") for part in text.split(",") if part.strip()]
    bad = [name for name in names if name not in _FORMATS]
    if not names or bad:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list of {', '.join(_FORMATS)}; got {text!r}")
    return tuple(dict.fromkeys(names))


def _system_name(text: str) -> str:
    """A system's command-line name: one of the package's maps, or ``dysts:NAME``."""
    from ..ours.systems_registry import resolve

    try:
        return resolve(text).name
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def _grid(text: str) -> int:
    value = _integer(text, 2)
    if value > 1000:
        raise argparse.ArgumentTypeError(f"expected an integer from 2 to 1000; got {text!r}")
    return value


# ------------------------------------------------------------------------------------------ parser
class _ConfigFlag(NamedTuple):
    """A flag that sets one field of :class:`Config`: its help is the field's own docstring."""

    field: str
    flag: str
    type: Callable
    metavar: str | None = None
    group: str = "learning"       #: "learning" (train) or "region" (train and estimate)


#: Every field of ``Config`` the command line sets, in the order of ``--help``: the one list the
#: parser and :func:`_config_from` read. ``--behaviours/-M`` and the method are
#: flags of their own, above.
CONFIG_FLAGS = (
    _ConfigFlag("ou_sigma", "--sigma", _nonnegative, "SIGMA"),
    _ConfigFlag("ou_theta", "--theta", _positive, "THETA"),
    _ConfigFlag("td_target_clip", "--clip-td", _clip, "C"),
    _ConfigFlag("steps_per_behaviour", "--steps-per-behaviour", _positive_int, "K"),
    _ConfigFlag("update_interval", "--update-interval", _positive_int, "KP"),
    _ConfigFlag("updates_per_round", "--updates-per-round", _positive_int, "I"),
    _ConfigFlag("learning_rate", "--learning-rate", _positive),
    _ConfigFlag("batch_size", "--batch-size", _positive_int),
    _ConfigFlag("gamma", "--gamma", _finite),
    _ConfigFlag("eval_starts", "--eval-starts", _positive_int),
    _ConfigFlag("final_eval_starts", "--final-eval-starts", _positive_int),
    _ConfigFlag("probe_steps", "--probe-steps", _positive_int),
    _ConfigFlag("retrain_attempts", "--retrain-attempts", _nonnegative_int, "A"),
    _ConfigFlag("device", "--device", str),
    _ConfigFlag("engine", "--engine", str, "{" + ",".join(ENGINES) + "}"),
    _ConfigFlag("eps", "--eps", _positive, None, "region"),
    _ConfigFlag("p", "--p", _norm, "{1,2,inf}", "region"),
    _ConfigFlag("region_seed", "--region-seed", _nonnegative_int, "SEED", "region"),
    _ConfigFlag("observe_initial", "--observe-initial", _positive_int, None, "region"),
    _ConfigFlag("observe_steps", "--observe-steps", _positive_int, None, "region"),
    _ConfigFlag("region_half_width", "--half-width", _positive, "H", "region"),
)


@functools.lru_cache(maxsize=None)
def field_help() -> dict:
    """Each ``Config`` field's docstring (the string below it in the class body), first sentence,
    as plain text: the help of its flag."""
    import ast
    import inspect
    import textwrap

    texts = {}
    for cls in reversed(Config.__mro__[:-1]):
        body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
        for node, after in zip(body, body[1:]):
            if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(after, ast.Expr)
                    and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str)):
                texts[node.target.id] = _plain_text(after.value.value)
    return texts


#: Words before a full stop that does not end a sentence ("Sec. IV", "Eq. 2").
_ABBREVIATIONS = ("Sec", "Eq", "Eqs", "Fig", "Figs", "e.g", "i.e", "cf", "vs")


def _plain_text(docstring: str) -> str:
    """The first sentence of an RST docstring, roles and literals as plain text."""
    text = " ".join(docstring.split())
    text = re.sub(r":[a-z]+:`~?(?:[\w.]+\.)?([^`]+)`", r"\1", text)
    text = text.replace("``", "")
    for match in re.finditer(r"\. (?=[A-Z])", text):
        if not text[:match.start()].endswith(_ABBREVIATIONS):
            text = text[:match.start()]
            break
    return text.rstrip(".").replace("%", "%%")


def _default_words(field: str) -> str:
    """``V; method: W``: the field's default and the methods that set it otherwise."""
    def shown(value):
        return "none" if value is None else value

    methods = "".join(f"; {name}: {shown(values[field])}" for name, values in METHOD_SETTINGS.items()
                      if field in values)
    return f"{shown(getattr(Config, field))}{methods}"


def _default_text(field: str) -> str:
    """`` (default V; method: W)``, the end of a flag's help."""
    return f" (default {_default_words(field)})"


def config_flag_table() -> str:
    """The README's table of the flags of ``train`` that set a field of ``Config``: each flag of
    :data:`CONFIG_FLAGS` with its field, its default (and the methods that set it otherwise) and
    its help, the first sentence of the field's docstring, as ``--help`` shows them."""
    def cell(text) -> str:
        return str(text).replace("%%", "%").replace("|", "\\|")

    rows = ["| flag | `Config` field | default | what it sets |", "| --- | --- | --- | --- |"]
    for flag in CONFIG_FLAGS:
        name = flag.flag + (f" {flag.metavar}" if flag.metavar else "")
        rows.append(f"| `{name}` | `{flag.field}` | {cell(_default_words(flag.field))} | "
                    f"{cell(field_help().get(flag.field, flag.field))} |")
    return "\n".join(rows) + "\n"


def _add_config_flags(parser: argparse.ArgumentParser, group_name: str, title: str, *, seed_flag: str | None = None):
    group = parser.add_argument_group(title)
    for flag in CONFIG_FLAGS:
        if flag.group != group_name:
            continue
        name = seed_flag if flag.field == "region_seed" and seed_flag else flag.flag
        extra = {"choices": ENGINES} if flag.field == "engine" else {}
        group.add_argument(name, dest=flag.field, type=flag.type, metavar=flag.metavar, default=_UNSET,
                           help=field_help().get(flag.field, flag.field) + _default_text(flag.field), **extra)


def _add_region_options(parser: argparse.ArgumentParser, seed_flag: str) -> None:
    _add_config_flags(parser, "region", "region estimation (Sec. II)", seed_flag=seed_flag)


def _verbosity_options(quiet_help: str) -> argparse.ArgumentParser:
    """``-v/--verbose`` and ``-q/--quiet``, for the main parser and every command (given before or
    after the command's name; a flag not given leaves no attribute, so neither place overrides the
    other)."""
    options = argparse.ArgumentParser(add_help=False)
    group = options.add_argument_group("diagnostics")
    group.add_argument("-v", "--verbose", action="count", default=argparse.SUPPRESS,
                       help="also the details of what is done (the chaos_naf logger's DEBUG) on stderr")
    group.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS, help=quiet_help)
    return options


_QUIET = "warnings and errors only on stderr (no notes)"


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description="Model-free control of chaos with continuous deep Q-learning "
                                            "(Ikemoto & Ushio): region estimation, training, evaluation, plots.",
                     parents=[_verbosity_options(_QUIET)])
    from ..base.version import __version__
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True, parser_class=_Parser)
    verbosity = _verbosity_options(_QUIET)

    estimate = commands.add_parser("estimate", help="estimate the fixed point and the region D (Sec. II)",
                                   parents=[verbosity],
                                   description="Observe the uncontrolled map, keep the near-stationary states "
                                               "of Eq. (2), cluster them and average the largest cluster (Eq. 3).")
    _add_region_options(estimate, "--seed")
    estimate.add_argument("--json", action="store_true", help="print one JSON object")
    estimate.add_argument("--period", type=_positive_int, metavar="P",
                          help="estimate the period-P orbit instead of the fixed point (ours, chapter 10), with the "
                               "book's settings for that orbit (default 1)")
    from ..ours.systems_registry import SYSTEMS, UNITS

    system_metavar = "{" + ",".join([*SYSTEMS, "dysts:NAME"]) + "}"
    estimate.add_argument("--system", type=_system_name, metavar=system_metavar,
                          help="the map observed, with the book's settings for it, in its own units (default "
                               "gumowski-mira, the paper's)")

    method_lines = "\n".join(f"  {name:<14}{method.description}" for name, method in METHODS.items())
    implied = "\n".join(f"  {name:<14}" + ", ".join(f"{k}={v}" for k, v in values.items())
                        for name, values in METHOD_SETTINGS.items() if values)
    system_lines = "\n".join(
        f"  {name:<14}{spec.description}; units {spec.units}"
        + "".join(f"\n  {'':<14}{method}: " + ", ".join(f"{k}={v}" for k, v in extra.items())
                  for method, extra in spec.method_settings.items())
        for name, spec in SYSTEMS.items())
    train = commands.add_parser(
        "train", help="train E learners with Algorithm 1 and write their controllers",
        parents=[_verbosity_options("no progress bar (drawn only where stderr is a terminal) and no notes; "
                                    "warnings and errors only")],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Train E independent learners (seeds S..S+E-1) with Algorithm 1 and write DIR/history.npz, "
                    "DIR/controllers/learner_XXX.pt, DIR/progress.csv and DIR/summary.json. The run is made in "
                    "the temporary folder .DIR.tmp-HOST-PID-RANDOM beside DIR, renamed to DIR when it is done; "
                    "its progress.csv there gains one row per learner per behaviour while it trains (the path "
                    "is printed at the start). One run per DIR at a time (the lock .DIR.lock names it).",
        epilog=f"methods (--method):\n{method_lines}\n\nsettings a method implies unless given:\n{implied}"
               f"\n\nsystems (--system), with the book's settings for each, used unless a flag is given:"
               f"\n{system_lines}\n\n--units D: the learner sees the plant in units of D, z = (x - x_hat_f) / h "
               "(chapter 8); flags stay in the plant's units.\n\n--config RUN/summary.json trains the recorded "
               "run again (its system, method, settings and seeds; the same histories, bit for bit); a flag "
               "given changes that setting.")
    train.add_argument("--learners", "-E", type=_positive_int, metavar="E",
                       help="number of learners E (default 1, or the recorded run's with --config)")
    train.add_argument("--behaviours", "-M", type=_positive_int, metavar="M",
                       help=f"behaviours M (default {Config.behaviours}, or the method's setting below)")
    train.add_argument("--seed", "-S", type=_nonnegative_int, metavar="S",
                       help="first seed S (default 0, or the recorded run's with --config)")
    train.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder (must not exist, "
                                                                               "or be empty)")
    train.add_argument("--overwrite", action="store_true",
                       help="replace an existing DIR that is a run folder holding only the run's files")
    train.add_argument("--method", choices=list(METHODS), help="training method (default paper)")
    train.add_argument("--system", type=_system_name, metavar=system_metavar,
                       help="the plant (default gumowski-mira, the paper's; dysts:NAME: a map of the dysts "
                            "catalogue, chapter 13; see below)")
    train.add_argument("--period", type=_positive_int, metavar="P",
                       help="stabilise the period-P orbit (ours, chapter 10) with the book's settings for that "
                            "orbit; the learner sees each orbit point's box in units of D and which point it is "
                            "(default 1: the fixed point, the paper's task)")
    train.add_argument("--units", choices=list(UNITS),
                       help="the units the learner sees the plant in (default: the system's, see below)")
    train.add_argument("--config", type=Path, metavar="SUMMARY",
                       help="repeat the run recorded in SUMMARY (a summary.json, or its folder)")
    train.add_argument("--tensorboard", type=Path, metavar="LOGDIR",
                       help="also write the progress log's records (one scalar per record, learner and "
                            "behaviour) as TensorBoard events in LOGDIR (made if missing; needs the "
                            "tensorboard package: pip install tensorboard); view with tensorboard --logdir "
                            "LOGDIR")
    _add_config_flags(train, "learning", "learning (Sec. IV; defaults are the paper's, a method's settings above)")
    _add_region_options(train, "--region-seed")

    evaluate = commands.add_parser("evaluate", help="run the controllers of a training folder greedily",
                                   parents=[verbosity],
                                   description="Load every controller listed in DIR/summary.json and run it "
                                               "greedily from x0 = [0.2, 1.8] (Fig. 7) and from N random starts "
                                               "on the attractor.")
    evaluate.add_argument("dir", type=Path, metavar="DIR", help="a folder written by 'chaos-naf train'")
    evaluate.add_argument("--starts", type=_positive_int, default=16, help="random starts (default 16)")
    evaluate.add_argument("--seed", type=_nonnegative_int, default=12345, help="seed of the starts (default 12345)")
    evaluate.add_argument("--steps", type=_positive_int, help="steps per behaviour (default: the training K)")
    evaluate.add_argument("--json", action="store_true", help="print JSON instead of a table")

    plot = commands.add_parser(
        "plot", help="draw the figures of a training folder (PNG and PDF)", parents=[verbosity],
        description="Draw the figures of DIR with the book's plotting functions and print their paths: "
                    "learning_curve (the mean learning curve of summary.json with its 99% interval, Fig. 6), "
                    "time_response (learner I from x0 = [0.2, 1.8], Fig. 7, or the system's reference "
                    "start; a start on the attractor drawn with --seed where the system has none), "
                    "control_map (its input over D', Fig. 8) and capture_map (the starts of a grid over D "
                    "by where they end after the steps). DIR itself is only read.")
    plot.add_argument("dir", type=Path, metavar="DIR", help="a folder written by 'chaos-naf train'")
    plot.add_argument("--out", type=Path, metavar="FOLDER",
                      help="where the figures go (default ./NAME-figures in the current folder, NAME being "
                           "DIR's name; made if missing; not inside DIR)")
    plot.add_argument("--format", dest="formats", type=_formats, default=("png", "pdf"), metavar="FORMATS",
                      help=f"comma-separated file formats among {','.join(_FORMATS)} (default png,pdf)")
    plot.add_argument("--overwrite", action="store_true",
                      help="replace figure files of these names that exist (else they are refused)")
    plot.add_argument("--learner", type=_nonnegative_int, default=0, metavar="I",
                      help="the controller row drawn in the time response and the maps (default 0)")
    plot.add_argument("--steps", type=_positive_int, help="closed-loop steps (default: the training K)")
    plot.add_argument("--grid", type=_grid, default=41, metavar="P",
                      help="starts per axis of the capture map's grid over D (default 41)")
    plot.add_argument("--seed", type=_nonnegative_int, default=12345,
                      help="seed of the time response's start where the system has no reference start "
                           "(default 12345)")
    _add_sweep_parser(commands)
    return parser


# ------------------------------------------------------------------------------------------ helpers
def _config_from(args, base: dict | None = None, recorded: dict | None = None, **fixed) -> Config:
    """The config of the flags given: the method's settings, then ``base`` (a system's settings),
    then the flags. With ``recorded`` (a summary's config), that config, then the flags."""
    changes = {k: v for k, v in fixed.items() if v is not None}
    method = changes.pop("method", "paper")
    for flag in CONFIG_FLAGS:
        value = getattr(args, flag.field, _UNSET)
        if value is not _UNSET:
            changes[flag.field] = value
    try:
        if recorded is not None:
            return Config.from_dict({**recorded, **changes})
        # the method's settings, then the system's, then the flags given
        return Config.for_method(method, **{**(base or {}), **changes})
    except (TypeError, ValueError) as error:
        raise CliError(f"invalid configuration: {error}") from None


def _recorded_run(path: Path) -> dict:
    """The summary.json that ``train --config`` repeats (a summary file or its run folder), checked
    for what a repeat needs: config, seeds, system."""
    folder = path
    if path.is_file():
        if path.name != "summary.json":
            raise CliError(f"--config {str(path)!r}: expected a run's summary.json or its folder")
        folder = path.parent
    summary = read_summary(folder)
    where = str(folder / "summary.json")
    config, seeds, system = summary.get("config"), summary.get("seeds"), summary.get("system")
    if not isinstance(config, dict) or not config:
        raise CliError(f"--config {where!r} records no config")
    if not (isinstance(seeds, list) and seeds and all(isinstance(s, int) and not isinstance(s, bool) for s in seeds)):
        raise CliError(f"--config {where!r} records no list of seeds")
    if not isinstance(system, dict) or "name" not in system:
        raise CliError(f"--config {where!r} records no system")
    # the controller files that are there must agree with the summary (a summary copied alone may be repeated)
    present = [row for row in summary["learners"]
               if os.path.lexists(path_inside(folder, row["controller"], "controller path"))]
    if present:
        load_controllers(folder, {**summary, "learners": present})
    return summary


def _seeds_from(args, recorded: list | None) -> list[int]:
    """Seeds S..S+E-1 of the flags; with a recorded run, its seeds unless -E or -S is given."""
    if recorded is not None and args.learners is None and args.seed is None:
        return list(recorded)
    start = args.seed if args.seed is not None else (recorded[0] if recorded else 0)
    count = args.learners if args.learners is not None else (len(recorded) if recorded else 1)
    return list(range(start, start + count))


def _train_setup(args):
    """What ``train`` trains: ``(config, build, system name, recorded seeds or None)``, the config
    from the flags and the system's settings, or from the run recorded in ``--config`` with the
    flags given on top; ``build()`` estimates the region and returns ``(learner config, task)``."""
    from ..ours import systems_registry as registry
    from ..ours.periodic import make_cycle_task
    from ..paper.task import make_task

    summary = system = None
    if args.config is not None:
        summary = _recorded_run(args.config)
        recorded = summary["config"]
        try:
            spec, units = registry.spec_for_record(summary["system"])
        except ValueError as error:
            raise CliError(f"--config: {error}") from None
        period = int(summary.get("period") or 1)
        for flag, given, was in (("--method", args.method, recorded.get("method", "paper")),
                                 ("--system", args.system, spec.name), ("--units", args.units, units),
                                 ("--period", args.period, period)):
            if given is not None and given != was:
                raise CliError(f"{flag} {given} differs from the recorded run's {was}; drop --config to train "
                               "another run")
        config = _config_from(args, recorded=recorded, behaviours=args.behaviours)
        try:
            system = registry.system_from_record(summary["system"])
        except (TypeError, ValueError) as error:
            raise CliError(f"--config: cannot rebuild the recorded system: {error}") from None
    else:
        spec = registry.resolve(args.system or "gumowski-mira")
        method = args.method or "paper"
        period = args.period or 1
        if period > 1 and args.units is not None:
            raise CliError(f"--units {args.units} applies to a fixed point; with --period {period} the learner "
                           "sees each orbit point's box in units of D")
        config = _config_from(args, base=_settings_of(spec, method, period), behaviours=args.behaviours,
                              method=method)

    def build():
        try:
            if period > 1:
                return config, make_cycle_task(spec.build(config) if system is None else system, config, period)
            if system is not None:
                return config, make_task(config, system=system)
            return registry.build_task(spec.name, config, args.units)
        except ValueError as error:  # e.g. no state satisfied Eq. (2)
            raise CliError(f"invalid configuration: {error}") from None

    return config, build, _shown(spec.name, period), None if summary is None else summary["seeds"]


def _settings_of(spec, method: str, period: int = 1) -> dict:
    """The book's settings of a map for ``method`` (and for its period-``period`` orbit), in plant units."""
    settings = {**spec.settings, **spec.method_settings.get(method, {})}
    if period > 1:
        from ..ours.periodic import ORBIT_SETTINGS

        settings.update(ORBIT_SETTINGS.get((spec.name, period), {}))
    return settings


def _shown(name: str, period: int) -> str:
    return name if period == 1 else f"{name}, its period-{period} orbit"


# ---------------------------------------------------------------------------------------- commands
def _cmd_estimate(args) -> int:
    from ..ours import systems_registry as registry
    from ..paper.region import BoxRegion

    name = args.system or "gumowski-mira"
    spec = registry.resolve(name)
    if args.period is not None and args.period > 1:
        return _estimate_orbit(args, spec)
    config = _config_from(args, base=dict(spec.settings))
    started = time.perf_counter()
    system = spec.build(config)
    try:
        estimate = registry.estimate_region(system, config)
    except ValueError as error:  # e.g. no state satisfied Eq. (2), or eps keeps nearly every state
        raise CliError(str(error)) from None
    region = BoxRegion.around(estimate.fixed_point, config.region_half_width)
    wall = time.perf_counter() - started
    data = {
        "system": name,
        "fixed_point": estimate.fixed_point.tolist(),
        "n_kept": int(len(estimate.samples)),
        "n_observed": int(estimate.n_observed),
        "region": region.to_dict(),
        "clusters": [{"mean": mean.tolist(), "size": int(size)}
                     for mean, size in zip(estimate.cluster_means, estimate.cluster_sizes)],
        "eps": config.eps,
        "p": "inf" if config.p == np.inf else config.p,
        "seed": config.region_seed,
        "wall_time_s": wall,
    }
    if args.json:
        print(dumps_json(data))
        return 0
    def vector(values) -> str:
        return "[" + ", ".join(f"{v:.4f}" for v in values) + "]"

    paper = "   (paper: [0.994, 0.001])" if name == "gumowski-mira" else ""
    print(f"{spec.label}: estimated fixed point x_hat_f = {vector(data['fixed_point'])}{paper}")
    clusters = len(data["clusters"])
    print(f"kept states (Eq. 2, eps={config.eps}, p={data['p']}): {data['n_kept']} of {data['n_observed']} "
          f"observed updates, {clusters} {'cluster' if clusters == 1 else 'clusters'}")
    for c, cluster in enumerate(data["clusters"]):
        print(f"  cluster {c}: {cluster['size']} states, mean {vector(cluster['mean'])}")
    coordinates = "xyzw" if len(region.low) <= 4 else [f"x{i}" for i in range(len(region.low))]
    print("region D: " + ", ".join(f"{low:.4f} <= {c} <= {high:.4f}"
                                   for c, low, high in zip(coordinates, region.low, region.high)))
    print(f"({wall:.2f} s)")
    return 0


def _estimate_orbit(args, spec) -> int:
    """``estimate --period P``: Sec. II for the period-P orbit (:func:`chaos_naf.ours.periodic.estimate_orbit`)."""
    from ..ours.periodic import estimate_orbit

    period = args.period
    config = _config_from(args, base=_settings_of(spec, "paper", period))
    started = time.perf_counter()
    system = spec.build(config)
    try:
        estimate = estimate_orbit(system, period, n_initial=config.observe_initial, n_steps=config.observe_steps,
                                  eps=config.eps, p=config.p, seed=config.region_seed, init_low=config.init_low,
                                  init_high=config.init_high, link_distance=float(config.region_half_width))
    except ValueError as error:  # no orbit of that period in the data
        raise CliError(str(error)) from None
    wall = time.perf_counter() - started
    data = {
        "system": spec.name, "period": period, "orbit": estimate.points.tolist(),
        "n_kept": int(len(estimate.samples)), "n_observed": int(estimate.n_observed),
        "half_width": config.region_half_width,
        "clusters": [{"mean": mean.tolist(), "size": int(size), "successor": int(next_)}
                     for mean, size, next_ in zip(estimate.cluster_means, estimate.cluster_sizes, estimate.successors)],
        "eps": config.eps, "p": "inf" if config.p == np.inf else config.p, "seed": config.region_seed,
        "wall_time_s": wall,
    }
    if args.json:
        print(dumps_json(data))
        return 0
    print(f"{spec.label}: estimated period-{period} orbit, in the map's order (F(x_hat_i) ~ x_hat_i+1):")
    for i, point in enumerate(data["orbit"], 1):
        print(f"  x_hat_{i} = [" + ", ".join(f"{v:.4f}" for v in point) + "]")
    print(f"kept states (Eq. 2 for F^{period}, eps={config.eps}, p={data['p']}): {data['n_kept']} of "
          f"{data['n_observed']} observed updates, {len(data['clusters'])} clusters")
    print(f"region D: the {period} boxes of half-width {config.region_half_width} around these points "
          f"({wall:.2f} s)")
    return 0


def _train_request(args) -> TrainRequest:
    """``train``'s flags as one request (:class:`~chaos_naf.runs.run_folder.TrainRequest`), every
    refusal of the flags themselves made here, in one line and before any work: the paths' text,
    ``--tensorboard``, the config (of the flags, or of the run recorded in ``--config``), what its
    arrays and steps need, and the seeds."""
    for flag, path in (("--out", args.out), ("--config", args.config), ("--tensorboard", args.tensorboard)):
        if path is not None:
            check_path_text(os.fspath(path), flag)
    if args.tensorboard is not None:
        from .progress_log import tensorboard_missing

        missing = tensorboard_missing()
        if missing is not None:
            raise CliError(f"--tensorboard needs the tensorboard package ({missing}): pip install tensorboard "
                           "(or the extra: pip install chaos_naf[tensorboard])")
        if os.path.lexists(args.tensorboard) and not args.tensorboard.is_dir():
            raise CliError(f"--tensorboard {str(args.tensorboard)!r} exists and is not a folder")
    config, build, system_name, recorded_seeds = _train_setup(args)
    try:    # what the arrays and steps need (Config.check_fits), before the seeds are made
        config.check_fits(args.learners or len(recorded_seeds or ()) or 1, name="--learners")
    except ValueError as error:
        raise CliError(str(error)) from None
    seeds = _checked_seeds(_seeds_from(args, recorded_seeds))

    def started(path) -> None:
        print(f"training {len(seeds)} learner(s) of {config.method} on {system_name}, {config.behaviours} "
              f"behaviours; progress: {os.path.relpath(path)}", flush=True)

    # the compiled engine on every core; the reference engine's torch on one CPU thread, with the greedy
    # evaluations beside the training on more than one core (the same numbers; the progress log then
    # follows one behind). The bar only where stderr is a terminal.
    return TrainRequest(config, seeds, args.out, build, overwrite=args.overwrite,
                        progress=not args.quiet and sys.stderr.isatty(), tensorboard=args.tensorboard,
                        started=started)


def _cmd_train(args) -> int:
    out: Path = args.out
    request = _train_request(args)
    result, summary = train_request(request)
    if "progress.csv" not in summary["files"]:
        LOGGER.warning("the progress log was removed while the run trained")
    mean, ci99 = summary["mean"], summary["ci99"]
    written = ["summary.json", "history.npz"] + (["progress.csv"] if "progress.csv" in summary["files"] else [])
    print(f"wrote {', '.join(f'{out}/{name}' for name in written)} and {len(request.seeds)} controller(s) in "
          f"{out}/controllers ({result.wall_time_s:.1f} s)")
    lo_hi = ci99["capture_fraction"]
    print(f"mean over learners: capture fraction {_fmt(mean['capture_fraction'], '.3f')}"
          + (f" (99% Wilson interval {lo_hi[0]:.3f}..{lo_hi[1]:.3f} over the learner-start pairs)" if lo_hi else "")
          + f", final distance to the true {'fixed point' if summary.get('period', 1) == 1 else 'orbit'} "
            f"{_fmt(mean['final_distance_to_true_fixed_point'], '.3g')}"
          + f", steady |u| {_fmt(mean['steady_abs_u'], '.3g')}")
    return 0


def _cmd_evaluate(args) -> int:
    from .run_evaluation import evaluate

    data = evaluate(args.dir, starts=args.starts, seed=args.seed, steps=args.steps)
    if args.json:
        print(dumps_json(data))
        return 0
    _print_table(data)
    return 0


def _fmt(value, spec=".4f") -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return format(value, spec)


def _print_table(data: dict) -> None:
    period = data.get("period") or 1
    target = f"x_hat_f = {data['fixed_point']}" if period == 1 else f"period-{period} orbit {data['orbit']}"
    print(f"{len(data['learners'])} controller(s) from {data['dir']}; {data['starts']} random starts "
          f"(seed {data['seed']}), {data['steps']} steps; {target}")
    header = (f"{'seed':>6} {'capture':>8} {'d_true':>9} {'d_est':>9} {'|u|':>9}   "
              f"{'x0=[0.2,1.8] -> final state':>28} {'d_true':>9} {'d_est':>9} {'|u|':>9}")
    print(header)
    print("-" * len(header))
    for row in data["learners"]:
        final = row.get("paper_start_final_state")
        final_text = "-" if final is None else f"[{final[0]:.4f}, {final[1]:.4f}]"
        print(f"{str(row['seed']):>6} {_fmt(row['capture_fraction'], '.3f'):>8} "
              f"{_fmt(row['final_distance_to_true_fixed_point'], '.2e'):>9} "
              f"{_fmt(row['final_distance_to_estimate'], '.2e'):>9} {_fmt(row['steady_abs_u'], '.2e'):>9}   "
              f"{final_text:>28} {_fmt(row.get('paper_start_distance_to_true_fixed_point'), '.2e'):>9} "
              f"{_fmt(row.get('paper_start_distance_to_estimate'), '.2e'):>9} "
              f"{_fmt(row.get('paper_start_final_abs_u'), '.2e'):>9}")
    print("-" * len(header))
    mean = data["mean"]
    print(f"{'mean':>6} {_fmt(mean['capture_fraction'], '.3f'):>8} "
          f"{_fmt(mean['final_distance_to_true_fixed_point'], '.2e'):>9} "
          f"{_fmt(mean['final_distance_to_estimate'], '.2e'):>9} {_fmt(mean['steady_abs_u'], '.2e'):>9}   "
          f"{'':>28} {_fmt(mean['paper_start_distance_to_true_fixed_point'], '.2e'):>9} "
          f"{_fmt(mean['paper_start_distance_to_estimate'], '.2e'):>9} "
          f"{_fmt(mean['paper_start_final_abs_u'], '.2e'):>9}")
    truth = "true fixed point / to x_hat_f" if period == 1 else "point of the true orbit / of the estimated one"
    print(f"capture: fraction of random starts ending in D; d_true / d_est: final distance to the nearest {truth} "
          "(over captured starts); |u|: final input")


def _figures_folder(args) -> Path:
    """Where ``plot`` writes: ``--out``, or ``./NAME-figures`` (NAME: DIR's name); refused when it
    is DIR or lies inside it (a run folder holds only its own files) or is not a folder."""
    folder = Path(args.dir)
    if args.out is not None:
        check_path_text(os.fspath(args.out), "--out")
        out = args.out
    else:
        name = folder.resolve().name or "run"
        out = Path(f"{name}-figures")
    real_run, real_out = folder.resolve(), out.resolve()
    if real_out == real_run or real_run in real_out.parents:
        raise CliError(f"--out {str(out)!r} lies inside the run folder {str(folder)!r}; a run folder holds only "
                       "the files its run wrote: choose a folder outside it")
    if os.path.lexists(out) and not out.is_dir():
        raise CliError(f"--out {str(out)!r} exists and is not a folder")
    return out


def _cmd_plot(args) -> int:
    from .run_evaluation import FIGURES, open_run, run_figures

    run = open_run(args.dir)
    out = _figures_folder(args)
    targets = [out / f"{name}.{fmt}" for name in FIGURES for fmt in args.formats]
    existing = [path for path in targets if os.path.lexists(path)]
    if existing and not args.overwrite:
        raise CliError(f"{str(existing[0])!r} exists" + (f" (and {len(existing) - 1} more of the figures)"
                                                          if len(existing) > 1 else "")
                       + "; give --overwrite to replace the figures, or another --out")
    for path in existing:
        if path.is_symlink() or not path.is_file():
            raise CliError(f"{str(path)!r} is not a regular file; it is not replaced")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..base.files import write_atomically
    from .plotting import book_style

    with matplotlib.rc_context():
        book_style()
        figures = run_figures(run, learner=args.learner, steps=args.steps, grid=args.grid, seed=args.seed)
        written = []
        try:
            for name, fig in figures.items():
                for fmt in args.formats:
                    path = out / f"{name}.{fmt}"
                    try:
                        write_atomically(path, lambda stream: fig.savefig(stream, format=fmt))
                    except OSError as error:
                        raise CliError(f"cannot write {str(path)!r}: {error.strerror or error}") from None
                    written.append(path)
                    LOGGER.debug("wrote %s", path)
        finally:
            for fig in figures.values():
                plt.close(fig)
    for path in written:
        print(path)
    return 0


# -------------------------------------------------------------------------------------------- sweep
def _add_sweep_parser(commands) -> None:
    """``chaos-naf sweep``: its parser (:mod:`chaos_naf.runs.sweep` trains and tabulates)."""
    from ..ours.systems_registry import SYSTEMS, UNITS

    fields = ", ".join(_sweep_fields())
    sweep = commands.add_parser(
        "sweep", help="train every point of a grid of settings (one run folder each) and tabulate them",
        parents=[_verbosity_options(_QUIET)], formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Train E learners (seeds S..S+E-1) at every point of a grid of settings, each as "
                    "'chaos-naf train' with those settings would (the same folder, bit for bit), into "
                    "DIR/point-NAME (NAME: the point's values, e.g. ou_sigma=0.2,batch_size=32); then "
                    "DIR/sweep.json, DIR/sweep.csv and DIR/sweep.md: per point the values, the learners and "
                    "every metric of summary.json with its 99% interval (the capture share's: Wilson's). "
                    "A point whose folder holds its complete run already is not trained again (run the same "
                    "command to resume). The flags of train set what all points share.",
        epilog=f"grid fields (--grid FIELD=V1,V2,...; values as the flag of the field takes them):\n  {fields}")
    sweep.add_argument("--grid", action="append", default=[], metavar="FIELD=V1,V2,...",
                       help="a Config field and its values (repeat for more fields: every combination is a point)")
    sweep.add_argument("--learners", "-E", type=_positive_int, metavar="E", help="learners per point (default 1)")
    sweep.add_argument("--behaviours", "-M", type=_positive_int, metavar="M",
                       help="behaviours M (default: the method's)")
    sweep.add_argument("--seed", "-S", type=_nonnegative_int, metavar="S", help="first seed S (default 0)")
    sweep.add_argument("--out", required=True, type=Path, metavar="DIR",
                       help="the sweep's folder (missing, empty, or a sweep's folder to resume)")
    sweep.add_argument("--overwrite", action="store_true",
                       help="train again a point whose folder holds a run of other settings")
    sweep.add_argument("--method", choices=list(METHODS), help="training method (default paper)")
    sweep.add_argument("--system", type=_system_name,
                       metavar="{" + ",".join([*SYSTEMS, "dysts:NAME"]) + "}",
                       help="the plant, with the book's settings for it (default gumowski-mira)")
    sweep.add_argument("--period", type=_positive_int, metavar="P", help="stabilise the period-P orbit")
    sweep.add_argument("--units", choices=list(UNITS), help="the units the learner sees the plant in")
    sweep.add_argument("--workers", type=_positive_int, default=1, metavar="N",
                       help="points side by side in local processes (default 1: one after the other, each on "
                            "every core)")
    sweep.add_argument("--ray-address", metavar="ADDR",
                       help="run the points as tasks of this Ray cluster instead (pip install chaos_naf[ray]; "
                            "'local': a new instance on this machine, 'auto': a running cluster; DIR must be a "
                            "folder every node sees)")
    sweep.add_argument("--ray-cpus", type=_positive, default=1.0, metavar="C",
                       help="CPUs a point's Ray task reserves (default 1)")
    _add_config_flags(sweep, "learning", "learning (fixed for every point; a --grid field is not given here)")
    _add_region_options(sweep, "--region-seed")


def _sweep_fields() -> dict:
    """Grid field → (the flag that sets it, its value type, its choices): ``behaviours``
    (``--behaviours``) and every field of :data:`CONFIG_FLAGS`."""
    fields = {"behaviours": ("--behaviours", _positive_int, None)}
    for flag in CONFIG_FLAGS:
        choices = ENGINES if flag.field == "engine" else None
        fields[flag.field] = (flag.flag, flag.type, choices)
    return fields


def _parse_sweep_grid(texts: list[str]) -> dict:
    """``--grid`` texts as field → values (parsed as their flags parse them), refused in one line."""
    if not texts:
        raise CliError("give at least one --grid FIELD=V1,V2,... (fields: " + ", ".join(_sweep_fields()) + ")")
    fields = _sweep_fields()
    grid = {}
    for text in texts:
        name, equals, values = text.partition("=")
        name = name.strip()
        if not equals:
            raise CliError(f"--grid {text!r}: expected FIELD=V1,V2,...")
        if name not in fields:
            raise CliError(f"--grid {text!r}: unknown field {name!r}; a grid takes "
                           + ", ".join(fields))
        if name in grid:
            raise CliError(f"--grid {name} is given twice; give all its values in one --grid {name}=V1,V2,...")
        parts = [part.strip() for part in values.split(",")]
        if not values.strip() or any(not part for part in parts):
            raise CliError(f"--grid {text!r}: expected a comma-separated list of values for {name}")
        _, parse, choices = fields[name]
        parsed = []
        for part in parts:
            try:
                value = parse(part)
            except argparse.ArgumentTypeError as error:
                raise CliError(f"--grid {name}={part}: {error}") from None
            if choices is not None and value not in choices:
                raise CliError(f"--grid {name}={part}: expected one of {', '.join(choices)}")
            if value in parsed:
                raise CliError(f"--grid {name}={part}: the value is given twice")
            parsed.append(value)
        grid[name] = parsed
    return grid


def _sweep_point_args(args, values: dict):
    """The arguments of ``train`` for one point: ``args`` with the point's ``values`` set."""
    point = argparse.Namespace(**vars(args))
    point.config = None
    for name, value in values.items():
        setattr(point, name, value)
    return point


def _sweep_points(args, grid: dict) -> list:
    """The points of ``grid`` with the flags of ``args``, each config built as ``train`` builds its
    own (:func:`_train_setup`); a value the config refuses is named."""
    from . import sweep

    for name in grid:
        given = getattr(args, name, _UNSET) not in (None, _UNSET)
        if given:
            flag = _sweep_fields()[name][0]
            raise CliError(f"{flag} and --grid {name} are both given; give {name} in one of them")

    def config_of(values: dict, where: str):
        try:
            return _train_setup(_sweep_point_args(args, values))[0]
        except CliError as error:
            raise CliError(f"{where}: {error}") from None

    for name, values in grid.items():      # each value alone first, so that the line names it
        for value in values:
            config_of({name: value}, f"--grid {name}={sweep.value_text(value)}")
    from ..ours.systems_registry import resolve

    system = resolve(args.system or "gumowski-mira").name
    return sweep.grid_points(grid, lambda name, values: sweep.SweepPoint(
        name, values, config_of(values, f"point {name}"), system, args.units, args.period or 1))


def _cmd_sweep(args) -> int:
    from . import sweep

    if args.ray_address is not None:
        missing = sweep.ray_missing()
        if missing is not None:
            raise CliError(f"--ray-address needs the ray package ({missing}): pip install ray (or the extra: "
                               "pip install chaos_naf[ray])")
    grid = _parse_sweep_grid(args.grid)
    points = _sweep_points(args, grid)
    seeds = _checked_seeds(_seeds_from(args, None))
    record = {"grid": {name: list(values) for name, values in grid.items()},
              "method": args.method or "paper", "system": points[0].system, "units": args.units,
              "period": args.period or 1}
    print(f"sweep of {counted(len(points), 'point')} of {counted(len(seeds), 'learner')} into {args.out}",
          flush=True)
    rows = sweep.run_sweep(points, seeds, args.out, overwrite=args.overwrite, workers=args.workers,
                     ray_address=args.ray_address, cpus_per_point=args.ray_cpus,
                     progress=not args.quiet and sys.stderr.isatty(), record=record)
    resumed = sum(row["resumed"] for row in rows)
    print(sweep.markdown_table(rows), end="")
    print(f"wrote {', '.join(str(Path(args.out) / name) for name in sweep.SWEEP_FILES)} "
          f"({counted(len(rows), 'point')}" + (f", {resumed} read from their folders" if resumed else "") + ")")
    return 0



COMMANDS = {"estimate": _cmd_estimate, "train": _cmd_train, "evaluate": _cmd_evaluate, "plot": _cmd_plot,
            "sweep": _cmd_sweep}


class _Terminated(KeyboardInterrupt):
    """SIGTERM (what batch schedulers send) or SIGHUP, raised where the process is, so that the
    cleanup of Ctrl-C runs; the exit status is 128 + the signal's number."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


@contextlib.contextmanager
def _signals_as_interrupts():
    """While the command runs: SIGTERM and SIGHUP raise :class:`_Terminated` and SIGINT raises
    ``KeyboardInterrupt``, each once: a repeat while the cleanup runs is ignored, so the cleanup
    finishes. Signals that are ignored (``nohup``) or handled by someone else are left alone; the
    package's start-up handler of the ``chaos-naf`` command (``chaos_naf_start_up``, see
    :mod:`chaos_naf`) is replaced while the command runs and put back after."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    raised = []

    def handler(signum, frame):
        if raised:
            return
        raised.append(signum)
        raise KeyboardInterrupt() if signum == signal.SIGINT else _Terminated(signum)

    previous = {}
    for name in ("SIGTERM", "SIGHUP", "SIGINT"):
        signum = getattr(signal, name, None)
        if signum is None:
            continue
        current = signal.getsignal(signum)
        start_up = getattr(current, "chaos_naf_start_up", False)
        if not start_up and (current is signal.SIG_IGN
                             or (signum == signal.SIGINT and current is not signal.default_int_handler)):
            continue
        previous[signum] = current
        signal.signal(signum, handler)
    try:
        yield
    finally:
        for signum, current in previous.items():
            signal.signal(signum, current if current is not None else signal.SIG_DFL)


_CLOSED = "closed when the command started"


class _Output:
    """``sys.stdout`` or ``sys.stderr`` while a command runs. What cannot be written (a closed pipe,
    a full device, a terminal that is gone) is dropped, and the first failure recorded; when the
    stream is the process's own (``sys.__stdout__``, ``sys.__stderr__``) its file descriptor is
    then pointed at the null device, so that what the stream still holds is dropped too when the
    interpreter ends, without an error. ``failure`` is None while all went out."""

    def __init__(self, stream, name: str):
        self.stream, self.name = stream, name
        self.failure: str | None = None if stream is not None else _CLOSED

    def write(self, text: str) -> int:
        if self.failure is None:
            try:
                self.stream.write(text)
            except (OSError, ValueError) as error:
                self._failed(error)
        return len(text)

    def flush(self) -> None:
        if self.failure is None:
            try:
                self.stream.flush()
            except (OSError, ValueError) as error:
                self._failed(error)

    def _failed(self, error: Exception) -> None:
        self.failure = getattr(error, "strerror", None) or _one_line(error) or type(error).__name__
        if self.stream is not sys.__stdout__ and self.stream is not sys.__stderr__:
            return
        try:
            descriptor = self.stream.fileno()
            null = os.open(os.devnull, os.O_WRONLY)
        except (OSError, ValueError, AttributeError):
            return
        try:
            os.dup2(null, descriptor)
        except OSError:
            pass
        finally:
            os.close(null)

    def isatty(self) -> bool:
        try:
            return self.failure is None and self.stream.isatty()
        except (OSError, ValueError, AttributeError):
            return False

    def fileno(self) -> int:
        if self.stream is None:
            raise OSError(9, "Bad file descriptor")
        return self.stream.fileno()

    @property
    def encoding(self) -> str:
        return getattr(self.stream, "encoding", None) or "utf-8"

    @property
    def errors(self) -> str:
        return getattr(self.stream, "errors", None) or "strict"

    def __getattr__(self, name: str):     # anything else a writer asks of a stream (name, mode, buffer, ...)
        if name == "stream":
            raise AttributeError(name)
        return getattr(self.stream, name)


@contextlib.contextmanager
def _outputs():
    """``sys.stdout`` and ``sys.stderr`` as :class:`_Output` while the block runs, flushed and put
    back after; yields the two."""
    saved = sys.stdout, sys.stderr
    stdout, stderr = _Output(sys.stdout, "stdout"), _Output(sys.stderr, "stderr")
    sys.stdout, sys.stderr = stdout, stderr
    try:
        yield stdout, stderr
    finally:
        stdout.flush()
        stderr.flush()
        sys.stdout, sys.stderr = saved


def _delivered(status: int, stdout: _Output, stderr: _Output) -> int:
    """``status``, or 1 when it is 0 and stdout or stderr failed: then one line on stderr naming
    what failed (none when stderr is what failed). A command that failed otherwise has said so in
    its own line and keeps its status."""
    stdout.flush()
    stderr.flush()
    failed = [stream for stream in (stdout, stderr) if stream.failure is not None]
    if not failed or status != 0:
        return status
    if stderr.failure is None:
        name, failure = failed[0].name, failed[0].failure
        stderr.write(f"{PROG}: error: {name} is closed; run the command with an open {name} (e.g. >/dev/null)\n"
                     if failure == _CLOSED else
                     f"{PROG}: error: could not write to {name} ({failure}); the output is incomplete\n")
        stderr.flush()
    return 1


def _checked_seeds(seeds) -> list[int]:
    """The seeds of the run (from the flags or a recorded summary), refused unless distinct integers >= 0."""
    from ..base.validation import check_seeds

    try:
        return check_seeds(seeds)
    except ValueError as error:
        raise CliError(f"invalid seeds: {error}") from None


class _LineFormatter(logging.Formatter):
    """``chaos-naf: MESSAGE`` for notes and details, ``chaos-naf: warning: MESSAGE`` (and so on)
    above; a message of several lines is joined into one."""

    def format(self, record: logging.LogRecord) -> str:
        message = _one_line(record.getMessage())
        if record.levelno >= logging.WARNING:
            return f"{PROG}: {record.levelname.lower()}: {message}"
        return f"{PROG}: {message}"


def _log_to_stderr(level: int = logging.INFO) -> None:
    """The package's diagnostics (the ``chaos_naf`` logger, ``level`` and up) as one-line
    ``chaos-naf: ...`` entries on stderr, until :func:`_stop_logging_to_stderr`; the logger's own
    level and propagation are put back then."""
    _stop_logging_to_stderr()
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_LineFormatter())
    handler.setLevel(level)
    handler.chaos_naf_cli = True
    handler.chaos_naf_saved = (LOGGER.level, LOGGER.propagate)
    LOGGER.addHandler(handler)
    LOGGER.setLevel(level)
    LOGGER.propagate = False     # the command's lines once, not again through a handler of the root logger


def _stop_logging_to_stderr() -> None:
    for handler in [h for h in LOGGER.handlers if getattr(h, "chaos_naf_cli", False)]:
        LOGGER.removeHandler(handler)
        LOGGER.setLevel(handler.chaos_naf_saved[0])
        LOGGER.propagate = handler.chaos_naf_saved[1]


def _log_level(args) -> int:
    """The level of ``-v`` (DEBUG), ``-q`` (WARNING) or neither (INFO); both together are refused."""
    args.verbose = int(getattr(args, "verbose", 0) or 0)
    args.quiet = bool(getattr(args, "quiet", False))
    if args.verbose and args.quiet:
        raise CliError("argument -q/--quiet: not allowed with argument -v/--verbose")
    return logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO


def _one_line(message) -> str:
    return " ".join(str(message).split())


def _kept(stop: BaseException) -> str:
    path = getattr(stop, "kept_progress_log", None)
    return "" if path is None else f"; the progress log so far is kept in {str(path)!r}"


def _interrupt_behind(error: BaseException) -> KeyboardInterrupt | None:
    """The Ctrl-C or SIGTERM (:class:`_Terminated`) that caused ``error``, directly or through its
    causes (numba reports a ``KeyboardInterrupt`` raised in a callback as a ``SystemError``)."""
    seen = set()
    while error is not None and id(error) not in seen:
        if isinstance(error, KeyboardInterrupt):
            return error
        seen.add(id(error))
        error = error.__cause__ or error.__context__
    return None


def _stopped(stop: KeyboardInterrupt) -> int:
    """The one line and the status of Ctrl-C (130), SIGTERM (143) or SIGHUP (129)."""
    if isinstance(stop, _Terminated):
        print(f"{PROG}: terminated by signal {stop.signum}{_kept(stop)}", file=sys.stderr)
        return 128 + stop.signum
    print(f"{PROG}: interrupted{_kept(stop)}", file=sys.stderr)
    return 130


def _command(argv: list[str]) -> int:
    """Parse ``argv`` and run its command: its exit status, every failure turned into one line."""
    try:
        parser = build_parser()
        try:
            args = parser.parse_args(argv)
        except SystemExit as stop:  # --help and --version
            return int(stop.code or 0) if not isinstance(stop.code, str) else 2
        _log_to_stderr(_log_level(args))
        return COMMANDS[args.command](args)
    except (CliError, RunFolderError) as error:
        print(f"{PROG}: error: {_one_line(error)}{_kept(error)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as stop:
        return _stopped(stop)
    except SystemError as error:    # a compiled kernel that called back into Python as the signal arrived
        stop = _interrupt_behind(error)
        if stop is None:
            raise
        stop.kept_progress_log = getattr(error, "kept_progress_log", None)
        return _stopped(stop)
    except MemoryError as error:
        print(f"{PROG}: error: out of memory ({_one_line(error) or 'an allocation failed'}); use smaller "
              f"settings (fewer learners, starts, steps or observations)", file=sys.stderr)
        return 2
    except RuntimeError as error:   # torch's allocator reports memory as a RuntimeError
        if "allocate" not in str(error):
            raise
        print(f"{PROG}: error: out of memory ({_one_line(error)[:200]}); use smaller settings (fewer "
              f"learners, starts, steps or observations)", file=sys.stderr)
        return 2
    except BrokenPipeError:  # a pipe other than stdout's (whose failures _Output records)
        return 1
    finally:
        _stop_logging_to_stderr()


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status: 0; 2 for bad input (one line
    ``chaos-naf: error: ...`` on stderr, nothing written); 130 on Ctrl-C, 143 on SIGTERM (129 on
    SIGHUP), after removing what the interrupted command had begun to write; 1 when stdout or stderr
    is closed when it starts (before any work) or cannot be written to (a closed pipe, a full
    device): what cannot be written is dropped, the command goes on, and one line on stderr names
    the stream (none when stderr is what failed)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        with _signals_as_interrupts(), _outputs() as (stdout, stderr), warnings.catch_warnings():
            warnings.filterwarnings("ignore", module=r"torch(\.|$)")   # torch's notices are not ours to print
            if stdout.failure is not None or stderr.failure is not None:    # closed when the command starts
                return _delivered(0, stdout, stderr)
            return _delivered(_command(argv), stdout, stderr)
    except KeyboardInterrupt as stop:   # while the handlers or the streams were being set up or put back
        return _stopped(stop)


if __name__ == "__main__":
    sys.exit(main())
