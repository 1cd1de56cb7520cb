"""What every section of the report reads (``Context``) and how a section writes a table (``Context.table``)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

from crop_verify.experiment import ExperimentConfig
from crop_verify.io import atomic_write_text
from crop_verify.report.runs import ReportError, RunRecord
from crop_verify.report.table import Table

__all__ = ["Context", "ReportError", "Section"]


@dataclass(frozen=True)
class Context:
    """The report's inputs: every run dir found (``found``), the complete ones (``runs``, the only ones in the
    statistics), their envs and methods in registry order, the experiment record, the options, and ``out``."""

    runs_dir: Path
    out: Path
    found: tuple[RunRecord, ...]
    runs: tuple[RunRecord, ...]
    envs: tuple[str, ...]
    methods: tuple[str, ...]
    config: ExperimentConfig | None
    experiment_command: str
    command: str
    window: int
    fraction: float
    seed: int
    derived_limits: Mapping[str, float]
    """LPPO's cost limits the runner derived from the penalty-based runs (``cost_limits.json``), by env."""
    sweep_dir: Path | None = None
    """A dir of pilot training runs of the penalty coefficients (the "Penalty coefficients" section), if any."""

    @property
    def cost_limits(self) -> dict[str, float]:
        """LPPO's cost limit per env: the configured ones, else the derived ones."""
        return {**self.derived_limits, **(self.config.cost_limits if self.config else {})}

    def write(self, table: Table) -> None:
        """Write ``table`` as ``out/tables/<name>.csv`` and ``.tex``."""
        atomic_write_text(self.out / "tables" / f"{table.name}.csv", table.csv())
        atomic_write_text(self.out / "tables" / f"{table.name}.tex", table.latex())

    def table(self, table: Table) -> list[str]:
        """Write ``table`` and return its Markdown subsection: title, table, caption with links to the files."""
        self.write(table)
        return [f"### {table.title}", "", table.markdown(), f"*{table.caption}* "
                f"([CSV](tables/{table.name}.csv), [LaTeX](tables/{table.name}.tex))", ""]


Section = Callable[[Context], list[str]]
"""A part of the report: the Markdown lines it adds (writing its tables and figures on the way)."""
