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


def test_a_bank_loop_is_stored_and_read_with_the_same_arrays_and_noise_stream(tmp_path):
    """cached_bank_over_starts: bitwise bank_over_starts, computed once; a noise generator leaves the
    read in the state the computed loop left it; another plant, controller state or option is
    another entry; a notebook's own class is never stored."""
    from chaos_naf.ours.bank import bank_over_starts
    from chaos_naf.ours.baselines import DelayedFeedbackController, OGYController, dlqr_gain, linearize
    from chaos_naf.paper.region import BoxRegion
    from chaos_naf.paper.systems import GumowskiMira
    from chaos_naf.runs.evaluations import cached_bank_over_starts

    system, target = GumowskiMira(), np.array([1.0, 0.0])
    A, B = linearize(system, target)
    group = [OGYController(dlqr_gain(A, B), target, radius=r) for r in (0.05, 0.2)]
    starts = target + np.random.default_rng(0).uniform(-0.3, 0.3, (6, 2))
    options = dict(target=target, noise_sigma=1e-4, u_max=0.5)
    direct_rng, rng = np.random.default_rng(3), np.random.default_rng(3)
    direct = bank_over_starts(system, group, starts, 300, rng=direct_rng, **options)
    next_draw = direct_rng.random()                  # the loop's noise came before it
    assert next_draw != np.random.default_rng(3).random()
    CACHE_LOG.clear()
    first = cached_bank_over_starts(system, group, starts, 300, tmp_path, rng=rng, **options)
    assert rng.random() == next_draw
    rng = np.random.default_rng(3)
    again = cached_bank_over_starts(system, group, starts, 300, tmp_path, rng=rng, **options)
    assert rng.random() == next_draw
    assert CACHE_LOG == [("bank-loop", False), ("bank-loop", True)] and len(list(tmp_path.glob("bank-loop-*"))) == 1
    for out in (first, again):
        assert set(out) == set(direct)
        for name, value in direct.items():
            np.testing.assert_array_equal(out[name], value)
    cached_bank_over_starts(GumowskiMira(input_gain=0.08), group, starts, 300, tmp_path, target=target)
    cached_bank_over_starts(system, group[:1], starts, 300, tmp_path, target=target)
    cached_bank_over_starts(system, group[:1], starts, 300, tmp_path, target=target, u_max=0.4)
    dfc = DelayedFeedbackController(np.array([[0.2, -0.1]]), BoxRegion.around(target, 1.0))
    cached_bank_over_starts(system, [dfc], starts, 300, tmp_path, target=target)
    assert len(list(tmp_path.glob("bank-loop-*"))) == 5
    dfc(starts + 0.01)                  # a stateful controller's state from its last use: the same entry
    CACHE_LOG.clear()
    cached_bank_over_starts(system, [dfc], starts, 300, tmp_path, target=target)
    assert CACHE_LOG == [("bank-loop", True)]

    class Notebooks(GumowskiMira):   # defined outside the package: computed, not stored
        pass

    out = cached_bank_over_starts(Notebooks(), group, starts, 50, tmp_path, target=target)
    assert len(list(tmp_path.glob("bank-loop-*"))) == 5 and out["final_state"].shape == (2, 6, 2)


def test_bank_loops_on_two_processes_are_the_loops_one_by_one(tmp_path):
    """cached_bank_loops: the arrays, the stored entries and the noise generators' states of one
    call each, with the missing loops computed in two processes; a generator shared by two loops
    is refused (the second's draws depend on the first)."""
    from chaos_naf.ours.bank import bank_over_starts
    from chaos_naf.ours.baselines import OGYController, dlqr_gain, linearize
    from chaos_naf.paper.systems import GumowskiMira
    from chaos_naf.runs.evaluations import cached_bank_loops

    system, target = GumowskiMira(), np.array([1.0, 0.0])
    A, B = linearize(system, target)
    group = [OGYController(dlqr_gain(A, B), target, radius=r) for r in (0.05, 0.2)]
    starts = target + np.random.default_rng(0).uniform(-0.3, 0.3, (6, 2))

    def loops(seed):
        return [dict(system=system, controllers=group, starts=starts, steps=300, target=target,
                     noise_sigma=sigma, rng=np.random.default_rng([seed, j])) for j, sigma in enumerate((1e-4, 1e-3))] \
            + [dict(system=system, controllers=group[:1], starts=starts, steps=200, target=target, u_max=0.4)]

    direct = [bank_over_starts(**loop) for loop in loops(5)]
    after = [loop["rng"].random() for loop in loops(5)[:2]]
    expected_after = []
    for loop in loops(5)[:2]:
        bank_over_starts(**loop)
        expected_after.append(loop["rng"].random())
    assert after != expected_after                       # the loops draw noise
    for attempt in ("computed", "read"):
        CACHE_LOG.clear()
        asked = loops(5)
        out = cached_bank_loops(asked, tmp_path, workers=2)
        assert CACHE_LOG == [("bank-loop", attempt == "read")] * 3
        assert [loop["rng"].random() for loop in asked[:2]] == expected_after
        for got, want in zip(out, direct):
            assert set(got) == set(want)
            for name, value in want.items():
                np.testing.assert_array_equal(got[name], value)
    assert len(list(tmp_path.glob("bank-loop-*"))) == 3
    shared = np.random.default_rng(1)
    with pytest.raises(ValueError, match="generator"):
        cached_bank_loops([dict(loop, rng=shared) for loop in loops(5)[:2]], tmp_path)


def test_a_closed_loop_is_stored_and_read_as_the_same_closed_loop(tmp_path):
    from chaos_naf.ours.baselines import OGYController, dlqr_gain, linearize
    from chaos_naf.paper.evaluation import closed_loop
    from chaos_naf.paper.systems import GumowskiMira
    from chaos_naf.runs.evaluations import cached_closed_loop

    system, target = GumowskiMira(), np.array([1.0, 0.0])
    ogy = OGYController(dlqr_gain(*linearize(system, target)), target, radius=0.1)
    starts = target + np.random.default_rng(1).uniform(-0.4, 0.4, (5, 2))
    options = dict(target=target, settle_window=20, settle_tol=1e-9)
    direct = closed_loop(system, ogy, starts, 400, **options)
    CACHE_LOG.clear()
    loops = [cached_closed_loop(system, ogy, starts, 400, tmp_path, **options) for _ in range(2)]
    assert CACHE_LOG == [("loop", False), ("loop", True)]
    for loop in loops:
        assert set(loop) == set(direct) and loop.trajectory is None
        for name in direct:
            np.testing.assert_array_equal(loop[name], direct[name])


def test_a_region_estimate_is_stored_and_read_as_the_same_estimate(tmp_path):
    from chaos_naf.paper.region import estimate_fixed_points
    from chaos_naf.paper.systems import GumowskiMira
    from chaos_naf.runs.book import cached_estimate

    options = dict(n_initial=1000, n_steps=4000, eps=0.03, p=np.inf, seed=2)
    direct = estimate_fixed_points(GumowskiMira(), **options)
    CACHE_LOG.clear()
    estimates = [cached_estimate(GumowskiMira(), tmp_path, **options) for _ in range(2)]
    cached_estimate(GumowskiMira(eta=-0.79), tmp_path, **options)          # another plant: another entry
    assert CACHE_LOG == [("estimate", False), ("estimate", True), ("estimate", False)]
    for estimate in estimates:
        assert estimate.n_observed == direct.n_observed and isinstance(estimate.n_observed, int)
        for name in ("samples", "cluster_labels", "cluster_means", "cluster_sizes"):
            np.testing.assert_array_equal(getattr(estimate, name), getattr(direct, name))
