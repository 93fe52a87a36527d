"""Ours, not the paper's: the methods built on Algorithm 1 and what we compare it with.

=====================  ================================================================
module                 what
=====================  ================================================================
``methods``            the method registry (``paper``, ``bias-removal``), :class:`Config`, ``train``
``restarts``           restart learners that fail a truth-free capture check
``forced_equilibria``  the fixed point from settled forced equilibria: the curve fit, its certified distance
``fixed_point_probe``  the closed-loop fixed-point probe: runs with shifted inputs, re-probes, the estimate
``bias_removal``       the bias-removal method: bias removal, self-check, retraining
``baselines``          OGY and delayed feedback, local models, LQR, delayed-feedback spectra
``bank``               many controllers side by side as one control law
``maps``               Hénon, logistic, a plant in the units of D
``flows``              the Rössler flow through its Poincaré map
``robustness``         drift, observation noise, input saturation
``relearning``         learners that keep learning on a changed plant
``systems_registry``   every map by name, with the settings the book trains it with
``sb3``                Stable-Baselines3's TD3 and SAC on the same task, for comparison
``periodic``           period-p orbits: Sec. II for F^p, Algorithm 1 and bias removal on the cycle, baselines
=====================  ================================================================

Modules here import :mod:`chaos_naf.paper`, never :mod:`chaos_naf.runs`.
"""
