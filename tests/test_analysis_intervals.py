"""Noncentral-t intervals of d_z and g, and the sensitivity figures, checked against their
definitions (written here with scipy) and by coverage."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from tahsc.analysis.intervals import noncentrality_ci, paired_dz_ci, two_sample_d_ci
from tahsc.analysis.sensitivity import detectable_dz, sensitivity_statement, significant_dz


def test_the_bounds_solve_the_defining_equations():
    for t, df in ((2.3, 3), (-4.1, 2), (0.4, 9), (35.0, 4)):
        low, high = noncentrality_ci(t, df)
        assert stats.nct.cdf(t, df, low) == pytest.approx(0.975, abs=1e-7)
        assert stats.nct.cdf(t, df, high) == pytest.approx(0.025, abs=1e-7)
        assert low < high


def test_zero_is_excluded_exactly_when_the_t_test_is_significant():
    for df in (2, 3, 5):
        crit = stats.t.ppf(0.975, df)
        inside = noncentrality_ci(crit * 0.999, df)
        outside = noncentrality_ci(crit * 1.001, df)
        assert inside[0] < 0 < inside[1]
        assert outside[0] > 0
        negative = noncentrality_ci(-crit * 1.001, df)
        assert negative[1] < 0


def test_symmetric_at_zero_and_scaled_by_the_sample_size():
    low, high = paired_dz_ci(0.0, 4)
    assert low == pytest.approx(-high)
    lam_low, lam_high = noncentrality_ci(2.0, 3)
    assert paired_dz_ci(2.0, 4) == pytest.approx((lam_low / 2, lam_high / 2))
    m = math.sqrt(3 * 5 / 8)
    lam_low, lam_high = noncentrality_ci(2.0, 6)
    assert two_sample_d_ci(2.0, 3, 5) == pytest.approx((lam_low / m, lam_high / m))


def test_undefined_without_degrees_of_freedom():
    assert all(math.isnan(v) for v in paired_dz_ci(3.0, 1))
    assert all(math.isnan(v) for v in noncentrality_ci(float("nan"), 3))


def test_paired_interval_covers_the_true_dz_95_percent_of_the_time():
    rng = np.random.default_rng(11)
    n, true_dz, runs = 4, 1.0, 400
    covered = 0
    for _ in range(runs):
        d = rng.normal(true_dz, 1.0, n)
        t = d.mean() / (d.std(ddof=1) / math.sqrt(n))
        low, high = paired_dz_ci(t, n)
        covered += low <= true_dz <= high
    # binomial SE at 95% and 400 runs is 1.1%: 4 SE either side
    assert abs(covered / runs - 0.95) < 0.044


def test_sensitivity_figures_from_their_definitions():
    # the smallest significant sample d_z at N = 3 (2.48)
    assert significant_dz(3) == pytest.approx(2.484, abs=1e-3)
    for n in (3, 4, 8):
        d = detectable_dz(n)
        df, crit = n - 1, stats.t.ppf(0.975, n - 1)
        lam = d * math.sqrt(n)
        power = stats.nct.sf(crit, df, lam) + stats.nct.cdf(-crit, df, lam)
        assert power == pytest.approx(0.80, abs=1e-4)
    text = sensitivity_statement(4)
    assert "N = 4 subjects" in text and "2.13" in text and "1.59" in text
    assert "no paired test" in sensitivity_statement(1)
