"""``chaos-naf train --system`` for every map, ``evaluate`` on each, and ``train --config`` repeating
a recorded run bit for bit."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

from chaos_naf.ours import systems_registry as registry
from chaos_naf.ours.maps import Rescaled
from chaos_naf.ours.methods import Config
from chaos_naf.paper.region import estimate_fixed_points
from chaos_naf.runs import cli

#: Per map, a run of a few seconds (the Rössler map integrates a flow at every step).
TINY = {
    "gumowski-mira": ["-M", "2", "--steps-per-behaviour", "300", "--update-interval", "20", "--eval-starts", "2",
                      "--final-eval-starts", "3", "--observe-initial", "500", "--observe-steps", "2000"],
    "henon": ["-M", "2", "--steps-per-behaviour", "200", "--eval-starts", "2", "--final-eval-starts", "3"],
    "logistic": ["-M", "2", "--steps-per-behaviour", "200", "--eval-starts", "2", "--final-eval-starts", "3"],
    "rossler": ["-M", "2", "--steps-per-behaviour", "20", "--eval-starts", "1", "--final-eval-starts", "2"],
}


def _summary(folder):
    return json.loads((folder / "summary.json").read_text())


def _histories(folder) -> dict:
    with np.load(folder / "history.npz") as data:
        return {key: data[key] for key in data.files}


def _assert_bitwise_equal(first: dict, second: dict) -> None:
    assert sorted(first) == sorted(second)
    for key in first:
        assert first[key].dtype == second[key].dtype and first[key].shape == second[key].shape, key
        assert first[key].tobytes() == second[key].tobytes(), key


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """One tiny run of two learners per map, through the command line."""
    folders = {}
    for name, flags in TINY.items():
        out = tmp_path_factory.mktemp(name) / "run"
        assert cli.main(["train", "--system", name, "-E", "2", "--seed", "3", "--quiet", *flags, "--out", str(out)]) == 0
        folders[name] = out
    return folders


def test_the_registry_has_every_map(capsys):
    assert list(registry.SYSTEMS) == ["gumowski-mira", "henon", "logistic", "rossler"]
    parser = cli.build_parser()
    for name in registry.SYSTEMS:
        assert parser.parse_args(["train", "--system", name, "--out", "x"]).system == name
    assert cli.main(["train", "--system", "lorenz", "--out", "x"]) == 2
    assert "rossler" in capsys.readouterr().err


@pytest.mark.parametrize("name", list(TINY))
def test_train_on_every_map_records_the_system_and_its_settings(runs, name):
    out, spec = runs[name], registry.SYSTEMS[name]
    summary = _summary(out)
    config = Config.from_dict(summary["config"])
    rescaled = spec.units == "D"
    assert summary["system"]["name"] == spec.system_name + ("-rescaled" if rescaled else "")
    assert summary["seeds"] == [3, 4] and config.behaviours == 2
    # the book's settings of the map, unless a flag changed them (in the learner's units)
    half_width = spec.settings.get("region_half_width", Config.region_half_width)
    assert config.region_half_width == (1.0 if rescaled else half_width)
    for key in ("update_interval", "observe_initial", "start_burn_in"):
        if key in spec.settings and f"--{key.replace('_', '-')}" not in TINY[name]:
            assert getattr(config, key) == spec.settings[key], key
    system = registry.system_from_record(summary["system"])
    assert system.parameters() == summary["system"]["parameters"]
    assert isinstance(system, Rescaled) == rescaled
    assert sorted(os.listdir(out)) == ["controllers", "history.npz", "progress.csv", "summary.json"]
    assert not (out.parent / "run.progress.csv").exists()


@pytest.mark.parametrize("name", list(TINY))
def test_evaluate_works_for_every_map(runs, name, capsys):
    capsys.readouterr()
    assert cli.main(["evaluate", str(runs[name]), "--starts", "3", "--steps", "30", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert len(data["learners"]) == 2 and data["steps"] == 30
    assert all(0.0 <= row["capture_fraction"] <= 1.0 for row in data["learners"])
    assert cli.main(["evaluate", str(runs[name]), "--starts", "2", "--steps", "10"]) == 0
    assert "mean" in capsys.readouterr().out


@pytest.mark.parametrize("name", ["gumowski-mira", "henon"])
def test_config_repeats_a_recorded_run_bit_for_bit(runs, name, tmp_path):
    again = tmp_path / "again"
    assert cli.main(["train", "--config", str(runs[name] / "summary.json"), "--quiet", "--out", str(again)]) == 0
    _assert_bitwise_equal(_histories(runs[name]), _histories(again))
    first, second = _summary(runs[name]), _summary(again)
    assert first["config"] == second["config"] and first["seeds"] == second["seeds"]
    assert first["system"] == second["system"]
    assert [r["capture_fraction"] for r in first["learners"]] == [r["capture_fraction"] for r in second["learners"]]


def test_config_takes_a_folder_and_flags_override(runs, tmp_path):
    recorded = runs["gumowski-mira"]
    shorter = tmp_path / "shorter"
    assert cli.main(["train", "--config", str(recorded), "-M", "1", "-E", "1", "--quiet", "--out", str(shorter)]) == 0
    summary = _summary(shorter)
    assert summary["config"]["behaviours"] == 1 and summary["seeds"] == [3]     # -E 1 from the recorded S
    first, second = _histories(recorded), _histories(shorter)
    for key in first:   # behaviour 1 of learner 3 does not depend on M or on the other learners
        assert first[key][:1, :1].tobytes() == second[key].tobytes(), key


@pytest.mark.parametrize("flags, mentions", [
    (["--method", "bias-removal"], "--method"),
    (["--system", "henon"], "--system"),
    (["--units", "D"], "--units"),
])
def test_config_refuses_to_change_what_the_run_is(runs, tmp_path, capsys, flags, mentions):
    assert cli.main(["train", "--config", str(runs["gumowski-mira"]), *flags, "--out", str(tmp_path / "x")]) == 2
    line = capsys.readouterr().err.strip()
    assert line.startswith("chaos-naf: error: ") and mentions in line
    assert not (tmp_path / "x").exists()


def test_config_refuses_what_is_not_a_summary(tmp_path, capsys):
    other = tmp_path / "notes.json"
    other.write_text("{}")
    assert cli.main(["train", "--config", str(other), "--out", str(tmp_path / "x")]) == 2
    assert "summary.json" in capsys.readouterr().err
    assert cli.main(["train", "--config", str(tmp_path), "--out", str(tmp_path / "x")]) == 2
    assert "summary.json" in capsys.readouterr().err


def test_units_d_is_chapter_8s_construction():
    """--system henon builds the config and the rescaled plant as chapter 8's ``config_for(method,
    spec, "D")`` does (so 20 learners there are the book's run)."""
    for method in ("paper", "bias-removal"):
        plant_config = registry.default_config("henon", method)
        config, task = registry.build_task("henon", plant_config)
        spec = registry.SYSTEMS["henon"]
        eps = Config().eps
        estimate = estimate_fixed_points(spec.build(), n_initial=500, n_steps=500, eps=eps, seed=0,
                                         init_low=(-0.3, -0.1), init_high=(0.3, 0.1))
        scaled = Rescaled(spec.build(), estimate.fixed_point, 0.2)
        probes = dict(probe_steps=1000) if method == "bias-removal" else {}
        book = Config.for_method(method, behaviours=8, steps_per_behaviour=1500, update_interval=15,
                                 observe_initial=500, observe_steps=500, **probes,
                                 init_low=tuple(scaled.from_plant((-0.3, -0.1)).tolist()),
                                 init_high=tuple(scaled.from_plant((0.3, 0.1)).tolist()),
                                 region_half_width=1.0, eps=eps / 0.2)
        assert config == book
        assert task.system.parameters() == scaled.parameters()


def test_units_own_trains_the_plant_as_it_is(tmp_path):
    out = tmp_path / "own"
    assert cli.main(["train", "--system", "logistic", "--units", "own", "--quiet", *TINY["logistic"],
                     "--out", str(out)]) == 0
    summary = _summary(out)
    assert summary["system"]["name"] == "logistic"
    assert summary["config"]["region_half_width"] == 0.05 and summary["config"]["init_low"] == [0.1]
