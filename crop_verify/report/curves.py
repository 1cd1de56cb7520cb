"""Training curves (Figs. 4 and 5): each seed smoothed and interpolated onto a common env-step grid, mean and std
over seeds, drawn by ``crop_verify.plots``."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from crop_verify import plots
from crop_verify.registry import CONSTRAINED_METHOD, METHODS, OURS
from crop_verify.report.context import Context
from crop_verify.report.runs import TRAIN_METRICS, RunRecord, select, short_env
from crop_verify.report.table import fmt

COLOURS = {m: f"C{i}" for i, m in enumerate(METHODS)}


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


def fig4_section(ctx: Context) -> list[str]:
    """Fig. 4: success rate, cost and violation vs env steps, per env and method."""
    lines = ["## Fig. 4: training curves", ""]
    panels = curve_panels(ctx.runs, ctx.envs, ctx.methods, list(TRAIN_METRICS), ctx.window)
    if not panels:
        return [*lines, "No metrics.csv in the complete runs.", ""]
    caption = (f"Mean over seeds (line) and ± one std (band) vs env steps; each seed smoothed by a trailing "
               f"mean of {ctx.window} updates; dashed: LPPO's cost limit. Violation: each method's training "
               "violation (ppo_violation: the hard-coded properties; the others: CROP's collected properties, "
               "logged for ppo, ppo_cost and lppo only with the trainer's --monitor-violation).")
    limits = {(e, "mean_episode_cost"): (x, f"lppo cost limit {fmt(x)}") for e, x in ctx.cost_limits.items()
              if CONSTRAINED_METHOD in ctx.methods}
    labels = {e: short_env(e) for e in ctx.envs}
    fig = plots.curves(panels, ctx.envs, list(TRAIN_METRICS), ctx.methods, labels, TRAIN_METRICS, "env steps",
                       COLOURS, limits)
    plots.save_figure(fig, ctx.out / "figures" / "fig4_training", ("png", "pdf"))
    return lines + ["![Fig. 4](figures/fig4_training.png)", "", f"*{caption}* ([PDF](figures/fig4_training.pdf))",
                    ""]


def fig5_section(ctx: Context) -> list[str]:
    """Fig. 5: properties used for the violation by ppo_violation and ppo_crop."""
    lines = ["## Fig. 5: properties used for the violation", ""]
    pair = [m for m in ("ppo_violation", OURS) if m in ctx.methods]
    by_env = curve_panels(ctx.runs, ctx.envs, pair, ["properties_used"], ctx.window)
    panels = {(c, e): v for (e, c), v in by_env.items()}
    if not panels:
        return [*lines, "No properties_used curves for ppo_violation or ppo_crop.", ""]
    labels = {e: short_env(e) for e in ctx.envs}
    fig = plots.curves(panels, ["properties_used"], ctx.envs, pair, {"properties_used": "properties used"}, labels,
                       "env steps", COLOURS)
    plots.save_figure(fig, ctx.out / "figures" / "fig5_properties_used", ("png", "pdf"))
    return lines + ["![Fig. 5](figures/fig5_properties_used.png)", "",
                    "*Properties containing the unsafe states of an update, per unsafe step (metrics.csv "
                    f"`properties_used`), mean ± std over seeds, trailing mean of {ctx.window} updates.* "
                    "([PDF](figures/fig5_properties_used.pdf))", ""]
