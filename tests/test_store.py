"""The one result store (chaos_naf.runs.store): one key policy, one fingerprint, one entry format,
one damage policy and one log for trained learners and every other cached computation."""
from __future__ import annotations

import json
import os
import threading
import warnings

import numpy as np
import pytest

import chaos_naf.runs.store as store
from chaos_naf.ours.maps import Henon, Rescaled
from chaos_naf.paper.systems import GumowskiMira
from chaos_naf.runs.memo import compute_all, computation
from chaos_naf.runs.store import (CACHE_LOG, ENTRY_FORMAT, CacheWarning, DamagedEntry, UncacheableSystem, entry_key,
                                  fingerprint, read_entry, read_stored, write_entry)


def test_the_key_covers_kind_data_sources_and_versions(monkeypatch):
    key = entry_key("thing", {"a": 1})
    assert key == entry_key("thing", {"a": 1}) and len(key) == 24
    assert len({key, entry_key("other", {"a": 1}), entry_key("thing", {"a": 2}),
                entry_key("thing", {"a": 1}, ("runs/memo.py",))}) == 4
    assert entry_key("thing", {"a": 1}, ("runs/store.py",)) == key        # the store is in every key
    monkeypatch.setitem(store.VERSIONS, "numpy", "0.0-other")
    assert entry_key("thing", {"a": 1}) != key


def test_the_fingerprint_follows_code_and_state():
    assert fingerprint(GumowskiMira()) == fingerprint(GumowskiMira())
    assert fingerprint(GumowskiMira(b=0.009)) != fingerprint(GumowskiMira())
    assert fingerprint(Rescaled(Henon(), [0.6, 0.2], 0.1)) != fingerprint(Rescaled(Henon(b=0.29), [0.6, 0.2], 0.1))
    plant = GumowskiMira()
    plant.lock = threading.Lock()
    with pytest.raises(UncacheableSystem):
        fingerprint(plant)


def test_an_entry_records_its_format_key_and_manifest(tmp_path):
    path = tmp_path / "thing-k.npz"
    write_entry({"x": np.arange(3.0)}, path, "k", {"note": "kept"})
    meta, arrays = read_entry(path, "k")
    assert meta["format"] == ENTRY_FORMAT and meta["note"] == "kept" and meta["arrays"] == {"x": ["<f8", [3]]}
    np.testing.assert_array_equal(arrays["x"], np.arange(3.0))
    with pytest.raises(DamagedEntry, match="key"):
        read_entry(path, "other")
    with pytest.raises(ValueError, match="meta"):
        write_entry({"meta": np.zeros(1)}, path, "k")


def test_a_computation_entry_is_an_entry_of_the_store(tmp_path):
    job = computation("thing", {"a": 1}, lambda: {"x": np.ones(2)}, tmp_path, required=("x",))
    compute_all([job])
    meta, arrays = read_entry(job.path, job.key)
    assert meta["format"] == ENTRY_FORMAT and set(arrays) == {"x"}
    assert job.path.name == f"thing-{job.key}.npz"


def _foreign(path):
    data = {"x": np.ones(2), "meta": np.array(json.dumps({"format": "other", "key": path.stem}))}
    np.savez(path, **data)


@pytest.mark.parametrize("damage", ["fifo", "folder", "truncated", "foreign", "manifest"])
def test_a_damaged_computation_entry_is_computed_again_with_one_warning(tmp_path, damage):
    calls = []

    def compute():
        calls.append(1)
        return {"x": np.arange(4.0)}

    job = computation("thing", {"a": 1}, compute, tmp_path, required=("x",))
    compute_all([job])
    job.path.unlink()
    if damage == "fifo":
        os.mkfifo(job.path)
    elif damage == "folder":
        job.path.mkdir()
    elif damage == "truncated":
        write_entry({"x": np.arange(4.0)}, job.path, job.key)
        job.path.write_bytes(job.path.read_bytes()[:60])
    elif damage == "foreign":
        _foreign(job.path)
    else:
        write_entry({"x": np.arange(4.0)}, job.path, job.key)
        with np.load(job.path) as data:
            arrays = {k: data[k] for k in data.files}
        arrays["x"] = np.arange(5.0)
        np.savez(job.path, **arrays)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        (arrays, hit), = compute_all([job])
    messages = [str(w.message) for w in caught if issubclass(w.category, CacheWarning)]
    assert not hit and len(calls) == 2 and np.array_equal(arrays["x"], np.arange(4.0))
    assert any("damaged" in m for m in messages) and all("\n" not in m for m in messages)
    assert len(messages) == (2 if damage == "folder" else 1)        # a folder's name cannot be written
    if damage != "folder":
        CACHE_LOG.clear()
        assert compute_all([job])[0][1] is True and CACHE_LOG == [("thing", True)]


def test_a_missing_entry_is_computed_without_a_warning(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert read_stored(tmp_path / "none.npz", "k", lambda meta, arrays: arrays, "test") == (False, None)
        (_, hit), = compute_all([computation("thing", {}, lambda: {"x": np.ones(1)}, tmp_path)])
    assert not hit


def test_an_entry_that_cannot_be_written_gives_one_warning_and_the_result(tmp_path):
    (tmp_path / "file").write_text("x")              # a folder the entry cannot be written in
    job = computation("thing", {}, lambda: {"x": np.ones(1)}, tmp_path / "file")
    with pytest.warns(CacheWarning, match="cannot store") as caught:
        (arrays, hit), = compute_all([job])
    assert len([w for w in caught if issubclass(w.category, CacheWarning)]) == 1
    assert not hit and arrays["x"].tolist() == [1.0]


def test_one_task_cache_serves_every_environment():
    from chaos_naf.paper import env

    built = []
    first = env.task_once(("test", 1), lambda: built.append(1) or "task")
    again = env.task_once(("test", 1), lambda: built.append(1) or "other")
    assert first == again == "task" and built == [1]
    for i in range(8):
        env.task_once(("test-fill", i), lambda: None)
    assert ("test", 1) not in env._TASKS and len(env._TASKS) == 8
