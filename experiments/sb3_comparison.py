"""Ours: chapter 11's comparison of SB3's TD3 and SAC with the paper's NAF, at any scale.

Trains (or reads from ``--cache-dir``, one .npz per learner) the SB3 learners of four rows (TD3
and SAC, with the paper's settings and with SB3's defaults), evaluates every learner from the
same ``--starts`` random starts on the attractor, applies the ``bias-removal`` method's
closed-loop fixed-point probe (float64, three refinements) and bias removal to every learner, and
prints the chapter's table. With ``--book-runs`` the book's two 100-learner NAF runs (chapters 4
and 5; computed if they are not in ``--cache-dir``, which takes a while) are rows too.

At the rates measured in chapter 11 (about 1,000 transitions per CPU second with the paper's
settings, about 50 with SB3's defaults) 100 learners at the paper's budget are hours to days of
CPU: use ``--workers`` and small sizes first. Everything is cached (the book's cache is
``book/_cache``), so an interrupted run resumes. A tiny run (a minute or two):

    nice -n 10 python experiments/sb3_comparison.py --learners 2 --transitions 2000 \\
        --default-learners 1 --default-transitions 300 --starts 16 --cache-dir /tmp/sb3 --workers 2
"""
from __future__ import annotations

import argparse
import time

from chaos_naf import Config, make_task
from chaos_naf.paper.controller import Controller
from chaos_naf.runs.evaluations import evaluate_controllers, evaluation_starts, probe_fixed_points, with_bias
from chaos_naf.runs.sb3_runs import Row, comparison_table, outcome_row, train_rows

LABELS = {("TD3", "paper"): "TD3, paper's settings", ("SAC", "paper"): "SAC, paper's settings",
          ("TD3", "default"): "TD3, SB3's defaults", ("SAC", "default"): "SAC, SB3's defaults"}


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="\n".join(__doc__.splitlines()[2:]))
    p.add_argument("--learners", type=int, default=8, help="learners per row with the paper's settings (8)")
    p.add_argument("--transitions", type=int, default=15_000, help="transitions per learner, paper's settings (15000)")
    p.add_argument("--default-learners", type=int, default=1, help="learners per row with SB3's defaults (1)")
    p.add_argument("--default-transitions", type=int, default=1_500, help="transitions per learner, defaults (1500)")
    p.add_argument("--checkpoints", type=int, default=6, help="actors kept per learner for learning curves (6)")
    p.add_argument("--starts", type=int, default=64, help="random starts on the attractor per learner (64)")
    p.add_argument("--start-seed", type=int, default=2024, help="the generator of those starts (2024)")
    p.add_argument("--workers", type=int, default=1, help="processes that train and evaluate (1)")
    p.add_argument("--cache-dir", default="book/_cache", help="where everything is cached (book/_cache)")
    p.add_argument("--book-runs", action="store_true", help="add the book's 100-learner NAF runs as rows")
    p.add_argument("--confidence", type=float, default=0.99, help="of the Wilson intervals (0.99)")
    return p


def main(argv=None) -> None:
    args = parser().parse_args(argv)
    config, probe_config = Config(), Config.for_method("bias-removal")
    task = make_task(config)
    K = config.steps_per_behaviour
    rows = [Row(a, s, tuple(range(n)), t, args.checkpoints)
            for s, n, t in (("paper", args.learners, args.transitions),
                            ("default", args.default_learners, args.default_transitions))
            for a in ("TD3", "SAC") if n > 0]
    started = time.perf_counter()
    runs = train_rows(rows, config, task, args.cache_dir, workers=args.workers)
    for row, run in runs.items():
        print(f"{LABELS[row.algorithm, row.settings]}: {len(row.seeds)} learners x {row.transitions:,} transitions, "
              f"{run.rate:.0f} transitions per CPU second, {int(run.from_cache.sum())} from the cache", flush=True)
    print(f"training: {time.perf_counter() - started:.0f} s", flush=True)
    starts = evaluation_starts(task, config, args.starts, args.start_seed)
    target = task.system.true_fixed_points()[1]                      # (1, 0), for measuring only
    groups = {row: run.actors.controllers(task.region) for row, run in runs.items()}
    networks = {row: run.actors for row, run in runs.items()}
    budgets = {row: f"{row.transitions:,} transitions" for row in runs}
    labels = {row: LABELS[row.algorithm, row.settings] for row in runs}
    if args.book_runs:
        from chaos_naf.runs.book import improved_run, paper_run

        book = {"NAF, paper's method (book)": paper_run(args.cache_dir),
                "NAF, bias-removal method (book)": improved_run(args.cache_dir)}
        for label, result in book.items():
            groups[label] = [Controller.from_training(result, i) for i in range(result.network.n_learners)]
            budgets[label], labels[label] = f"{result.config.behaviours} behaviours", label
        networks["NAF, paper's method (book)"] = book["NAF, paper's method (book)"].network   # + bias removal
    learned = evaluate_controllers(task.system, groups, starts, K, args.cache_dir, target=target, workers=args.workers)
    probes = probe_fixed_points(networks, task, probe_config, args.cache_dir, workers=args.workers)
    removed = evaluate_controllers(task.system, {key: with_bias(groups[key], probe.bias, probe_config.probe_precision)
                                                 for key, (probe, _) in probes.items()},
                                   starts, K, args.cache_dir, target=target, workers=args.workers)
    entries = {}
    for key in groups:
        entries[labels[key]] = (budgets[key], outcome_row(learned[key][0], args.confidence))
        if key in removed:
            entries[labels[key] + " + bias removal"] = (budgets[key], outcome_row(removed[key][0], args.confidence))
    print(comparison_table(entries, args.confidence))
    print(f"\nall: {time.perf_counter() - started:.0f} s; starts: {args.starts} on the attractor (seed "
          f"{args.start_seed}), the same for every learner; intervals: {args.confidence:.0%} Wilson")


if __name__ == "__main__":
    main()
