"""The ablation variants of the bias-removal method (chaos_naf.runs.ablation): each changes one thing at a time."""
from __future__ import annotations

import numpy as np
import pytest

from chaos_naf import Config, train
from chaos_naf.runs.ablation import ABLATIONS, FLOAT32_PROBES, ablation_config, ablation_row


def test_every_variant_is_a_valid_config_with_the_asked_behaviours():
    for name in ABLATIONS:
        assert ablation_config(name, 7).behaviours == 7


def test_the_last_variant_is_the_full_method():
    assert ablation_config(list(ABLATIONS)[-1], 20) == Config.for_method("bias-removal")
    assert ablation_config("paper", 20) == Config.for_method("paper", behaviours=20)


def test_each_step_of_the_ladder_adds_one_change():
    without_restarts = ablation_config("sigma 0.5 + clip + bias removal", 20)
    with_restarts = ablation_config("... + restarts on the capture check", 20)
    assert without_restarts.replace(restart_checks=with_restarts.restart_checks) == with_restarts
    with_retraining = ablation_config("... + retrain failed self-checks", 20)
    assert with_restarts.replace(retrain_attempts=2) == with_retraining
    method = ablation_config("... + float64 probes and certified self-check (= bias-removal)", 20)
    assert method == Config.for_method("bias-removal")
    assert with_retraining.replace(**{k: getattr(method, k) for k in FLOAT32_PROBES}) == method


def test_unknown_variant_is_named_in_the_error():
    with pytest.raises(ValueError, match="'sigma 9'"):
        ablation_config("sigma 9", 20)


def test_row_shares_lie_in_their_intervals(tiny_config, tiny_task):
    row = ablation_row(train(tiny_config, [0, 1, 2], task=tiny_task, progress=False))
    for key in ("policy capture", "capture", "precise", "precise from x0", "exact", "exact from x0"):
        mean, low, high = row[key]
        assert 0.0 <= mean <= 1.0 and low <= mean <= high
    assert row["wall_time_s"] > 0


def test_bias_removal_without_retraining_reuses_the_paper_stage(tiny_config, tiny_task, tmp_path, monkeypatch):
    import chaos_naf.paper.task as task_module
    import chaos_naf.runs.ablation as ablation

    config = Config.for_method("bias-removal", **{k: getattr(tiny_config, k) for k in (
        "behaviours", "steps_per_behaviour", "update_interval", "observe_initial", "observe_steps",
        "eval_starts", "final_eval_starts", "learning_starts")}, retrain_attempts=0, probe_steps=50)
    direct = train(config, [0, 1], task=tiny_task, progress=False)
    monkeypatch.setattr(task_module, "estimate_fixed_points", lambda *a, **k: tiny_task.estimate)
    derived = ablation.variant_result(config, [0, 1], tmp_path, progress=False)
    assert len(list(tmp_path.glob("train-*.npz"))) == 1          # only the paper-method stage is trained
    assert derived.config == config
    for key, values in direct.final.items():
        np.testing.assert_array_equal(np.asarray(derived.final[key]), np.asarray(values))
    np.testing.assert_array_equal(derived.bias, direct.bias)
    np.testing.assert_array_equal(derived.self_check_passed, direct.self_check_passed)
    np.testing.assert_array_equal(derived.first_attempt_policy_capture, direct.first_attempt_policy_capture)


def test_an_ablation_row_is_computed_once_and_then_read(tmp_path, monkeypatch):
    """A variant's row is stored whole: a second execution reads it (no probes, no evaluation)."""
    import chaos_naf.runs.ablation as ablation

    calls = []
    row = {"capture": (0.5, 0.2, 0.8), "exact": (0.25, 0.05, 0.6), "wall_time_s": 12.5}
    monkeypatch.setattr(ablation, "variant_result", lambda config, seeds, *a: calls.append(seeds) or "result")
    monkeypatch.setattr(ablation, "ablation_row", lambda result: dict(row))
    first = ablation.cached_ablation_row("paper", range(3), 4, tmp_path, progress=False)
    again = ablation.cached_ablation_row("paper", range(3), 4, tmp_path, progress=False)
    assert first == again == row and calls == [[0, 1, 2]]
    [entry] = tmp_path.glob("ablation-row-*.npz")
    ablation.cached_ablation_row("paper", range(3), 5, tmp_path, progress=False)   # another config
    assert len(calls) == 2
    entry.write_bytes(entry.read_bytes()[:40])                                    # damaged: computed again
    assert ablation.cached_ablation_row("paper", range(3), 4, tmp_path, progress=False) == row
    assert len(calls) == 3
    assert ablation.cached_ablation_row("paper", range(3), 4, None, progress=False) == row and len(calls) == 4


def test_ablations_side_by_side_are_the_rows_one_after_the_other(tiny_config, tiny_task, tmp_path, monkeypatch):
    """run_ablations on two processes: each distinct training once (two variants share the paper's),
    the trainings side by side, then the rows; the same rows as one variant after the other."""
    import chaos_naf.paper.task as task_module
    import chaos_naf.runs.ablation as ablation

    tiny = {k: getattr(tiny_config, k) for k in ("steps_per_behaviour", "update_interval", "observe_initial",
                                                 "observe_steps", "eval_starts", "final_eval_starts",
                                                 "learning_starts")}
    monkeypatch.setattr(ablation, "ABLATIONS", {
        "paper": lambda M: Config.for_method("paper", behaviours=M, **tiny),
        "sigma 0.5": lambda M: Config.for_method("paper", behaviours=M, ou_sigma=0.5, **tiny),
        "bias removal on the paper's stage 1": lambda M: Config.for_method(
            "bias-removal", behaviours=M, ou_sigma=0.2, td_target_clip=None, restart_checks=(), retrain_attempts=0,
            **FLOAT32_PROBES, **tiny)})
    monkeypatch.setattr(task_module, "estimate_fixed_points", lambda *a, **k: tiny_task.estimate)
    names = list(ablation.ABLATIONS)
    apart = ablation.run_ablations(names, [0, 1], 2, tmp_path / "apart", progress=False, workers=1)
    together = ablation.run_ablations(names, [0, 1], 2, tmp_path / "together", progress=False, workers=2)
    assert list(together) == names and len(list((tmp_path / "together").glob("train-*.npz"))) == 2
    for name in names:
        assert {k: v for k, v in together[name].items() if k != "wall_time_s"} == \
               {k: v for k, v in apart[name].items() if k != "wall_time_s"}
    assert ablation.run_ablations(names, [0, 1], 2, tmp_path / "together", progress=False, workers=2) == together
