"""Welch's test, the t tail and the bootstrap interval against closed forms and known values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from crop_verify.stats import betainc, bootstrap_diff_ci, mean_std, t_two_sided_p, welch_test


@pytest.mark.parametrize("t", [0.0, 0.1, 1.0, 2.5, 10.0, 100.0])
def test_t_tail_closed_forms(t):
    assert t_two_sided_p(t, 1) == pytest.approx(1 - 2 / math.pi * math.atan(t), abs=1e-12)  # Cauchy
    assert t_two_sided_p(t, 2) == pytest.approx(1 - t / math.sqrt(2 + t * t), abs=1e-12)
    assert t_two_sided_p(t, 1e8) == pytest.approx(math.erfc(t / math.sqrt(2)), abs=1e-7)  # normal limit
    assert t_two_sided_p(-t, 5) == t_two_sided_p(t, 5)


def test_betainc_symmetry_and_ends():
    for a, b, x in [(0.5, 0.5, 0.3), (2.0, 3.0, 0.7), (10.0, 0.5, 0.99)]:
        assert betainc(a, b, x) + betainc(b, a, 1 - x) == pytest.approx(1.0, abs=1e-12)
    assert betainc(2.0, 3.0, 0.0) == 0.0 and betainc(2.0, 3.0, 1.0) == 1.0
    assert betainc(1.0, 1.0, 0.37) == pytest.approx(0.37)
    with pytest.raises(ValueError):
        betainc(1.0, 1.0, 1.5)


def test_welch_known_value():
    w = welch_test([1, 2, 3, 4], [2, 3, 4, 5, 9])
    # t and Welch-Satterthwaite df by hand: means 2.5 and 4.6, variances 5/3 and 7.3
    se = math.sqrt(5 / 3 / 4 + 7.3 / 5)
    assert w.diff == pytest.approx(-2.1) and w.t == pytest.approx(-2.1 / se)
    assert w.df == pytest.approx(se ** 4 / ((5 / 12) ** 2 / 3 + 1.46 ** 2 / 4))
    assert w.p == pytest.approx(t_two_sided_p(w.t, w.df)) and 0.17 < w.p < 0.18


def test_welch_edge_cases():
    assert welch_test([1.0], [1.0, 2.0]) is None
    assert welch_test([1.0, 1.0], [1.0, 1.0]) is None
    w = welch_test([1.0, 1.0], [2.0, 2.0])
    assert w.t == -math.inf and w.p == 0.0


def test_bootstrap_interval_is_seeded_and_covers_the_difference():
    rng = np.random.default_rng(3)
    a, b = rng.normal(1.0, 1.0, 30), rng.normal(0.0, 1.0, 30)
    ci = bootstrap_diff_ci(a, b, seed=1)
    assert ci == bootstrap_diff_ci(a, b, seed=1) and ci[0] < a.mean() - b.mean() < ci[1]
    assert ci[1] - ci[0] == pytest.approx(2 * 1.96 * math.sqrt(a.var() / 30 + b.var() / 30), rel=0.15)
    assert bootstrap_diff_ci([1.0], [2.0, 3.0]) is None


def test_mean_std():
    assert mean_std([1.0, 3.0]) == (2.0, pytest.approx(math.sqrt(2)))
    assert mean_std([4.0]) == (4.0, 0.0)
    assert all(math.isnan(v) for v in mean_std([]))


def test_mean_ci_of_counts_is_clipped_at_zero():
    from crop_verify.stats import mean_ci

    lo, hi = mean_ci([0.0, 0.0, 1.0])
    assert lo < 0 < hi
    clipped = mean_ci([0.0, 0.0, 1.0], floor=0.0)
    assert clipped == (0.0, hi)
