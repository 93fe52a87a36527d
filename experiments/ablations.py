"""Full-scale ablations of the bias-removal method: 100 learners per variant, printed as a table.

    python experiments/ablations.py [--learners 100] [--behaviours 20] [--cache runs/ablation-cache]
                                    [--workers N] [--ray-address ADDRESS]

Variants run in parallel: ``--workers`` local processes (default: the cores available;
:func:`chaos_naf.runs.ablation.run_ablations`, which trains a training that two variants share
once), or the tasks of a Ray cluster with ``--ray-address`` (``pip install ray``; ``auto`` joins a running
cluster). Every variant is deterministic from its seeds, so the table is the same as a sequential
run's (``--workers 1``). Results are cached, so a rerun after an interruption only trains what is
missing (with Ray, the cache folder must be shared by the workers).
"""
from __future__ import annotations

import argparse
import sys

from chaos_naf.runs.ablation import ABLATIONS, ablation_config, ablation_row, run_ablations, variant_result
from chaos_naf.runs.parallel import default_workers


def one_variant(name: str, learners: int, behaviours: int, cache: str) -> dict:
    """The row of one variant (run in a worker process or a Ray task)."""
    import torch

    torch.set_num_threads(1)
    # one process per variant: the variants themselves run in parallel
    return ablation_row(variant_result(ablation_config(name, behaviours), range(learners), cache, progress=False,
                                       workers=1))


def run_variants(names, learners: int, behaviours: int, cache: str, workers: int, ray_address: str | None) -> dict:
    if ray_address:
        import ray

        ray.init(address=ray_address)
        remote = ray.remote(one_variant)
        rows = ray.get([remote.remote(name, learners, behaviours, cache) for name in names])
        return dict(zip(names, rows))
    return run_ablations(names, range(learners), behaviours, cache, progress=False, workers=workers)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--learners", type=int, default=100)
    parser.add_argument("--behaviours", type=int, default=20)
    parser.add_argument("--cache", default="runs/ablation-cache")
    parser.add_argument("--only", nargs="*", choices=list(ABLATIONS), default=list(ABLATIONS))
    parser.add_argument("--workers", type=int, default=default_workers(), help="local processes (default: cores)")
    parser.add_argument("--ray-address", help="run the variants as tasks of this Ray cluster instead")
    args = parser.parse_args(argv)
    if args.learners < 2 or args.behaviours < 1 or args.workers < 1:
        parser.error(f"--learners must be >= 2, --behaviours >= 1 and --workers >= 1; "
                     f"got {args.learners}, {args.behaviours}, {args.workers}")
    rows = run_variants(args.only, args.learners, args.behaviours, args.cache, args.workers, args.ray_address)
    print(f"{args.learners} learners, {args.behaviours} behaviours; share of learners, mean [99% CI]")
    columns = {"policy capture": "mu captures", "capture": "controller captures", "precise": "within 1e-3",
               "precise from x0": "from x0, 1e-3", "exact": "within 1e-9", "exact from x0": "from x0, 1e-9"}
    print(f"{'variant':40s} " + " ".join(f"{title:>20s}" for title in columns.values()) + f" {'minutes':>8s}")
    for name, row in rows.items():
        cells = [f"{m:.2f} [{lo:.2f}, {hi:.2f}]" for m, lo, hi in (row[key] for key in columns)]
        print(f"{name:40s} " + " ".join(f"{cell:>20s}" for cell in cells) + f" {row['wall_time_s'] / 60:8.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
