"""Small training runs whose every output is recorded (``tests/data``), on each engine.

``tests/test_reference_runs.py`` trains them again with today's code and compares bitwise: the
map is chaotic, so any change of rounding anywhere in a training run (the closed loop, the
network, the buffer, the bias removal) changes every number.

* on the reference engine (torch, ``engine="reference"``) the runs are those recorded at revision
  fa2c3fb (``reference_fa2c3fb*.npz``): its arithmetic has not changed since;
* on the compiled engine (the default) they are those of ``COMPILED_FILE``, recorded with the
  engine (the Rössler return map has no compiled form and trains on the reference engine there too).

A change that is meant to alter the compiled engine's results records new references with
``python tests/reference_runs.py`` (the compiled engine only) and says so.

Only the package's top-level names are used, so the runs mean the same thing across layouts.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

REFERENCE_FILE = Path(__file__).parent / "data" / "reference_fa2c3fb.npz"
#: The compiled engine's runs, recorded on an AMD EPYC (Zen 3, AVX2 + FMA, no AVX-512).
COMPILED_FILE = Path(__file__).parent / "data" / "reference_compiled_amd_avx2.npz"

#: Short runs on every kind of system, both methods; restarts and retraining both occur.
SMALL = dict(behaviours=3, steps_per_behaviour=600, update_interval=20, observe_initial=2000,
             observe_steps=2000, eval_starts=3, final_eval_starts=5, learning_starts=8)
#: The bias removal as it was at fa2c3fb: the network's own float32 precision, fixed probe stages.
FLOAT32_PROBES = dict(probe_precision="float32", probe_tolerance=1e-6, probe_refinements=0, self_check_distance=None)
ROSSLER = dict(eps=0.05, observe_initial=100, observe_steps=30, init_low=(-9.0, 0.0), init_high=(-3.0, 0.05),
               start_burn_in=5, region_half_width=0.5, steps_per_behaviour=40, behaviours=2,
               update_interval=1, updates_per_round=1, eval_starts=2, final_eval_starts=3, learning_starts=16)


def cases():
    """Name → (config, seeds, system or None)."""
    import chaos_naf
    from chaos_naf import Config

    henon = chaos_naf.Henon()
    return {
        "gm-paper": (Config.for_method("paper", **SMALL), [0, 1, 2], None),
        "gm-bias-removal": (Config.for_method("bias-removal", **SMALL, **FLOAT32_PROBES, restart_checks=(1,), retrain_attempts=1,
                                              probe_steps=400, self_check_runs=2), [0, 1, 2], None),
        "gm-bias-removal-captured": (Config.for_method("bias-removal", **FLOAT32_PROBES, behaviours=8, observe_initial=2000,
                                                       observe_steps=2000, final_eval_starts=8, retrain_attempts=0,
                                                       restart_checks=(4,), self_check_runs=2), [0, 1, 2], None),
        "henon-rescaled-paper": (Config.for_method("paper", **{**SMALL, "init_low": (-0.3, -0.1),
                                                              "init_high": (0.3, 0.1)}, eps=0.02),
                                 [4, 5], chaos_naf.Rescaled(henon, henon.true_fixed_points()[0], 0.2)),
        "logistic-bias-removal": (Config.for_method("bias-removal", **{**SMALL, "init_low": (0.1,),
                                                                       "init_high": (0.9,)}, **FLOAT32_PROBES,
                                                    region_half_width=0.05, probe_steps=300, retrain_attempts=0,
                                                    self_check_runs=2),
                                  [7], chaos_naf.Logistic()),
        "rossler-paper": (Config.for_method("paper", **ROSSLER), [0, 1], chaos_naf.RosslerReturnMap()),
    }


def run_case(config, seeds, system, engine: str = "compiled") -> dict:
    """Every array a TrainingResult of ``engine`` holds, flattened to name → array."""
    from chaos_naf import make_task, train

    config = config.replace(engine=engine)
    task = make_task(config, system=system) if system is not None else None
    result = train(config, seeds, task=task, progress=False)
    arrays = {f"history/{k}": np.asarray(v) for k, v in result.history.items()}
    arrays.update({f"final/{k}": np.asarray(v) for k, v in result.final.items()})
    arrays.update({f"param/{i}": p.detach().cpu().numpy() for i, p in enumerate(result.network.params)})
    for name in ("bias", "fixed_point_estimates", "self_check_passed", "attempts", "restarts",
                 "first_attempt_capture", "first_attempt_policy_capture"):
        value = getattr(result, name, None)
        if value is not None:
            arrays[name] = np.asarray(value)
    arrays["trained_seeds"] = np.asarray(result.trained_seeds)
    arrays["region_center"] = np.asarray(result.task.region.center)
    return arrays


def record(path: Path = COMPILED_FILE) -> None:
    """Record the compiled engine's runs of every case into ``path``."""
    arrays = {}
    for name, (config, seeds, system) in cases().items():
        for key, value in run_case(config, seeds, system, "compiled").items():
            arrays[f"{name}:{key}"] = value
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)
    print(f"wrote {len(arrays)} arrays to {path}")


if __name__ == "__main__":
    sys.exit(record())
