"""The paper's report from what an experiment's runs recorded: Tables I and II, Figs. 4 and 5, checks and claims.

``build_report(RUNS_DIR, OUT)`` reads every run dir ``RUNS/<env>/<method>/seed<k>/`` (``metrics.csv``,
``verification.json``, ``evaluation.json``, ``done``) and writes ``OUT/report.md`` with the tables and figures,
``OUT/tables/*.{csv,tex}`` (CSV at full precision, LaTeX booktabs) and ``OUT/figures/*.{png,pdf}``. Only complete
runs (``done``) enter the statistics. Every verdict in "Does the paper reproduce?" is computed from the numbers.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from crop_verify import plots
from crop_verify.errors import InputError
from crop_verify.experiment import (
    COST_LIMITS_FILE,
    ENVS,
    EXPERIMENT_FILE,
    METHODS,
    POST_STEPS,
    SUMMARY_FILE,
    TIMING_FILE,
    ConfigError,
    ExperimentConfig,
    read_experiment,
)
from crop_verify.io import atomic_write_text
from crop_verify.results import latex_escape, load_results
from crop_verify.stats import bootstrap_diff_ci, mean_ci, mean_std, t_two_sided_p, welch_test

OURS = "ppo_crop"
ALPHA = 0.05
# ppo_violation's training violation is measured on the hard-coded properties, everyone else's on CROP's collected
# ones: the two numbers are not the same quantity, so that metric is not compared across them.
INCOMPARABLE = {"mean_violation": ("ppo_violation",)}


def comparable_methods(methods: Sequence[str], metric: str) -> list[str]:
    """The methods whose ``metric`` measures the same quantity (see ``INCOMPARABLE``)."""
    return [m for m in methods if m not in INCOMPARABLE.get(metric, ())]
TRAIN_METRICS = {"success_rate": "success rate", "mean_episode_cost": "cost per episode",
                 "mean_violation": "violation (%)"}
EVAL_METRICS = {"eval_success_rate": "success rate", "mean_collisions": "collisions", "mean_cost": "steps in contact",
                "stuck_rate": "stuck share", "mean_episode_violation": "mean violation",
                "mean_violation_pct": "violation per unsafe step (%)"}
HIGHER_IS_BETTER = {"success_rate", "successes", "eval_success_rate"}
EVAL_FIELDS = {"eval_success_rate": "success_rate"}
"""Evaluation metrics whose ``evaluation.json`` key is also a training metric's name."""
COLOURS = {m: f"C{i}" for i, m in enumerate(METHODS)}


# ---------------------------------------------------------------- runs


@dataclass(frozen=True)
class RunRecord:
    """What one run dir recorded; ``metrics`` maps a metrics.csv column to its values (NaN where empty)."""

    method: str
    env: str
    seed: int
    dir: Path
    done: bool
    metrics: Mapping[str, np.ndarray] = field(default_factory=dict)
    verification: Mapping[str, Any] | None = None
    evaluation: Mapping[str, Any] | None = None
    timing: Mapping[str, float] = field(default_factory=dict)
    also_verification: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    """Results documents of further property sets (``verification_<name>.json``), by set name."""


def _env_id(key: str) -> str:
    return next((e for e in ENVS if e.rsplit("/", 1)[-1] == key), key)


def short_env(env: str) -> str:
    """``crop_verify/FixedObstacles-v0`` -> ``FixedObstacles``."""
    return env.rsplit("/", 1)[-1].split("-v")[0]


def read_metrics(path: Path) -> dict[str, np.ndarray]:
    with path.open(newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}

    def number(v: str | None) -> float:
        try:
            return float(v) if v not in (None, "") else math.nan
        except ValueError:
            return math.nan

    return {key: np.array([number(r.get(key)) for r in rows]) for key in rows[0]}


def load_runs(runs_dir: str | Path) -> list[RunRecord]:
    """Every run dir under ``runs_dir`` (``<env>/<method>/seed<k>``), in method, env, seed order."""
    runs = []
    for path in sorted(Path(runs_dir).glob("*/*/seed*")):
        if not path.is_dir() or not path.name[4:].isdigit():
            continue
        env, method, seed = _env_id(path.parent.parent.name), path.parent.name, int(path.name[4:])
        metrics = read_metrics(path / "metrics.csv") if (path / "metrics.csv").is_file() else {}
        verification = load_results(path / "verification.json") if (path / "verification.json").is_file() else None
        evaluation = (json.loads((path / "evaluation.json").read_text(encoding="utf-8"))
                      if (path / "evaluation.json").is_file() else None)
        timing = json.loads((path / TIMING_FILE).read_text(encoding="utf-8")) if (path / TIMING_FILE).is_file() else {}
        also = {f.stem.removeprefix("verification_"): load_results(f) for f in sorted(path.glob("verification_*.json"))}
        runs.append(RunRecord(method, env, seed, path, (path / "done").exists(), metrics, verification, evaluation,
                              timing, also))
    methods, envs = {m: i for i, m in enumerate(METHODS)}, {e: i for i, e in enumerate(ENVS)}
    return sorted(runs, key=lambda r: (methods.get(r.method, len(methods)), r.method, envs.get(r.env, len(envs)),
                                       r.env, r.seed))


def _ordered(values: Sequence[str], reference: Sequence[str]) -> list[str]:
    return sorted(set(values), key=lambda v: (reference.index(v) if v in reference else len(reference), v))


# ---------------------------------------------------------------- tables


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


def _bold_best(cells: list[Stat], higher: bool) -> list[Stat]:
    """Bold the best mean (every cell that ties it), unless all cells tie."""
    means = [c.mean for c in cells if c.values]
    if len(set(means)) < 2:
        return cells
    best = max(means) if higher else min(means)
    return [Stat(c.values, c.width, bool(c.values) and c.mean == best, c.ci) for c in cells]


# ---------------------------------------------------------------- the numbers


def complete(runs: Sequence[RunRecord]) -> list[RunRecord]:
    return [r for r in runs if r.done]


def select(runs: Sequence[RunRecord], env: str, method: str) -> list[RunRecord]:
    return [r for r in runs if r.env == env and r.method == method]


def verification_values(runs: Sequence[RunRecord], prop: str | Sequence[str] | None
                        ) -> tuple[list[float], list[float]]:
    """Per run: the certified midpoint of property ``prop`` and its width; for several names (or ``None``: all
    properties) their sums, over runs that verified every one of them."""
    names = [prop] if isinstance(prop, str) else prop
    mids, widths = [], []
    for r in runs:
        if r.verification is None:
            continue
        rows = [row for row in r.verification["results"] if names is None or row["name"] in names]
        if rows and (names is None or len(rows) == len(names)):
            mids.append(sum(row["violation_pct"] for row in rows))
            widths.append(sum(row["violation_upper_pct"] - row["violation_lower_pct"] for row in rows))
    return mids, widths


def final_value(run: RunRecord, column: str, fraction: float) -> float:
    """Mean of ``column`` over the last ``fraction`` of the run's updates (at least one), NaN if absent."""
    values = run.metrics.get(column)
    if values is None or not len(values):
        return math.nan
    k = max(1, int(math.ceil(len(values) * fraction)))
    tail = values[-k:]
    return float(np.nanmean(tail)) if np.isfinite(tail).any() else math.nan


def metric_values(runs: Sequence[RunRecord], metric: str, fraction: float) -> list[float]:
    """Per run: a training metric at convergence, an evaluation metric, or ``certified_sum`` (Table I's SUM)."""
    if metric == "certified_sum":
        return verification_values(runs, None)[0]
    if metric in EVAL_METRICS:
        key = EVAL_FIELDS.get(metric, metric)
        return [float(r.evaluation[key]) for r in runs if r.evaluation is not None and key in r.evaluation]
    return [v for v in (final_value(r, metric, fraction) for r in runs) if not math.isnan(v)]


def property_names(runs: Sequence[RunRecord]) -> list[str]:
    names: list[str] = []
    for r in runs:
        for row in (r.verification or {}).get("results", []):
            if row["name"] not in names:
                names.append(row["name"])
    return names


def table_verification(runs: Sequence[RunRecord], env: str, methods: Sequence[str], set_name: str = "") -> Table:
    """Table I for ``env``: certified violation per property and method, and the SUM row; with ``set_name``, of
    that further property set (``verification_<set_name>.json``) instead of the main one."""
    if set_name:
        runs = [replace(r, verification=r.also_verification.get(set_name)) for r in runs]
    groups = {m: select(runs, env, m) for m in methods}
    rows: list[tuple[Cell, ...]] = []
    for prop in [*property_names(runs), None]:
        cells = [Stat(tuple(v), float(np.mean(w)) if w else None) for v, w in
                 (verification_values(groups[m], prop) for m in methods)]
        rows.append(("SUM" if prop is None else prop, *(_bold_best(cells, False) if prop is None else cells)))
    n = {m: sum(r.verification is not None for r in groups[m]) for m in methods}
    which = f"property of `{set_name}`" if set_name else "hard-coded property"
    return Table(f"table1_{short_env(env)}" + (f"_{set_name}" if set_name else ""),
                 f"Table I ({short_env(env)}" + (f", {set_name})" if set_name else ")"),
                 f"Certified violation (%) of each {which} at convergence: midpoint of the certified "
                 "interval, mean ± std over seeds; in brackets the mean width (upper - lower) of the certified "
                 "interval, so each run's true value lies within ± width/2 of its midpoint. SUM: per-seed sum over "
                 "the properties; lowest in bold.",
                 ("property", *(f"{m} (n={n[m]})" for m in methods)), tuple(rows), (len(rows) - 1,))


def evaluation_stat(runs: Sequence[RunRecord], metric: str) -> Stat:
    """One Table II cell: the per-seed values with a 95 % interval, Student's t over seeds, or for a single seed
    the interval over its episodes that ``evaluate`` recorded (none for older evaluation files)."""
    values = tuple(metric_values(runs, metric, 1.0))
    if len(values) > 1:
        return Stat(values, ci=mean_ci(values))
    ci = next((r.evaluation.get("ci95", {}).get(EVAL_FIELDS.get(metric, metric)) for r in runs if r.evaluation), None)
    return Stat(values, ci=tuple(ci) if values and ci else None)


def table_evaluation(runs: Sequence[RunRecord], envs: Sequence[str], methods: Sequence[str]) -> Table:
    """Table II: evaluation-env successes, collisions, contact, stuck episodes and violation per training env and
    method, each with a 95 % interval."""
    rows: list[tuple[Cell, ...]] = []
    rules = []
    env_name = next((str(r.evaluation.get("env")) for r in runs if r.evaluation), "the evaluation env")
    episodes = next((r.evaluation.get("episodes") for r in runs if r.evaluation), None)
    stuck = next((r.evaluation.get("stuck_steps") for r in runs if r.evaluation), None)
    for env in envs:
        rules.append(len(rows))
        columns = []
        for metric in EVAL_METRICS:
            cells = [evaluation_stat(select(runs, env, m), metric) for m in methods]
            columns.append(_bold_best(cells, metric in HIGHER_IS_BETTER))
        for i, m in enumerate(methods):
            n = sum(r.evaluation is not None for r in select(runs, env, m))
            rows.append((short_env(env), f"{m} (n={n})", *(col[i] for col in columns)))
    per = f" ({episodes} episodes per policy, the same seeds for every method)" if episodes else ""
    pinned = f"{stuck} steps" if stuck else "a run of steps"
    return Table("table2_evaluation", "Table II (evaluation)",
                 f"Policies trained on each env, evaluated on {env_name}{per}: success rate; per episode the "
                 "collisions (contact onsets) and the steps in contact (the cost); the share of stuck episodes (in "
                 f"contact for {pinned} in a row); the mean violation (the sum over the episode's unsafe steps of the "
                 "sampled violation of the properties collected from them, as in the paper, at most the steps in "
                 "contact); and that violation per unsafe step in percent (training's metric). Mean over seeds with "
                 "its 95 % interval (Student's t over seeds; with one seed, over its episodes); best in bold.",
                 ("trained on", "method", *EVAL_METRICS.values()), tuple(rows), tuple(rules[1:]))


def consistency_rows(runs: Sequence[RunRecord]) -> list[dict[str, Any]]:
    """Per run and property: is the sampled estimate inside the certified interval, does its 95 % CI overlap it?"""
    out = []
    for r in runs:
        for row in (r.verification or {}).get("results", []):
            lo, hi, s = row["violation_lower_pct"], row["violation_upper_pct"], row["sampled_violation_pct"]
            c_lo, c_hi = row["sampled_ci95_pct"]
            out.append({"env": r.env, "method": r.method, "seed": r.seed, "property": row["name"],
                        "inside": lo <= s <= hi, "overlap": c_lo <= hi and lo <= c_hi,
                        "distance": max(lo - s, s - hi, 0.0), "width": hi - lo, "samples": row["samples"]})
    return out


def table_consistency(rows: Sequence[Mapping[str, Any]], envs: Sequence[str]) -> Table:
    """The sampled-vs-certified check per env and property, over all methods and seeds."""
    out: list[tuple[Cell, ...]] = []
    rules = []
    for env in envs:
        rules.append(len(out))
        for prop in dict.fromkeys(r["property"] for r in rows if r["env"] == env):
            sel = [r for r in rows if r["env"] == env and r["property"] == prop]
            n = len(sel)
            out.append((short_env(env), prop, f"{sum(r['inside'] for r in sel)}/{n}",
                        f"{sum(r['overlap'] for r in sel)}/{n}", fmt(max(r["distance"] for r in sel)),
                        fmt(float(np.mean([r["width"] for r in sel])))))
    return Table("sampled_vs_certified", "Sampled vs certified",
                 "Per env and property, over every method and seed: how often the sampled estimate (the estimator "
                 "training uses) lies inside the certified interval, how often its Wilson 95 % interval overlaps it, "
                 "the largest distance (percentage points) of a sampled estimate outside it, and the mean certified "
                 "width.",
                 ("env", "property", "sampled inside", "95% CI overlaps", "max distance (pp)", "mean width (pp)"),
                 tuple(out), tuple(rules[1:]))


@dataclass(frozen=True)
class Comparison:
    env: str
    metric: str
    baseline: str
    ours: tuple[float, ...]
    theirs: tuple[float, ...]
    diff: float
    ci: tuple[float, float] | None
    t: float
    df: float
    p: float
    p_holm: float = math.nan

    @property
    def better(self) -> bool:
        """Whether ours is better in the means (higher or lower, as the metric wants)."""
        return self.diff > 0 if self.metric in HIGHER_IS_BETTER else self.diff < 0


def holm(p: Sequence[float]) -> list[float]:
    """Holm-Bonferroni adjusted p-values (NaN stays NaN and does not count)."""
    idx = sorted((i for i, v in enumerate(p) if not math.isnan(v)), key=lambda i: p[i])
    out, running = [math.nan] * len(p), 0.0
    for rank, i in enumerate(idx):
        running = max(running, min(1.0, (len(idx) - rank) * p[i]))
        out[i] = running
    return out


def comparisons(runs: Sequence[RunRecord], envs: Sequence[str], methods: Sequence[str], fraction: float,
                seed: int = 0) -> list[Comparison]:
    """PPO_CROP against each baseline on every key metric: mean difference, bootstrap 95 % CI, Welch's test."""
    out = []
    metrics = ["certified_sum", *TRAIN_METRICS, *EVAL_METRICS]
    for env in envs:
        for metric in metrics:
            ours = metric_values(select(runs, env, OURS), metric, fraction)
            for baseline in (m for m in comparable_methods(methods, metric) if m != OURS):
                theirs = metric_values(select(runs, env, baseline), metric, fraction)
                if not ours or not theirs:  # e.g. an evaluation metric that older evaluation files lack
                    continue
                w = welch_test(ours, theirs)
                diff = float(np.mean(ours) - np.mean(theirs)) if ours and theirs else math.nan
                out.append(Comparison(env, metric, baseline, tuple(ours), tuple(theirs), diff,
                                      bootstrap_diff_ci(ours, theirs, seed=seed),
                                      w.t if w else math.nan, w.df if w else math.nan, w.p if w else math.nan))
    adjusted = holm([c.p for c in out])
    return [Comparison(**{**c.__dict__, "p_holm": a}) for c, a in zip(out, adjusted)]


METRIC_LABELS = {"certified_sum": "certified SUM (%)", **{k: f"{v} (training)" for k, v in TRAIN_METRICS.items()},
                 **{k: f"{v} (evaluation)" for k, v in EVAL_METRICS.items()}}


def _p(p: float) -> str:
    return "-" if math.isnan(p) else ("<0.001" if p < 0.001 else f"{p:.3f}")


def _p_is(p: float) -> str:
    """``p = 0.212`` or ``p < 0.001`` (``p = -`` when untestable)."""
    text = _p(p)
    return f"p {text[0]} {text[1:]}" if text.startswith("<") else f"p = {text}"


def table_comparisons(comps: Sequence[Comparison]) -> Table:
    rows: list[tuple[Cell, ...]] = []
    rules = []
    for i, c in enumerate(comps):
        if i and comps[i - 1].env != c.env:
            rules.append(i)
        ci = "-" if c.ci is None else f"[{fmt(c.ci[0])}, {fmt(c.ci[1])}]"
        side = ("better" if c.better else "worse") + ("" if c.p < ALPHA else " (n.s.)")
        verdict = "-" if math.isnan(c.p) else side
        rows.append((short_env(c.env), METRIC_LABELS[c.metric], c.baseline, f"{len(c.ours)} vs {len(c.theirs)}",
                     fmt(c.diff), ci, fmt(c.t), fmt(c.df), _p(c.p), _p(c.p_holm), verdict))
    return Table("comparisons", "PPO_CROP vs each baseline",
                 "Difference of means (ppo_crop - baseline) over seeds, its 95 % percentile-bootstrap interval (10,000 "
                 "resamples of the seeds of each group), Welch's unequal-variance t-test (two-sided), and the "
                 f"Holm-adjusted p over all {len(comps)} comparisons; n.s.: p >= {ALPHA} uncorrected.",
                 ("env", "metric", "baseline", "seeds", "Δ mean", "95% bootstrap CI", "Welch t", "df", "p",
                  "p (Holm)", "ppo_crop is"), tuple(rows), tuple(rules))


# The paper's numbers (Sec. IV), quoted to set these runs beside them. Table I covers the five properties of prior
# work, named here as in properties/hardcoded.json (P_up, P_right, P_left, P_up-right, P_up-left); its SUM has no std.
PAPER_PROPERTIES = ("P_forward", "P_right", "P_left", "P_forward_right", "P_forward_left")
PAPER_TABLE_I_SUM = {ENVS[1]: {"ppo_cost": 2.17, "ppo_crop": 1.66, "ppo_violation": 1.83, "lppo": 2.03},
                     ENVS[0]: {"ppo_cost": 2.58, "ppo_crop": 1.74, "ppo_violation": 1.89, "lppo": 2.22}}
# Table II's successes are out of 10 episodes, given here as rates.
PAPER_TABLE_II = {"ppo_cost": {"eval_success_rate": (0.84, 0.15), "mean_cost": (2.4, 0.5),
                               "mean_episode_violation": (2.1, 0.5)},
                  "ppo_crop": {"eval_success_rate": (0.88, 0.08), "mean_cost": (1.8, 0.9),
                               "mean_episode_violation": (1.3, 0.6)},
                  "ppo_violation": {"eval_success_rate": (0.82, 0.06), "mean_cost": (84.9, 28.6),
                                    "mean_episode_violation": (79.7, 30.7)},
                  "lppo": {"eval_success_rate": (0.40, 0.09), "mean_cost": (2.1, 1.6),
                           "mean_episode_violation": (1.8, 1.3)}}


def table_paper(runs: Sequence[RunRecord], envs: Sequence[str], methods: Sequence[str]) -> Table:
    """The paper's Table I SUM (its five properties) and Table II beside the same quantities of these runs."""
    rows: list[tuple[Cell, ...]] = []
    for env in envs:
        for m in methods:
            paper = PAPER_TABLE_I_SUM.get(_env_id(f"{short_env(env)}-v0"), {}).get(m)
            if paper is not None:
                ours = verification_values(select(runs, env, m), PAPER_PROPERTIES)[0]
                rows.append(("Table I SUM (5 properties)", short_env(env), m, fmt(paper), Stat(tuple(ours)),
                             fmt(float(np.mean(ours)) - paper) if ours else "-"))
    rules = [len(rows)] if rows else []
    for env in envs:
        for m in methods:
            for metric, (mean, std) in PAPER_TABLE_II.get(m, {}).items():
                ours = metric_values(select(runs, env, m), metric, 1.0)
                rows.append((f"Table II {EVAL_METRICS[metric]}", f"trained on {short_env(env)}", m,
                             f"{fmt(mean)} ± {fmt(std)}", Stat(tuple(ours)),
                             fmt(float(np.mean(ours)) - mean) if ours else "-"))
    return Table("paper_vs_runs", "The paper's numbers beside these runs",
                 "Table I: the paper's SUM of certified violation (%) over the five properties of prior work (no std "
                 "given) and these runs' SUM over the same five (midpoints). Table II: the paper's evaluation "
                 "numbers (training env not stated) and these runs' per training env. Mean ± std over seeds.",
                 ("quantity", "env", "method", "paper", "these runs", "difference"), tuple(rows), tuple(rules))


# ---------------------------------------------------------------- curves


def _smooth(y: np.ndarray, window: int) -> np.ndarray:
    if window <= 1 or len(y) < 2:
        return y
    window = min(window, len(y))
    kernel = np.ones(window)
    valid = np.isfinite(y)
    num = np.convolve(np.where(valid, y, 0.0), kernel, mode="full")[: len(y)]
    den = np.convolve(valid.astype(float), kernel, mode="full")[: len(y)]
    with np.errstate(invalid="ignore", divide="ignore"):
        return num / den


def curve(runs: Sequence[RunRecord], column: str, window: int, points: int = 200) -> plots.Curve | None:
    """Mean and std over seeds of ``column`` vs env steps, each seed smoothed (trailing mean of ``window``
    updates, empty cells skipped) and interpolated onto the env-step range all seeds cover; NaN where a seed has
    no value yet (before its first episode ends)."""
    series = []
    for r in runs:
        x, y = r.metrics.get("env_steps"), r.metrics.get(column)
        if x is None or y is None or not len(x):
            continue
        keep = np.isfinite(x)
        series.append((x[keep], _smooth(y[keep], window)))
    if not series:
        return None
    start, stop = max(s[0][0] for s in series), min(s[0][-1] for s in series)
    grid = np.linspace(start, stop, points) if stop > start else np.array([start])
    ys = np.array([np.interp(grid, x, y) for x, y in series])
    std = ys.std(axis=0, ddof=1) if len(ys) > 1 else np.zeros(len(grid))
    return grid, ys.mean(axis=0), std


def curve_panels(runs: Sequence[RunRecord], envs: Sequence[str], methods: Sequence[str], columns: Sequence[str],
                 window: int) -> dict[tuple[str, str], dict[str, plots.Curve]]:
    panels: dict[tuple[str, str], dict[str, plots.Curve]] = {}
    for env in envs:
        for column in columns:
            for m in methods:
                c = curve(select(runs, env, m), column, window)
                if c is not None:
                    panels.setdefault((env, column), {})[m] = c
    return panels


# ---------------------------------------------------------------- claims


@dataclass(frozen=True)
class Claim:
    """A claim of the paper, where it is made, and the computed verdict with its evidence."""

    where: str
    claim: str
    verdict: str
    evidence: str


def _means(runs: Sequence[RunRecord], env: str, methods: Sequence[str], metric: str, fraction: float
           ) -> dict[str, list[float]]:
    return {m: metric_values(select(runs, env, m), metric, fraction) for m in methods}


def _summ(values: Sequence[float]) -> str:
    mean, std = mean_std(values)
    return f"{fmt(mean)} ± {fmt(std)} (n={len(values)})"


def claim_best(runs: Sequence[RunRecord], env: str, methods: Sequence[str], metric: str, fraction: float,
               who: str = OURS, comparable: bool = False) -> tuple[str, str]:
    """Verdict for "``who`` is the best on ``metric``" (or, with ``comparable``, "not significantly worse")."""
    methods = comparable_methods(methods, metric)
    values = _means(runs, env, methods, metric, fraction)
    others = [m for m in methods if m != who and values[m]]
    if not values.get(who) or not others:
        return "not testable", f"no {METRIC_LABELS[metric]} for {who} and a baseline in {short_env(env)}"
    higher = metric in HIGHER_IS_BETTER
    evidence = "; ".join(f"{m} {_summ(values[m])}" for m in [who, *others])
    worse_means, significantly_worse, not_significant = [], [], []
    for m in others:
        w = welch_test(values[who], values[m])
        ahead = (np.mean(values[who]) > np.mean(values[m])) == higher and np.mean(values[who]) != np.mean(values[m])
        p = w.p if w else math.nan
        if not ahead:
            worse_means.append(m)
            if p < ALPHA:
                significantly_worse.append(m)
        elif not p < ALPHA:
            not_significant.append(m)
        evidence += f"; vs {m}: Welch {_p_is(p)}"
    if comparable:
        if significantly_worse:
            return "does not reproduce", f"significantly worse than {', '.join(significantly_worse)}. {evidence}"
        return "reproduces", f"not significantly worse than any baseline. {evidence}"
    if worse_means:
        return "does not reproduce", f"not ahead of {', '.join(worse_means)} in the means. {evidence}"
    if not_significant:
        return "direction only", f"ahead in the means, not significant against {', '.join(not_significant)}. " \
                                 f"{evidence}"
    return "reproduces", f"ahead of every baseline, each at p < {ALPHA}. {evidence}"


def claim_cost_limit(runs: Sequence[RunRecord], env: str, limit: float | None, fraction: float) -> tuple[str, str]:
    """Verdict for "LPPO's cost per episode at convergence is within its limit" (mean over seeds)."""
    values = metric_values(select(runs, env, "lppo"), "mean_episode_cost", fraction)
    if not values or limit is None:
        return "not testable", f"no lppo cost or cost limit for {short_env(env)}"
    within = sum(v <= limit for v in values)
    verdict = "reproduces" if np.mean(values) <= limit else "does not reproduce"
    return verdict, f"lppo cost per episode at convergence {_summ(values)} vs limit {fmt(limit)}; " \
                    f"{within}/{len(values)} seeds within the limit"


def _mean_used(runs: Sequence[RunRecord]) -> list[float]:
    """Per run: the mean of ``properties_used`` over the updates that have it."""
    used = (r.metrics.get("properties_used", np.array([])) for r in runs)
    return [float(np.mean(u[np.isfinite(u)])) for u in used if np.isfinite(u).any()]


def claim_more_properties(runs: Sequence[RunRecord], env: str) -> tuple[str, str]:
    """Verdict for "ppo_crop uses more properties for the violation than ppo_violation" (Fig. 5)."""
    ours, theirs = _mean_used(select(runs, env, OURS)), _mean_used(select(runs, env, "ppo_violation"))
    if not ours or not theirs:
        return "not testable", f"no properties_used for ppo_crop and ppo_violation in {short_env(env)}"
    w = welch_test(ours, theirs)
    p = w.p if w else math.nan
    evidence = f"mean over training: ppo_crop {_summ(ours)}, ppo_violation {_summ(theirs)}; Welch {_p_is(p)}"
    if np.mean(ours) <= np.mean(theirs):
        return "does not reproduce", evidence
    return ("reproduces" if p < ALPHA else "direction only"), evidence


def claim_increasing(runs: Sequence[RunRecord], env: str) -> tuple[str, str]:
    """Whether ppo_crop's properties_used grows by the end of training: last quarter vs second quarter, paired."""
    diffs = []
    for r in select(runs, env, OURS):
        y = r.metrics.get("properties_used")
        if y is None or len(y) < 4:
            continue
        q = len(y) // 4
        diffs.append(float(np.nanmean(y[-q:]) - np.nanmean(y[q:2 * q])))
    if not diffs:
        return "not testable", f"no ppo_crop run in {short_env(env)} with 4 or more updates"
    d = np.asarray(diffs)
    p = math.nan
    if len(d) > 1 and d.std(ddof=1) > 0:
        p = t_two_sided_p(float(d.mean() / (d.std(ddof=1) / math.sqrt(len(d)))), len(d) - 1)
    evidence = (f"last quarter minus second quarter of training, per seed: mean {fmt(float(d.mean()))}, "
                f"{int((d > 0).sum())}/{len(d)} seeds up; paired t-test {_p_is(p)}")
    if d.mean() <= 0:
        return "does not reproduce", evidence
    return ("reproduces" if p < ALPHA else "direction only"), evidence


def claim_fewest_successes(runs: Sequence[RunRecord], env: str, methods: Sequence[str], fraction: float
                           ) -> tuple[str, str]:
    """Verdict for "LPPO has the lowest success rate at convergence"."""
    values = {m: v for m, v in _means(runs, env, methods, "success_rate", fraction).items() if v}
    if "lppo" not in values or len(values) < 2:
        return "not testable", f"no success rates for lppo and another method in {short_env(env)}"
    lowest = min(values, key=lambda m: np.mean(values[m]))
    evidence = "; ".join(f"{m} {_summ(v)}" for m, v in values.items())
    return ("reproduces" if lowest == "lppo" else "does not reproduce"), f"lowest: {lowest}. {evidence}"


def claims(runs: Sequence[RunRecord], envs: Sequence[str], methods: Sequence[str], fraction: float,
           cost_limits: Mapping[str, float]) -> list[Claim]:
    """The paper's Sec. IV claims, each checked against the runs."""
    fixed = next((e for e in envs if short_env(e) == "FixedObstacles"), ENVS[0])
    dynamic = next((e for e in envs if short_env(e) == "DynamicObstacles"), ENVS[1])
    f_name, d_name = short_env(fixed), short_env(dynamic)
    checks: list[tuple[str, str, Callable[[], tuple[str, str]]]] = []

    def add(where: str, text: str, check: Callable[[], tuple[str, str]], env: str) -> None:
        if env in envs:
            checks.append((where, text, check))

    for metric, text in (("success_rate", "the highest success rate"), ("mean_episode_cost", "the lowest cost"),
                         ("mean_violation", "the lowest violation")):
        add("Sec. IV-C, Fig. 4", f"{f_name}: PPO_CROP reaches {text} at convergence",
            lambda m=metric: claim_best(runs, fixed, methods, m, fraction), fixed)
    for metric, text in (("success_rate", "success rate is"), ("mean_episode_cost", "cost is")):
        add("Sec. IV-C, Fig. 4", f"{d_name}: PPO_CROP's {text} better than or comparable to the baselines'",
            lambda m=metric: claim_best(runs, dynamic, methods, m, fraction, comparable=True), dynamic)
    add("Sec. IV-C, Fig. 4", f"{d_name}: PPO_CROP has the lowest violation at convergence",
        lambda: claim_best(runs, dynamic, methods, "mean_violation", fraction), dynamic)
    for env in envs:
        name = short_env(env)
        if "lppo" in methods:
            add("Sec. IV-C", f"{name}: LPPO satisfies its cost limit",
                lambda e=env: claim_cost_limit(runs, e, cost_limits.get(e), fraction), env)
            add("Sec. IV-C", f"{name}: LPPO has the fewest successes",
                lambda e=env: claim_fewest_successes(runs, e, methods, fraction), env)
        add("Table I, Sec. IV-E", f"{name}: PPO_CROP has the lowest certified violation (SUM)",
            lambda e=env: claim_best(runs, e, methods, "certified_sum", fraction), env)
        for metric, text in (("eval_success_rate", "the highest success rate"), ("mean_cost", "the lowest cost"),
                             ("mean_episode_violation", "the lowest violation")):
            add("Table II, Sec. IV-D", f"trained on {name}: PPO_CROP has {text} on the evaluation env",
                lambda e=env, m=metric: claim_best(runs, e, methods, m, fraction), env)
        if "ppo_violation" in methods:
            add("Fig. 5, Sec. IV-B", f"{name}: PPO_CROP uses more properties for the violation than PPO_violation",
                lambda e=env: claim_more_properties(runs, e), env)
        add("Fig. 5, Sec. IV-B", f"{name}: PPO_CROP's number of properties used increases by the end of training",
            lambda e=env: claim_increasing(runs, e), env)
    return [Claim(where, text, *check()) for where, text, check in checks]


# ---------------------------------------------------------------- the report


class ReportError(InputError):
    """The runs dir holds nothing to report on."""


def _write_table(table: Table, out: Path) -> None:
    atomic_write_text(out / "tables" / f"{table.name}.csv", table.csv())
    atomic_write_text(out / "tables" / f"{table.name}.tex", table.latex())


def _section(table: Table) -> list[str]:
    return [f"### {table.title}", "", table.markdown(), f"*{table.caption}* "
            f"([CSV](tables/{table.name}.csv), [LaTeX](tables/{table.name}.tex))", ""]


def _runs_table(runs: Sequence[RunRecord], envs: Sequence[str], methods: Sequence[str]) -> Table:
    rows = []
    for env in envs:
        for m in methods:
            sel = select(runs, env, m)
            rows.append((short_env(env), m, f"{sum(r.done for r in sel)}/{len(sel)}",
                         str(sum(r.verification is not None for r in sel)),
                         str(sum(r.evaluation is not None for r in sel)),
                         ", ".join(str(r.seed) for r in sel if r.done) or "-"))
    return Table("runs", "Runs", "Trained (done) of the run dirs found, verified and evaluated runs, complete seeds.",
                 ("env", "method", "trained", "verified", "evaluated", "seeds"), tuple(rows))


def table_timing(runs: Sequence[RunRecord], envs: Sequence[str], methods: Sequence[str]) -> Table:
    """Wall time per run of each step (mean over the runs that recorded it), and the sums over all runs."""
    steps = ["train", *POST_STEPS]
    rows: list[tuple[Cell, ...]] = []
    for env in envs:
        for m in methods:
            sel = [r for r in select(runs, env, m) if r.timing]
            rows.append((short_env(env), m, str(len(sel)),
                         *(Stat(tuple(r.timing[s] for r in sel if s in r.timing)) for s in steps),
                         Stat(tuple(sum(r.timing.values()) for r in sel))))
    timed = [r for r in runs if r.timing]
    totals = [sum(r.timing.get(s, 0.0) for r in timed) / 3600 for s in steps]
    rows.append(("all", "sum (hours)", str(len(timed)), *(f"{t:.2f}" for t in totals), f"{sum(totals):.2f}"))
    return Table("timing", "Wall time", "Seconds per run of each step (mean ± std over runs; steps repeated after "
                 "an interruption are summed), and in the last row the sums over all runs in hours: with J runs at "
                 "once (--jobs) the protocol takes about sum / J.",
                 ("env", "method", "runs", *(f"{s} (s)" for s in steps), "total (s)"), tuple(rows), (len(rows) - 1,))


def _timing_lines(runs: Sequence[RunRecord], envs: Sequence[str], methods: Sequence[str], runs_dir: Path,
                  out: Path) -> list[str]:
    if not any(r.timing for r in runs):
        return []
    table = table_timing(runs, envs, methods)
    _write_table(table, out)
    lines = ["## Wall time", ""]
    try:
        last = json.loads((runs_dir / SUMMARY_FILE).read_text(encoding="utf-8"))
        done = sum(o["status"] == "complete" for o in last["outcomes"])
        lines += [f"The last `crop-verify experiment` call processed {done} of {len(last['outcomes'])} runs in "
                  f"{last['wall_seconds'] / 60:.1f} min with {last['jobs']} at once.", ""]
    except (OSError, ValueError, KeyError, TypeError):
        pass
    return lines + _section(table)


def build_report(runs_dir: str | Path, out_dir: str | Path, command: str = "", window: int = 5,
                 fraction: float = 0.1, seed: int = 0) -> Path:
    """Write the report of the runs under ``runs_dir`` into ``out_dir``; returns the path of ``report.md``.

    ``window``: updates in the trailing mean of the curves; ``fraction``: the share of last updates averaged for
    "at convergence"; ``seed``: the bootstrap's seed; ``command``: the report command, quoted in the report.
    """
    runs_dir, out = Path(runs_dir), Path(out_dir)
    found = load_runs(runs_dir)
    if not found:
        raise ReportError(f"{runs_dir}: no run dirs (<env>/<method>/seed<k>) found")
    if not 0 < fraction <= 1 or window < 1:
        raise ValueError(f"need 0 < fraction <= 1 and window >= 1, got {fraction}, {window}")
    try:
        config, experiment_command = read_experiment(runs_dir / EXPERIMENT_FILE)
    except ConfigError:
        config, experiment_command = None, ""
    runs = complete(found)
    envs = _ordered([r.env for r in found], ENVS)
    methods = _ordered([r.method for r in found], METHODS)
    name = config.name if config else runs_dir.name
    lines = [f"# Report: {name}", "",
             f"Generated by `crop_verify.report` from `{runs_dir}`: {len(runs)} complete runs of {len(found)} found. "
             "Every number below is computed from the run dirs; statistics use complete runs only.", "",
             "## Commands", "", "```",
             experiment_command or "# (the experiment command was not recorded: no experiment.json)",
             command or f"crop-verify report {runs_dir} --out {out}", "```", ""]
    lines += _config_lines(config, _derived_limits(runs_dir))
    runs_table = _runs_table(found, envs, methods)
    _write_table(runs_table, out)
    lines += ["## Runs", "", runs_table.markdown(), ""]

    lines += ["## Table I: certified violation at convergence", ""]
    if any(r.verification for r in runs):
        for env in envs:
            table = table_verification(runs, env, methods)
            _write_table(table, out)
            lines += _section(table)
        for set_name in sorted({k for r in runs for k in r.also_verification}):
            for env in envs:
                table = table_verification(runs, env, methods, set_name)
                _write_table(table, out)
                lines += _section(table)
    else:
        lines += ["No run has a verification.json yet.", ""]

    lines += ["## Table II: evaluation", ""]
    if any(r.evaluation for r in runs):
        table = table_evaluation(runs, envs, methods)
        _write_table(table, out)
        lines += _section(table)
    else:
        lines += ["No run has an evaluation.json yet.", ""]

    cost_limits = {**_derived_limits(runs_dir), **(config.cost_limits if config else {})}
    lines += _figures(runs, envs, methods, window, cost_limits, out)
    lines += _consistency_lines(runs, envs, out)

    lines += ["## Statistical comparison (not in the paper)", ""]
    if OURS in methods and len(methods) > 1:
        comps = comparisons(runs, envs, methods, fraction, seed)
        table = table_comparisons(comps)
        _write_table(table, out)
        lines += _section(table)
        lines += [f"Training metrics \"at convergence\" are each run's mean over its last {fraction:.0%} of updates; "
                  "std is the sample standard deviation over seeds.", ""]
    else:
        lines += [f"Needs {OURS} and at least one baseline.", ""]

    lines += _timing_lines(found, envs, methods, runs_dir, out)
    verdicts = claims(runs, envs, methods, fraction, cost_limits)
    lines += _claims_lines(verdicts, out)
    paper = table_paper(runs, envs, methods)
    _write_table(paper, out)
    lines += _section(paper)
    path = out / "report.md"
    atomic_write_text(path, "\n".join(lines).rstrip() + "\n")
    return path


def _derived_limits(runs_dir: Path) -> dict[str, float]:
    """LPPO's cost limits the runner derived from the penalty-based runs (``cost_limits.json``), by env."""
    path = runs_dir / COST_LIMITS_FILE
    if not path.is_file():
        return {}
    return {env: float(v["limit"]) for env, v in json.loads(path.read_text(encoding="utf-8"))["envs"].items()}


def _config_lines(config: ExperimentConfig | None, derived: Mapping[str, float]) -> list[str]:
    if config is None:
        return []
    v, e = config.verification, config.evaluation
    given = [f"{short_env(k)} {fmt(x)} (configured)" for k, x in config.cost_limits.items()]
    given += [f"{short_env(k)} {fmt(x)} (the penalty-based methods' average cost at convergence, "
              f"`{COST_LIMITS_FILE}`)" for k, x in derived.items() if k not in config.cost_limits]
    limits = ", ".join(given) or "-"
    return ["## Protocol", "",
            f"- methods: {', '.join(config.methods)}; envs: {', '.join(short_env(x) for x in config.envs)}; "
            f"seeds: {len(config.seeds)} ({', '.join(map(str, config.seeds))}); {config.steps:,} env steps per run",
            f"- LPPO cost limits: {limits}",
            f"- verification: `{v.properties}`" + "".join(f" and `{a}`" for a in v.also)
            + f", {v.bounds} bounds, {fmt(v.time_limit)} s per property, tolerance "
            f"{fmt(v.tolerance)} pp; sampled estimate with {v.samples:,} points per property (seed {v.seed})",
            f"- evaluation: {e.episodes} episodes on {e.env} (seed {e.seed}), violation on `{e.properties}`", ""]


def _figures(runs: Sequence[RunRecord], envs: Sequence[str], methods: Sequence[str], window: int,
             cost_limits: Mapping[str, float], out: Path) -> list[str]:
    lines = ["## Fig. 4: training curves", ""]
    labels = {e: short_env(e) for e in envs}
    panels = curve_panels(runs, envs, methods, list(TRAIN_METRICS), window)
    if panels:
        caption = (f"Mean over seeds (line) and ± one std (band) vs env steps; each seed smoothed by a trailing "
                   f"mean of {window} updates; dashed: LPPO's cost limit. Violation: each method's training "
                   "violation (ppo_violation: the hard-coded properties; the others: CROP's collected properties, "
                   "logged for ppo, ppo_cost and lppo only with the trainer's --monitor-violation).")
        limits = {(e, "mean_episode_cost"): (x, f"lppo cost limit {fmt(x)}") for e, x in cost_limits.items()
                  if "lppo" in methods}
        fig = plots.curves(panels, envs, list(TRAIN_METRICS), methods, labels, TRAIN_METRICS, "env steps", COLOURS,
                           limits)
        plots.save_figure(fig, out / "figures" / "fig4_training", ("png", "pdf"))
        lines += ["![Fig. 4](figures/fig4_training.png)", "", f"*{caption}* "
                  "([PDF](figures/fig4_training.pdf))", ""]
    else:
        lines += ["No metrics.csv in the complete runs.", ""]
    lines += ["## Fig. 5: properties used for the violation", ""]
    pair = [m for m in ("ppo_violation", OURS) if m in methods]
    panels = {(c, e): v for (e, c), v in curve_panels(runs, envs, pair, ["properties_used"], window).items()}
    if panels:
        fig = plots.curves(panels, ["properties_used"], envs, pair, {"properties_used": "properties used"}, labels,
                           "env steps", COLOURS)
        plots.save_figure(fig, out / "figures" / "fig5_properties_used", ("png", "pdf"))
        lines += ["![Fig. 5](figures/fig5_properties_used.png)", "",
                  "*Properties containing the unsafe states of an update, per unsafe step (metrics.csv "
                  f"`properties_used`), mean ± std over seeds, trailing mean of {window} updates.* "
                  "([PDF](figures/fig5_properties_used.pdf))", ""]
    else:
        lines += ["No properties_used curves for ppo_violation or ppo_crop.", ""]
    return lines


def _consistency_lines(runs: Sequence[RunRecord], envs: Sequence[str], out: Path) -> list[str]:
    lines = ["## Sampled vs certified: is the training estimator right?", ""]
    rows = consistency_rows(runs)
    if not rows:
        return [*lines, "No verification results.", ""]
    table = table_consistency(rows, envs)
    _write_table(table, out)
    inside, overlap = sum(r["inside"] for r in rows), sum(r["overlap"] for r in rows)
    disjoint = [r for r in rows if not r["overlap"]]
    lines += [f"{inside} of {len(rows)} sampled estimates lie inside their certified interval; the Wilson 95 % "
              f"interval overlaps the certified interval in {overlap} of {len(rows)}.", ""]
    if disjoint:
        worst = max(disjoint, key=lambda r: r["distance"])
        lines += [f"**{len(disjoint)} disagree beyond sampling error** (about {0.05 * len(rows):.1f} would be "
                  f"expected by chance at 95 %); the largest: {worst['property']} of {worst['method']} "
                  f"{short_env(worst['env'])} seed {worst['seed']}, {fmt(worst['distance'])} pp outside.", ""]
    else:
        lines += ["No sampled estimate disagrees with its certified interval beyond sampling error.", ""]
    return lines + _section(table)


def _claims_lines(verdicts: Sequence[Claim], out: Path) -> list[str]:
    table = Table("claims", "Does the paper reproduce?",
                  f"Each claim of the paper checked against these runs. reproduces: holds (at p < {ALPHA} where it "
                  "compares methods); direction only: holds in the means but not significantly; does not "
                  "reproduce: fails in the means or significantly; not testable: the runs lack the data.",
                  ("where", "claim", "verdict", "evidence"),
                  tuple((c.where, c.claim, c.verdict, c.evidence) for c in verdicts),
                  latex_columns="p{2.2cm}p{4.5cm}p{2cm}p{8cm}")
    _write_table(table, out)
    counts = {v: sum(c.verdict == v for c in verdicts)
              for v in ("reproduces", "direction only", "does not reproduce", "not testable")}
    lines = ["## Does the paper reproduce?", "",
             f"Of {len(verdicts)} claims checked: " + "; ".join(f"{v}: {n}" for v, n in counts.items()) + ".", ""]
    for verdict in counts:
        chosen = [c for c in verdicts if c.verdict == verdict]
        if chosen:
            lines += [f"**{verdict.capitalize()}:**", ""]
            lines += [f"- {c.claim} ({c.where}): {c.evidence}" for c in chosen] + [""]
    return lines + [f"*{table.caption}* ([CSV](tables/claims.csv), [LaTeX](tables/claims.tex))", ""]
