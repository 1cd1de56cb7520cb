"""The report's table engine (crop_verify.report.table): CSV at full precision, the best cell in bold."""

from __future__ import annotations

import csv
import math

import pytest

from crop_verify.report.table import Stat, Table, bold_best, fmt


def test_table_csv_keeps_full_precision():
    table = Table("t", "T", "c", ("a", "b"), (("x", Stat((1 / 3, 2 / 3))),))
    [_, row] = list(csv.reader(table.csv().splitlines()))
    assert float(row[1]) == 0.5 and float(row[2]) == pytest.approx(math.sqrt(2 / 36)) and row[3] == "2"


def test_best_is_bold_with_ties_and_not_when_all_tie():
    cells = [Stat((1.0, 2.0)), Stat((0.5,)), Stat(()), Stat((0.5, 0.5))]
    assert [c.bold for c in bold_best(cells, higher=False)] == [False, True, False, True]
    assert [c.bold for c in bold_best(cells, higher=True)] == [True, False, False, False]
    assert not any(c.bold for c in bold_best([Stat((0.0,)), Stat((0.0, 0.0))], higher=True))


def test_table_renders_markdown_latex_and_ci_cells():
    table = Table("t", "T", "cap", ("label", "value"), (("a|b", Stat((1.0,), ci=(0.5, 1.5))), ("c", Stat(()))),
                  rules=(1,))
    assert table.markdown().splitlines()[2] == "| a\\|b | 1.00 [0.50, 1.50] |"
    tex = table.latex()
    assert tex.count("\\midrule") == 2 and "% T: cap" in tex
    header = next(csv.reader(table.csv().splitlines()))
    assert header == ["label", "value mean", "value std", "value n", "value ci95 low", "value ci95 high"]
    assert fmt(math.nan) == "-" and fmt(0.001234) == "0.0012" and fmt(2.0) == "2.00"
