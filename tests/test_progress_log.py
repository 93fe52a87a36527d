"""The progress CSV of a training run: a row per learner per behaviour, on disk as the run goes."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import TINY

import chaos_naf
from chaos_naf import Config
from chaos_naf.paper.algorithm import HISTORY_KEYS, BehaviourEnd
from chaos_naf.runs.progress_log import COLUMNS, CsvProgressLog, read_progress


def _end(index, seeds, E=None, value=0.0):
    E = len(seeds) if E is None else E
    history = {key: np.full((4, E), value + index) for key in HISTORY_KEYS}
    return BehaviourEnd(index, history, {}, SimpleNamespace(seeds=list(seeds)))


def _lines(path) -> int:
    with open(path) as file:
        return sum(1 for _ in file)


def test_the_header_is_there_before_the_first_behaviour(tmp_path):
    path = tmp_path / "run.progress.csv"
    path.write_text("an old run\n")
    CsvProgressLog(path)
    assert path.read_text() == ",".join(COLUMNS) + "\n"        # replaced, not appended to


def test_rows_match_the_history_to_every_digit_and_are_on_disk_after_each_behaviour(tmp_path, tiny_config,
                                                                                    tiny_task):
    path = tmp_path / "progress.csv"
    log = CsvProgressLog(path, [3, 4])
    counts = []
    config = tiny_config.replace(behaviours=3)
    result = chaos_naf.train(config, [3, 4], task=tiny_task, progress=False,
                             hooks=[log, lambda end: counts.append(_lines(path))])
    assert counts == [1 + 2, 1 + 4, 1 + 6]                      # written (and flushed) as it goes
    rows = read_progress(path)
    assert rows["behaviour"].tolist() == [1, 1, 2, 2, 3, 3] and rows["learner"].tolist() == [0, 1] * 3
    assert rows["seed"].tolist() == [3, 4] * 3 and not rows["restarts"].any() and not rows["stage"].any()
    for key in ("learning_curve", "training_reward", "capture_fraction", "td_loss", "max_value"):
        np.testing.assert_array_equal(rows[key].reshape(3, 2), result.history[key])  # NaN == NaN here
    assert np.all(np.diff(rows["elapsed_s"]) >= 0)


def test_restarts_are_counted_from_the_seeds_and_rows_name_the_measured_learner(tmp_path):
    path = tmp_path / "progress.csv"
    log = CsvProgressLog(path, seeds=[0, 1])
    log(_end(0, [0, 100004]))           # learner 1 restarted right after behaviour 1
    log(_end(1, [0, 100004]))
    log(_end(2, [100003, 100004]))      # learner 0 restarted after behaviour 3
    log(_end(3, [100003, 100004]))
    # a retraining round (bias-removal): one learner, behaviours from 1 again
    log(_end(0, [1000004], E=1))
    log(_end(1, [1000004], E=1))
    rows = read_progress(path)
    assert rows["stage"].tolist() == [0] * 8 + [1, 1]
    assert rows["behaviour"].tolist() == [1, 1, 2, 2, 3, 3, 4, 4, 1, 2]
    assert rows["seed"].tolist() == [0, 1, 0, 100004, 0, 100004, 100003, 100004, 1000004, 1000004]
    assert rows["restarts"].tolist() == [0, 1, 0, 1, 1, 1, 1, 1, 0, 0]


@pytest.mark.filterwarnings("ignore:Mean of empty slice")
def test_bias_removal_restarts_and_retraining_rounds(tmp_path, tiny_task):
    config = Config.for_method("bias-removal", **{**TINY, "behaviours": 3}, restart_checks=(2,),
                               retrain_attempts=1, probe_steps=50, self_check_runs=1)
    seeds = [0, 1, 2]
    path = tmp_path / "progress.csv"
    result = chaos_naf.train(config, seeds, task=tiny_task, progress=False, hooks=[CsvProgressLog(path, seeds)])
    rows = read_progress(path)
    assert (rows["stage"] == 0).sum() == 3 * len(seeds)
    retrained = np.flatnonzero(np.asarray(result.attempts) > 1)
    assert (rows["stage"] == 1).sum() == 3 * len(retrained)     # the retraining round logs its learners
    for i in range(len(seeds)):
        # each learner's final training: stage 0 row i, or stage 1 row j for the j-th retrained learner
        stage, row = (1, int(np.searchsorted(retrained, i))) if i in retrained else (0, i)
        mine = (rows["stage"] == stage) & (rows["learner"] == row)
        assert rows["behaviour"][mine].tolist() == [1, 2, 3]
        for key in ("learning_curve", "capture_fraction", "td_loss", "max_value"):
            np.testing.assert_array_equal(rows[key][mine], result.history[key][:, i])
        assert rows["restarts"][mine][-1] == result.restarts[i]
        assert rows["seed"][mine][-1] == result.trained_seeds[i]
        assert rows["restarts"][mine][0] == 0                          # the check is after behaviour 2


def test_a_cli_run_can_be_watched_while_it_runs(tmp_path):
    out = tmp_path / "run"
    argv = [sys.executable, "-m", "chaos_naf", "train", "-E", "1", "-M", "5", "--steps-per-behaviour", "1000",
            "--update-interval", "10", "--eval-starts", "1", "--final-eval-starts", "1", "--quiet",
            "--observe-initial", "500", "--observe-steps", "2000", "--out", str(out)]
    process = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                               env={**os.environ, "OMP_NUM_THREADS": "1"})
    first = process.stdout.readline()                                 # the path is printed at the start
    progress = tmp_path / first.rsplit("progress: ", 1)[-1].strip()
    assert progress.parent.name.startswith(".run.tmp-") and progress.name == "progress.csv", first
    seen = set()
    deadline = time.monotonic() + 300
    while process.poll() is None and time.monotonic() < deadline:
        if progress.exists():
            seen.add(_lines(progress))
        time.sleep(0.02)
    stdout, stderr = process.communicate(timeout=60)
    assert process.returncode == 0, stderr
    assert not progress.exists() and _lines(out / "progress.csv") == 1 + 5   # published with the run
    assert len({n for n in seen if 1 < n < 6}) >= 1, seen             # rows seen before the run ended
