"""The chaos-naf command line: estimate, train, evaluate, and one-line errors for bad input."""
from __future__ import annotations

import json
import errno
import os
import subprocess
import sys

import numpy as np
import pytest

from chaos_naf import Config
from chaos_naf.ours.methods import METHODS
from chaos_naf.paper.controller import Controller
from chaos_naf.runs import cli

#: Region estimation small enough for tests (a fraction of a second).
SMALL_REGION = ["--observe-initial", "500", "--observe-steps", "2000"]
#: A training run of about a second.
TINY_TRAIN = ["-E", "2", "-M", "2", "--seed", "5", "--steps-per-behaviour", "300", "--update-interval", "20",
              "--eval-starts", "2", "--final-eval-starts", "3", "--quiet", *SMALL_REGION]


def _strict_json(text: str):
    """json.loads that rejects NaN and Infinity tokens (invalid JSON)."""
    def reject(token):
        raise ValueError(f"invalid JSON token {token}")
    return json.loads(text, parse_constant=reject)


def _error_line(capsys) -> str:
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("chaos-naf: error: ")
    assert "Traceback" not in captured.err and captured.out == ""
    return lines[0]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("train") / "run"
    assert cli.main(["train", *TINY_TRAIN, "--out", str(out)]) == 0
    return out


# ------------------------------------------------------------------------------------------ estimate
def test_estimate_json(capsys):
    assert cli.main(["estimate", *SMALL_REGION, "--json"]) == 0
    data = _strict_json(capsys.readouterr().out)
    assert {"fixed_point", "n_kept", "region", "clusters", "n_observed", "eps", "p"} <= set(data)
    assert np.allclose(data["fixed_point"], [1.0, 0.0], atol=0.1)  # few samples here
    assert data["n_kept"] > 0 and data["n_observed"] == 500 * 2000
    assert np.allclose(np.subtract(data["region"]["high"], data["region"]["low"]), 2.0)
    assert data["eps"] == 0.02 and data["p"] == 1


def test_estimate_text_and_options(capsys):
    assert cli.main(["estimate", *SMALL_REGION, "--eps", "0.05", "--p", "inf", "--seed", "3",
                     "--half-width", "0.5"]) == 0
    out = capsys.readouterr().out
    assert "x_hat_f" in out and "region D" in out and "eps=0.05, p=inf" in out


@pytest.mark.parametrize("name", ["henon", "logistic"])
def test_estimate_observes_every_map_of_train(name, capsys):
    from chaos_naf.ours.systems_registry import SYSTEMS

    assert cli.main(["estimate", "--system", name, "--json"]) == 0
    data = _strict_json(capsys.readouterr().out)
    plant = SYSTEMS[name].build()
    assert data["system"] == name and len(data["fixed_point"]) == plant.state_dim
    nearest = min(np.abs(np.subtract(data["fixed_point"], point)).max() for point in plant.true_fixed_points())
    assert nearest < 0.02      # Sec. II's estimate near a true fixed point (the truth only checks it)
    assert cli.main(["estimate", "--system", name]) == 0
    out = capsys.readouterr().out
    assert SYSTEMS[name].label in out and "paper:" not in out
    assert out.count(" <= ") == 2 * plant.state_dim and "cluster(s)" not in out


# ------------------------------------------------------------------------------------------ errors
@pytest.mark.parametrize("argv, mentions", [
    (["train", "--learners", "-1", "--out", "OUT"], "--learners"),
    (["train", "--learners", "0", "--out", "OUT"], "integer >= 1"),
    (["train", "--behaviours", "2.5", "--out", "OUT"], "--behaviours"),
    (["train", "--method", "nope", "--out", "OUT"], "paper"),
    (["train", "--sigma", "nan", "--out", "OUT"], "finite"),
    (["train", "--learning-rate", "inf", "--out", "OUT"], "finite"),
    (["train", "--gamma", "1.5", "--out", "OUT"], "gamma"),            # a Config ValueError
    (["train", "--clip-td", "lots", "--out", "OUT"], "'none'"),
    (["train", "--device", "tpu", "--out", "OUT"], "'cpu' or 'cuda'; got 'tpu'"),
    (["train"], "--out"),
    (["estimate", "--p", "3"], "1, 2 or inf"),
    (["estimate", "--eps", "-0.1"], "positive"),
    (["estimate", "--observe-initial", "1", "--observe-steps", "1"], "Eq. (2)"),
    (["evaluate", "MISSING"], "MISSING"),
    (["evaluate"], "DIR"),
    (["frobnicate"], "frobnicate"),
    ([], "COMMAND"),
])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(argv, mentions, tmp_path, capsys):
    argv = [str(tmp_path / "out") if a == "OUT" else str(tmp_path / "missing") if a == "MISSING" else a
            for a in argv]
    assert cli.main(argv) == 2
    line = _error_line(capsys)
    assert mentions.replace("MISSING", str(tmp_path / "missing")) in line
    assert os.listdir(tmp_path) == []


def test_module_entry_point_prints_one_line_without_traceback(tmp_path):
    done = subprocess.run([sys.executable, "-m", "chaos_naf", "estimate", "--p", "3"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [
        "chaos-naf: error: argument --p: expected 1, 2 or inf (the l_p norm of Eq. 2); got '3'"]


def test_train_help_lists_the_methods(capsys):
    assert cli.main(["train", "--help"]) == 0
    out = capsys.readouterr().out
    for name, method in METHODS.items():
        assert name in out and method.description in out


# ------------------------------------------------------------------------------------------- train
def test_train_writes_history_controllers_and_summary(run_dir):
    assert sorted(os.listdir(run_dir)) == ["controllers", "history.npz", "progress.csv", "summary.json"]
    assert sorted(os.listdir(run_dir / "controllers")) == ["learner_000.pt", "learner_001.pt"]
    assert [p for p in os.listdir(run_dir.parent) if p != "run"] == []      # no temporary folders left
    with np.load(run_dir / "history.npz") as history:
        assert "learning_curve" in history and "capture_fraction" in history
        assert all(history[k].shape == (2, 2) for k in history.files)


def test_summary_json(run_dir):
    summary = _strict_json((run_dir / "summary.json").read_text())
    for key in ("fixed_point", "region", "config", "wall_time_s", "package_version", "learners", "mean", "ci99"):
        assert key in summary, key
    assert summary["config"]["method"] == "paper" and summary["config"]["behaviours"] == 2
    assert summary["config"]["steps_per_behaviour"] == 300
    assert summary["region"]["center"] == summary["fixed_point"]
    learners = summary["learners"]
    assert [row["seed"] for row in learners] == [5, 6]
    for row in learners:
        for key in ("seed", "controller", "capture_fraction", "final_distance_to_true_fixed_point",
                    "final_distance_to_estimate", "steady_abs_u", "max_value", "max_P", "learning_curve",
                    "paper_start_final_state"):
            assert key in row, key
        assert len(row["learning_curve"]) == 2 and len(row["paper_start_final_state"]) == 2
        controller = Controller.load(run_dir / row["controller"])
        assert controller.metadata["seed"] == row["seed"]
    for key in ("capture_fraction", "final_distance_to_true_fixed_point", "steady_abs_u", "max_value"):
        assert key in summary["mean"] and key in summary["ci99"]
    values = [row["max_value"] for row in learners]
    assert summary["mean"]["max_value"] == pytest.approx(np.mean(values))
    low, high = summary["ci99"]["max_value"]
    assert low <= summary["mean"]["max_value"] <= high
    captures = [row["capture_fraction"] for row in learners]      # a share: Wilson over the pairs, in [0, 1]
    assert summary["mean"]["capture_fraction"] == pytest.approx(np.mean(captures))
    low, high = summary["ci99"]["capture_fraction"]
    assert 0.0 <= low <= summary["mean"]["capture_fraction"] <= high <= 1.0


def test_a_share_over_few_learners_has_a_wilson_interval_inside_0_1():
    from chaos_naf.runs.outcomes import share_confidence_interval
    from chaos_naf.runs.outcomes import aggregate, share_and_interval

    # two learners of 64 starts: Student's t with one degree of freedom gave -27.3..28.4
    mean, (low, high), count = share_and_interval([36 / 64, 0.0, None, float("nan")], 64)
    assert count == 2 and mean == pytest.approx(18 / 64)
    expected = share_confidence_interval(np.arange(128) < 36, 0.99)
    assert (low, high) == pytest.approx(expected[1:]) and 0.0 < low < mean < high < 1.0
    assert share_and_interval([1.0, 1.0], 8)[1][1] == 1.0 and share_and_interval([1.0, 1.0], 8)[1][0] < 1.0
    assert share_and_interval([None], 8) == (pytest.approx(float("nan"), nan_ok=True), None, 0)
    rows = [{"capture_fraction": 0.5, "steady_abs_u": 1.0}, {"capture_fraction": 0.625, "steady_abs_u": 3.0}]
    mean, ci, count = aggregate(rows, ("capture_fraction", "steady_abs_u"), trials=8)
    assert 0.0 <= ci["capture_fraction"][0] and ci["capture_fraction"][1] <= 1.0
    assert ci["steady_abs_u"][0] < 0.0 < 4.0 < ci["steady_abs_u"][1]     # other metrics: the t-interval
    assert aggregate(rows, ("capture_fraction",))[1]["capture_fraction"][0] < 0.0   # without trials, as before


def test_existing_output_is_refused_then_overwritten(run_dir, tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert cli.main(["train", *TINY_TRAIN, "--out", str(out)]) == 2
    assert "--overwrite" in _error_line(capsys)
    assert cli.main(["train", *TINY_TRAIN, "--out", str(out), "--overwrite"]) == 2   # not a run's file
    assert "'keep.txt'" in _error_line(capsys)
    assert os.listdir(out) == ["keep.txt"]
    (out / "keep.txt").unlink()                                                     # an empty folder is taken
    assert cli.main(["train", *TINY_TRAIN, "-M", "1", "--out", str(out)]) == 0
    assert cli.main(["train", *TINY_TRAIN, "-M", "1", "--out", str(out), "--overwrite"]) == 0   # a run is replaced
    assert sorted(os.listdir(out)) == ["controllers", "history.npz", "progress.csv", "summary.json"]
    assert os.listdir(tmp_path) == ["run"]


def test_a_failure_while_writing_leaves_nothing_but_the_progress_log(tmp_path, monkeypatch, capsys):
    def broken(self, path):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Controller, "save", broken)
    monkeypatch.setenv("TMPDIR", str(tmp_path / "elsewhere"))
    (tmp_path / "elsewhere").mkdir()
    assert cli.main(["train", *TINY_TRAIN, "-E", "1", "-M", "1", "--out", str(tmp_path / "run")]) == 2
    line = capsys.readouterr().err.strip()
    assert "No space left on device" in line and "could not be kept anywhere" in line and "\n" not in line
    # no run folder, no temporary folder and no lock; the progress log of the failed run is kept beside it
    assert os.listdir(tmp_path / "elsewhere") == []
    (kept,) = [name for name in os.listdir(tmp_path) if name != "elsewhere"]
    assert kept.startswith("run.progress-") and kept.endswith(".csv") and kept in line
    assert len((tmp_path / kept).read_text().splitlines()) == 1 + 1     # the header and the one behaviour


def test_a_run_that_cannot_be_written_keeps_its_trained_learners(tmp_path, monkeypatch, capsys):
    import chaos_naf.runs.run_folder as run_folder

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(run_folder.np, "savez", full)     # history.npz: the disk is full
    assert cli.main(["train", *TINY_TRAIN, "-E", "2", "-M", "1", "--out", str(tmp_path / "run")]) == 2
    line = capsys.readouterr().err.strip()
    (kept,) = os.listdir(tmp_path)
    assert kept.startswith("run.unwritten-") and str(tmp_path / kept) in line and "\n" not in line
    assert sorted(os.listdir(tmp_path / kept)) == ["controllers", "progress.csv"]
    controllers = [Controller.load(tmp_path / kept / "controllers" / name)
                   for name in sorted(os.listdir(tmp_path / kept / "controllers"))]
    assert [c.metadata["seed"] for c in controllers] == [5, 6]


@pytest.mark.filterwarnings("ignore:Mean of empty slice")  # the trainer's progress text on all-NaN rewards
def test_bias_removal_method_implies_its_settings(tmp_path):
    out = tmp_path / "run"
    without_behaviours = [a for k, a in enumerate(TINY_TRAIN) if "-M" not in TINY_TRAIN[max(k - 1, 0):k + 1]]
    assert "-M" not in without_behaviours and len(without_behaviours) == len(TINY_TRAIN) - 2
    assert cli.main(["train", *without_behaviours, "-E", "1", "--probe-steps", "50", "--retrain-attempts", "1",
                     "--method", "bias-removal", "--out", str(out)]) == 0   # the method's own behaviours
    summary = _strict_json((out / "summary.json").read_text())
    expected = Config.for_method("bias-removal", retrain_attempts=1)
    assert summary["config"]["method"] == "bias-removal"
    assert summary["config"]["ou_sigma"] == expected.ou_sigma and summary["config"]["td_target_clip"] == 0.0
    assert summary["config"]["behaviours"] == expected.behaviours == summary["behaviours"]
    assert summary["config"]["retrain_attempts"] == 1
    row = summary["learners"][0]
    assert {"bias", "fixed_point_estimate", "self_check_passed", "attempts", "trained_seed", "restarts",
            "first_training_policy_capture", "first_training_controller_capture"} <= set(row)
    assert len(row["learning_curve"]) == expected.behaviours
    assert row["attempts"] in (1, 2)


def test_the_engine_is_a_flag_recorded_in_the_summary(run_dir, tmp_path, capsys):
    assert _strict_json((run_dir / "summary.json").read_text())["config"]["engine"] == "compiled"
    out = tmp_path / "reference"
    assert cli.main(["train", *TINY_TRAIN, "--engine", "reference", "--out", str(out)]) == 0
    assert _strict_json((out / "summary.json").read_text())["config"]["engine"] == "reference"
    capsys.readouterr()
    assert cli.main(["train", *TINY_TRAIN, "--engine", "fast", "--out", str(tmp_path / "x")]) == 2
    assert "--engine" in _error_line(capsys) and not (tmp_path / "x").exists()


def test_a_plant_without_a_compiled_form_says_so_in_one_line(tmp_path, capsys):
    out = tmp_path / "rossler"
    argv = ["train", "--system", "rossler", "-E", "1", "-M", "1", "--steps-per-behaviour", "20", "--eval-starts", "1",
            "--final-eval-starts", "1", "--observe-initial", "60", "--observe-steps", "30", "--out", str(out)]
    assert cli.main(argv) == 0
    notes = [line for line in capsys.readouterr().err.splitlines() if "reference engine" in line]
    assert len(notes) == 1 and notes[0].startswith("chaos-naf: ") and "no compiled form" in notes[0]


# ---------------------------------------------------------------------------------------- evaluate
def test_evaluate_json(run_dir, capsys):
    assert cli.main(["evaluate", str(run_dir), "--starts", "3", "--steps", "200", "--json"]) == 0
    data = _strict_json(capsys.readouterr().out)
    assert len(data["learners"]) == 2 and data["starts"] == 3 and data["steps"] == 200
    for row in data["learners"]:
        for key in ("capture_fraction", "final_distance_to_true_fixed_point", "final_distance_to_estimate",
                    "steady_abs_u", "paper_start_final_state", "paper_start_distance_to_true_fixed_point",
                    "paper_start_distance_to_estimate", "paper_start_final_abs_u"):
            assert key in row, key
    assert "capture_fraction" in data["mean"] and "capture_fraction" in data["ci99"]


def test_evaluate_table(run_dir, capsys):
    assert cli.main(["evaluate", str(run_dir), "--starts", "2", "--steps", "100"]) == 0
    out = capsys.readouterr().out
    assert "mean" in out and "capture" in out


def test_evaluate_rejects_a_corrupt_controller(run_dir, tmp_path, capsys):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(run_dir, copy)
    target = copy / "controllers" / "learner_001.pt"
    target.write_bytes(target.read_bytes()[:100])
    assert cli.main(["evaluate", str(copy)]) == 2
    assert "learner_001.pt" in _error_line(capsys)


def test_evaluate_rejects_a_folder_without_summary(tmp_path, capsys):
    assert cli.main(["evaluate", str(tmp_path)]) == 2
    assert "summary.json" in _error_line(capsys)
    (tmp_path / "summary.json").write_text("{broken")
    assert cli.main(["evaluate", str(tmp_path)]) == 2
    assert "not a valid training summary" in _error_line(capsys)


def test_train_run_in_python_writes_the_folder_the_command_writes(run_dir, tmp_path):
    """``chaos_naf.train_run`` is the command's training and writing: the same files, the same numbers."""
    import chaos_naf
    from chaos_naf.base.files import dumps_json
    from chaos_naf.paper.task import make_task

    recorded = json.loads((run_dir / "summary.json").read_text())
    config = Config.from_dict(recorded["config"])
    summary = chaos_naf.train_run(config, recorded["seeds"], tmp_path / "run", task=make_task(config),
                                  progress=False)
    assert summary["files"] == recorded["files"]
    assert (tmp_path / "run" / "progress.csv").read_text().splitlines()[0] == \
        (run_dir / "progress.csv").read_text().splitlines()[0]
    for key in ("mean", "ci99", "learners", "fixed_point", "region"):
        assert json.loads(dumps_json(summary[key])) == recorded[key], key
    history, again = np.load(run_dir / "history.npz"), np.load(tmp_path / "run" / "history.npz")
    for key in history.files:
        np.testing.assert_array_equal(history[key], again[key])


def test_the_readme_table_of_config_flags_lists_exactly_config_flags_with_their_defaults():
    """README's table of the flags of train that set Config fields is cli.config_flag_table(): the
    flags of CONFIG_FLAGS, in their order, with the defaults and the help --help shows."""
    from pathlib import Path

    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text(encoding="utf-8")
    table = cli.config_flag_table()
    assert table in readme
    rows = readme[readme.index(table.splitlines()[0]):].split("\n\n")[0].splitlines()[2:]
    assert [row.split("`")[1].split()[0] for row in rows] == [flag.flag for flag in cli.CONFIG_FLAGS]
    for row, flag in zip(rows, cli.CONFIG_FLAGS):
        assert f"| `{flag.field}` | {Config.__dataclass_fields__[flag.field].default}".replace("None", "none") in row


def test_the_summary_records_behaviours_and_an_older_summary_s_episodes_read_as_behaviours(run_dir, tmp_path,
                                                                                            capsys):
    import shutil

    from chaos_naf.runs.run_folder import read_summary

    summary = _strict_json((run_dir / "summary.json").read_text())
    assert summary["behaviours"] == summary["config"]["behaviours"] == 2 and "episodes" not in summary
    old = tmp_path / "old"
    shutil.copytree(run_dir, old)
    summary["episodes"] = summary.pop("behaviours")
    (old / "summary.json").write_text(json.dumps(summary))
    again = read_summary(old)
    assert again["behaviours"] == 2 and "episodes" not in again
    assert cli.main(["train", "--help"]) == 0
    text = capsys.readouterr().out
    assert "--behaviours M, -M M" in text and "--episodes" not in text


def test_the_flags_that_set_config_fields_come_from_one_table_with_the_fields_docstrings(capsys):
    import dataclasses

    fields = {f.name for f in dataclasses.fields(Config)}
    assert {flag.field for flag in cli.CONFIG_FLAGS} <= fields
    assert len({flag.field for flag in cli.CONFIG_FLAGS}) == len(cli.CONFIG_FLAGS)
    help_texts = cli.field_help()
    for flag in cli.CONFIG_FLAGS:
        assert help_texts[flag.field] and "``" not in help_texts[flag.field], flag.field
    assert cli.main(["train", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    for flag in cli.CONFIG_FLAGS:
        shown = flag.flag if flag.field != "region_seed" else "--region-seed"
        assert shown in text and " ".join(help_texts[flag.field].split()[:4]) in text, flag.field
    # every flag of the table reaches the config
    argv = ["train", "--out", "OUT", "--sigma", "0.3", "--half-width", "0.7", "--engine", "reference",
            "--clip-td", "none", "--p", "inf"]
    args = cli.build_parser().parse_args(argv)
    config = cli._config_from(args)
    assert (config.ou_sigma, config.region_half_width, config.engine, config.td_target_clip, config.p) == \
        (0.3, 0.7, "reference", None, np.inf)
