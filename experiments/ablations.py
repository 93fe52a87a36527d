"""Full-scale ablations of the bias-removal method: 100 learners per variant, printed as a table.

    python experiments/ablations.py [--learners 100] [--behaviours 20] [--cache runs/ablation-cache]

Each variant takes a few minutes on a 2-core machine; results are cached, so a rerun after an
interruption only trains what is missing.
"""
from __future__ import annotations

import argparse
import sys

from chaos_naf.ablation import ABLATIONS, run_ablations


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--learners", type=int, default=100)
    parser.add_argument("--behaviours", type=int, default=20)
    parser.add_argument("--cache", default="runs/ablation-cache")
    parser.add_argument("--only", nargs="*", choices=list(ABLATIONS), default=list(ABLATIONS))
    args = parser.parse_args(argv)
    if args.learners < 2 or args.behaviours < 1:
        parser.error(f"--learners must be >= 2 and --behaviours >= 1; got {args.learners}, {args.behaviours}")
    rows = run_ablations(args.only, range(args.learners), args.behaviours, args.cache)
    print(f"{args.learners} learners, {args.behaviours} behaviours; share of learners, mean [99% CI]")
    columns = {"policy capture": "mu captures", "capture": "controller captures", "precise": "within 1e-3",
               "precise from x0": "from x0, 1e-3"}
    print(f"{'variant':40s} " + " ".join(f"{title:>20s}" for title in columns.values()) + f" {'minutes':>8s}")
    for name, row in rows.items():
        cells = [f"{m:.2f} [{lo:.2f}, {hi:.2f}]" for m, lo, hi in (row[key] for key in columns)]
        print(f"{name:40s} " + " ".join(f"{cell:>20s}" for cell in cells) + f" {row['wall_time_s'] / 60:8.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
