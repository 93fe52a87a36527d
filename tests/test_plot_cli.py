"""``chaos-naf plot``, ``train --tensorboard``, ``-v``/``-q`` and :func:`chaos_naf.evaluate`."""
from __future__ import annotations

import json
import logging
import os

import numpy as np
import pytest

import chaos_naf
from chaos_naf.runs import cli, progress_log
from chaos_naf.runs.progress_log import read_progress
from chaos_naf.runs.run_evaluation import FIGURES

SMALL_REGION = ["--observe-initial", "500", "--observe-steps", "2000"]
#: The tiny run of tests/test_fault_injection.py, with two behaviours (a curve, not a point).
TINY_TRAIN = ["-E", "2", "-M", "2", "--seed", "5", "--steps-per-behaviour", "200", "--update-interval", "20",
              "--eval-starts", "2", "--final-eval-starts", "2", "--quiet", *SMALL_REGION]
#: Closed loops short enough for tests.
QUICK_PLOT = ["--steps", "60", "--grid", "9"]


def _error_line(capsys) -> str:
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("chaos-naf: error: "), captured.err
    assert "Traceback" not in captured.err and captured.out == ""
    return lines[0]


def _listing(folder) -> dict:
    return {os.path.relpath(os.path.join(root, name), folder): os.stat(os.path.join(root, name)).st_mtime_ns
            for root, _, names in os.walk(folder) for name in names}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("train") / "run"
    assert cli.main(["train", *TINY_TRAIN, "--out", str(out)]) == 0
    return out


# ---------------------------------------------------------------------------------------------- plot
def test_plot_writes_the_four_figures_in_both_formats_beside_the_current_folder(run_dir, tmp_path, monkeypatch,
                                                                                 capsys):
    before = _listing(run_dir)
    monkeypatch.chdir(tmp_path)
    assert cli.main(["plot", str(run_dir)]) == 0
    printed = capsys.readouterr().out.split()
    expected = [os.path.join("run-figures", f"{name}.{fmt}") for name in FIGURES for fmt in ("png", "pdf")]
    assert printed == expected
    for path in expected:
        data = (tmp_path / path).read_bytes()
        assert data.startswith(b"\x89PNG" if path.endswith(".png") else b"%PDF")
    assert sorted(os.listdir(tmp_path)) == ["run-figures"]            # no temporary files left
    assert _listing(run_dir) == before                                  # the run folder is only read


def test_plot_out_format_and_overwrite(run_dir, tmp_path, capsys):
    out = tmp_path / "figures"
    assert cli.main(["plot", str(run_dir), "--out", str(out), "--format", "png", *QUICK_PLOT]) == 0
    assert sorted(os.listdir(out)) == sorted(f"{name}.png" for name in FIGURES)
    capsys.readouterr()
    (out / "notes.txt").write_text("mine")
    assert cli.main(["plot", str(run_dir), "--out", str(out), "--format", "png", *QUICK_PLOT]) == 2
    line = _error_line(capsys)
    assert "exists" in line and "--overwrite" in line
    stamp = (out / "capture_map.png").stat().st_mtime_ns
    assert cli.main(["plot", str(run_dir), "--out", str(out), "--format", "png,svg", "--overwrite",
                     "--learner", "1", *QUICK_PLOT]) == 0
    assert len(capsys.readouterr().out.split()) == 2 * len(FIGURES)
    assert (out / "notes.txt").read_text() == "mine" and (out / "capture_map.png").stat().st_mtime_ns != stamp
    assert (out / "control_map.svg").read_text().lstrip().startswith("<?xml")


@pytest.mark.parametrize("case", ["missing", "no summary", "bad summary", "bad curve", "inside", "format",
                                  "learner", "file out"])
def test_plot_refuses_bad_input_in_one_line(case, run_dir, tmp_path, capsys):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(run_dir, copy)
    argv, mentions = ["plot", str(copy), "--out", str(tmp_path / "figures")], str(copy)
    if case == "missing":
        argv[1], mentions = str(tmp_path / "missing"), "missing"
    elif case == "no summary":
        (copy / "summary.json").unlink()
        mentions = "summary.json"
    elif case == "bad summary":
        (copy / "summary.json").write_text("[1, 2")
        mentions = "not a valid training summary"
    elif case == "bad curve":
        summary = json.loads((copy / "summary.json").read_text())
        summary["learning_curve"]["mean"] = "lots"
        (copy / "summary.json").write_text(json.dumps(summary))
        mentions = "learning_curve"
    elif case == "inside":
        argv[3], mentions = str(copy / "figures"), "inside the run folder"
    elif case == "format":
        argv += ["--format", "png,gif"]
        mentions = "--format"
    elif case == "learner":
        argv += ["--learner", "2"]
        mentions = "--learner 2"
    elif case == "file out":
        (tmp_path / "figures").write_text("mine")
        mentions = "not a folder"
    before = _listing(tmp_path)
    assert cli.main(argv) == 2
    assert mentions in _error_line(capsys)
    assert _listing(tmp_path) == before


# ---------------------------------------------------------------------------------- Python evaluate
def test_python_evaluate_is_what_evaluate_json_prints(run_dir, capsys):
    assert cli.main(["evaluate", str(run_dir), "--json"]) == 0
    assert chaos_naf.evaluate(run_dir) == json.loads(capsys.readouterr().out)
    assert cli.main(["evaluate", str(run_dir), "--json", "--starts", "3", "--seed", "4", "--steps", "50"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert chaos_naf.evaluate(str(run_dir), starts=3, seed=4, steps=50) == printed
    assert printed["starts"] == 3 and printed["steps"] == 50 and len(printed["learners"]) == 2
    with pytest.raises(ValueError, match="starts"):
        chaos_naf.evaluate(run_dir, starts=0)
    with pytest.raises(ValueError, match="summary.json"):
        chaos_naf.evaluate(run_dir / "controllers")


# -------------------------------------------------------------------------------------- tensorboard
def test_train_tensorboard_writes_the_progress_records(tmp_path, capsys):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    logdir = tmp_path / "tb"
    assert cli.main(["train", *TINY_TRAIN, "--out", str(tmp_path / "run"), "--tensorboard", str(logdir)]) == 0
    assert any(name.startswith("events.out.tfevents.") for name in os.listdir(logdir))
    events = EventAccumulator(str(logdir))
    events.Reload()
    rows = read_progress(tmp_path / "run" / "progress.csv")
    for key in ("learning_curve", "training_reward", "capture_fraction", "td_loss", "max_value", "seed"):
        for learner in (0, 1):
            mine = rows["learner"] == learner
            scalars = events.Scalars(f"{key}/learner_{learner}")
            assert [s.step for s in scalars] == rows["behaviour"][mine].tolist()
            np.testing.assert_allclose([s.value for s in scalars], rows[key][mine].astype(np.float32), rtol=0)


def test_train_tensorboard_without_the_package_is_refused_before_training(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(progress_log, "tensorboard_missing", lambda: "No module named 'tensorboard'")
    assert cli.main(["train", *TINY_TRAIN, "--out", str(tmp_path / "run"), "--tensorboard",
                     str(tmp_path / "tb")]) == 2
    assert "pip install tensorboard" in _error_line(capsys)
    assert os.listdir(tmp_path) == []


# ------------------------------------------------------------------------------------------- -v / -q
def test_verbose_and_quiet(run_dir, tmp_path, capsys):
    argv = ["plot", str(run_dir), "--out", str(tmp_path / "figures"), "--format", "png", "--overwrite", *QUICK_PLOT]
    assert cli.main(["-v", *argv]) == 0
    captured = capsys.readouterr()
    assert "chaos-naf: read " in captured.err and "chaos-naf: wrote " in captured.err
    assert len(captured.out.split()) == len(FIGURES)
    assert cli.main([*argv, "--verbose"]) == 0
    assert "chaos-naf: wrote " in capsys.readouterr().err
    assert cli.main([*argv, "-q"]) == 0
    captured = capsys.readouterr()
    assert captured.err == "" and len(captured.out.split()) == len(FIGURES)
    assert cli.main(["-v", *argv, "-q"]) == 2
    assert "-q/--quiet: not allowed with argument -v/--verbose" in _error_line(capsys)
    logger = logging.getLogger("chaos_naf")
    assert not [h for h in logger.handlers if getattr(h, "chaos_naf_cli", False)] and logger.propagate


def test_warnings_are_one_line_and_kept_by_quiet(run_dir, tmp_path, monkeypatch, capsys):
    from chaos_naf.runs import run_evaluation

    def figures(run, **options):
        logging.getLogger("chaos_naf").warning("something to know\nabout")
        return {}

    monkeypatch.setattr(run_evaluation, "run_figures", figures)
    assert cli.main(["plot", str(run_dir), "--out", str(tmp_path / "figures"), "-q"]) == 0
    assert capsys.readouterr().err == "chaos-naf: warning: something to know about\n"


def test_evaluate_takes_a_training_result_as_the_folder_written_from_it(tmp_path):
    import chaos_naf
    from chaos_naf.ours.methods import train
    from chaos_naf.paper.task import make_task
    from chaos_naf.runs.run_folder import write_run
    from conftest import TINY

    config = chaos_naf.Config(**TINY)
    result = train(config, [4, 5], task=make_task(config), progress=False)
    write_run(result, tmp_path / "run")
    in_memory, on_disk = chaos_naf.evaluate(result, starts=4), chaos_naf.evaluate(tmp_path / "run", starts=4)
    assert in_memory["dir"] is None
    for key in ("mean", "ci99", "fixed_point", "period", "orbit"):
        assert in_memory[key] == on_disk[key], key
    assert [{k: v for k, v in row.items() if k != "controller"} for row in in_memory["learners"]] == \
        [{k: v for k, v in row.items() if k != "controller"} for row in on_disk["learners"]]


def test_write_run_with_its_progress_log_holds_what_the_command_writes(tmp_path):
    import chaos_naf
    from chaos_naf.ours.methods import train
    from chaos_naf.paper.task import make_task
    from chaos_naf.runs.progress_log import CsvProgressLog
    from chaos_naf.runs.run_folder import write_run
    from conftest import TINY

    config = chaos_naf.Config(**TINY)
    log = tmp_path / "log.csv"
    result = train(config, [4, 5], task=make_task(config), progress=False, hooks=[CsvProgressLog(log, [4, 5])])
    summary = write_run(result, tmp_path / "run", progress_log=log)
    assert "progress.csv" in summary["files"]
    assert (tmp_path / "run" / "progress.csv").read_bytes() == log.read_bytes()
    assert set(summary["files"]) == {"summary.json", "history.npz", "progress.csv", "controllers/learner_000.pt",
                                     "controllers/learner_001.pt"}
