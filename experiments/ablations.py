"""Full-scale ablations of the bias-removal method: 100 learners per variant, printed as a table.

    python experiments/ablations.py [--learners 100] [--behaviours 20] [--out runs/ablations]
                                    [--only VARIANT ...] [--workers N] [--ray-address ADDRESS]

Every variant of :data:`chaos_naf.runs.ablation.ABLATIONS` is one point of a sweep
(:func:`chaos_naf.runs.sweep.run_sweep`, the pipeline of ``chaos-naf sweep``): trained on the
seeds 0..E-1 as ``chaos-naf train`` trains, into its own run folder ``OUT/point-NAME`` (NAME: the
variant's name as a folder name), with the sweep's table in ``OUT/sweep.json``, ``sweep.csv`` and
``sweep.md``. The variants run ``--workers`` at a time in local processes (default 1: one after
the other, each on every core), or as the tasks of a Ray cluster with ``--ray-address``
(``pip install chaos_naf[ray]``; ``local`` starts an instance on this machine, ``auto`` joins a
running cluster; OUT must be a folder every node sees). Every variant is deterministic from its
seeds, so the table is the same however they run. A variant whose folder holds its run already is
read, not trained again, so a rerun after an interruption only trains what is missing
(``--cache`` is another name of ``--out``).

The table: per variant the share of learners whose learned policy mu(s) captures the state after
its first training, whose final controller captures, that end within 1e-3 of a true fixed point
with steady |u| < 1e-3 (from >= 90 % of random starts, and from x0 = [0.2, 1.8]) and within 1e-9
with |u| < 1e-12, each with its 99 % Wilson interval
(:func:`chaos_naf.runs.ablation.ablation_row`, computed from the run folders' summaries), and the
minutes the variant trained.
"""
from __future__ import annotations

import argparse
import re
import sys
from types import SimpleNamespace

import numpy as np

from chaos_naf.runs.ablation import ABLATIONS, ablation_config, ablation_row
from chaos_naf.runs.outcomes import captures, share_confidence_interval
from chaos_naf.runs.sweep import SweepPoint, point_folder, run_sweep

#: What a learner of a summary gives the ablation row (the keys of ``TrainingResult.final`` it reads).
FINAL_KEYS = ("capture_fraction", "final_distance_to_true_fixed_point", "steady_abs_u", "paper_start_final_state",
              "paper_start_final_input")


def folder_name(variant: str) -> str:
    """A variant's name as the name of its point (letters, digits, '.', '=', '+' and '-')."""
    return re.sub(r"-{2,}", "-", re.sub(r"[^A-Za-z0-9.=+]+", "-", variant)).strip("-.") or "variant"


def variant_points(names, behaviours: int) -> list[SweepPoint]:
    """The sweep's points of the ablation variants ``names``."""
    return [SweepPoint(folder_name(name), {"variant": name}, ablation_config(name, behaviours)) for name in names]


def row_from_summary(summary: dict) -> dict:
    """:func:`ablation_row` of the run a summary records (its learners' final metrics, the plant
    rebuilt from its record); the policy's capture after the first training where the method
    records it (``bias-removal``), else the controller's."""
    from chaos_naf.ours.systems_registry import system_from_record

    learners = summary["learners"]
    final = {key: np.asarray([np.nan if row.get(key) is None else row[key] for row in learners], dtype=float)
             for key in FINAL_KEYS}
    system = system_from_record(summary["system"])
    row = ablation_row(SimpleNamespace(final=final, task=SimpleNamespace(system=system),
                                       wall_time_s=summary["wall_time_s"]))
    if all("first_training_policy_capture" in learner for learner in learners):
        row["policy capture"] = share_confidence_interval(captures(
            {"capture_fraction": np.asarray([learner["first_training_policy_capture"] for learner in learners])}))
    return row


def run_variants(names, learners: int, behaviours: int, out: str, workers: int = 1,
                 ray_address: str | None = None) -> dict:
    """name → ablation row of every variant in ``names``, through the sweep."""
    from chaos_naf.runs.run_folder import read_summary

    points = variant_points(names, behaviours)
    run_sweep(points, range(learners), out, workers=workers, ray_address=ray_address,
              record={"ablations": list(names), "behaviours": behaviours})
    return {name: row_from_summary(read_summary(point_folder(out, point))) for name, point in zip(names, points)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--learners", type=int, default=100)
    parser.add_argument("--behaviours", type=int, default=20)
    parser.add_argument("--out", "--cache", dest="out", default="runs/ablations",
                        help="the sweep's folder (default runs/ablations)")
    parser.add_argument("--only", nargs="*", choices=list(ABLATIONS), default=list(ABLATIONS))
    parser.add_argument("--workers", type=int, default=1, help="variants side by side in local processes (default 1)")
    parser.add_argument("--ray-address", help="run the variants as tasks of this Ray cluster instead")
    args = parser.parse_args(argv)
    if args.learners < 2 or args.behaviours < 1 or args.workers < 1:
        parser.error(f"--learners must be >= 2, --behaviours >= 1 and --workers >= 1; "
                     f"got {args.learners}, {args.behaviours}, {args.workers}")
    from chaos_naf.runs.publishing import RunFolderError

    try:
        rows = run_variants(args.only, args.learners, args.behaviours, args.out, args.workers, args.ray_address)
    except RunFolderError as error:    # a folder that cannot take the sweep, ray missing: one line, status 2
        parser.error(str(error))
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
