"""Run infrastructure: what computes, stores and reports runs of the methods.

=====================  ================================================================
module                 what
=====================  ================================================================
``store``              the one result store: keys, fingerprints, entries, damage, the log
``cache``              training runs and re-learning stages through the store
``memo``               other computations (evaluations, probes, SB3 learners) through the store
``evaluations``        cached closed-loop evaluations and fixed-point probes of controllers
``parallel``           the learners of a run split over processes (bitwise one process's result)
``progress_log``       one CSV row per learner and behaviour while a run trains
``book``               the book's two 100-learner runs, defined once, and its short mode
``tables``             the chapters' held criterion, medians, rankings, affine fits and table cells
``ablation``           ablations of the bias-removal method
``outcomes``           the criteria (captures, precise) and intervals (t, Wilson), a summary's statistics
``publishing``         a run put into its folder safely: checks of DIR, the lock, the renames
``run_folder``         the folder ``chaos-naf train`` writes and ``evaluate`` reads
``run_evaluation``     a run folder read back: its evaluation and its figures
``plotting``           the book's figure helpers
``cli``                the ``chaos-naf`` command line
``sb3_runs``           chapter 12's SB3 learners, cached, and its comparison table
``periodic_study``     the periodic-orbit chapter's trainings and measurements, cached
=====================  ================================================================
"""
