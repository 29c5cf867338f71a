"""Confidence intervals of standardised mean differences from the noncentral t distribution.

A t statistic with ``df`` degrees of freedom is ``delta * sqrt(m)`` plus noise, where ``delta`` is
the population standardised difference and ``m`` the effective sample size (``n`` for paired
data, ``n_a n_b / (n_a + n_b)`` for two samples with a pooled SD). Its distribution is the
noncentral t with noncentrality ``lambda = delta * sqrt(m)``. The interval for lambda is the set
of values under which the observed t is not in either alpha/2 tail (test inversion; Steiger &
Fouladi 1997, Cumming & Finch 2001); dividing by ``sqrt(m)`` gives the interval for delta.

Because lambda = 0 is the central t of the test itself, the interval excludes 0 exactly when the
two-sided t test reported next to it has p < alpha: the CI and the test always agree in sign.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import optimize, stats


def noncentrality_ci(t: float, df: float, ci_level: float = 0.95) -> tuple[float, float]:
    """The ``ci_level`` interval of the noncentrality lambda given an observed ``t`` on ``df``.

    Solves ``F(t; df, lambda_low) = 1 - alpha/2`` and ``F(t; df, lambda_high) = alpha/2`` for the
    noncentral-t CDF F (decreasing in lambda). ``(nan, nan)`` when t or df is not finite or
    df < 1, or when the CDF cannot be evaluated that far out.
    """
    if not (math.isfinite(t) and math.isfinite(df)) or df < 1:
        return math.nan, math.nan
    alpha = 1.0 - ci_level

    def solve(target: float) -> float:
        def f(lam: float) -> float:
            return float(stats.nct.cdf(t, df, lam)) - target

        # the spread of t grows with |lambda| (t ~ lambda * sqrt(df / chi2_df)): bracket
        # outward from t until the CDF crosses the target
        width = 2.0 + abs(t)
        lo, hi = t - width, t + width
        for _ in range(60):
            f_lo, f_hi = f(lo), f(hi)
            if not (np.isfinite(f_lo) and np.isfinite(f_hi)):
                return math.nan
            if f_lo >= 0.0 >= f_hi:
                return float(optimize.brentq(f, lo, hi, xtol=1e-10, rtol=1e-12, maxiter=200))
            if f_lo < 0.0:
                lo -= width
            if f_hi > 0.0:
                hi += width
            width *= 2.0
        return math.nan

    return solve(1.0 - alpha / 2.0), solve(alpha / 2.0)


def paired_dz_ci(t: float, n: int, ci_level: float = 0.95) -> tuple[float, float]:
    """CI of the population d_z of paired data from the paired t on ``n`` pairs:
    lambda = d_z sqrt(n), df = n - 1."""
    low, high = noncentrality_ci(t, n - 1, ci_level)
    return low / math.sqrt(n), high / math.sqrt(n)


def two_sample_d_ci(t: float, n_a: int, n_b: int, ci_level: float = 0.95) -> tuple[float, float]:
    """CI of the population standardised difference delta (pooled SD) from Student's two-sample
    t: lambda = delta sqrt(n_a n_b / (n_a + n_b)), df = n_a + n_b - 2. Hedges' g estimates the
    same delta (g = J d shrinks d towards 0 by J = 1 - 3 / (4 (n_a + n_b) - 9))."""
    m = math.sqrt(n_a * n_b / (n_a + n_b))
    low, high = noncentrality_ci(t, n_a + n_b - 2, ci_level)
    return low / m, high / m
