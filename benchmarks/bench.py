"""Speed figures of chaos_naf, optionally side by side with another git revision (prints numbers;
asserts nothing; performance goals are read off its output, never checked by timed tests).

    .venv/bin/python benchmarks/bench.py                       # this working tree
    .venv/bin/python benchmarks/bench.py --against fa2c3fb     # and revision fa2c3fb, with ratios
    .venv/bin/python benchmarks/bench.py --quick               # smaller sizes (a minute or two)
    .venv/bin/python benchmarks/bench.py --protocol 0          # skip the 100 x 60 protocol run

Figures, each measured in a fresh process whose ``chaos_naf`` is the tree being measured:

1. uncontrolled map updates per second (``GumowskiMira.step`` on a chunk of 16384 states);
2. one behaviour of Algorithm 1 for E = 1 and E = 100 learners (K = 10800), split into the training
   behaviour (``Learners.behaviour``: exploration, storage, updates) and the greedy evaluation that
   follows it (``Learners.greedy_metrics`` from ``eval_starts`` starts per learner), after an
   untimed short behaviour of one learner that pays the process's one-time costs (lazy imports);
3. the paper protocol: 100 learners x 60 behaviours (``--protocol M`` behaviours), wall time of the
   whole ``train``; this tree uses :func:`chaos_naf.runs.parallel.train_in_parallel` on every core
   it may use, an older revision its own ``train``;
4. with ``--device cuda`` where torch sees a GPU: figure 2 for E = 100 and E = 1000 on that device.

``--against REV`` checks REV out into a temporary git worktree, measures it in the same run with the
same sizes, and prints the ratio REV / this tree for every figure.

On a shared machine a figure varies by ±20 % from one run to the next, and by 2x now and then
(another tenant's load only ever slows a run down), so figures 1, 2 and 4 are measured
``--repeat N`` times (default 3) in fresh processes, the two sides taking turns (REV, this tree,
REV, ...), and the best round is printed (the shortest time, the highest rate), as ``timeit``
advises; the protocol run (minutes) is measured once per side, in the first round.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


# ----------------------------------------------------------------------------------- measurement
def _api():
    """The training internals of whichever layout is imported (this one, or the flat one of older revisions)."""
    import chaos_naf

    # Decide by the measured tree's own files (an editable install of another tree can still
    # resolve submodules that this tree does not have).
    package = Path(chaos_naf.__file__).parent
    if (package / "paper" / "algorithm.py").is_file():
        from chaos_naf.paper import algorithm
        from chaos_naf.paper.algorithm import LearnerStreams, Learners

        # the learners of the tree's default engine (the compiled one, where the tree has it)
        make = getattr(algorithm, "make_learners", None)
        if make is not None:
            Learners = make  # noqa: N806 - a factory with the class's signature
    else:  # revisions before the paper/ours/runs layout
        from chaos_naf.trainer import LearnerStreams
        from chaos_naf.trainer import _Learners as Learners
    train_in_parallel = default_workers = None
    if (package / "runs" / "parallel.py").is_file():
        from chaos_naf.runs.parallel import default_workers, train_in_parallel
    return chaos_naf, Learners, LearnerStreams, train_in_parallel, default_workers


def measure(quick: bool, protocol: int, device: str) -> dict:
    import numpy as np
    import torch

    torch.set_num_threads(1)
    chaos_naf, Learners, LearnerStreams, train_in_parallel, default_workers = _api()
    figures = {"chaos_naf": str(Path(chaos_naf.__file__).parent), "numpy": np.__version__, "torch": torch.__version__}

    system = chaos_naf.GumowskiMira()
    x = np.random.default_rng(0).uniform(-3, 3, size=(16384, 2))
    steps = 100 if quick else 500
    started = time.perf_counter()
    for _ in range(steps):
        x = system.step(x)
    figures["map_updates_per_s"] = 16384 * steps / (time.perf_counter() - started)

    K = 2000 if quick else 10800
    config = chaos_naf.Config(steps_per_behaviour=K, observe_initial=2000 if quick else 20000)
    task = chaos_naf.make_task(config)
    def one_behaviour(behaviour_config, E: int) -> dict:
        learners = Learners(behaviour_config, task, [LearnerStreams(seed) for seed in range(E)])
        started = time.perf_counter()
        learners.behaviour()
        training = time.perf_counter() - started
        started = time.perf_counter()
        learners.greedy_metrics(behaviour_config.eval_starts, [s.eval for s in learners.streams])
        return {"training_s": training, "evaluation_s": time.perf_counter() - started}

    # Untimed warm-up: what a process pays once (lazy imports such as scipy.signal for the OU
    # noise, about 1 s; torch's first autograd pass) is not part of a behaviour.
    one_behaviour(dataclasses.replace(config, steps_per_behaviour=min(K, 500)), 1)
    for E in (1, 100):
        figures[f"behaviour_E{E}"] = one_behaviour(config, E)
    if protocol:
        protocol_config = chaos_naf.Config(behaviours=protocol, observe_initial=config.observe_initial,
                                           steps_per_behaviour=K)
        started = time.perf_counter()
        if train_in_parallel is not None:
            train_in_parallel(protocol_config, range(100), task=task, workers=default_workers())
            figures["protocol_workers"] = min(default_workers(), 100)
        else:
            chaos_naf.train(protocol_config, range(100), task=task, progress=False)
            figures["protocol_workers"] = 1
        figures["protocol_s"] = time.perf_counter() - started
        figures["protocol"] = {"learners": 100, "behaviours": protocol, "K": K}
    if (Path(chaos_naf.__file__).parent / "paper" / "kernels.py").is_file():
        figures.update(_compiled_figures(chaos_naf, task, quick))
    if device != "cpu":
        if not torch.cuda.is_available():
            figures["device"] = f"{device}: torch sees no GPU here"
        else:
            for E in (100, 1000):
                figures[f"{device}_behaviour_E{E}"] = one_behaviour(config.replace(device=device), E)
    return figures


def _flops_per_row(widths) -> int:
    """Multiply-adds of one forward pass, as FLOPs (2 per multiply-add)."""
    return 2 * sum(a * b for a, b in zip(widths[:-1], widths[1:]))


def _compiled_figures(chaos_naf, task, quick: bool) -> dict:
    """The compiled engine's own figures: one update and one step of 100 learners (time, FLOPs,
    GFLOP/s against the core's peak), and a behaviour with its evaluation for E = 1, 10, 100, 1000
    on 1 and 2 threads (K = 2000)."""
    import numba
    import numpy as np

    from chaos_naf.paper import kernels
    from chaos_naf.paper.algorithm import LearnerStreams, make_learners

    figures = {}
    config = chaos_naf.Config()
    widths = [2, *config.hidden, 3]
    row = _flops_per_row(widths)
    batch = config.batch_size
    update_flops = batch * 4 * row            # target forward, forward, weight and input gradients
    learners = make_learners(config, task, [LearnerStreams(s) for s in range(100)])
    rng = np.random.default_rng(0)
    E, n, m = 100, 2, 1
    S = rng.normal(size=(E, batch, n)).astype(np.float32)
    U = rng.normal(size=(E, batch, m)).astype(np.float32)
    R = -rng.random((E, batch)).astype(np.float32)
    T = rng.random((E, batch)) < 0.2
    args = (learners.theta, learners.target, learners.adam_m, learners.adam_v, learners.steps, learners.layout, m,
            S, U, R, S, T, learners.hp, learners.hp64, False)
    for threads in (1, 2):
        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
        kernels.updates(*args)
        best = float("inf")
        for _ in range(5):
            started = time.perf_counter()
            for _ in range(20):
                kernels.updates(*args)
            best = min(best, (time.perf_counter() - started) / 20)
        figures[f"update_E100_threads{threads}_ms"] = best * 1e3
    figures["update_flops_E100"] = 100 * update_flops
    # a step of 100 learners inside D: the policy (one state each), the plant, phi, the reward, the buffer
    steps = 2000 if quick else 10800
    step_config = config.replace(steps_per_behaviour=steps, learning_starts=10 ** 9, start_burn_in=0,
                                 init_low=tuple(np.asarray(task.region.center) - 0.01),
                                 init_high=tuple(np.asarray(task.region.center) + 0.01))
    for threads in (1, 2):
        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
        stepping = make_learners(step_config, task, [LearnerStreams(s) for s in range(100)])
        stepping.behaviour()
        started = time.perf_counter()
        _, stored, _ = stepping.behaviour()
        figures[f"step_E100_threads{threads}_us"] = (time.perf_counter() - started) / steps * 1e6
        figures[f"step_E100_inside_share"] = float(stored.sum() / (100 * steps))
    figures["step_flops_E100"] = 100 * row
    scaling = config.replace(steps_per_behaviour=2000)
    for threads in (1, 2):
        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
        for E in (1, 10, 100, 1000):
            scaled = make_learners(scaling, task, [LearnerStreams(s) for s in range(E)])
            started = time.perf_counter()
            scaled.behaviour()
            scaled.greedy_metrics(scaling.eval_starts, [s.eval for s in scaled.streams])
            figures[f"scaling_E{E}_threads{threads}_s"] = time.perf_counter() - started
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    return figures


def _start_times(tree: Path) -> dict:
    """Seconds from a fresh process's start to the end of a short behaviour of one learner, with an
    empty numba cache (the first run: the kernels compile) and again with the cache it filled."""
    cache = Path(tempfile.mkdtemp(prefix="chaos_naf-numba-"))
    script = ("import time; t = time.perf_counter(); import chaos_naf; "
              "from chaos_naf import Config, train; "
              "train(Config(behaviours=1, steps_per_behaviour=200, observe_initial=2000, observe_steps=2000, "
              "eval_starts=1, final_eval_starts=1), [0], progress=False); print(time.perf_counter() - t)")
    env = {**os.environ, "PYTHONPATH": str(tree), "NUMBA_CACHE_DIR": str(cache)}
    times = {}
    for name in ("first_run_s", "cached_start_s"):
        out = subprocess.run([sys.executable, "-c", script], cwd=tempfile.gettempdir(), env=env,
                             capture_output=True, text=True)
        if out.returncode:
            raise SystemExit(f"bench.py: the start of {tree} failed:\n{out.stderr[-3000:]}")
        times[name] = float(out.stdout.strip().splitlines()[-1])
    return times


# ------------------------------------------------------------------------------------ reporting
def _run_in(tree: Path, args, protocol: int) -> dict:
    """Measure the package in ``tree`` in a fresh process (its folder first on the import path)."""
    command = [sys.executable, str(Path(__file__).resolve()), "--measure", "--protocol", str(protocol),
               "--device", args.device] + (["--quick"] if args.quick else [])
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run(command, cwd=tempfile.gettempdir(), env=env, capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(f"bench.py: measuring {tree} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _best(rounds: list[dict]) -> dict:
    """The figures of several rounds of one side: of every number measured in each round the best
    (the shortest time, the highest rate ``*_per_s``); what only the first round measured (the
    protocol) or holds (names, versions) as there."""
    merged = {}
    for key, first in rounds[0].items():
        values = [r[key] for r in rounds if key in r]
        if isinstance(first, dict):
            merged[key] = _best(values)
        elif isinstance(first, float) and len(values) == len(rounds):
            merged[key] = max(values) if key.endswith("_per_s") else min(values)
        else:
            merged[key] = first
    return merged


def _rows(figures: dict) -> list[tuple[str, float, str]]:
    rows = [("map updates per second", figures["map_updates_per_s"] / 1e6, "M/s")]
    for E in (1, 100):
        b = figures[f"behaviour_E{E}"]
        rows += [(f"E = {E:>3}: training behaviour", b["training_s"], "s"),
                 (f"E = {E:>3}: greedy evaluation", b["evaluation_s"], "s"),
                 (f"E = {E:>3}: behaviour + evaluation", b["training_s"] + b["evaluation_s"], "s")]
    if "protocol_s" in figures:
        p = figures["protocol"]
        rows.append((f"protocol {p['learners']} x {p['behaviours']} (K = {p['K']}), "
                     f"{figures['protocol_workers']} process(es)", figures["protocol_s"], "s"))
    if "update_E100_threads1_ms" in figures:
        peak = 100.0    # GFLOP/s of one core of the machine the figures were taken on (float32, AVX2 + FMA)
        for threads in (1, 2):
            ms = figures[f"update_E100_threads{threads}_ms"]
            rows.append((f"compiled: update of 100 learners, {threads} thread(s) "
                         f"({figures['update_flops_E100'] / 1e6:.0f} MFLOP, "
                         f"{figures['update_flops_E100'] / ms / 1e6:.0f} GFLOP/s of {peak * threads:.0f})", ms, "ms"))
        for threads in (1, 2):
            us = figures[f"step_E100_threads{threads}_us"]
            rows.append((f"compiled: step of 100 untrained learners started in D, {threads} thread(s) "
                         f"({100 * figures['step_E100_inside_share']:.0f} % of steps in D; policy "
                         f"{figures['step_flops_E100'] / 1e3:.0f} kFLOP a step in D)", us, "us"))
        for threads in (1, 2):
            for E in (1, 10, 100, 1000):
                rows.append((f"compiled: behaviour + evaluation, K = 2000, E = {E}, {threads} thread(s)",
                             figures[f"scaling_E{E}_threads{threads}_s"], "s"))
    for key in ("first_run_s", "cached_start_s"):
        if key in figures:
            rows.append(("start to a first behaviour, " + ("empty numba cache (compiling)" if key == "first_run_s"
                                                            else "cached kernels"), figures[key], "s"))
    for key, value in figures.items():
        if key.endswith(("_behaviour_E100", "_behaviour_E1000")):
            rows.append((f"{key}: training + evaluation", value["training_s"] + value["evaluation_s"], "s"))
    return rows


class _Parser(argparse.ArgumentParser):
    """argparse whose errors are one line (``bench.py: error: ...``) and exit status 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def main(argv=None) -> int:
    parser = _Parser(prog="bench.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="K = 2000 and a smaller region estimate")
    parser.add_argument("--protocol", type=int, default=60, metavar="M",
                        help="behaviours of the 100-learner protocol run (default 60; 0 skips it)")
    parser.add_argument("--against", metavar="REV", help="also measure this git revision and print ratios")
    parser.add_argument("--device", default="cpu", help="also time figure 2 on this torch device (e.g. cuda)")
    parser.add_argument("--repeat", type=int, default=3, metavar="N",
                        help="rounds of figures 1, 2 and 4 per side, the best printed (default 3)")
    parser.add_argument("--json", action="store_true", help="also print all figures as one JSON object")
    parser.add_argument("--measure", action="store_true", help=argparse.SUPPRESS)  # one side, as JSON
    args = parser.parse_args(argv)
    if args.protocol < 0:
        parser.error(f"--protocol must be >= 0; got {args.protocol}")
    if args.repeat < 1:
        parser.error(f"--repeat must be >= 1; got {args.repeat}")
    if args.against and subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--verify", "--quiet",
                                        f"{args.against}^{{commit}}"], capture_output=True).returncode:
        parser.error(f"--against: {args.against!r} is not a commit of this repository")
    if args.measure:
        print(json.dumps(measure(args.quick, args.protocol, args.device)))
        return 0
    print(f"chaos_naf benchmark ({'quick' if args.quick else 'paper sizes'}); python {platform.python_version()}, "
          f"{os.cpu_count()} cpu(s), load average {os.getloadavg()[0]:.1f}; "
          f"best of {args.repeat} round(s), sides taking turns", flush=True)
    trees = {"this tree": ROOT}
    worktree = None
    if args.against:
        worktree = Path(tempfile.mkdtemp(prefix="chaos_naf-bench-")) / "tree"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(worktree), args.against],
                       check=True, capture_output=True)
        trees = {args.against: worktree, **trees}
    try:
        starts = {name: _start_times(tree) for name, tree in trees.items()
                  if not args.quick and (tree / "chaos_naf" / "paper" / "kernels.py").is_file()}
        rounds = {name: [] for name in trees}
        for r in range(args.repeat):
            for name, tree in trees.items():
                rounds[name].append(_run_in(tree, args, args.protocol if r == 0 else 0))
    finally:
        if worktree is not None:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(worktree)], check=False)
    sides = {name: {**_best(figures), **starts.get(name, {})} for name, figures in rounds.items()}
    names = list(sides)
    table = {name: _rows(figures) for name, figures in sides.items()}
    print(f"{'figure':62s}" + "".join(f"{name:>14s}" for name in names) + ("   ratio" if len(names) == 2 else ""))
    for i, (label, value, unit) in enumerate(table[names[-1]]):
        cells = []
        for name in names:
            rows = table[name]
            same = i < len(rows) and rows[i][0].split(",")[0] == label.split(",")[0]
            cells.append(f"{rows[i][1]:11.2f} {unit:2s}" if same else f"{'-':>14s}")
        ratio = ""
        if len(names) == 2 and i < len(table[names[0]]) and table[names[0]][i][0].split(",")[0] == label.split(",")[0]:
            old, new = table[names[0]][i][1], value
            ratio = f"   {old / new:5.2f}x" if unit == "s" else f"   {new / old:5.2f}x"
        print(f"{label:62s}" + "".join(cells) + ratio)
    if len(names) == 2:
        print("ratio: how many times faster this tree is (seconds: old / new; rates: new / old)")
    if args.json:
        print(json.dumps(sides))
    return 0


if __name__ == "__main__":
    sys.exit(main())
