"""The cache of computations beyond training (runs.memo): computed once, read after, recomputed when
damaged or incomplete, keyed by what determines it, counted by a chapter's clock."""
from __future__ import annotations

import numpy as np
import pytest

from chaos_naf.runs.book import ChapterClock
from chaos_naf.runs.cache import CACHE_LOG
from chaos_naf.runs.memo import array_digest, compute_all, computation


class Counting:
    """A computation that counts its calls (in this process)."""

    def __init__(self, value: float):
        self.value, self.calls = value, 0

    def __call__(self) -> dict:
        self.calls += 1
        return {"x": np.arange(4) * self.value, "y": np.array(self.value)}


def test_computed_once_then_read(tmp_path):
    work = Counting(2.0)
    first = compute_all([computation("thing", {"a": 1}, work, tmp_path, required=("x", "y"))])
    again = compute_all([computation("thing", {"a": 1}, work, tmp_path, required=("x", "y"))])
    assert work.calls == 1 and first[0][1] is False and again[0][1] is True
    np.testing.assert_array_equal(first[0][0]["x"], again[0][0]["x"])
    assert [p.name.split("-")[0] for p in tmp_path.iterdir()] == ["thing"]


def test_the_key_covers_the_data_and_the_sources(tmp_path):
    paths = {computation("thing", {"a": 1}, dict, tmp_path).path,
             computation("thing", {"a": 2}, dict, tmp_path).path,
             computation("other", {"a": 1}, dict, tmp_path).path,
             computation("thing", {"a": 1}, dict, tmp_path, sources=("runs/memo.py",)).path}
    assert len(paths) == 4


@pytest.mark.parametrize("damage", ["truncated", "garbage", "empty", "missing array"])
def test_a_damaged_or_incomplete_entry_is_computed_again(tmp_path, damage):
    work = Counting(3.0)
    job = computation("thing", {"a": 1}, work, tmp_path, required=("x", "y"))
    compute_all([job])
    if damage == "truncated":
        job.path.write_bytes(job.path.read_bytes()[:40])
    elif damage == "garbage":
        job.path.write_bytes(b"not an npz file at all")
    elif damage == "empty":
        job.path.write_bytes(b"")
    else:
        np.savez(job.path, x=np.zeros(4))       # no "y"
    (arrays, hit), = compute_all([job])
    assert not hit and work.calls == 2 and float(arrays["y"]) == 3.0
    assert compute_all([job])[0][1] is True


def test_workers_give_the_same_results_and_the_clock_counts_them(tmp_path):
    clock = ChapterClock()
    jobs = [computation("thing", {"i": i}, Counting(float(i)), tmp_path, cost=i) for i in range(3)]
    parallel = compute_all(jobs, workers=2)
    serial = compute_all([computation("thing", {"i": i}, Counting(float(i)), tmp_path / "one") for i in range(3)])
    for (a, _), (b, _) in zip(parallel, serial):
        assert array_digest([a["x"], a["y"]]) == array_digest([b["x"], b["y"]])
    compute_all(jobs)
    assert CACHE_LOG[-3:] == [("thing", True)] * 3
    assert "3 thing were read from the cache and 6 thing computed" in clock.summary()


def test_workers_must_be_a_positive_integer(tmp_path):
    with pytest.raises(ValueError, match="workers"):
        compute_all([], workers=0)
