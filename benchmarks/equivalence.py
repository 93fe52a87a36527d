"""The compiled engine against the torch reference: equivalent in distribution, measured in one run.

    .venv/bin/python benchmarks/equivalence.py                 # the engine contract (about 15 minutes)
    .venv/bin/python benchmarks/equivalence.py --learners 20 --behaviours 10   # a quick look

The two engines compute Algorithm 1 with other rounding (and draw the replay minibatches from the
same stream in another way), so on the chaotic map their runs differ from the first updates on;
what must agree is the distribution of what a run measures. Measured here, both engines on the
same seeds and the same region, in this process:

1. **the paper's method**, E learners x M behaviours each (default 100 x 60, the paper's protocol):
   * the learning curves: at each behaviour a two-sided Mann-Whitney U test of the E learners'
     values, Holm's correction over the M behaviours (the smallest adjusted p is printed), and one
     test on each learner's mean over the whole curve;
   * the capture fractions of the final evaluation (per learner) the same way;
   * the counts of learners that capture (chaos_naf.runs.outcomes.captures) and that are precise
     (``precise``: 1e-3 of the true fixed point) compared by Fisher's exact test;
   equivalence passes when no p is below 1 %;
2. **the bias removal** on the compiled engine, E learners: how many are exact (1e-9 of the true
   fixed point with steady |u| < 1e-12, ``outcomes.exact``); the contract asks for >= 99 of 100;
3. wall times of both.

It asserts nothing; the printed report is what benchmarks/README.md records.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def _holm(p_values) -> np.ndarray:
    """Holm's step-down adjustment of p-values (the adjusted values, in the input's order)."""
    p = np.asarray(p_values, dtype=float)
    order = np.argsort(p)
    adjusted = np.empty_like(p)
    running = 0.0
    for rank, index in enumerate(order):
        running = max(running, (len(p) - rank) * p[index])
        adjusted[index] = min(1.0, running)
    return adjusted


def _mann_whitney(a, b) -> float:
    from scipy import stats

    a, b = np.asarray(a, float), np.asarray(b, float)
    a, b = a[np.isfinite(a)], b[np.isfinite(b)]
    if a.size == 0 or b.size == 0 or (np.all(a == a[0]) and np.all(b == a[0])):
        return 1.0
    return float(stats.mannwhitneyu(a, b, alternative="two-sided").pvalue)


def _fisher(count_a: int, count_b: int, n: int) -> float:
    from scipy import stats

    return float(stats.fisher_exact([[count_a, n - count_a], [count_b, n - count_b]]).pvalue)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--learners", type=int, default=100, help="learners per engine (default 100)")
    parser.add_argument("--behaviours", type=int, default=60, help="behaviours of the paper's method (default 60)")
    parser.add_argument("--bias-removal-learners", type=int, default=100,
                        help="learners of the bias-removal run on the compiled engine (default 100; 0 skips it)")
    args = parser.parse_args(argv)
    if args.learners < 2 or args.behaviours < 1 or args.bias_removal_learners < 0:
        parser.exit(2, "equivalence.py: error: --learners >= 2, --behaviours >= 1, --bias-removal-learners >= 0\n")

    import chaos_naf
    from chaos_naf import Config, make_task
    from chaos_naf.runs.outcomes import captures, exact, precise
    from chaos_naf.runs.parallel import train_in_parallel

    E, M = args.learners, args.behaviours
    print(f"equivalence of the engines: {E} learners x {M} behaviours, paper's method, seeds 0..{E - 1}; "
          f"chaos_naf {chaos_naf.__version__}", flush=True)
    task = make_task(Config())
    results, seconds = {}, {}
    for engine in ("reference", "compiled"):
        started = time.perf_counter()
        results[engine] = train_in_parallel(Config(behaviours=M, engine=engine), range(E), task=task)
        seconds[engine] = time.perf_counter() - started
        print(f"  {engine:9s}: {seconds[engine]:7.1f} s", flush=True)
    ref, new = results["reference"], results["compiled"]
    rows = []
    for key in ("learning_curve", "capture_fraction", "training_reward"):
        per_behaviour = [_mann_whitney(ref.history[key][m], new.history[key][m]) for m in range(M)]
        whole = _mann_whitney(np.nanmean(ref.history[key], axis=0), np.nanmean(new.history[key], axis=0))
        rows.append((f"{key}: Holm-adjusted min p over {M} behaviours", float(_holm(per_behaviour).min())))
        rows.append((f"{key}: p of the per-learner mean over the curve", whole))
        print(f"  {key}: mean over learners and behaviours {np.nanmean(ref.history[key]):.4f} (reference) "
              f"{np.nanmean(new.history[key]):.4f} (compiled)")
    rows.append(("final capture fraction per learner: p", _mann_whitney(ref.final["capture_fraction"],
                                                                         new.final["capture_fraction"])))
    for name, criterion in (("capture", captures), ("precise (1e-3)", precise)):
        a, b = int(criterion(ref.final).sum()), int(criterion(new.final).sum())
        rows.append((f"{name}: {a} of {E} (reference) against {b} of {E} (compiled), Fisher p", _fisher(a, b, E)))
    print(f"{'test':78s} {'p':>8s}")
    for label, p in rows:
        print(f"{label:78s} {p:8.3f}")
    verdict = "equivalent" if min(p for _, p in rows) >= 0.01 else "NOT equivalent"
    print(f"verdict at the 1 % level: {verdict}")
    if args.bias_removal_learners:
        n = args.bias_removal_learners
        started = time.perf_counter()
        result = train_in_parallel(Config.for_method("bias-removal"), range(n), task=task)
        took = time.perf_counter() - started
        held = exact(result.final)
        print(f"bias removal (compiled engine), {n} learners: {int(held.sum())} of {n} exact (1e-9, |u| < 1e-12); "
              f"{took:.1f} s")
    print(f"wall time: reference {seconds['reference']:.1f} s, compiled {seconds['compiled']:.1f} s "
          f"({seconds['reference'] / seconds['compiled']:.2f}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
