"""The ``chaos-naf`` command line (also ``python -m chaos_naf``).

Subcommands:

* ``estimate``  — Sec. II: estimate x_hat_f from uncontrolled data and print the region D.
* ``train``     — Algorithm 1 for E learners; writes history.npz, controllers/ and summary.json.
* ``evaluate``  — load the controllers of a training folder and run them greedily.

A bad flag or value exits with status 2 and one line ``chaos-naf: error: ...`` on stderr.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from .config import METHOD_SETTINGS, METHODS, Config

__all__ = ["main", "build_parser"]

PROG = "chaos-naf"

#: Final metrics of each learner that summary.json aggregates (mean and 99% t-interval).
FINAL_METRICS = ("capture_fraction", "mean_reward", "final_distance_to_true_fixed_point",
                 "final_distance_to_estimate", "steady_abs_u", "max_value", "max_P")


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


# ------------------------------------------------------------------------------------------ parser
def _add_region_options(parser: argparse.ArgumentParser, seed_flag: str) -> None:
    group = parser.add_argument_group("region estimation (Sec. II)")
    group.add_argument("--eps", type=_positive, help="epsilon of Eq. (2) (paper: 0.02)")
    group.add_argument("--p", type=_norm, metavar="{1,2,inf}", help="the l_p norm of Eq. (2) (paper: 1)")
    group.add_argument(seed_flag, dest="region_seed", type=_nonnegative_int, metavar="SEED",
                       help="seed of the uncontrolled observations (default 0)")
    group.add_argument("--observe-initial", type=_positive_int,
                       help=f"uncontrolled behaviours observed (default {Config.observe_initial})")
    group.add_argument("--observe-steps", type=_positive_int,
                       help=f"steps per uncontrolled behaviour (default {Config.observe_steps})")
    group.add_argument("--half-width", dest="region_half_width", type=_positive, metavar="H",
                       help=f"half-width of the box D, infinity norm (default {Config.region_half_width})")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description="Model-free control of chaos with continuous deep Q-learning "
                                            "(Ikemoto & Ushio): region estimation, training, evaluation.")
    from . import __version__
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True, parser_class=_Parser)

    estimate = commands.add_parser("estimate", help="estimate the fixed point and the region D (Sec. II)",
                                   description="Observe the uncontrolled map, keep the near-stationary states "
                                               "of Eq. (2), cluster them and average the largest cluster (Eq. 3).")
    _add_region_options(estimate, "--seed")
    estimate.add_argument("--json", action="store_true", help="print one JSON object")

    method_lines = "\n".join(f"  {name:<14}{text}" for name, text in METHODS.items())
    implied = "\n".join(f"  {name:<14}" + ", ".join(f"{k}={v}" for k, v in values.items())
                        for name, values in METHOD_SETTINGS.items() if values)
    train = commands.add_parser(
        "train", help="train E learners with Algorithm 1 and write their controllers",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Train E independent learners (seeds S..S+E-1) with Algorithm 1 and write DIR/history.npz, "
                    "DIR/controllers/learner_XXX.pt and DIR/summary.json.",
        epilog=f"methods (--method):\n{method_lines}\n\nsettings a method implies unless given:\n{implied}")
    train.add_argument("--learners", "-E", type=_positive_int, metavar="E", default=1, help="number of learners E (default 1)")
    train.add_argument("--episodes", "-M", type=_positive_int, metavar="M",
                       help=f"behaviours M (default {Config.behaviours}, or the method's setting below)")
    train.add_argument("--seed", "-S", type=_nonnegative_int, metavar="S", default=0, help="first seed S (default 0)")
    train.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder (must not exist, "
                                                                               "or be empty)")
    train.add_argument("--overwrite", action="store_true", help="replace an existing non-empty DIR")
    train.add_argument("--method", choices=list(METHODS), default="paper", help="training method (default paper)")
    train.add_argument("--quiet", action="store_true", help="no progress bar")
    learning = train.add_argument_group("learning (Sec. IV; defaults are the paper's)")
    learning.add_argument("--sigma", dest="ou_sigma", type=_nonnegative, metavar="SIGMA",
                          help=f"OU noise scale sigma (default {Config.ou_sigma})")
    learning.add_argument("--theta", dest="ou_theta", type=_positive, metavar="THETA", help=f"OU rate theta (default {Config.ou_theta})")
    learning.add_argument("--clip-td", dest="td_target_clip", type=_clip, metavar="C", default=_UNSET,
                          help="clip TD targets to <= C, or 'none' (paper: none)")
    learning.add_argument("--steps-per-behaviour", type=_positive_int, metavar="K",
                          help=f"K, transitions per behaviour (default {Config.steps_per_behaviour})")
    learning.add_argument("--update-interval", type=_positive_int, metavar="KP",
                          help=f"k_p (default {Config.update_interval})")
    learning.add_argument("--updates-per-round", type=_positive_int, metavar="I",
                          help=f"I (default {Config.updates_per_round})")
    learning.add_argument("--learning-rate", type=_positive, help=f"Adam step size (default {Config.learning_rate})")
    learning.add_argument("--batch-size", type=_positive_int, help=f"minibatch size N (default {Config.batch_size})")
    learning.add_argument("--gamma", type=_finite, help=f"discount rate (default {Config.gamma})")
    learning.add_argument("--eval-starts", type=_positive_int,
                          help=f"greedy starts per learner after each behaviour (default {Config.eval_starts})")
    learning.add_argument("--final-eval-starts", type=_positive_int,
                          help=f"greedy starts of the final evaluation (default {Config.final_eval_starts})")
    learning.add_argument("--probe-steps", type=_positive_int,
                          help=f"bias-removal: steps per closed-loop probe (default {Config.probe_steps})")
    learning.add_argument("--retrain-attempts", type=_nonnegative_int, metavar="A",
                          help="bias-removal: retrainings of a learner that fails its self-check "
                               f"(default {METHOD_SETTINGS.get('bias-removal', {}).get('retrain_attempts', 0)})")
    learning.add_argument("--device", help="torch device: cpu (default) or cuda")
    _add_region_options(train, "--region-seed")

    evaluate = commands.add_parser("evaluate", help="run the controllers of a training folder greedily",
                                   description="Load every controller listed in DIR/summary.json and run it "
                                               "greedily from x0 = [0.2, 1.8] (Fig. 7) and from N random starts "
                                               "on the attractor.")
    evaluate.add_argument("dir", type=Path, metavar="DIR", help="a folder written by 'chaos-naf train'")
    evaluate.add_argument("--starts", type=_positive_int, default=16, help="random starts (default 16)")
    evaluate.add_argument("--seed", type=_nonnegative_int, default=12345, help="seed of the starts (default 12345)")
    evaluate.add_argument("--steps", type=_positive_int, help="steps per behaviour (default: the training K)")
    evaluate.add_argument("--json", action="store_true", help="print JSON instead of a table")
    return parser


# ------------------------------------------------------------------------------------------ helpers
def _config_from(args, **fixed) -> Config:
    fields = ("eps", "p", "region_seed", "observe_initial", "observe_steps", "region_half_width", "ou_sigma",
              "ou_theta", "steps_per_behaviour", "update_interval", "updates_per_round", "learning_rate",
              "batch_size", "gamma", "eval_starts", "final_eval_starts", "probe_steps", "retrain_attempts",
              "device")
    changes = {k: v for k, v in fixed.items() if v is not None}
    method = changes.pop("method", "paper")
    for name in fields:
        value = getattr(args, name, None)
        if value is not None:
            changes[name] = value
    clip = getattr(args, "td_target_clip", _UNSET)
    if clip is not _UNSET:
        changes["td_target_clip"] = clip
    try:
        return Config.for_method(method, **changes)   # the method's settings, then the flags given
    except ValueError as error:
        raise CliError(f"invalid configuration: {error}") from None


def _dumps(data, **kwargs) -> str:
    from .controller import to_jsonable

    return json.dumps(to_jsonable(data), allow_nan=False, **kwargs)


def _ci99(values) -> tuple[float, list | None, int]:
    """NaN-aware mean and 99% t-interval of ``values``: (mean, [low, high] or None, count)."""
    from scipy import stats

    values = np.asarray(values, dtype=float)
    finite = values[np.isfinite(values)]
    n = len(finite)
    if n == 0:
        return float("nan"), None, 0
    mean = float(finite.mean())
    if n < 2:
        return mean, None, n
    half = float(stats.t.ppf(0.995, n - 1) * finite.std(ddof=1) / math.sqrt(n))
    return mean, [mean - half, mean + half], n


def _aggregate(rows: list[dict], keys) -> tuple[dict, dict, dict]:
    mean, ci, count = {}, {}, {}
    for key in keys:
        values = [row.get(key) for row in rows]
        values = [np.nan if v is None else v for v in values]
        mean[key], ci[key], count[key] = _ci99(values)
    return mean, ci, count


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _check_out_dir(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise CliError(f"--out {str(out)!r} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise CliError(f"--out {str(out)!r} exists and is not empty; pass --overwrite to replace it")
    parent = out.resolve().parent
    probe = parent
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise CliError(f"--out {str(out)!r}: cannot create it ({str(probe)!r} is not a folder)")
    if not os.access(probe, os.W_OK):
        raise CliError(f"--out {str(out)!r}: cannot create it (no write permission in {str(probe)!r})")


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


# ---------------------------------------------------------------------------------------- commands
def _cmd_estimate(args) -> int:
    from .region import BoxRegion, estimate_fixed_points
    from .systems import GumowskiMira

    config = _config_from(args)
    started = time.perf_counter()
    system = GumowskiMira(b=config.b, eta=config.eta)
    try:
        estimate = estimate_fixed_points(system, n_initial=config.observe_initial, n_steps=config.observe_steps,
                                         eps=config.eps, p=config.p, seed=config.region_seed,
                                         init_low=config.init_low, init_high=config.init_high)
    except ValueError as error:  # e.g. no state satisfied Eq. (2)
        raise CliError(str(error)) from None
    region = BoxRegion.around(estimate.fixed_point, config.region_half_width)
    wall = time.perf_counter() - started
    data = {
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
        print(_dumps(data))
        return 0
    x, y = data["fixed_point"]
    print(f"estimated fixed point x_hat_f = [{x:.4f}, {y:.4f}]   (paper: [0.994, 0.001])")
    print(f"kept states (Eq. 2, eps={config.eps}, p={data['p']}): {data['n_kept']} of {data['n_observed']} "
          f"observed updates, {len(data['clusters'])} cluster(s)")
    for c, cluster in enumerate(data["clusters"]):
        print(f"  cluster {c}: {cluster['size']} states, mean [{cluster['mean'][0]:.4f}, {cluster['mean'][1]:.4f}]")
    low, high = region.low, region.high
    print(f"region D: {low[0]:.4f} <= x <= {high[0]:.4f}, {low[1]:.4f} <= y <= {high[1]:.4f}")
    print(f"({wall:.2f} s)")
    return 0


def _learner_rows(result, controllers: list[str]) -> list[dict]:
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
        if result.fixed_point_estimates is not None:
            row["fixed_point_estimate"] = np.asarray(result.fixed_point_estimates[i]).tolist()
        if result.self_check_passed is not None:
            row["self_check_passed"] = bool(result.self_check_passed[i])
        if result.first_attempt_policy_capture is not None:
            row["first_training_policy_capture"] = float(result.first_attempt_policy_capture[i])
            row["first_training_controller_capture"] = float(result.first_attempt_capture[i])
        row["attempts"] = int(result.attempts[i])
        row["restarts"] = int(result.restarts[i])
        row["trained_seed"] = int(result.trained_seeds[i])
        rows.append(row)
    return rows


def _cmd_train(args) -> int:
    from . import __version__

    out: Path = args.out
    config = _config_from(args, behaviours=args.episodes, method=args.method)
    episodes = config.behaviours
    if config.device != "cpu":
        import torch
        try:
            device = torch.device(config.device)
        except RuntimeError:
            raise CliError(f"--device {config.device!r} is not a torch device; use cpu or cuda") from None
        if device.type == "cuda" and not torch.cuda.is_available():
            raise CliError(f"--device {config.device!r}: torch sees no CUDA GPU here; use cpu")
        if device.type not in ("cuda", "cpu"):
            raise CliError(f"--device {config.device!r} is not supported; use cpu or cuda")
    _check_out_dir(out, args.overwrite)
    seeds = list(range(args.seed, args.seed + args.learners))

    from .controller import Controller
    from .trainer import train

    result = train(config, seeds, progress=not args.quiet)  # train() runs torch on one CPU thread

    out.resolve().parent.mkdir(parents=True, exist_ok=True)
    temporary = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.resolve().parent))
    try:
        os.chmod(temporary, 0o777 & ~_umask())  # mkdtemp makes 0700; give DIR the usual permissions
        (temporary / "controllers").mkdir()
        np.savez(temporary / "history.npz", **{k: np.asarray(v) for k, v in result.history.items()})
        names = []
        width = max(3, len(str(len(seeds) - 1)))
        for i in range(len(seeds)):
            name = f"controllers/learner_{i:0{width}d}.pt"
            Controller.from_training(result, i).save(temporary / name)
            names.append(name)
        rows = _learner_rows(result, names)
        mean, ci99, count = _aggregate(rows, FINAL_METRICS)
        curve = np.asarray(result.history["learning_curve"], dtype=float)
        curve_stats = [_ci99(curve[e]) for e in range(curve.shape[0])]
        estimate = result.task.estimate
        summary = {
            "format": "chaos_naf.training", "format_version": 1,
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
            "episodes": episodes,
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
        (temporary / "summary.json").write_text(_dumps(summary, indent=2) + "\n")
        _publish(temporary, out)
    except BaseException:
        shutil.rmtree(temporary, ignore_errors=True)
        raise
    print(f"wrote {out}/summary.json, {out}/history.npz and {len(seeds)} controller(s) in {out}/controllers "
          f"({result.wall_time_s:.1f} s)")
    lo_hi = ci99["capture_fraction"]
    print(f"mean over learners: capture fraction {_fmt(mean['capture_fraction'], '.3f')}"
          + (f" (99% CI {lo_hi[0]:.3f}..{lo_hi[1]:.3f})" if lo_hi else "")
          + f", final distance to the true fixed point {_fmt(mean['final_distance_to_true_fixed_point'], '.3g')}"
          + f", steady |u| {_fmt(mean['steady_abs_u'], '.3g')}")
    return 0


def _read_summary(folder: Path) -> dict:
    path = folder / "summary.json"
    if not folder.is_dir():
        raise CliError(f"DIR {str(folder)!r} is not a folder (expected one written by 'chaos-naf train')")
    if not path.is_file():
        raise CliError(f"{str(path)!r} does not exist (expected a folder written by 'chaos-naf train')")
    try:
        summary = json.loads(path.read_text())
        learners = summary["learners"]
        if not isinstance(learners, list) or not learners:
            raise ValueError("no learners")
        for row in learners:
            if not isinstance(row.get("controller"), str):
                raise ValueError("a learner without a controller path")
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as error:
        raise CliError(f"{str(path)!r} is not a valid training summary ({error})") from None
    return summary


def _evaluate_controller(controller, system, starts: np.ndarray, steps: int) -> dict:
    """Greedy metrics from x0 = [0.2, 1.8] and from ``starts`` (B, n) for one controller."""
    from .evaluate import closed_loop_metrics, rollout
    from .trainer import _true_points

    region = controller.region
    true_points = _true_points(system)
    from .reward import QuadraticReward

    config = controller.metadata.get("config") or {}
    reward = QuadraticReward(config.get("m1", Config.m1) * np.eye(system.state_dim),
                             config.get("m2", Config.m2) * np.eye(system.input_dim), config.get("q", Config.q))

    def policy(s):
        return controller.policy(s)

    random = rollout(system, region, reward, policy, starts[None], steps)
    metrics = {k: float(v[0]) for k, v in closed_loop_metrics(random, region, true_points).items()}
    row = {"capture_fraction": metrics["capture_fraction"], "mean_reward": metrics["mean_reward"],
           "final_distance_to_estimate": metrics["final_distance_to_estimate"],
           "final_distance_to_true_fixed_point": metrics.get("final_distance_to_true_fixed_point"),
           "steady_abs_u": metrics["steady_abs_u"]}
    if system.reference_start is not None:
        paper = rollout(system, region, reward, policy, system.reference_start[None, None, :], steps)
        final = paper.final_state[0, 0]
        row["paper_start_final_state"] = final.tolist()
        row["paper_start_inside"] = bool(region.contains(final))
        row["paper_start_distance_to_estimate"] = float(np.linalg.norm(final - controller.fixed_point))
        row["paper_start_distance_to_true_fixed_point"] = (
            None if true_points is None else float(np.linalg.norm(true_points - final, axis=1).min()))
        row["paper_start_final_abs_u"] = float(np.abs(paper.final_input[0, 0]).max())
    return row


def _cmd_evaluate(args) -> int:
    from .controller import Controller, ControllerFileError
    from .evaluate import random_starts
    from .systems import GumowskiMira

    folder: Path = args.dir
    summary = _read_summary(folder)
    controllers = []
    for row in summary["learners"]:
        try:
            controllers.append((row, Controller.load(folder / row["controller"])))
        except ControllerFileError as error:
            raise CliError(str(error)) from None
    config_data = summary.get("config") or {}
    try:
        config = Config.from_dict(config_data) if config_data else Config()
    except (TypeError, ValueError) as error:
        raise CliError(f"the config in {str(folder / 'summary.json')!r} is invalid: {error}") from None
    parameters = (summary.get("system") or {}).get("parameters") or {"b": config.b, "eta": config.eta}
    try:
        system = GumowskiMira(**parameters)
    except (TypeError, ValueError) as error:
        raise CliError(f"the system parameters in summary.json are invalid: {error}") from None
    steps = args.steps or config.steps_per_behaviour
    generator = np.random.default_rng(args.seed)
    starts = random_starts(system, [generator], args.starts, config.init_low, config.init_high,
                           config.start_burn_in)[0]
    rows = []
    for row, controller in controllers:
        evaluated = _evaluate_controller(controller, system, starts, steps)
        rows.append({"seed": row.get("seed"), "controller": row["controller"], **evaluated})
    keys = ("capture_fraction", "mean_reward", "final_distance_to_true_fixed_point", "final_distance_to_estimate",
            "steady_abs_u", "paper_start_distance_to_true_fixed_point", "paper_start_distance_to_estimate",
            "paper_start_final_abs_u")
    mean, ci99, count = _aggregate(rows, keys)
    data = {"dir": str(folder), "starts": args.starts, "seed": args.seed, "steps": steps,
            "fixed_point": summary.get("fixed_point"), "learners": rows, "mean": mean, "ci99": ci99,
            "n_finite": count}
    if args.json:
        print(_dumps(data))
        return 0
    _print_table(data)
    return 0


def _fmt(value, spec=".4f") -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return format(value, spec)


def _print_table(data: dict) -> None:
    print(f"{len(data['learners'])} controller(s) from {data['dir']}; {data['starts']} random starts "
          f"(seed {data['seed']}), {data['steps']} steps; x_hat_f = {data['fixed_point']}")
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
    print("capture: fraction of random starts ending in D; d_true / d_est: final distance to the nearest true "
          "fixed point / to x_hat_f (over captured starts); |u|: final input")


COMMANDS = {"estimate": _cmd_estimate, "train": _cmd_train, "evaluate": _cmd_evaluate}


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status (0, 2 for bad input, 130 on Ctrl-C)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    try:
        try:
            args = parser.parse_args(argv)
        except SystemExit as stop:  # --help and --version
            return int(stop.code or 0) if not isinstance(stop.code, str) else 2
        return COMMANDS[args.command](args)
    except CliError as error:
        message = " ".join(str(error).split())
        print(f"{PROG}: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `chaos-naf estimate --json | head -c 100`
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 1


if __name__ == "__main__":
    sys.exit(main())
