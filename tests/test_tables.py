"""The chapters' shared measurements and table cells (chaos_naf.runs.tables), and the book's short mode."""
import numpy as np
import pytest

from chaos_naf.paper.region import BoxRegion
from chaos_naf.runs import book, tables


def test_held_needs_both_inside_and_still():
    region = BoxRegion.around((0.5, 0.5), 0.5)
    out = {"final_state": np.array([[[0.5, 0.5], [0.5, 0.5], [2.0, 0.5]]]),
           "last_move": np.array([[0.0, 1e-3, 0.0]])}
    assert tables.held(out, region).tolist() == [[True, False, False]]
    assert tables.held(out, region, move=1e-2).tolist() == [[True, True, False]]


def test_median_where_and_nan_when_empty():
    values = np.array([[1.0, 5.0], [3.0, 100.0]])
    mask = np.array([[True, False], [True, False]])
    assert tables.median_where(values, mask) == 2.0
    assert np.isnan(tables.median_where(values, np.zeros_like(mask)))


def test_ranked_by_share_then_error():
    out = {"final_error": np.array([[1e-3, 1e-3], [1e-9, 1.0], [1e-6, 1e-6]])}
    held = np.array([[True, True], [True, False], [True, True]])
    # members 0 and 2 hold both starts; 2 is closer; member 1 holds one
    assert tables.ranked(out, held).tolist() == [2, 0, 1]
    success = np.array([[False, False], [True, False], [False, False]])
    assert tables.ranked(out, held, success)[0] == 1


def test_affine_fit_recovers_an_affine_policy():
    grid = np.stack(np.meshgrid(np.linspace(-1, 1, 7), np.linspace(-1, 1, 7)), -1).reshape(-1, 2)
    fit = tables.affine_fit(lambda s: (0.25 + s @ np.array([2.0, -3.0]))[:, None], grid)
    assert np.allclose(fit.coefficients, [0.25, 2.0, -3.0])
    assert fit.r_squared == pytest.approx(1.0) and fit.max_residual < 1e-12
    coefficients, r_squared, max_residual = fit          # a plain triple too
    assert r_squared == fit.r_squared


def test_cells():
    assert tables.number_cell(float("nan")) == "–" and tables.number_cell(0.5, ".1e") == "5.0e-01"
    assert tables.interval_cell((0.5, 0.4, 0.6)) == "0.50 [0.40, 0.60]"
    assert tables.interval_cell((0.5, [0.4, 0.6], 10)) == "0.50 [0.40, 0.60]"
    assert tables.interval_cell((0.5, None, 0)) == "0.50"
    assert tables.interval_cell(float("inf")) == "–"
    text = tables.markdown_table(["a", "b"], [(1, 2)])
    assert text.splitlines() == ["| a | b |", "|---|---:|", "| 1 | 2 |"]
    with pytest.raises(ValueError, match="2 columns"):
        tables.markdown_table(["a", "b"], [(1,)])


@pytest.mark.parametrize("value, short", [("", False), ("0", False), ("no", False), ("1", True), ("yes", True)])
def test_short_mode_reads_the_environment(value, short):
    assert book.short_mode({"CHAOS_NAF_SHORT": value}) is short
    assert book.short_mode({}) is False


def test_sized_is_full_in_this_process():
    assert book.SHORT is book.short_mode()
    assert book.sized("full", "short") == ("short" if book.SHORT else "full")


def test_what_we_found_pastes_from_its_chapter(tmp_path):
    import json

    cells = [{"cell_type": "markdown", "source": ["# A chapter\n"]},
             {"cell_type": "markdown", "source": [
                 "## What we found\n", "\n", "- {glue:text}`n_held` of {glue:text}`n:d` learners, "
                 "{glue:md}`table:myst`.\n", "\n", "{glue:text}`ch_clock`\n", "\n", "## Exercises\n", "- not this\n"]}]
    path = tmp_path / "04_x.ipynb"
    path.write_text(json.dumps({"cells": cells}), encoding="utf-8")
    assert book.what_we_found(path) == ("- {glue:text}`04_x.ipynb::n_held:s` of {glue:text}`04_x.ipynb::n:d` learners, "
                                        "{glue}`04_x.ipynb::table`.")
    path.write_text(json.dumps({"cells": cells[:1]}), encoding="utf-8")
    with pytest.raises(LookupError, match="What we found"):
        book.what_we_found(path)


@pytest.mark.parametrize("log, words", [
    ([("estimate", True)], "its cached result (1 region estimate) was read from the cache"),
    ([("estimate", True), ("train", True)], "its cached results (1 region estimate, 1 training run) were all read"),
    ([("train", False)], "its cached result (1 training run) was computed, it was not in the cache yet"),
    ([("train", True), ("train", False)], "1 training run was read from the cache and 1 training run computed"),
    ([("loop", True), ("loop", True), ("train", False)], "2 closed loops were read from the cache"),
])
def test_the_clock_line_agrees_with_its_counts(monkeypatch, log, words):
    clock = book.ChapterClock()
    book.CACHE_LOG.extend(log)
    try:
        assert words in clock.summary()
    finally:
        del book.CACHE_LOG[len(book.CACHE_LOG) - len(log):]
