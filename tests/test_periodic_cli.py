"""Periodic orbits through the command line and Gymnasium (chaos_naf.ours.periodic, chapter 10):
``estimate --period``, ``train --period`` with its progress log and its run folder, ``evaluate``'s
distances to the orbit, ``train --config`` of a periodic run, and the registered environments."""
from __future__ import annotations

import json

import numpy as np
import pytest

from chaos_naf.ours import periodic
from chaos_naf.ours.maps import Henon
from chaos_naf.paper.controller import Controller
from chaos_naf.runs import cli

TINY = ["-E", "2", "-M", "2", "--seed", "3", "--steps-per-behaviour", "300", "--eval-starts", "2",
        "--final-eval-starts", "4", "--quiet"]


@pytest.fixture(scope="module")
def orbit_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("orbit") / "run"
    assert cli.main(["train", "--system", "henon", "--period", "2", *TINY, "--out", str(out)]) == 0
    return out


def test_estimate_finds_the_period_2_orbit_of_henon_from_data(capsys):
    assert cli.main(["estimate", "--system", "henon", "--period", "2", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    orbit = np.asarray(data["orbit"])
    truth = periodic.true_orbit(Henon(), orbit)
    assert data["period"] == 2 and orbit.shape == (2, 2)
    assert np.abs(orbit - truth).max() < 0.02
    assert np.abs(Henon().step(orbit[:1]) - orbit[1:]).max() < 0.05     # in the map's order


def test_a_periodic_run_records_its_period_and_orbit_everywhere(orbit_run):
    summary = json.loads((orbit_run / "summary.json").read_text())
    assert summary["period"] == 2 and np.asarray(summary["orbit"]).shape == (2, 2)
    assert "progress.csv" in summary["files"]
    rows = (orbit_run / "progress.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 2                           # the header, 2 learners x 2 behaviours
    controller = Controller.load(orbit_run / summary["learners"][0]["controller"])
    assert controller.period == 2 and controller.metadata["orbit"] == summary["orbit"]
    u = controller(np.asarray(summary["orbit"]))            # plant states in, the plant's input out
    assert np.size(u) == 2 and np.all(np.isfinite(u))


def test_evaluate_reports_distances_to_the_orbit(orbit_run, capsys):
    assert cli.main(["evaluate", str(orbit_run), "--starts", "4", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["period"] == 2 and len(data["orbit"]) == 2
    assert cli.main(["evaluate", str(orbit_run), "--starts", "4"]) == 0
    text = capsys.readouterr().out
    assert "period-2 orbit" in text and "true orbit" in text


def test_a_periodic_run_repeats_bitwise_and_refuses_what_contradicts_it(orbit_run, tmp_path, capsys):
    again = tmp_path / "again"
    assert cli.main(["train", "--config", str(orbit_run), "--quiet", "--out", str(again)]) == 0
    capsys.readouterr()
    first, second = np.load(orbit_run / "history.npz"), np.load(again / "history.npz")
    for key in first.files:
        np.testing.assert_array_equal(first[key], second[key])
    assert cli.main(["train", "--config", str(orbit_run), "--period", "3", "--out", str(tmp_path / "x")]) == 2
    assert "--period 3 differs" in capsys.readouterr().err
    assert cli.main(["train", "--system", "henon", "--period", "2", "--units", "D", "--out", str(tmp_path / "y")]) == 2
    assert "applies to a fixed point" in capsys.readouterr().err


def test_the_orbit_environment_is_the_learners_task():
    from gymnasium.utils.env_checker import check_env

    env = periodic.make_orbit_env("logistic", 2)
    check_env(env.unwrapped, skip_render_check=True)
    observation, _ = env.reset(seed=0)
    assert observation.shape == (1 + 2,) and observation[1:].sum() == 1.0      # deviation, then the code


def test_every_orbit_the_book_trains_has_its_registered_environment():
    import gymnasium

    import chaos_naf  # noqa: F401 - registers the ids
    from chaos_naf.ours.systems_registry import ORBIT_ENVS

    # the Gumowski-Mira map's attractor holds no period-2 orbit (chapter 10): no environment for it
    assert set(ORBIT_ENVS) == {orbit for orbit in periodic.ORBIT_SETTINGS if orbit[0] != "gumowski-mira"}
    env = gymnasium.make(ORBIT_ENVS[("henon", 2)])
    observation, _ = env.reset(seed=1)
    assert observation.shape == (2 + 2,) and env.spec.max_episode_steps == 1500
