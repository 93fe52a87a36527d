"""Fault injection: what a hostile user, a crash or a scheduler does to the cache, the run folder,
the command line and the public API, and what must hold afterwards (nothing stale, nothing lost,
one-line errors before any long work).

Kinds: damaged files (cache entries, controller files, summaries), signals at each stage
(importing, estimating, training, writing, publishing; Ctrl-C, and SIGTERM as a batch scheduler
sends it), hostile paths (--out, controller paths of evaluate), links and files beside and inside
DIR (what --overwrite may replace), runs that meet (the lock), outputs that are closed or full, a
disk that fills, an evaluation process that dies, a run folder that contradicts itself, cache
entries that are not regular files, names no filesystem holds, and hostile numbers and sizes
(Config fields, learner counts, shapes, work that would not end).
"""
from __future__ import annotations

import contextlib
import errno
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

import chaos_naf.ours.methods as methods_module
import chaos_naf.runs.cache as cache_module
import chaos_naf.runs.store as store_module
from chaos_naf.ours.maps import Henon, Rescaled
from chaos_naf.ours.methods import Config
from chaos_naf.paper.config import AlgorithmConfig, ConfigError
from chaos_naf.paper.controller import Controller, ControllerFileError
from chaos_naf.base.files import host_name, usual_mode, write_atomically
from chaos_naf.paper.region import BoxRegion
from chaos_naf.paper.systems import ControlledMap, GumowskiMira
from chaos_naf.runs import cli
from chaos_naf.runs.cache import CacheWarning, cache_key, cached_train
from chaos_naf.runs.publishing import RunFolderError, check_out_dir, foreign_content, recorded_files
from chaos_naf.runs.run_folder import path_inside, write_run

from conftest import TINY

SMALL_REGION = ["--observe-initial", "500", "--observe-steps", "2000"]
TINY_TRAIN = ["-E", "2", "-M", "1", "--seed", "5", "--steps-per-behaviour", "200", "--update-interval", "20",
              "--eval-starts", "2", "--final-eval-starts", "2", "--quiet", *SMALL_REGION]

#: A PID no process has: above every Linux pid_max.
DEAD_PID = 2 ** 22 + 12345


def _error_line(capsys) -> str:
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("chaos-naf: error: "), captured.err
    assert "Traceback" not in captured.err
    return lines[0]


@pytest.fixture
def no_training(monkeypatch):
    """Fail the test if anything is trained (a bad input must be refused before)."""
    def refuse(*args, **kwargs):
        raise AssertionError("training started although the input is bad")
    monkeypatch.setattr(methods_module, "train", refuse)
    monkeypatch.setattr(cache_module, "train_in_parallel", refuse)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "run"
    assert cli.main(["train", *TINY_TRAIN, "--out", str(out)]) == 0
    return out


def _copy_run(run_dir, tmp_path) -> Path:
    copy = tmp_path / "copy"
    shutil.copytree(run_dir, copy)
    return copy


def _debris(folder: Path) -> list[str]:
    """Temporary siblings, files and locks left in ``folder``."""
    return sorted(p.name for p in folder.iterdir()
                  if ".tmp" in p.name or ".old-" in p.name or ".probe-" in p.name or p.name.endswith(".lock"))


def _kept_logs(folder: Path) -> list[Path]:
    """The progress logs that runs which ended before they were written kept beside their DIR."""
    return sorted(p for p in folder.iterdir() if ".progress-" in p.name and p.name.endswith(".csv"))


def _snapshot(folder: Path) -> dict:
    """Everything under ``folder``: path -> the bytes of a file, the target of a link, or 'folder'."""
    found = {}
    for path in sorted(folder.rglob("*")):
        relative = str(path.relative_to(folder))
        found[relative] = (f"link to {os.readlink(path)}" if path.is_symlink() else "folder" if path.is_dir()
                           else path.read_bytes())
    return found


def _python_command(*argv: str) -> list[str]:
    return [sys.executable, "-m", "chaos_naf", *argv]


REPOSITORY = Path(__file__).resolve().parent.parent


# ==================================================================================== the cache
class _Plant(ControlledMap):
    """A map whose gain is an attribute that parameters() does not report."""

    state_dim, input_dim, name = 2, 1, "plant"

    def __init__(self, gain):
        self.gain = gain
        self.inner = GumowskiMira()

    def _step(self, x, u):
        return self.inner._step(x, u * self.gain)


def _define(source: str, name: str):
    """A class defined the way a notebook cell defines one: no module file behind it."""
    namespace = {"ControlledMap": ControlledMap, "GumowskiMira": GumowskiMira, "__name__": "__main__"}
    exec(compile(textwrap.dedent(source), "<cell>", "exec"), namespace)
    return namespace[name]


CELL = """
class Cell(ControlledMap):
    state_dim, input_dim, name = 2, 1, "cell"
    def _step(self, x, u):
        return GumowskiMira()._step(x, u * {gain})
"""


def test_cache_key_follows_the_systems_code_and_state_wherever_it_is_defined(tiny_config):
    key = lambda system: cache_key(tiny_config, [0], system)  # noqa: E731
    assert key(_Plant(1.0)) != key(_Plant(0.0))                       # state parameters() does not report
    one, zero = _define(CELL.format(gain=1.0), "Cell"), _define(CELL.format(gain=0.0), "Cell")
    assert key(one()) != key(zero())                                  # the code of a class of a notebook cell
    assert key(one()) == key(_define(CELL.format(gain=1.0), "Cell")())  # the same code, the same key
    assert key(Rescaled(one(), [0.0, 0.0], 1.0)) != key(Rescaled(zero(), [0.0, 0.0], 1.0))   # the wrapped plant
    assert key(Rescaled(Henon(), [0.6, 0.2], 0.1)) != key(Rescaled(Henon(b=0.29), [0.6, 0.2], 0.1))


def test_cache_key_follows_globals_the_code_reads_and_the_libraries(tiny_config, monkeypatch):
    Reader = _define("""
GAIN = 1.0
class Reader(ControlledMap):
    state_dim, input_dim, name = 2, 1, "reader"
    def _step(self, x, u):
        return GumowskiMira()._step(x, u * GAIN)
""", "Reader")
    before = cache_key(tiny_config, [0], Reader())
    Reader._step.__globals__["GAIN"] = 0.0
    assert cache_key(tiny_config, [0], Reader()) != before
    plain = cache_key(tiny_config, [0])
    for library in ("scipy", "numpy", "torch", "python"):
        monkeypatch.setitem(store_module.VERSIONS, library, "0.0-other")
        assert cache_key(tiny_config, [0]) != plain, library
        monkeypatch.undo()


def test_a_changed_gain_is_never_served_from_the_cache(tiny_config, tmp_path):
    """A plant whose gain changes (gain 1, then gain 0, same class, same parameters()) is never served
    the other gain's entry."""
    first = cached_train(tiny_config, [0], tmp_path, progress=False, system=_Plant(1.0))
    second = cached_train(tiny_config, [0], tmp_path, progress=False, system=_Plant(0.0))
    assert len(list(tmp_path.glob("train-*.npz"))) == 2
    assert second.task.system.gain == 0.0 and first.task.system.gain == 1.0
    again = cached_train(tiny_config, [0], tmp_path, progress=False, system=_Plant(0.0))
    assert again.wall_time_s == second.wall_time_s      # read from its own entry


def test_a_system_that_cannot_be_described_is_trained_without_the_cache(tiny_config, tmp_path):
    system = _Plant(1.0)
    system.lock = threading.Lock()
    with pytest.warns(CacheWarning, match="cannot be part of a cache key"):
        result = cached_train(tiny_config, [0], tmp_path, progress=False, system=system)
    assert result.task.system is system
    assert list(tmp_path.glob("train-*.npz")) == []


def _entry(tmp_path) -> Path:
    (path,) = tmp_path.glob("train-*.npz")
    return path


def _rewrite(path: Path, change) -> None:
    """Rewrite an entry with ``change(arrays, meta)`` applied and a consistent manifest."""
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    meta = json.loads(str(arrays.pop("meta")))
    change(arrays, meta)
    meta["arrays"] = store_module.manifest(arrays)
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez(path, **arrays)


def _nan_weights(arrays, meta):
    arrays["param/0"] = np.full_like(arrays["param/0"], np.nan)


def _wrong_shape(arrays, meta):
    arrays["param/2"] = arrays["param/2"][:, :3]


def _other_seeds(arrays, meta):
    meta["seeds"] = [9]


def _no_history(arrays, meta):
    del arrays["history/learning_curve"]


def _nan_region(arrays, meta):
    meta["region"]["center"] = [float("nan"), 0.0]


DAMAGE = {
    "empty": lambda path: path.write_bytes(b""),
    "truncated": lambda path: path.write_bytes(path.read_bytes()[: path.stat().st_size // 2]),
    "random bytes": lambda path: path.write_bytes(os.urandom(3000)),
    "a pickle": lambda path: path.write_bytes(b"\x80\x04\x95" + os.urandom(200)),
    "a foreign npz": lambda path: np.savez(path, x=np.zeros(3)),
    "a flipped bit": lambda path: path.write_bytes(
        (lambda b: b[:1500] + bytes([b[1500] ^ 0x10]) + b[1501:])(path.read_bytes())),
    "a folder": lambda path: (path.unlink(), path.mkdir()),
    "NaN weights": lambda path: _rewrite(path, _nan_weights),
    "wrong shapes": lambda path: _rewrite(path, _wrong_shape),
    "other seeds": lambda path: _rewrite(path, _other_seeds),
    "a missing record": lambda path: _rewrite(path, _no_history),
    "a NaN region": lambda path: _rewrite(path, _nan_region),
    "another key's entry": lambda path: _rewrite(path, lambda arrays, meta: meta.update(key="0" * 24)),
}


@pytest.mark.parametrize("damage", list(DAMAGE))
def test_a_damaged_cache_entry_is_computed_again(damage, tiny_config, tmp_path):
    first = cached_train(tiny_config, [0, 1], tmp_path, progress=False)
    path = _entry(tmp_path)
    DAMAGE[damage](path)
    if path.is_dir():
        path.rmdir()   # a folder in the entry's place is not a cache entry: it is computed and written anew
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        again = cached_train(tiny_config, [0, 1], tmp_path, progress=False)
    messages = [str(w.message) for w in caught if issubclass(w.category, CacheWarning)]
    assert len(messages) <= 1 and all("\n" not in m for m in messages)
    assert messages or damage == "a folder"
    for a, b in zip(first.network.params, again.network.params):
        np.testing.assert_array_equal(a.detach().numpy(), b.detach().numpy())
    with warnings.catch_warnings():
        warnings.simplefilter("error")   # the replaced entry is whole: read without a warning
        cached_train(tiny_config, [0, 1], tmp_path, progress=False)
    assert [p.name for p in tmp_path.iterdir()] == [path.name]


def test_cache_entries_have_the_usual_mode_and_stale_temporaries_go(tiny_config, tmp_path):
    cached_train(tiny_config, [0], tmp_path, progress=False)
    path = _entry(tmp_path)
    assert path.stat().st_mode & 0o777 == usual_mode()
    host = host_name()
    stale = tmp_path / f".{path.name}.{host}-{DEAD_PID}-0123abcd.npz.tmp"
    live = tmp_path / f".{path.name}.{host}-{os.getppid()}-0123abcd.npz.tmp"   # a running process's
    stale.write_bytes(b"half")
    live.write_bytes(b"half")
    cached_train(tiny_config, [0], tmp_path, progress=False)
    assert not stale.exists() and live.exists()


@pytest.mark.parametrize("changes, mentions", [
    ({"seeds": [0, 0]}, "distinct"), ({"seeds": [True]}, "seed"), ({"seeds": [1.5]}, "seed"),
    ({"seeds": [-1]}, "seed"), ({"seeds": 3}, "seeds"), ({"seeds": "01"}, "seeds"), ({"seeds": []}, "seed"),
    ({"seeds": [np.int64(2)]}, None), ({"config": AlgorithmConfig()}, "chaos_naf.Config"),
    ({"system": "henon"}, "ControlledMap"), ({"progress": "no"}, "progress"), ({"cache_dir": 5}, "cache_dir"),
    ({"cache_dir": ""}, "cache_dir"), ({"seeds": list(range(10 ** 6))}, "memory"),
    ({"system": Henon(), "config": Config(**TINY, init_low=(-1.0,), init_high=(1.0,))}, "init_low"),
])
def test_cached_train_refuses_bad_arguments_before_any_work(changes, mentions, tiny_config, tmp_path, no_training):
    arguments = {"config": tiny_config, "seeds": [0], "cache_dir": tmp_path / "cache", "progress": False, **changes}
    if mentions is None:   # numpy integers are integers: this one is good, and reaches training
        with pytest.raises(AssertionError, match="training started"):
            cached_train(**arguments)
        return
    with pytest.raises(ValueError, match=mentions) as info:
        cached_train(**arguments)
    assert "\n" not in str(info.value)
    assert not (tmp_path / "cache").exists()


def test_cached_train_refuses_a_cache_dir_it_cannot_write(tiny_config, tmp_path, no_training):
    (tmp_path / "file").write_text("x")
    for bad in (tmp_path / "file", tmp_path / "file" / "below", Path("/proc/chaos_naf_cache")):
        with pytest.raises(ValueError, match="cache_dir"):
            cached_train(tiny_config, [0], bad, progress=False)


def test_a_damaged_relearning_entry_is_computed_again(tiny_config, tmp_path):
    from chaos_naf.runs.cache import cached_relearn

    result = _tiny_result(tiny_config)
    plant = GumowskiMira(b=0.009)
    first = cached_relearn(result, [0], plant, 1, seed_offset=7, cache_dir=tmp_path)
    (path,) = tmp_path.glob("relearn-*.npz")
    assert path.stat().st_mode & 0o777 == usual_mode()
    other = cached_relearn(result, [0], GumowskiMira(b=0.0095), 1, seed_offset=7, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("relearn-*.npz"))) == 2 and other[0].region != first[0].region
    path.write_bytes(path.read_bytes()[:100])
    with pytest.warns(CacheWarning, match="damaged"):
        again = cached_relearn(result, [0], plant, 1, seed_offset=7, cache_dir=tmp_path)
    assert [stage.region for stage in again] == [stage.region for stage in first]
    for a, b in zip(first[-1].controllers[0].params, again[-1].controllers[0].params):
        np.testing.assert_array_equal(a, b)


# ================================================================================== the --out folder
def _out_cases(tmp_path: Path) -> dict:
    (tmp_path / "file").write_text("x")
    os.mkfifo(tmp_path / "fifo")
    (tmp_path / "target").mkdir()
    os.symlink(tmp_path / "target", tmp_path / "link")
    os.symlink(tmp_path / "nowhere", tmp_path / "dangling")
    package = Path(cli.__file__).resolve().parent.parent
    return {
        "": "working folder", " ": "must name a folder", ".": "working folder", "..": "folder above",
        "sub/..": "folder above", str(tmp_path / "target" / ".."): "folder above",
        str(Path.cwd()): "working folder", "/": "working folder",
        str(package): "package", str(package / "paper"): "package", str(package / "new_run"): "package",
        str(package.parent): "package", str(Path.home()): "home",
        str(tmp_path / "file"): "is a file", str(tmp_path / "fifo"): "named pipe", "/dev/null": "device",
        str(tmp_path / "file" / "below"): "not a folder", str(tmp_path / "link"): "symbolic link",
        str(tmp_path / "dangling"): "symbolic link", "/proc/chaos_naf_run": "cannot write",
        "/sys/chaos_naf_run": "cannot write", "x" * 200: "too long",
    }


def test_every_bad_out_is_refused_before_training(tmp_path, monkeypatch, capsys, no_training):
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    for out, mentions in _out_cases(tmp_path).items():
        before = sorted(os.listdir(tmp_path))
        assert cli.main(["train", *TINY_TRAIN, "--out", out]) == 2, out
        line = _error_line(capsys)
        assert mentions in line, (out, line)
        assert sorted(os.listdir(tmp_path)) == before and os.listdir(work) == [], out


def test_the_write_probe_is_real_whatever_os_access_says(tmp_path, monkeypatch, capsys, no_training):
    monkeypatch.setattr(os, "access", lambda *args, **kwargs: True)
    real_mkdir = os.mkdir

    def read_only(path, *args, **kwargs):
        if Path(path).parent == tmp_path:
            raise PermissionError(13, "Permission denied")
        return real_mkdir(path, *args, **kwargs)

    monkeypatch.setattr(os, "mkdir", read_only)
    assert cli.main(["train", *TINY_TRAIN, "--out", str(tmp_path / "run")]) == 2
    assert "cannot write a run" in _error_line(capsys)
    assert os.listdir(tmp_path) == []


def test_a_mount_point_and_a_tree_of_folders_are_not_replaced(tmp_path, capsys, no_training):
    assert cli.main(["train", *TINY_TRAIN, "--out", "/proc", "--overwrite"]) == 2
    assert "mount point" in _error_line(capsys)
    tree = tmp_path / "documents"
    (tree / "letters").mkdir(parents=True)
    assert cli.main(["train", *TINY_TRAIN, "--out", str(tree), "--overwrite"]) == 2
    assert "letters" in _error_line(capsys)
    assert (tree / "letters").is_dir()


def test_run_folders_have_the_usual_modes(run_dir):
    for path in [run_dir, *run_dir.rglob("*")]:
        expected = usual_mode(0o777) if path.is_dir() else usual_mode()
        assert path.stat().st_mode & 0o777 == expected, path


def test_stale_temporaries_of_killed_runs_of_the_same_target_are_removed(tmp_path):
    host = host_name()
    out = tmp_path / "run"
    stale_tmp = tmp_path / f".run.tmp-{host}-{DEAD_PID}-0123abcd"
    stale_probe = tmp_path / f".run.probe-{host}-{DEAD_PID}-0123abcd"
    old = tmp_path / f".run.old-{host}-{DEAD_PID}-0123abcd"     # killed between the two renames
    live = tmp_path / f".run.tmp-{host}-{os.getppid()}-0123abcd"  # a run still going
    other_host = tmp_path / f".run.tmp-elsewhere-{DEAD_PID}-0123abcd"
    other_target = tmp_path / f".runs.tmp-{host}-{DEAD_PID}-0123abcd"
    for folder in (stale_tmp, stale_probe, old, live, other_host, other_target):
        folder.mkdir()
    (old / "summary.json").write_text("{}")
    check_out_dir(out, overwrite=False)
    assert not stale_tmp.exists() and not stale_probe.exists() and not old.exists()
    assert (out / "summary.json").exists(), "the replaced run whose successor never arrived is restored"
    assert live.exists() and other_host.exists() and other_target.exists()


def _tiny_result(tiny_config):
    return methods_module.train(tiny_config, [0], progress=False)


def test_a_failed_publication_loses_neither_run(tiny_config, tmp_path, monkeypatch):
    result = _tiny_result(tiny_config)
    out = tmp_path / "run"
    write_run(result, out)
    old_summary = (out / "summary.json").read_text()
    real_rename = os.rename
    calls = []

    def second_fails(source, target):
        calls.append((source, target))
        if len(calls) == 2:
            raise OSError(5, "Input/output error")
        return real_rename(source, target)

    monkeypatch.setattr(os, "rename", second_fails)
    with pytest.raises(RunFolderError, match="kept in") as info:
        write_run(result, out)
    assert "\n" not in str(info.value)
    monkeypatch.undo()
    assert (out / "summary.json").read_text() == old_summary           # the old run is back
    kept = [p for p in tmp_path.iterdir() if ".unpublished-" in p.name]
    assert len(kept) == 1 and (kept[0] / "summary.json").exists()      # the finished run is kept, visible
    assert _debris(tmp_path) == []


@pytest.mark.parametrize("overwrite", [[], ["--overwrite"]])
def test_a_folder_that_appears_while_training_is_not_replaced(overwrite, tmp_path, monkeypatch, capsys):
    """Checked again when the run is moved in: with --overwrite too, a file no run wrote stays."""
    out = tmp_path / "run"
    real_train = methods_module.train

    def someone_else_writes(*args, **kwargs):
        out.mkdir()
        (out / "theirs.txt").write_text("theirs")
        return real_train(*args, **kwargs)

    monkeypatch.setattr(methods_module, "train", someone_else_writes)
    assert cli.main(["train", *TINY_TRAIN, *overwrite, "--out", str(out)]) == 2
    assert "kept in" in _error_line(capsys)
    assert os.listdir(out) == ["theirs.txt"]
    kept = [p for p in tmp_path.iterdir() if ".unpublished-" in p.name]
    assert len(kept) == 1 and (kept[0] / "summary.json").exists() and _debris(tmp_path) == []


def test_a_failing_first_rename_changes_nothing(tiny_config, tmp_path, monkeypatch):
    result = _tiny_result(tiny_config)
    out = tmp_path / "run"
    write_run(result, out)
    real_rename = os.rename

    def first_fails(source, target):
        if Path(source) == out:
            raise OSError(16, "Device or resource busy")
        return real_rename(source, target)

    monkeypatch.setattr(os, "rename", first_fails)
    with pytest.raises(RunFolderError):
        write_run(result, out)
    monkeypatch.undo()
    assert (out / "summary.json").exists() and _debris(tmp_path) == []


# ========================================================================= what a run owns, one at a time
def test_nothing_beside_dir_is_written_through_a_link_or_replaced(tmp_path, monkeypatch, capsys):
    """The progress log lives in the run's temporary folder: a link or a user's file named like
    the old log beside DIR, and the file the link points to, stay as they were."""
    monkeypatch.chdir(tmp_path)
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    os.symlink(victim, tmp_path / "run.progress.csv")
    (tmp_path / ".run.progress.csv").write_text("mine")
    before = _snapshot(tmp_path)
    assert cli.main(["train", *TINY_TRAIN, "--out", "run"]) == 0
    printed = capsys.readouterr().out.splitlines()[0].rsplit("progress: ", 1)[1]
    assert Path(printed).parent.name.startswith(".run.tmp-") and Path(printed).name == "progress.csv"
    assert {k: v for k, v in _snapshot(tmp_path).items() if not k.startswith("run/") and k != "run"} == before
    assert (tmp_path / "run" / "progress.csv").read_text().startswith("stage,behaviour,")


def test_the_summary_lists_every_file_of_the_run(run_dir):
    files = {str(p.relative_to(run_dir)) for p in run_dir.rglob("*") if not p.is_dir()}
    assert json.loads((run_dir / "summary.json").read_text())["files"] == sorted(files)
    assert recorded_files(run_dir) == files and foreign_content(run_dir) is None


def _add_notes(run):
    (run / "notes.txt").write_text("mine")


def _add_photos(run):
    (run / "controllers" / "photos").mkdir()
    (run / "controllers" / "photos" / "cat.jpg").write_bytes(b"\xff\xd8")


def _add_empty_folder(run):
    (run / "controllers" / "photos").mkdir()


def _add_hidden_file(run):
    (run / "controllers" / ".notes").write_text("mine")


def _link_a_controller(run):
    target = run.parent / "elsewhere.pt"
    (run / "controllers" / "learner_000.pt").rename(target)
    os.symlink(target, run / "controllers" / "learner_000.pt")


def _unlist_files(run):
    _write_summary(run, lambda s: s.pop("files"))


def _list_outside(run):
    _write_summary(run, lambda s: s["files"].append("../outside.txt"))


FOREIGN = {
    "an extra file": (_add_notes, "", "'notes.txt'"),
    "a folder in controllers": (_add_photos, "", "'controllers/photos'"),
    "an empty folder in controllers": (_add_empty_folder, "", "'controllers/photos'"),
    "a hidden file": (_add_hidden_file, "", "'controllers/.notes'"),
    "a link in place of a controller": (_link_a_controller, "", "'controllers/learner_000.pt'"),
    "the controllers of a run": (None, "controllers", "not a run folder"),
    "a summary that lists no files": (_unlist_files, "", "not a run folder"),
    "a summary that lists a path outside": (_list_outside, "", "not a run folder"),
}


@pytest.mark.parametrize("case", list(FOREIGN))
def test_overwrite_replaces_only_what_a_run_wrote(case, run_dir, tmp_path, capsys, no_training):
    change, below, mentions = FOREIGN[case]
    copy = _copy_run(run_dir, tmp_path)
    if change is not None:
        change(copy)
    before = _snapshot(tmp_path)
    assert cli.main(["train", *TINY_TRAIN, "--out", str(copy / below), "--overwrite"]) == 2
    line = _error_line(capsys)
    assert mentions in line and "--overwrite replaces only" in line, line
    assert _snapshot(tmp_path) == before


def _lock_of(host, pid) -> str:
    return json.dumps({"format": "chaos_naf.run_lock", "host": host, "pid": pid})


LOCKS = {
    "a live process of this host": (lambda tmp: _lock_of(host_name(), os.getppid()), f"process {os.getppid()}"),
    "a process of another host": (lambda tmp: _lock_of("elsewhere", DEAD_PID), "'elsewhere'"),
    "a user's file": (lambda tmp: "my notes\n", "not a lock"),
    "a symbolic link": (lambda tmp: tmp / "victim.txt", "symbolic link"),
    "a folder": (lambda tmp: None, "a folder"),
}


@pytest.mark.parametrize("case", list(LOCKS))
def test_a_second_run_into_the_same_dir_stops_at_once_naming_the_holder(case, tmp_path, capsys, no_training):
    """A lock beside DIR that is held, or is not a lock, stops a run before any work, changing nothing."""
    make, mentions = LOCKS[case]
    lock = tmp_path / ".run.lock"
    (tmp_path / "victim.txt").write_text("precious")
    content = make(tmp_path)
    if content is None:
        lock.mkdir()
    elif isinstance(content, Path):
        os.symlink(content, lock)
    else:
        lock.write_text(content)
    before = _snapshot(tmp_path)
    started = time.perf_counter()
    assert cli.main(["train", *TINY_TRAIN, "--out", str(tmp_path / "run")]) == 2
    assert mentions in _error_line(capsys)
    assert time.perf_counter() - started < 10
    assert _snapshot(tmp_path) == before


def test_a_stale_lock_of_a_dead_process_is_taken_over_and_removed_at_the_end(tmp_path):
    (tmp_path / ".run.lock").write_text(_lock_of(host_name(), DEAD_PID))
    assert cli.main(["train", *TINY_TRAIN, "--out", str(tmp_path / "run")]) == 0
    assert os.listdir(tmp_path) == ["run"]


def test_a_live_run_holds_its_lock_and_ctrl_c_keeps_only_its_progress_log(tmp_path, capsys):
    """A real run: its lock names it, a second run stops naming it, and Ctrl-C in the middle of the
    training ends it with 130 and one line naming the progress log, which alone is left."""
    out = tmp_path / "run"
    command = _python_command("train", "-E", "2", "-M", "5000", "--quiet", *SMALL_REGION,
                              "--steps-per-behaviour", "3000", "--out", str(out))
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPOSITORY)
    try:
        first = process.stdout.readline()
        assert first.startswith("training"), process.stderr.read()
        holder = json.loads((tmp_path / ".run.lock").read_text())
        assert (holder["host"], holder["pid"]) == (host_name(), process.pid)
        assert cli.main(["train", *TINY_TRAIN, "--out", str(out)]) == 2
        assert f"process {process.pid}" in _error_line(capsys)
        live = REPOSITORY / first.rsplit("progress: ", 1)[1].strip()      # printed relative to its folder
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(live.read_text().splitlines()) < 3:
            time.sleep(0.05)
        process.send_signal(signal.SIGINT)
        _, err = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == 130, err
    (kept,) = _kept_logs(tmp_path)
    assert err.splitlines() == [f"chaos-naf: interrupted; the progress log so far is kept in {str(kept)!r}"]
    assert os.listdir(tmp_path) == [kept.name]
    assert len(kept.read_text().splitlines()) >= 3



# ======================================================================================= signals
def _send_sigterm(*args, **kwargs):
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(0.01)
    raise AssertionError("SIGTERM was not raised where the process was")


def _send_sigint(*args, **kwargs):
    os.kill(os.getpid(), signal.SIGINT)
    time.sleep(0.01)
    raise AssertionError("SIGINT was not raised where the process was")


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
@pytest.mark.parametrize("stage", ["estimating the region", "training", "writing a controller",
                                   "writing the summary"])
def test_a_signal_at_each_stage_exits_128_plus_it_and_keeps_only_the_progress_log(stage, signum, tmp_path,
                                                                                  monkeypatch, capsys):
    import chaos_naf.ours.systems_registry as registry
    import chaos_naf.runs.run_folder as module

    send = _send_sigterm if signum == signal.SIGTERM else _send_sigint
    if stage == "estimating the region":
        monkeypatch.setattr(registry, "build_task", send)
    elif stage == "training":
        monkeypatch.setattr(methods_module, "train", send)
    elif stage == "writing a controller":
        monkeypatch.setattr(Controller, "save", send)
    else:
        monkeypatch.setattr(module, "write_text_atomically", send)
    out = tmp_path / "run"
    assert cli.main(["train", *TINY_TRAIN, "--out", str(out)]) == 128 + signum
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("chaos-naf: " + ("terminated" if signum == signal.SIGTERM
                                                                    else "interrupted")), lines
    assert not out.exists() and _debris(tmp_path) == []
    kept = _kept_logs(tmp_path)
    assert [p.name for p in tmp_path.iterdir()] == [p.name for p in kept]     # nothing else is left
    if stage == "estimating the region":
        assert kept == []                                    # no log yet
    else:
        assert len(kept) == 1 and str(kept[0]) in lines[0]   # the one line names it
        assert kept[0].read_text().startswith("stage,behaviour,")
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL     # main() restores the handlers
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_sigterm_while_publishing_is_held_until_the_run_is_in_place(tmp_path, monkeypatch, capsys):
    real_rename = os.rename

    def rename_and_signal(source, target):
        if ".probe-" not in str(source):      # the publication's renames, not the write probe's
            os.kill(os.getpid(), signal.SIGTERM)
        return real_rename(source, target)

    out = tmp_path / "run"
    assert cli.main(["train", *TINY_TRAIN, "--out", str(out)]) == 0
    monkeypatch.setattr(os, "rename", rename_and_signal)
    assert cli.main(["train", *TINY_TRAIN, "-E", "1", "--out", str(out), "--overwrite"]) == 128 + signal.SIGTERM
    monkeypatch.undo()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_learners"] == 1 and _debris(tmp_path) == []


def test_a_real_sigterm_from_outside_leaves_no_temporary_folder(tmp_path):
    """The process a batch scheduler stops: SIGTERM in the middle of a run, then a fresh run."""
    out = tmp_path / "run"
    command = [sys.executable, "-m", "chaos_naf", "train", "-E", "2", "-M", "50", "--quiet", *SMALL_REGION,
               "--steps-per-behaviour", "3000", "--out", str(out)]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               cwd=Path(__file__).resolve().parent.parent)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not process.stdout.readline().startswith("training"):
        pass
    time.sleep(0.5)
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 128 + signal.SIGTERM, err
    assert err.strip().splitlines()[-1].startswith("chaos-naf: terminated"), err
    assert "Traceback" not in err
    assert not out.exists() and _debris(tmp_path) == []


def _console_script() -> Path:
    return Path(sys.executable).parent / "chaos-naf"


@pytest.mark.parametrize("entry", ["python -m chaos_naf", "console script"])
def test_ctrl_c_while_the_command_imports_is_one_line_and_130(entry, tmp_path):
    """SIGINT while torch is being imported (its library mapped, the import not done): the
    package's start-up handler ends the process with one line, and nothing is written."""
    if not Path("/proc/self/maps").exists():
        pytest.skip("needs /proc to see the import")
    start = _python_command() if entry == "python -m chaos_naf" else [str(_console_script())]
    if not Path(start[0]).exists():
        pytest.skip(f"no {start[0]}")
    process = subprocess.Popen([*start, "train", *TINY_TRAIN, "--out", str(tmp_path / "run")], text=True,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp_path)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and process.poll() is None:
        with contextlib.suppress(OSError):
            if "libtorch" in Path(f"/proc/{process.pid}/maps").read_text():
                break
        time.sleep(0.002)
    process.send_signal(signal.SIGINT)
    out, err = process.communicate(timeout=60)
    assert process.returncode == 130, err
    assert err.splitlines() == ["chaos-naf: interrupted"] and out == ""
    assert os.listdir(tmp_path) == []


class _Broken(io.StringIO):
    """A stream every write or flush of which fails as ``error`` says."""

    def __init__(self, error):
        super().__init__()
        self.error = error

    def write(self, text):
        raise self.error

    def flush(self):
        raise self.error


@pytest.mark.parametrize("error, words", [(OSError(errno.ENOSPC, "No space left on device"), "No space left on device"),
                                          (BrokenPipeError(errno.EPIPE, "Broken pipe"), "Broken pipe")])
def test_train_with_a_stdout_that_fails_writes_its_run_and_exits_1_in_one_line(error, words, tmp_path,
                                                                               monkeypatch, capsys):
    monkeypatch.setattr(sys, "stdout", _Broken(error))
    out = tmp_path / "run"
    assert cli.main(["train", *TINY_TRAIN, "--out", str(out)]) == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == [f"chaos-naf: error: could not write to stdout ({words}); the output is incomplete"], lines
    assert (out / "summary.json").is_file() and os.listdir(tmp_path) == ["run"]   # the run is written


def test_a_closed_stdout_or_stderr_stops_the_command_at_once_with_exit_1(tmp_path, monkeypatch, capsys, no_training):
    monkeypatch.setattr(sys, "stdout", None)          # what Python makes of a closed file descriptor 1
    assert cli.main(["train", *TINY_TRAIN, "--out", str(tmp_path / "run")]) == 1
    assert capsys.readouterr().err.strip().splitlines() == [
        "chaos-naf: error: stdout is closed; run the command with an open stdout (e.g. >/dev/null)"]
    monkeypatch.undo()
    monkeypatch.setattr(sys, "stderr", None)
    assert cli.main(["train", *TINY_TRAIN, "--out", str(tmp_path / "run")]) == 1
    assert capsys.readouterr().out == ""
    assert os.listdir(tmp_path) == []


SHELL_CASES = {
    ">/dev/full": ["chaos-naf: error: could not write to stdout (No space left on device); the output is incomplete"],
    ">&-": ["chaos-naf: error: stdout is closed; run the command with an open stdout (e.g. >/dev/null)"],
    "2>&-": [],                                           # stderr itself unusable: silence
    "closed pipe": ["chaos-naf: error: could not write to stdout (Broken pipe); the output is incomplete"],
}


@pytest.mark.parametrize("redirect", list(SHELL_CASES))
def test_an_output_that_is_closed_or_full_is_one_line_or_silence_and_exit_1(redirect, tmp_path):
    command = _python_command("estimate", "--json", *SMALL_REGION)
    if redirect == "closed pipe":     # the reader has gone before the command writes (as after `| head -c 10`)
        process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                   cwd=tmp_path)
        process.stdout.close()
        err = process.stderr.read()
        status = process.wait(timeout=120)
    else:
        done = subprocess.run(["bash", "-c", f'"$@" {redirect}', "bash", *command], capture_output=True, text=True,
                              cwd=tmp_path, timeout=120)
        err, status = done.stderr, done.returncode
    assert status == 1, err
    assert err.splitlines() == SHELL_CASES[redirect], err
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("terminal", [False, True])
def test_the_progress_bar_only_where_stderr_is_a_terminal(terminal, tmp_path, monkeypatch, capsys):
    asked = []

    def train(*args, progress, **kwargs):
        asked.append(progress)
        raise KeyboardInterrupt()

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    monkeypatch.setattr(methods_module, "train", train)
    if terminal:
        monkeypatch.setattr(sys, "stderr", Terminal())
    argv = [a for a in TINY_TRAIN if a != "--quiet"]
    assert cli.main(["train", *argv, "--out", str(tmp_path / "run")]) == 130
    assert asked == [terminal]


# ===================================================================================== evaluate
def _write_summary(folder: Path, change) -> None:
    path = folder / "summary.json"
    summary = json.loads(path.read_text())
    change(summary)
    path.write_text(json.dumps(summary))


@pytest.mark.parametrize("controller", ["/etc/passwd", "../outside.pt", "controllers/../../outside.pt",
                                        "link_out.pt", "", 5, None])
def test_evaluate_reads_only_files_inside_its_run_folder(controller, run_dir, tmp_path, monkeypatch, capsys):
    copy = _copy_run(run_dir, tmp_path)
    (tmp_path / "outside.pt").write_bytes((copy / "controllers" / "learner_000.pt").read_bytes())
    os.symlink(tmp_path / "outside.pt", copy / "link_out.pt")
    _write_summary(copy, lambda s: s["learners"][0].update(controller=controller))
    opened = []
    real_load = torch.load
    monkeypatch.setattr(torch, "load", lambda path, *a, **k: (opened.append(Path(path).resolve()),
                                                              real_load(path, *a, **k))[1])
    assert cli.main(["evaluate", str(copy), "--starts", "1", "--steps", "5"]) == 2
    _error_line(capsys)
    assert all(copy.resolve() in path.parents for path in opened), opened


def test_evaluate_refuses_a_summary_that_is_a_link_out_of_the_folder(run_dir, tmp_path, capsys):
    copy = _copy_run(run_dir, tmp_path)
    (tmp_path / "summary.json").write_text((copy / "summary.json").read_text())
    (copy / "summary.json").unlink()
    os.symlink(tmp_path / "summary.json", copy / "summary.json")
    assert cli.main(["evaluate", str(copy)]) == 2
    assert "outside" in _error_line(capsys)


@pytest.mark.parametrize("change", [
    lambda s: s.update(system=[1, 2]), lambda s: s.update(config="paper"), lambda s: s.update(learners=[5]),
    lambda s: s["config"].update(unknown_field=1), lambda s: s["config"].update(gamma=True),
    lambda s: s.update(system={"name": "gumowski-mira", "parameters": [0.008]}),
])
def test_evaluate_refuses_a_hostile_summary_in_one_line(change, run_dir, tmp_path, capsys):
    copy = _copy_run(run_dir, tmp_path)
    _write_summary(copy, change)
    assert cli.main(["evaluate", str(copy)]) == 2
    _error_line(capsys)


@pytest.mark.parametrize("seeds", [[-1], [3, 3], list(range(10 ** 6))])
def test_train_refuses_hostile_recorded_seeds(seeds, run_dir, tmp_path, capsys, no_training):
    copy = _copy_run(run_dir, tmp_path)
    _write_summary(copy, lambda s: s.update(seeds=seeds))
    assert cli.main(["train", "--config", str(copy), "--quiet", "--out", str(tmp_path / "again")]) == 2
    line = _error_line(capsys)
    assert "seed" in line or "memory" in line
    assert not (tmp_path / "again").exists()


def _save_payload(path: Path, payload) -> None:
    write_atomically(path, lambda stream: torch.save(payload, stream))


def _payload_of(path: Path) -> dict:
    return torch.load(path, weights_only=True)


def test_evaluate_refuses_a_controller_of_another_shape(run_dir, tmp_path, capsys):
    copy = _copy_run(run_dir, tmp_path)
    one_d = Controller([np.ones((1, 4), np.float32), np.zeros(4, np.float32), np.ones((4, 3), np.float32),
                        np.zeros(3, np.float32)], 2.0, BoxRegion.around([0.7], 0.05))
    one_d.save(copy / "controllers" / "learner_001.pt")
    assert cli.main(["evaluate", str(copy)]) == 2
    assert "its region" in _error_line(capsys)   # the file's metadata are the truth, and contradict the summary


def test_evaluate_refuses_weights_whose_inputs_are_not_finite(run_dir, tmp_path, capsys):
    copy = _copy_run(run_dir, tmp_path)
    huge = np.full((2, 2), 3e38, np.float32)
    cancel = np.array([[1.0, 1.0, 1.0], [-1.0, -1.0, -1.0]], np.float32)
    payload = _payload_of(copy / "controllers" / "learner_000.pt")
    payload["tensors"] = {"W0": torch.from_numpy(huge), "b0": torch.zeros(2), "W1": torch.from_numpy(cancel),
                          "b1": torch.zeros(3), "bias": torch.zeros(1, dtype=torch.float64)}
    _save_payload(copy / "controllers" / "learner_000.pt", payload)
    assert cli.main(["evaluate", str(copy)]) == 2
    assert "not finite" in _error_line(capsys)


# ============================================================================== controller files
class _Boom:
    def __reduce__(self):
        return (os.system, ("touch PWNED",))


def _hostile_controllers(good: dict) -> dict:
    def metadata(**changes):
        data = json.loads(good["metadata_json"])
        data.update(changes)
        return {**good, "metadata_json": json.dumps(data)}

    def tensors(**changes):
        return {**good, "tensors": {**good["tensors"], **changes}}

    return {
        "a NaN region": metadata(region={"center": [float("nan"), 0.0], "low": [0.0, -1.0], "high": [2.0, 1.0]}),
        "an infinite region": metadata(region={"center": [1.0, 0.0], "low": [-np.inf, -1.0], "high": [2.0, 1.0]}),
        "an inverted region": metadata(region={"center": [1.0, 0.0], "low": [2.0, 1.0], "high": [0.0, -1.0]}),
        "a ragged region": metadata(region={"center": [1.0], "low": [0.0, -1.0], "high": [2.0, 1.0]}),
        "a centre outside": metadata(region={"center": [5.0, 0.0], "low": [0.0, -1.0], "high": [2.0, 1.0]}),
        "an infinite mu_scale": metadata(mu_scale=float("inf")),
        "a boolean mu_scale": metadata(mu_scale=True),
        "text metadata": {**good, "metadata_json": "[1, 2]"},
        "deep metadata": {**good, "metadata_json": "[" * 100000 + "]" * 100000},
        "integer weights": tensors(W0=torch.ones(2, 32, dtype=torch.int64)),
        "complex weights": tensors(W0=torch.ones(2, 32, dtype=torch.complex64)),
        "NaN weights": tensors(b0=torch.full((32,), float("nan"))),
        "a wrong shape": tensors(W1=torch.ones(31, 32)),
        "a NaN bias": tensors(bias=torch.tensor([float("nan")], dtype=torch.float64)),
        "a sparse tensor": tensors(b0=torch.zeros(32).to_sparse()),
        "missing tensors": {**good, "tensors": {"W0": good["tensors"]["W0"]}},
        "another format": {**good, "format": "something.else"},
        "another version": {**good, "format_version": 99},
        "not a dict": [1, 2, 3],
    }


def test_controller_load_refuses_every_hostile_file_in_one_line(run_dir, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    source = run_dir / "controllers" / "learner_000.pt"
    good = _payload_of(source)
    cases = {name: payload for name, payload in _hostile_controllers(good).items()}
    files = {}
    for name, payload in cases.items():
        files[name] = tmp_path / f"{name.replace(' ', '_')}.pt"
        _save_payload(files[name], payload)
    raw = {"empty": b"", "truncated": source.read_bytes()[:300], "random": os.urandom(2000),
           "text": b"hello, world\n"}
    for name, data in raw.items():
        files[name] = tmp_path / f"{name}.pt"
        files[name].write_bytes(data)
    files["code"] = tmp_path / "code.pt"
    torch.save({"format": "chaos_naf.controller", "x": _Boom()}, files["code"])   # runs os.system if unpickled
    files["a folder"] = tmp_path / "folder.pt"
    files["a folder"].mkdir()
    files["missing"] = tmp_path / "missing.pt"
    files["a pipe"] = tmp_path / "pipe.pt"
    os.mkfifo(files["a pipe"])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for name, path in files.items():
            with pytest.raises(ControllerFileError) as info:
                Controller.load(path)
            assert "\n" not in str(info.value) and len(str(info.value)) < 800, name
    assert not (tmp_path / "PWNED").exists()
    with pytest.raises(ControllerFileError):
        Controller.load(3.5)
    loaded = Controller.load(source)                      # the good one still loads
    assert np.all(np.isfinite(loaded(np.array([[1.0, 0.0]]))))


# ================================================================================== hostile numbers
NUMERIC_FIELDS = ["b", "eta", "eps", "observe_initial", "observe_steps", "region_half_width", "region_seed", "m1",
                  "m2", "q", "mu_scale", "buffer_size", "batch_size", "learning_rate", "beta", "gamma",
                  "steps_per_behaviour", "updates_per_round", "update_interval", "behaviours", "learning_starts",
                  "ou_theta", "ou_sigma", "start_burn_in", "td_target_clip", "eval_starts", "final_eval_starts",
                  "eval_grid", "p", "self_check_runs", "retrain_attempts", "probe_steps", "probe_tolerance",
                  "probe_refinements", "self_check_distance"]


@pytest.mark.parametrize("name", NUMERIC_FIELDS)
@pytest.mark.parametrize("value", [True, False, np.True_, "1", None, [1], float("nan")])
def test_no_numeric_field_takes_a_boolean_text_or_nan(name, value):
    if value is None and name in ("td_target_clip", "self_check_distance"):
        return   # None is "no clipping" and "no distance test"
    with pytest.raises(ValueError, match=name) as info:
        Config(**{name: value})
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("changes", [
    {"hidden": (True, 32)}, {"hidden": (0,)}, {"hidden": ()}, {"hidden": (32.0,)}, {"hidden": "32"},
    {"init_low": (True, -3.0)}, {"init_low": ("-3", "-3")}, {"probe_offsets": (True,)}, {"device": 3},
    {"device": ""}, {"device": "not a device"}, {"method": None}, {"restart_checks": (True,)},
    {"hidden": [32, 32]}, {"init_low": np.array([-3.0, -3.0])},
])
def test_tuple_and_text_fields_are_checked(changes):
    with pytest.raises(ValueError, match=next(iter(changes))):
        Config(**changes)


def test_numpy_scalars_are_plain_numbers_and_unknown_fields_are_named():
    config = Config(behaviours=np.int64(3), eps=np.float32(0.5), q=np.int32(20), hidden=(np.int64(8), 4),
                    init_low=tuple(np.array([-2, -2])), p=np.float64(np.inf))
    assert type(config.behaviours) is int and type(config.eps) is float and type(config.q) is float
    assert config.hidden == (8, 4) and config.init_low == (-2.0, -2.0) and config.p == np.inf
    assert json.loads(config.fingerprint())["behaviours"] == 3
    assert Config(q=20).fingerprint() == Config(q=20.0).fingerprint() == Config(q=np.float32(20)).fingerprint()
    for build in (lambda: Config(bogus=1), lambda: Config.from_dict({**Config().to_dict(), "bogus": 1}),
                  lambda: Config().replace(bogus=1)):
        with pytest.raises(ConfigError, match="unknown Config fields: bogus"):
            build()
    with pytest.raises(TypeError):      # what Python raises for an unknown keyword, too
        Config(bogus=1)
    with pytest.raises(ValueError, match="dict"):
        Config.from_dict([("gamma", 0.9)])


@pytest.mark.parametrize("argv, mentions", [
    (["-E", str(10 ** 9)], "--learners 1000000000"), (["-E", str(10 ** 30)], "memory"),
    (["-M", str(10 ** 15)], "memory"), (["--steps-per-behaviour", str(10 ** 13)], "memory"),
    (["--eval-starts", str(10 ** 13)], "memory"), (["--batch-size", str(10 ** 13)], "memory"),
    (["--observe-initial", str(10 ** 13)], "memory"), (["--device", "cuda:7"], "device"),
    (["--device", "cpu:3"], "device"), (["--eps", "1e-300"], "Eq. (2)"),
])
def test_hostile_numbers_on_the_command_line_are_one_line_before_training(argv, mentions, tmp_path, capsys,
                                                                          no_training):
    started = time.perf_counter()
    assert cli.main(["train", *TINY_TRAIN, *argv, "--out", str(tmp_path / "run")]) == 2
    assert mentions in _error_line(capsys)
    assert time.perf_counter() - started < 20
    assert not (tmp_path / "run").exists() and _debris(tmp_path) == []


@pytest.mark.parametrize("argv", [["--observe-initial", str(10 ** 13)], ["--eps", "1e-300", *SMALL_REGION],
                                  ["--half-width", "1e400"], ["--seed", "-3"], ["--p", "True"]])
def test_hostile_numbers_to_estimate_are_one_line(argv, capsys):
    assert cli.main(["estimate", *argv]) == 2
    _error_line(capsys)


def test_evaluate_refuses_starts_that_cannot_fit(run_dir, capsys):
    assert cli.main(["evaluate", str(run_dir), "--starts", str(10 ** 13)]) == 2
    assert "--starts" in _error_line(capsys)


def test_path_inside_is_the_one_rule(tmp_path):
    (tmp_path / "a").mkdir()
    assert path_inside(tmp_path, "a/b.pt") == (tmp_path / "a" / "b.pt").resolve()
    for bad in ("/abs.pt", "../x", "a/../../x", "", "C:/x.pt", "\\\\server\\x"):
        with pytest.raises(RunFolderError):
            path_inside(tmp_path, bad)


# =================================================================================== the environment
@pytest.fixture(scope="module")
def env(tiny_task, tiny_config):
    from chaos_naf.paper.env import GumowskiMiraEnv

    return GumowskiMiraEnv(tiny_config, tiny_task)


@pytest.mark.parametrize("call, mentions", [
    (lambda env: env.reset(seed=True), "seed"), (lambda env: env.reset(seed=-1), "seed"),
    (lambda env: env.reset(seed=1.5), "seed"), (lambda env: env.reset(options=[1]), "options"),
    (lambda env: env.reset(options={"x0": [True, False]}), "x0"), (lambda env: env.reset(options={"x0": "ab"}), "x0"),
    (lambda env: env.reset(options={"x0": [1.0]}), "x0"), (lambda env: env.reset(options={"x0": [np.nan, 0]}), "x0"),
    (lambda env: (env.reset(seed=0), env.step(True)), "action"),
    (lambda env: (env.reset(seed=0), env.step("0.1")), "action"),
    (lambda env: (env.reset(seed=0), env.step([np.inf])), "action"),
    (lambda env: (env.reset(seed=0), env.step([0.1, 0.2])), "action"),
])
def test_the_environment_refuses_bad_input_naming_it(call, mentions, env):
    with pytest.raises(ValueError, match=mentions) as info:
        call(env)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("steps", [True, 0, 2.5, "5", None, float("nan")])
def test_the_environment_refuses_a_bad_max_entry_steps(steps, tiny_task, tiny_config):
    from chaos_naf.paper.env import GumowskiMiraEnv

    with pytest.raises(ValueError, match="max_entry_steps"):
        GumowskiMiraEnv(tiny_config, tiny_task, max_entry_steps=steps)


def test_the_environment_takes_numpy_seeds(env):
    first, _ = env.reset(seed=np.int64(3))
    again, _ = env.reset(seed=3)
    np.testing.assert_array_equal(first, again)


# ============================================== a run folder that contradicts itself, hostile sizes
def _edit_controller_metadata(path: Path, change) -> None:
    """Rewrite the metadata of a controller file (what a user with torch could do)."""
    controller = Controller.load(path)
    metadata = json.loads(json.dumps(controller.metadata))
    change(metadata)
    Controller(controller.params, controller.mu_scale, controller.region, bias=controller.bias, metadata=metadata,
               precision=controller.precision).save(path)


@pytest.mark.parametrize("change, names", [
    (lambda s: s["system"]["parameters"].update(b=0.01), "system.parameters.b"),
    (lambda s: s["system"].update(name="henon"), "system.name"),
    (lambda s: s["config"].update(eta=-0.7), "config.eta"),
    (lambda s: s["config"].update(steps_per_behaviour=10 ** 12), "config.steps_per_behaviour"),
    (lambda s: s["config"].update(init_low=[-1e308, -1e308], init_high=[1e308, 1e308]), "config.init_high"),
    (lambda s: s.update(fixed_point=[0.0, 0.0]), "fixed_point"),
    (lambda s: s["learners"][1].update(seed=99), "seed"),
])
def test_a_summary_that_contradicts_its_controllers_is_refused_both_ways(change, names, run_dir, tmp_path, capsys,
                                                                        no_training):
    copy = _copy_run(run_dir, tmp_path)
    _write_summary(copy, change)
    assert cli.main(["evaluate", str(copy)]) == 2
    line = _error_line(capsys)
    assert "contradicts" in line or "gives" in line
    assert names in line
    assert cli.main(["train", "--config", str(copy), "--quiet", "--out", str(tmp_path / "again")]) == 2
    assert names in _error_line(capsys)
    assert not (tmp_path / "again").exists()


def test_what_train_writes_its_own_check_accepts(run_dir):
    from chaos_naf.runs.run_folder import check_consistent, read_summary

    summary = read_summary(run_dir)
    check_consistent(summary, [(row, Controller.load(run_dir / row["controller"]).metadata)
                               for row in summary["learners"]], run_dir)


@pytest.mark.parametrize("change, evaluate_code", [
    (lambda c: c.update(steps_per_behaviour=10 ** 12), 2), (lambda c: c.update(start_burn_in=10 ** 13), 2),
    (lambda c: c.update(eval_grid=10 ** 7), 0), (lambda c: c.update(observe_initial=10 ** 9, observe_steps=10 ** 6), 0),
])
def test_hostile_sizes_in_a_consistent_run_folder_are_refused_at_once(change, evaluate_code, run_dir, tmp_path,
                                                                      capsys, no_training):
    """Sizes read from a run folder go through the estimates of the flags: train --config refuses
    them all; evaluate refuses those it would use (steps, burn-in) and needs none of the others."""
    copy = _copy_run(run_dir, tmp_path)
    _write_summary(copy, lambda s: change(s["config"]))
    for name in sorted(os.listdir(copy / "controllers")):
        _edit_controller_metadata(copy / "controllers" / name, lambda m: change(m["config"]))
    started = time.perf_counter()
    assert cli.main(["train", "--config", str(copy), "--quiet", "--out", str(tmp_path / "again")]) == 2
    line = _error_line(capsys)
    assert "memory" in line or "allowed" in line
    assert cli.main(["evaluate", str(copy)]) == evaluate_code
    if evaluate_code == 2:
        assert "allowed" in _error_line(capsys)
    assert time.perf_counter() - started < 30
    assert not (tmp_path / "again").exists()


@pytest.mark.parametrize("argv, mentions", [
    (["--steps", str(10 ** 13)], "allowed"), (["--starts", "100000", "--steps", str(10 ** 9)], "allowed"),
])
def test_evaluate_refuses_work_that_would_not_end(argv, mentions, run_dir, capsys):
    started = time.perf_counter()
    assert cli.main(["evaluate", str(run_dir), *argv]) == 2
    assert mentions in _error_line(capsys)
    assert time.perf_counter() - started < 20


@pytest.mark.parametrize("argv, mentions", [
    (["-M", str(10 ** 5), "--steps-per-behaviour", str(10 ** 8)], "allowed"),
    (["--half-width", "1e39"], "region_half_width"),
    (["-M", str(10 ** 7), "--steps-per-behaviour", str(10 ** 6)], "allowed"),
])
def test_train_refuses_work_or_a_region_it_could_not_finish_or_read(argv, mentions, tmp_path, capsys, no_training):
    assert cli.main(["train", *TINY_TRAIN, *argv, "--out", str(tmp_path / "run")]) == 2
    assert mentions in _error_line(capsys)
    assert os.listdir(tmp_path) == []


def test_config_takes_fractions_and_refuses_a_box_too_wide_to_draw_from():
    from fractions import Fraction

    assert Config(eps=Fraction(1, 50)) == Config(eps=0.02)
    assert Config(eps=Fraction(1, 50)).fingerprint() == Config(eps=0.02).fingerprint()
    with pytest.raises(ConfigError, match="finite width"):
        Config(init_low=(-1e308, -1e308), init_high=(1e308, 1e308))
    with pytest.raises(ConfigError, match="region_half_width"):
        Config(region_half_width=1e39)


@pytest.mark.parametrize("name", ["a" * 300, "bad\udcff"])
@pytest.mark.parametrize("command", ["train", "evaluate", "config"])
def test_names_no_filesystem_holds_or_no_output_can_show_are_one_line(name, command, tmp_path, capsys, no_training):
    argv = {"train": ["train", *TINY_TRAIN, "--out", str(tmp_path / name)],
            "evaluate": ["evaluate", str(tmp_path / name)],
            "config": ["train", "--config", str(tmp_path / name), "--out", str(tmp_path / "run")]}[command]
    assert cli.main(argv) == 2
    line = _error_line(capsys)
    assert "UTF-8" in line or "255 bytes" in line
    assert os.listdir(tmp_path) == []


def test_free_space_is_checked_against_the_runs_size_before_training(tmp_path, monkeypatch, capsys, no_training):
    import chaos_naf.runs.publishing as publishing

    monkeypatch.setattr(publishing.shutil, "disk_usage", lambda path: shutil._ntuple_diskusage(10 ** 9, 10 ** 9, 1000))
    assert cli.main(["train", *TINY_TRAIN, "--out", str(tmp_path / "run")]) == 2
    assert "MiB free" in _error_line(capsys)
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("make", [os.mkfifo, os.mkdir, lambda p: os.symlink("/dev/zero", p)])
def test_a_cache_entry_that_is_not_a_regular_file_is_computed_again_without_waiting(make, tiny_config, tmp_path):
    path = tmp_path / f"train-{cache_key(tiny_config, [0])}.npz"
    make(path)
    started = time.perf_counter()
    with pytest.warns(CacheWarning, match="not a regular file"):
        result = cached_train(tiny_config, [0], tmp_path, progress=False)
    assert time.perf_counter() - started < 60
    assert np.isfinite(np.asarray(result.final["capture_fraction"])).all()


@pytest.mark.parametrize("when, signum", [(0, signal.SIGKILL), (1, signal.SIGTERM), (2, signal.SIGKILL)])
def test_an_evaluation_helper_that_dies_costs_nothing_but_time(when, signum, tiny_config, tiny_task):
    """The reference engine's evaluation process killed (or stopped) after behaviour ``when``: the
    training process computes what it owed, with the numbers of a training in one process."""
    from chaos_naf.ours.methods import train
    from chaos_naf.runs.parallel import EvaluationProcess

    config = tiny_config.replace(engine="reference", behaviours=3)
    made = []

    class Watched(EvaluationProcess):
        def __init__(self, learners):
            super().__init__(learners)
            made.append(self)

    def kill(end):
        if end.index == when:
            os.kill(made[0]._pid, signum)

    alone = train(config, [0, 1, 2], task=tiny_task, progress=False)
    beside = train(config, [0, 1, 2], task=tiny_task, progress=False, hooks=[kill], evaluations=Watched)
    assert made[0]._alone
    for key in alone.final:
        np.testing.assert_array_equal(np.asarray(alone.final[key]), np.asarray(beside.final[key]))
    for key in alone.history:
        np.testing.assert_array_equal(np.asarray(alone.history[key]), np.asarray(beside.history[key]))
