"""The paper's report from what an experiment's runs recorded: Tables I and II, Figs. 4 and 5, checks and claims.

``build_report(RUNS_DIR, OUT)`` reads every run dir ``RUNS/<env>/<method>/seed<k>/`` (``metrics.csv``,
``verification.json``, ``evaluation.json``, ``done``) and writes ``OUT/report.md`` with the tables and figures,
``OUT/tables/*.{csv,tex}`` (CSV at full precision, LaTeX booktabs) and ``OUT/figures/*.{png,pdf}``. Only complete
runs (``done``) enter the statistics. Every verdict in "Does the paper reproduce?" is computed from the numbers.

Modules: ``runs`` (loading, per-run numbers), ``table`` (the table engine), ``tables`` (Tables I, II, the paper's
numbers), ``curves`` (Figs. 4 and 5), ``compare`` (sampled vs certified, PPO_CROP vs each baseline), ``sweep``
(the penalty coefficients' pilot sweep), ``claims``,
``context`` (what a section reads) and ``assemble`` (the sections in order, ``build_report``).
"""

from crop_verify.report.assemble import SECTIONS, build_report, table_timing
from crop_verify.report.claims import (
    Claim,
    claim_best,
    claim_cost_limit,
    claim_fewest_successes,
    claim_increasing,
    claim_more_properties,
    claims,
)
from crop_verify.report.compare import (
    Comparison,
    comparisons,
    consistency_rows,
    holm,
    table_comparisons,
    table_consistency,
)
from crop_verify.report.context import Context, ReportError, Section
from crop_verify.report.curves import curve, curve_panels
from crop_verify.report.runs import RunRecord, load_runs, metric_values, read_metrics, short_env
from crop_verify.report.table import Stat, Table, bold_best, fmt
from crop_verify.report.tables import table_evaluation, table_paper, table_verification

__all__ = ["SECTIONS", "Claim", "Comparison", "Context", "ReportError", "RunRecord", "Section", "Stat", "Table",
           "bold_best", "build_report", "claim_best", "claim_cost_limit", "claim_fewest_successes",
           "claim_increasing", "claim_more_properties", "claims", "comparisons", "consistency_rows", "curve",
           "curve_panels", "fmt", "holm", "load_runs", "metric_values", "read_metrics", "short_env",
           "table_comparisons", "table_consistency", "table_evaluation", "table_paper", "table_timing",
           "table_verification"]
