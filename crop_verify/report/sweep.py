"""The penalty coefficients' sensitivity: a pilot sweep's runs, the rule that picks each method's coefficient, and
a figure of success and cost against the coefficient (issue 9, docs/training.md "Penalty coefficients").

A sweep dir holds plain training run dirs (``crop-verify train ... --out SWEEP/<name>``), one per coefficient and
method, and the plain-PPO reference on the same env and seed. The rule: per method and env, among the coefficients
whose success keeps at least ``KEEP`` of plain PPO's, the one with the lowest cost per episode.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from crop_verify import plots
from crop_verify.io import read_document
from crop_verify.registry import (
    CONFIG_FILE,
    DOCUMENT_VERSION,
    DONE_FILE,
    METHODS,
    METRICS_FILE,
    PENALTY_COEFFICIENT,
    TRAIN_CONFIG_FORMAT,
)
from crop_verify.report.context import Context
from crop_verify.report.curves import COLOURS
from crop_verify.report.runs import ReportError, RunRecord, final_value, read_metrics, short_env
from crop_verify.report.table import Table, fmt

COEFFICIENT = PENALTY_COEFFICIENT
"""The option a penalty-based method's sweep varies (``registry.PENALTY_COEFFICIENT``)."""
REFERENCE = "ppo"
KEEP = 0.75
"""The share of plain PPO's success a coefficient must keep to be eligible: a penalty that stops the robot buys its
low cost with the task."""
SWEEP_METRICS = {"success_rate": "success rate", "mean_episode_cost": "cost per episode"}


@dataclass(frozen=True)
class SweepRun:
    """One run of a sweep: its record and the swept coefficient (NaN for the reference)."""

    run: RunRecord
    coefficient: float

    @property
    def method(self) -> str:
        return self.run.method

    @property
    def env(self) -> str:
        return self.run.env


def load_sweep(sweep_dir: Path) -> list[SweepRun]:
    """The complete runs (``done``) under ``sweep_dir`` of the reference and the penalty-based methods."""
    if not sweep_dir.is_dir():
        raise ReportError(f"{sweep_dir}: no such sweep directory")
    runs = []
    for path in sorted(p for p in sweep_dir.iterdir() if (p / DONE_FILE).exists() and (p / METRICS_FILE).is_file()):
        config = read_document(path / CONFIG_FILE, TRAIN_CONFIG_FORMAT, DOCUMENT_VERSION, ReportError, legacy=True)
        try:
            method, env, seed = str(config["method"]), str(config["env"]), int(config["seed"])
            coefficient = float(config[COEFFICIENT[method]]) if method in COEFFICIENT else math.nan
        except (KeyError, TypeError, ValueError):
            raise ReportError(f"{path / CONFIG_FILE}: not a training run's config (method, env, seed and the "
                              "coefficient)") from None
        if method != REFERENCE and method not in COEFFICIENT:
            continue
        runs.append(SweepRun(RunRecord(method, env, seed, path, True, read_metrics(path / METRICS_FILE)), coefficient))
    order = {m: i for i, m in enumerate(METHODS)}
    return sorted(runs, key=lambda s: (s.env, order.get(s.method, len(order)), s.coefficient))


def picks(runs: Sequence[SweepRun], fraction: float) -> dict[tuple[str, str], float]:
    """The rule's coefficient per (env, method); none where the env has no reference or no coefficient is
    eligible."""
    chosen = {}
    for env in sorted({s.env for s in runs}):
        reference = [v for v in (final_value(s.run, "success_rate", fraction) for s in runs
                                 if s.env == env and s.method == REFERENCE) if not math.isnan(v)]
        if not reference:
            continue
        floor = KEEP * float(np.mean(reference))
        for method in sorted({s.method for s in runs if s.env == env and s.method != REFERENCE}):
            eligible = [(final_value(s.run, "mean_episode_cost", fraction), s.coefficient) for s in runs
                        if s.env == env and s.method == method
                        and final_value(s.run, "success_rate", fraction) >= floor]
            eligible = [e for e in eligible if not math.isnan(e[0])]
            if eligible:
                chosen[env, method] = min(eligible)[1]
    return chosen


def table_sweep(runs: Sequence[SweepRun], fraction: float) -> Table:
    """One row per sweep run: its coefficient, success, cost and training violation at convergence, and the pick."""
    chosen = picks(runs, fraction)
    rows = []
    for s in runs:
        name = COEFFICIENT.get(s.method, "-")
        coef = "-" if math.isnan(s.coefficient) else f"{name} {s.coefficient:g}"
        picked = "yes" if chosen.get((s.env, s.method)) == s.coefficient else ""
        rows.append((short_env(s.env), s.method, coef, str(s.run.seed),
                     *(fmt(final_value(s.run, c, fraction)) for c in ("success_rate", "mean_episode_cost",
                                                                        "mean_violation")), picked))
    return Table("sweep", "Penalty coefficients: the pilot sweep",
                 f"Means over the last {100 * fraction:g} % of updates of each pilot run (one seed per cell; the "
                 f"reference is plain PPO on the same env). Picked: among the coefficients whose success keeps at "
                 f"least {100 * KEEP:g} % of plain PPO's, the lowest cost.",
                 ("env", "method", "coefficient", "seed", "success", "cost per episode", "training violation (%)",
                  "picked"), tuple(rows))


def sweep_section(ctx: Context) -> list[str]:
    """The sensitivity to the penalty coefficients (only with ``build_report(..., sweep_dir=...)``)."""
    if ctx.sweep_dir is None:
        return []
    runs = load_sweep(ctx.sweep_dir)
    lines = ["## Penalty coefficients", ""]
    if not runs:
        return [*lines, f"No complete training runs under `{ctx.sweep_dir}`.", ""]
    envs = sorted({s.env for s in runs})
    methods = [m for m in METHODS if m in {s.method for s in runs} and m != REFERENCE]
    panels: dict[tuple[str, str], dict[str, plots.Curve]] = {}
    hlines: dict[tuple[str, str], tuple[float, str]] = {}
    for env in envs:
        for column in SWEEP_METRICS:
            for m in methods:
                cells = sorted((s.coefficient, final_value(s.run, column, ctx.fraction)) for s in runs
                               if s.env == env and s.method == m)
                if cells:
                    x, y = np.array(cells).T
                    panels.setdefault((env, column), {})[m] = (x, y, np.zeros_like(y))
            ref = [final_value(s.run, column, ctx.fraction) for s in runs if s.env == env and s.method == REFERENCE]
            if ref:
                hlines[env, column] = (float(np.mean(ref)), f"plain ppo {fmt(float(np.mean(ref)))}")
    fig = plots.curves(panels, envs, list(SWEEP_METRICS), methods, {e: short_env(e) for e in envs}, SWEEP_METRICS,
                       "penalty coefficient", COLOURS, hlines)
    ticks = sorted({s.coefficient for s in runs if not math.isnan(s.coefficient)})
    for ax in fig.axes:
        ax.set_xscale("log")
        ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
        ax.minorticks_off()
        for line in ax.get_lines():
            if line.get_linestyle() != "--":
                line.set_marker("o")
    plots.save_figure(fig, ctx.out / "figures" / "sweep", ("png", "pdf"))
    return [*lines, *ctx.table(table_sweep(runs, ctx.fraction)), "![Penalty coefficients](figures/sweep.png)", "",
            "*Success and cost per episode at convergence against each method's penalty coefficient (log scale); "
            "dashed: plain PPO on the same env and seed.* ([PDF](figures/sweep.pdf))", ""]
