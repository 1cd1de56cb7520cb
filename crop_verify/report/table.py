"""The table engine: a ``Table`` of label and ``Stat`` cells, rendered as Markdown, LaTeX (booktabs) and CSV at
full precision; every table of the report is one."""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from typing import Any

from crop_verify.results import latex_escape
from crop_verify.stats import mean_std


@dataclass(frozen=True)
class Stat:
    """Per-seed values of one table cell, shown as mean +- std (and the mean certified width, if any), or as mean
    [lo, hi] when it carries a 95 % interval ``ci``."""

    values: tuple[float, ...]
    width: float | None = None
    bold: bool = False
    ci: tuple[float, float] | None = None

    @property
    def mean(self) -> float:
        return mean_std(self.values)[0]

    @property
    def std(self) -> float:
        return mean_std(self.values)[1]


Cell = str | Stat


def fmt(x: float) -> str:
    """Two decimals, or two significant digits below 0.01; "-" for NaN."""
    if x is None or math.isnan(x):
        return "-"
    return f"{x:.2f}" if x == 0 or abs(x) >= 0.01 else f"{x:.2g}"


def _tex(text: str) -> str:
    """LaTeX-escaped text, with the few non-ASCII symbols the report uses in math mode."""
    return latex_escape(text).replace("±", "$\\pm$").replace("Δ", "$\\Delta$")


@dataclass(frozen=True)
class Table:
    """A table with label columns (strings) and value columns (``Stat`` or strings); ``rules``: midrule rows;
    ``latex_columns``: a tabular column spec replacing the default (labels left, values centred)."""

    name: str
    title: str
    caption: str
    header: tuple[str, ...]
    rows: tuple[tuple[Cell, ...], ...]
    rules: tuple[int, ...] = ()
    latex_columns: str = ""

    def _text(self, cell: Cell, tex: bool) -> str:
        if isinstance(cell, str):
            return _tex(cell) if tex else cell.replace("|", "\\|")
        if not cell.values:
            return "-"
        pm = " $\\pm$ " if tex else " ± "
        if cell.ci is not None:
            text = f"{fmt(cell.mean)} [{fmt(cell.ci[0])}, {fmt(cell.ci[1])}]"
        else:
            text = fmt(cell.mean) + (pm + fmt(cell.std) if len(cell.values) > 1 else "")
        if cell.bold:
            text = f"\\textbf{{{text}}}" if tex else f"**{text}**"
        if cell.width is not None:
            text += f" {{\\scriptsize [{fmt(cell.width)}]}}" if tex else f" [{fmt(cell.width)}]"
        return text

    def markdown(self) -> str:
        lines = ["| " + " | ".join(self.header) + " |", "|" + "|".join("---" for _ in self.header) + "|"]
        lines += ["| " + " | ".join(self._text(c, False) for c in row) + " |" for row in self.rows]
        return "\n".join(lines) + "\n"

    def latex(self) -> str:
        labels = sum(isinstance(c, str) for c in self.rows[0]) if self.rows else 1
        spec = self.latex_columns or "l" * labels + "c" * (len(self.header) - labels)
        lines = [f"% {self.title}: {self.caption}", f"\\begin{{tabular}}{{{spec}}}", "\\toprule",
                 " & ".join(f"\\textbf{{{_tex(h)}}}" for h in self.header) + " \\\\", "\\midrule"]
        for i, row in enumerate(self.rows):
            if i in self.rules:
                lines.append("\\midrule")
            lines.append(" & ".join(self._text(c, True) for c in row) + " \\\\")
        return "\n".join([*lines, "\\bottomrule", "\\end{tabular}"]) + "\n"

    def csv(self) -> str:
        """Wide CSV at full precision: a value column becomes ``mean``, ``std``, ``n`` (and ``width``) columns."""
        stat_cols = {j for row in self.rows for j, c in enumerate(row) if isinstance(c, Stat)}
        widths = {j for row in self.rows for j, c in enumerate(row) if isinstance(c, Stat) and c.width is not None}
        cis = {j for row in self.rows for j, c in enumerate(row) if isinstance(c, Stat) and c.ci is not None}
        header: list[str] = []
        for j, h in enumerate(self.header):
            if j in stat_cols:
                header += [f"{h} mean", f"{h} std", f"{h} n"] + ([f"{h} width"] if j in widths else [])
                header += [f"{h} ci95 low", f"{h} ci95 high"] if j in cis else []
            else:
                header.append(h)
        out = io.StringIO()
        writer = csv.writer(out, lineterminator="\n")
        writer.writerow(header)
        for row in self.rows:
            cells: list[Any] = []
            for j, c in enumerate(row):
                if j in stat_cols:
                    s = c if isinstance(c, Stat) else Stat(())
                    cells += [repr(s.mean), repr(s.std), len(s.values)]
                    if j in widths:
                        cells.append("" if s.width is None else repr(s.width))
                    if j in cis:
                        cells += ["", ""] if s.ci is None else [repr(s.ci[0]), repr(s.ci[1])]
                else:
                    cells.append(c)
            writer.writerow(cells)
        return out.getvalue()


def bold_best(cells: list[Stat], higher: bool) -> list[Stat]:
    """Bold the best mean (every cell that ties it), unless all cells tie."""
    means = [c.mean for c in cells if c.values]
    if len(set(means)) < 2:
        return cells
    best = max(means) if higher else min(means)
    return [Stat(c.values, c.width, bool(c.values) and c.mean == best, c.ci) for c in cells]
