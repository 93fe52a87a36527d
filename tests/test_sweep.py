"""chaos-naf sweep: a grid of Config fields trained as chaos-naf train trains, its table, resume,
one-line refusals, and the same sweep on local processes and on a local Ray instance."""
from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import pytest

from chaos_naf.runs import cli, sweep

#: Region estimation and training small enough for tests (about a second a point).
TINY = ["-E", "2", "-M", "2", "--seed", "5", "--steps-per-behaviour", "300", "--update-interval", "20",
        "--eval-starts", "2", "--observe-initial", "500", "--observe-steps", "2000", "--quiet"]
#: Two points that differ in a setting the table shows (the capture share's interval over 3 or 4 starts each).
GRID = ["--grid", "ou_sigma=0.5", "--grid", "final_eval_starts=3,4"]
NAMES = ["ou_sigma=0.5,final_eval_starts=3", "ou_sigma=0.5,final_eval_starts=4"]


def _error_line(capsys) -> str:
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("chaos-naf: error: ") and "Traceback" not in captured.err
    return lines[0]


def _same_run(a: Path, b: Path) -> None:
    """Two run folders hold the same run, bit for bit but the wall times."""
    summary_a, summary_b = (json.loads((folder / "summary.json").read_text()) for folder in (a, b))
    assert summary_a["files"] == summary_b["files"]
    for name in summary_a["files"]:
        if name.endswith((".npz", ".pt")):
            assert (a / name).read_bytes() == (b / name).read_bytes(), name
    summary_a.pop("wall_time_s"), summary_b.pop("wall_time_s")
    assert summary_a == summary_b

    def without_elapsed(folder):
        rows = list(csv.reader((folder / "progress.csv").read_text().splitlines()))
        return [row[:-1] for row in rows]       # elapsed_s, the last column

    assert without_elapsed(a) == without_elapsed(b)


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "grid"
    assert cli.main(["sweep", *GRID, *TINY, "--out", str(out)]) == 0
    return out


def test_points_are_the_runs_of_train(swept, tmp_path):
    assert sorted(p.name for p in swept.iterdir()) == sorted([*(f"point-{n}" for n in NAMES), *sweep.SWEEP_FILES])
    out = tmp_path / "train"
    assert cli.main(["train", *TINY, "--sigma", "0.5", "--final-eval-starts", "4", "--out", str(out)]) == 0
    _same_run(swept / f"point-{NAMES[1]}", out)


def test_table(swept, capsys):
    data = json.loads((swept / "sweep.json").read_text())
    assert data["format"] == sweep.SWEEP_FORMAT and data["seeds"] == [5, 6] and data["n_points"] == 2
    assert data["grid"] == {"ou_sigma": [0.5], "final_eval_starts": [3, 4]} and data["method"] == "paper"
    for row, name, starts in zip(data["points"], NAMES, (3, 4)):
        summary = json.loads((swept / row["folder"] / "summary.json").read_text())
        assert row["name"] == name and row["values"] == {"ou_sigma": 0.5, "final_eval_starts": starts}
        assert row["learners"] == 2 and row["mean"] == summary["mean"] and row["ci99"] == summary["ci99"]
        share, (low, high) = row["capture"]["share"], row["capture"]["wilson99"]
        assert share == summary["mean"]["capture_fraction"] and 0 <= low <= share <= high <= 1
    first, second = (row["capture"]["wilson99"] for row in data["points"])
    assert first != second       # Wilson's interval over 2 x 3 and 2 x 4 learner-start pairs
    rows = list(csv.DictReader((swept / "sweep.csv").read_text().splitlines()))
    assert [row["point"] for row in rows] == NAMES and [row["final_eval_starts"] for row in rows] == ["3", "4"]
    assert float(rows[0]["capture_fraction_ci99_high"]) == pytest.approx(first[1])
    markdown = (swept / "sweep.md").read_text()
    assert "capture share [99 % Wilson]" in markdown and markdown.count("\n| 0.5 |") == 2


def test_resume(swept, capsys):
    folders = {name: os.stat(swept / f"point-{name}").st_ino for name in NAMES}
    before = json.loads((swept / "sweep.json").read_text())
    assert cli.main(["sweep", *GRID, *TINY, "--out", str(swept)]) == 0
    assert "2 read from their folders" in capsys.readouterr().out
    assert {name: os.stat(swept / f"point-{name}").st_ino for name in NAMES} == folders     # not trained again
    after = json.loads((swept / "sweep.json").read_text())
    assert [row["mean"] for row in after["points"]] == [row["mean"] for row in before["points"]]
    assert all(row["resumed"] for row in after["points"])


def test_missing_point_is_trained(tmp_path, capsys):
    out = tmp_path / "grid"
    assert cli.main(["sweep", "--grid", "final_eval_starts=3", *TINY, "--out", str(out)]) == 0
    kept = os.stat(out / "point-final_eval_starts=3").st_ino
    assert cli.main(["sweep", "--grid", "final_eval_starts=3,4", *TINY, "--out", str(out)]) == 0
    assert "1 read from their folders" in capsys.readouterr().out
    assert os.stat(out / "point-final_eval_starts=3").st_ino == kept
    assert (out / "point-final_eval_starts=4" / "summary.json").is_file()
    # the same point with other seeds is a run of other settings: refused, then trained again with --overwrite
    assert cli.main(["sweep", "--grid", "final_eval_starts=3", *TINY, "-S", "7", "--out", str(out)]) == 2
    assert "seeds" in _error_line(capsys) and os.stat(out / "point-final_eval_starts=3").st_ino == kept
    assert cli.main(["sweep", "--grid", "final_eval_starts=3", *TINY, "-S", "7", "--out", str(out),
                     "--overwrite"]) == 0
    assert json.loads((out / "point-final_eval_starts=3" / "summary.json").read_text())["seeds"] == [7, 8]


@pytest.mark.parametrize("argv, words", [
    (["--grid", "no_such_field=1"], ["no_such_field", "ou_sigma", "batch_size"]),
    (["--grid", "batch_size=32,0"], ["batch_size=0", "integer >= 1"]),
    (["--grid", "gamma=0.9,2"], ["gamma=2.0", "gamma must be a number in [0, 1)"]),
    (["--grid", "engine=fast"], ["engine=fast", "compiled, reference"]),
    ([], ["--grid FIELD=V1,V2"]),
    (["--grid", "ou_sigma="], ["ou_sigma", "comma-separated"]),
    (["--grid", "ou_sigma"], ["FIELD=V1,V2"]),
    (["--grid", "ou_sigma=0.2,0.2"], ["ou_sigma=0.2", "twice"]),
    (["--grid", "ou_sigma=0.2", "--grid", "ou_sigma=0.5"], ["ou_sigma", "twice"]),
    (["--grid", "ou_sigma=0.2", "--sigma", "0.3"], ["--sigma", "--grid ou_sigma"]),
    (["--grid", "behaviours=1,2", "-M", "3"], ["--behaviours", "--grid behaviours"]),
])
def test_bad_input_is_one_line_before_any_work(tmp_path, capsys, argv, words):
    out = tmp_path / "grid"
    assert cli.main(["sweep", *argv, *TINY, "--out", str(out)]) == 2
    line = _error_line(capsys)
    assert all(word in line for word in words), line
    assert not os.path.lexists(out)


def test_folder_that_is_no_sweep_is_refused(tmp_path, capsys):
    out = tmp_path / "grid"
    out.mkdir()
    (out / "notes.txt").write_text("mine\n")
    assert cli.main(["sweep", "--grid", "ou_sigma=0.2", *TINY, "--out", str(out)]) == 2
    assert "notes.txt" in _error_line(capsys)
    assert sorted(os.listdir(out)) == ["notes.txt"]
    (out / "notes.txt").unlink()
    (out / "point-ou_sigma=0.2").mkdir()
    (out / "point-ou_sigma=0.2" / "half.txt").write_text("x\n")     # a point folder that holds no run
    assert cli.main(["sweep", "--grid", "ou_sigma=0.2", *TINY, "--out", str(out), "--overwrite"]) == 2
    assert "point ou_sigma=0.2" in _error_line(capsys)


def test_a_table_the_user_wrote_is_never_replaced(tmp_path, capsys):
    out = tmp_path / "grid"
    out.mkdir()
    (out / "sweep.csv").write_text("my own numbers\n")          # no sweep.json a sweep wrote beside it
    assert cli.main(["sweep", "--grid", "ou_sigma=0.2", *TINY, "--out", str(out)]) == 2
    assert "sweep.csv" in _error_line(capsys)
    assert sorted(os.listdir(out)) == ["sweep.csv"] and (out / "sweep.csv").read_text() == "my own numbers\n"


def test_ray_address_without_ray_is_refused(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(sweep, "ray_missing", lambda: "No module named 'ray'")
    out = tmp_path / "grid"
    assert cli.main(["sweep", "--grid", "no_such_field=1", "--ray-address", "local", "--out", str(out)]) == 2
    line = _error_line(capsys)
    assert "--ray-address needs the ray package" in line and "chaos_naf[ray]" in line
    assert not os.path.lexists(out)


def test_python_function_checks_every_point_first(tmp_path):
    from chaos_naf.ours.methods import Config

    config = Config.for_method("paper", behaviours=1, steps_per_behaviour=50)
    points = [sweep.SweepPoint("a", {}, config), sweep.SweepPoint("a", {}, config)]
    with pytest.raises(sweep.RunFolderError, match="more than once"):
        sweep.run_sweep(points, [0], tmp_path / "out")
    with pytest.raises(sweep.RunFolderError, match="cannot name a folder"):
        sweep.run_sweep([sweep.SweepPoint("a/b", {}, config)], [0], tmp_path / "out")
    with pytest.raises(sweep.RunFolderError, match="at least one point"):
        sweep.run_sweep([], [0], tmp_path / "out")
    assert not os.path.lexists(tmp_path / "out")


def test_local_processes_give_the_same_points(swept, tmp_path):
    out = tmp_path / "grid"
    assert cli.main(["sweep", *GRID, *TINY, "--workers", "2", "--out", str(out)]) == 0
    for name in NAMES:
        _same_run(out / f"point-{name}", swept / f"point-{name}")


def test_local_ray_instance_gives_the_same_points(swept, tmp_path):
    ray = pytest.importorskip("ray")
    try:
        ray.init(num_cpus=2, include_dashboard=False)
    except Exception as error:   # Ray waits 30 s for its raylet: a machine loaded that much cannot run it
        ray.shutdown()
        pytest.skip(f"a local Ray instance did not start: {error}")
    out = tmp_path / "grid"
    try:     # the sweep's tasks on the instance this process has started
        assert cli.main(["sweep", *GRID, *TINY, "--ray-address", "local", "--out", str(out)]) == 0
    finally:
        ray.shutdown()
    for name in NAMES:
        _same_run(out / f"point-{name}", swept / f"point-{name}")
    table = json.loads((out / "sweep.json").read_text())
    assert [row["mean"] for row in table["points"]] == [
        row["mean"] for row in json.loads((swept / "sweep.json").read_text())["points"]]


def test_ablation_script_is_a_sweep(tmp_path, monkeypatch):
    """experiments/ablations.py: its variants as sweep points, the rows from their run folders."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "experiments" / "ablations.py"
    spec = importlib.util.spec_from_file_location("ablations_script", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    names = ["paper", "sigma 0.5 + clip", "... + float64 probes and certified self-check (= bias-removal)"]
    points = script.variant_points(names, 2)
    assert [p.name for p in points] == ["paper", "sigma-0.5-+-clip",
                                        "+-float64-probes-and-certified-self-check-=-bias-removal"]
    assert len({p.name for p in points}) == len(names) and all(p.values["variant"] in names for p in points)
    tiny = dict(steps_per_behaviour=300, update_interval=20, eval_starts=2, final_eval_starts=3,
                observe_initial=500, observe_steps=2000)
    monkeypatch.setattr(script, "ablation_config", lambda name, M: script.ABLATIONS[name](M).replace(**tiny))
    rows = script.run_variants(["paper", "sigma 0.5"], 2, 1, str(tmp_path / "abl"))
    assert set(rows) == {"paper", "sigma 0.5"}
    for row in rows.values():
        assert {"policy capture", "capture", "precise", "precise from x0", "exact", "exact from x0",
                "wall_time_s"} <= set(row)
        share, low, high = row["capture"]
        assert 0 <= low <= share <= high <= 1
    assert (tmp_path / "abl" / "point-sigma-0.5" / "summary.json").is_file()
    assert (tmp_path / "abl" / "sweep.md").is_file()
