"""Checks beyond the paper: the sampled estimate against the certified interval, and PPO_CROP against each
baseline (bootstrap intervals, Welch's test, Holm's correction)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from crop_verify.registry import OURS
from crop_verify.report.context import Context
from crop_verify.report.runs import (
    EVAL_METRICS,
    HIGHER_IS_BETTER,
    TRAIN_METRICS,
    RunRecord,
    comparable_methods,
    metric_values,
    select,
    short_env,
)
from crop_verify.report.table import Cell, Table, fmt
from crop_verify.stats import bootstrap_diff_ci, welch_test

ALPHA = 0.05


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
    metrics = ["certified_sum", "sampled_sum", *TRAIN_METRICS, *EVAL_METRICS]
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


METRIC_LABELS = {"certified_sum": "certified SUM (%)", "sampled_sum": "sampled SUM (%)",
                 **{k: f"{v} (training)" for k, v in TRAIN_METRICS.items()},
                 **{k: f"{v} (evaluation)" for k, v in EVAL_METRICS.items()}}


def _p(p: float) -> str:
    return "-" if math.isnan(p) else ("<0.001" if p < 0.001 else f"{p:.3f}")


def p_is(p: float) -> str:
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


def consistency_section(ctx: Context) -> list[str]:
    """Sampled vs certified over every run and property."""
    lines = ["## Sampled vs certified: is the training estimator right?", ""]
    rows = consistency_rows(ctx.runs)
    if not rows:
        return [*lines, "No verification results.", ""]
    table = table_consistency(rows, ctx.envs)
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
    return lines + ctx.table(table)


def comparison_section(ctx: Context) -> list[str]:
    """PPO_CROP against each baseline on every key metric."""
    lines = ["## Statistical comparison (not in the paper)", ""]
    if OURS not in ctx.methods or len(ctx.methods) < 2:
        return [*lines, f"Needs {OURS} and at least one baseline.", ""]
    lines += ctx.table(table_comparisons(comparisons(ctx.runs, ctx.envs, ctx.methods, ctx.fraction, ctx.seed)))
    return lines + [f"Training metrics \"at convergence\" are each run's mean over its last {ctx.fraction:.0%} of "
                    "updates; std is the sample standard deviation over seeds.", ""]
