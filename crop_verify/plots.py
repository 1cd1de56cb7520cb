"""The package's figures (matplotlib, Agg): training curves, properties used, a property's lidar intervals.

Every function returns a ``Figure``; ``save_figure`` writes it atomically as PNG and/or PDF.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.ticker import FuncFormatter  # noqa: E402

from crop_verify.errors import InputError  # noqa: E402
from crop_verify.io import atomic_write_bytes  # noqa: E402
from crop_verify.properties import Property, PropertySet  # noqa: E402
from crop_verify.registry import LIDAR_RANGE, LIDAR_RAY_ANGLES, LIDAR_RAYS  # noqa: E402

Curve = tuple[np.ndarray, np.ndarray, np.ndarray]  # x, mean, std
METRIC_RANGES: dict[str, tuple[float | None, float | None]] = {
    "success_rate": (0.0, 1.0), "mean_episode_cost": (0.0, None), "mean_violation": (0.0, 100.0),
    "properties_used": (0.0, None)}
"""The values a metric can take: a curve's +-std band is clipped to them (a rate's band never leaves [0, 1])."""


def _clip(values: np.ndarray, lo: float | None, hi: float | None) -> np.ndarray:
    return values if lo is None and hi is None else np.clip(values, lo, hi)


def short_number(x: float, pos: int | None = None) -> str:
    """An axis tick as 0, 25k, 150k, 1.5M: long step counts overlap as 150000."""
    for div, suffix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(x) >= div:
            return f"{x / div:g}{suffix}"
    return f"{x:g}"


def save_figure(fig: Figure, path: str | Path, formats: Sequence[str] = ()) -> list[Path]:
    """Write ``fig`` to ``path`` (its suffix), or to ``path`` with each suffix of ``formats``; then close it."""
    path = Path(path)
    targets = [path.with_suffix(f".{f}") for f in formats] if formats else [path]
    for target in targets:
        buffer = io.BytesIO()
        fig.savefig(buffer, format=target.suffix.lstrip("."), dpi=150, bbox_inches="tight")
        atomic_write_bytes(target, buffer.getvalue())
    plt.close(fig)
    return targets


def polar_property(prop: Property, props: PropertySet, max_range: float = LIDAR_RANGE) -> Figure:
    """The first ``LIDAR_RAYS`` inputs of ``prop`` (normalised lidar) as range bands lower..upper x ``max_range`` around
    the robot, heading up, with the unsafe state of its provenance (if any) as dots; the other inputs and the
    provenance are listed beside it."""
    rays = LIDAR_RAYS
    if props.input_size < rays:
        raise InputError(f"a polar picture needs {rays} lidar inputs, the set has {props.input_size}")
    lower = np.asarray(prop.lower[:rays]) * max_range
    upper = np.asarray(prop.upper[:rays]) * max_range
    theta = np.asarray(LIDAR_RAY_ANGLES) % (2 * np.pi)
    free = (upper - lower) >= max_range * (1 - 1e-9)
    fig = plt.figure(figsize=(7.5, 5.2))
    ax = fig.add_axes((0.02, 0.05, 0.6, 0.85), projection="polar")
    ax.set_theta_zero_location("N")
    ax.set_theta_direction(1)
    width = 2 * np.pi / rays * 0.85
    if free.any():
        ax.bar(theta[free], (upper - lower)[free], width=width, bottom=lower[free], color="0.88", edgecolor="0.6",
               linewidth=0.5, label="ray unconstrained (full range)")
    if (~free).any():
        ax.bar(theta[~free], np.maximum(upper - lower, max_range * 0.004)[~free], width=width, bottom=lower[~free],
               color="tab:red", alpha=0.75, edgecolor="darkred", linewidth=0.6, label="range interval of the ray",
               zorder=3)
    state = prop.provenance.get("state")
    if isinstance(state, (list, tuple)) and len(state) >= rays:
        ax.plot(theta, np.asarray(state[:rays], dtype=float) * max_range, "k.", markersize=4, zorder=4,
                label="the unsafe state it was collected from")
    ax.plot([0], [0], marker="^", color="black", markersize=8, zorder=1, label="robot, heading up")
    ax.set_rscale("function", functions=(np.sqrt, np.square))
    ax.set_ylim(0, max_range * 1.03)
    ax.set_yticks([0.1, 0.25, 0.5, 1.0, 2.0, max_range])
    ax.set_xticks(theta)
    ax.set_thetalim(0, 2 * np.pi)
    ax.set_xticklabels([str(i) for i in range(rays)], fontsize=7)
    ax.set_rlabel_position(180)
    ax.tick_params(axis="y", labelsize=7)
    ax.legend(loc="lower left", bbox_to_anchor=(-0.05, -0.17), fontsize=7, frameon=False)
    actions = ", ".join(props.action_names[a] if props.action_names else str(a) for a in prop.forbidden_actions)
    ax.set_title(f"{prop.name}: never {prop.decision} = {actions}\nlidar ray i at (i-{rays // 2})*360/{rays} deg, "
                 f"ray {rays // 2} ahead; range in m (square-root scale)", fontsize=9)
    names = props.input_names or tuple(f"X_{i}" for i in range(props.input_size))
    text = [f"source: {prop.source}"]
    text += [f"{names[i]}: [{prop.lower[i]:.4g}, {prop.upper[i]:.4g}]" for i in range(rays, props.input_size)]
    text += [f"{k}: {f'[{len(v)} values]' if isinstance(v, (list, tuple)) and len(v) > 4 else v}"
             for k, v in list(prop.provenance.items())[:12]]
    fig.text(0.66, 0.88, "\n".join(text), va="top", fontsize=8, family="monospace", wrap=True)
    return fig


def curves(panels: Mapping[tuple[str, str], Mapping[str, Curve]], rows: Sequence[str], cols: Sequence[str],
           series: Sequence[str], row_label: Mapping[str, str], col_label: Mapping[str, str], xlabel: str,
           colours: Mapping[str, str], hlines: Mapping[tuple[str, str], tuple[float, str]] | None = None,
           ranges: Mapping[str, tuple[float | None, float | None]] = METRIC_RANGES) -> Figure:
    """A grid of mean curves with a +-std band: ``panels[(row, col)][name] = (x, mean, std)``, names in ``series``
    order, each in its ``colours[name]``; ``hlines[(row, col)] = (y, label)`` adds a dashed reference line, named
    in the panel's own legend (placed where it hides the least). A row or column named in ``ranges`` clips its
    bands to that metric's values; x ticks read 50k, 150k."""
    fig, axes = plt.subplots(len(rows), len(cols), figsize=(4.2 * len(cols), 3.0 * len(rows)), squeeze=False)
    for r, row in enumerate(rows):
        for c, col in enumerate(cols):
            ax = axes[r][c]
            lo, hi = ranges.get(col, ranges.get(row, (None, None)))
            for name, (x, mean, std) in panels.get((row, col), {}).items():
                ax.plot(x, mean, color=colours[name], label=name, lw=1.4)
                ax.fill_between(x, _clip(mean - std, lo, hi), _clip(mean + std, lo, hi), color=colours[name],
                                alpha=0.2, lw=0)
            if hlines and (row, col) in hlines:
                y, label = hlines[(row, col)]
                line = ax.axhline(y, color="0.3", ls="--", lw=1)
                ax.legend([line], [label], loc="best", fontsize=7, frameon=True, framealpha=0.85)
            ax.xaxis.set_major_formatter(FuncFormatter(short_number))
            ax.grid(alpha=0.3)
            ax.set_title(f"{row_label.get(row, row)}: {col_label.get(col, col)}", fontsize=10)
            if r == len(rows) - 1:
                ax.set_xlabel(xlabel)
    handles = [plt.Line2D([], [], color=colours[s], lw=2) for s in series]
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.25 / (3.0 * len(rows))))
    fig.legend(handles, series, loc="upper center", ncol=len(series), frameon=False, bbox_to_anchor=(0.5, 1.0))
    return fig
