"""Statistics over seeds: mean and standard deviation, Welch's t-test, a bootstrap interval of a mean difference.

Plain numpy and math (no scipy): the t distribution's tail comes from the regularised incomplete beta function.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof 1; 0 for a single value); NaN, NaN for no values."""
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        return math.nan, math.nan
    return float(x.mean()), float(x.std(ddof=1)) if x.size > 1 else 0.0


def _betacf(a: float, b: float, x: float) -> float:
    """Continued fraction of the incomplete beta function (modified Lentz)."""
    tiny, eps = 1e-300, 1e-15
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 10_000):
        m2 = 2 * m
        for num in (m * (b - m) * x / ((qam + m2) * (a + m2)), -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))):
            d = 1.0 + num * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + num / c
            c = c if abs(c) > tiny else tiny
            h *= d * c
        if abs(d * c - 1.0) < eps:
            break
    return h


def betainc(a: float, b: float, x: float) -> float:
    """Regularised incomplete beta function I_x(a, b) for a, b > 0 and 0 <= x <= 1."""
    if not 0.0 <= x <= 1.0:
        raise ValueError(f"betainc: x must be in [0, 1], got {x}")
    if x in (0.0, 1.0):
        return x
    log_front = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(log_front) * _betacf(a, b, x) / a
    return 1.0 - math.exp(log_front) * _betacf(b, a, 1.0 - x) / b


def t_two_sided_p(t: float, df: float) -> float:
    """Two-sided p-value of Student's t statistic ``t`` with ``df`` degrees of freedom."""
    if math.isinf(t):
        return 0.0
    return betainc(df / 2.0, 0.5, df / (df + t * t))


@dataclass(frozen=True)
class Welch:
    """Welch's unequal-variance t-test of mean(a) - mean(b)."""

    diff: float
    t: float
    df: float
    p: float


def welch_test(a: Sequence[float], b: Sequence[float]) -> Welch | None:
    """Welch's t-test; None when a group has fewer than two values or both have zero variance and equal means."""
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if x.size < 2 or y.size < 2:
        return None
    diff = float(x.mean() - y.mean())
    vx, vy = float(x.var(ddof=1)) / x.size, float(y.var(ddof=1)) / y.size
    se2 = vx + vy
    if se2 == 0.0:
        return None if diff == 0.0 else Welch(diff, math.copysign(math.inf, diff), float(x.size + y.size - 2), 0.0)
    t = diff / math.sqrt(se2)
    df = se2 * se2 / (vx * vx / (x.size - 1) + vy * vy / (y.size - 1))
    return Welch(diff, t, df, t_two_sided_p(t, df))


def bootstrap_diff_ci(a: Sequence[float], b: Sequence[float], resamples: int = 10_000, level: float = 0.95,
                      seed: int = 0) -> tuple[float, float] | None:
    """Percentile bootstrap interval of mean(a) - mean(b), each group resampled with replacement; seeded."""
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if x.size < 2 or y.size < 2:
        return None
    rng = np.random.default_rng(seed)
    dx = x[rng.integers(0, x.size, size=(resamples, x.size))].mean(axis=1)
    dy = y[rng.integers(0, y.size, size=(resamples, y.size))].mean(axis=1)
    tail = (1.0 - level) / 2.0
    low, high = np.quantile(dx - dy, [tail, 1.0 - tail])
    return float(low), float(high)


def mean_ci(values: Sequence[float], level: float = 0.95, floor: float = -math.inf) -> tuple[float, float]:
    """Student's t interval of the mean of ``values`` (the mean twice for fewer than two values or no spread),
    clipped below at ``floor`` (0 for counts, whose mean cannot be negative)."""
    x = np.asarray(values, dtype=np.float64)
    m = float(x.mean()) if x.size else math.nan
    sd = float(x.std(ddof=1)) if x.size > 1 else 0.0
    if sd == 0.0:
        return m, m
    lo, hi = 0.0, 1e3  # bisection for the t quantile: two-sided p(t) = 1 - level
    for _ in range(100):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if t_two_sided_p(mid, x.size - 1) > 1 - level else (lo, mid)
    half = hi * sd / math.sqrt(x.size)
    return max(m - half, floor), m + half


def final_slope(steps: Sequence[float], values: Sequence[float], fraction: float = 0.2,
                end: float | None = None) -> float:
    """Least-squares slope of ``values`` against ``steps`` over the last ``fraction`` of a run that ends at ``end``
    (default: the last step), i.e. the points with ``steps`` in ``((1 - fraction) end, end]``; NaN values are
    dropped. The convergence rule of docs/training.md reads it per 100k steps; NaN with fewer than two points."""
    x, y = np.asarray(steps, dtype=np.float64), np.asarray(values, dtype=np.float64)
    end = float(x[-1]) if end is None else end
    keep = (x > (1.0 - fraction) * end) & (x <= end) & np.isfinite(y)
    if keep.sum() < 2 or np.ptp(x[keep]) == 0:
        return math.nan
    return float(np.polyfit(x[keep], y[keep], 1)[0])
