"""Effect sizes: d_z, rank-biserial correlations, partial eta squared (in the stats table), and
Hedges' g (not in it: the table has no two-group comparison of people, and within one subject it
reports no standardized effect, docs/analysis.md "Within one subject"). The tests themselves
come from scipy and statsmodels. The CI of d_z in the stats table is a noncentral-t interval
(`analysis.intervals`); the bootstrap CI of g here is kept for large samples only (see
`hedges_g_ci`)."""

from __future__ import annotations

import warnings
import zlib

import numpy as np
from scipy import stats


def row_rng(seed: int, *key: object) -> np.random.Generator:
    """A generator for one stats row: the same seed and key give the same stream whatever the
    order in which rows are computed."""
    return np.random.default_rng([seed, zlib.crc32("|".join(map(str, key)).encode())])


def hedges_g(a: np.ndarray, b: np.ndarray, axis: int = -1) -> np.ndarray | float:
    """Hedges' g of ``a - b``: Cohen's d with the pooled SD, times the small-sample correction
    ``J = 1 - 3 / (4 (n_a + n_b) - 9)``. Vectorised along `axis` (for the bootstrap)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    n_a, n_b = a.shape[axis], b.shape[axis]
    var_a = np.var(a, axis=axis, ddof=1)
    var_b = np.var(b, axis=axis, ddof=1)
    pooled = np.sqrt(((n_a - 1) * var_a + (n_b - 1) * var_b) / (n_a + n_b - 2))
    with np.errstate(divide="ignore", invalid="ignore"):
        d = (np.mean(a, axis=axis) - np.mean(b, axis=axis)) / pooled
    correction = 1.0 - 3.0 / (4.0 * (n_a + n_b) - 9.0)
    g: np.ndarray | float = d * correction
    return g


def hedges_g_ci(
    a: np.ndarray, b: np.ndarray, *, rng: np.random.Generator, n_resamples: int = 2000, ci_level: float = 0.95
) -> tuple[float, float, str]:
    """Bootstrap CI of Hedges' g (scipy.stats.bootstrap, resampling within each group).

    Valid only for samples of roughly 20 or more per group: with a few values per group the
    resamples repeat a handful of distinct samples, some with near-zero variance, and the
    interval is not a CI (at 3 per group it gave bounds up to 5e14). The stats table does not
    use it (for a noncentral-t CI of a two-sample delta see `analysis.intervals.two_sample_d_ci`).

    BCa first; percentile when BCa is undefined (tiny or degenerate samples). Returns
    ``(low, high, method)``; ``(nan, nan, "")`` when no resample has a finite g.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    for method in ("BCa", "percentile"):
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                res = stats.bootstrap(
                    (a, b),
                    hedges_g,
                    n_resamples=n_resamples,
                    confidence_level=ci_level,
                    method=method,
                    vectorized=True,
                    rng=rng,
                )
            except Exception:  # noqa: BLE001 - scipy raises several types on degenerate data
                continue
        low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
        if np.isfinite(low) and np.isfinite(high):
            return low, high, method
    return float("nan"), float("nan"), ""


def cohens_dz(differences: np.ndarray) -> float:
    """d_z of paired data: mean difference over the SD of the differences."""
    d = np.asarray(differences, dtype=float)
    sd = np.std(d, ddof=1)
    return float(np.mean(d) / sd) if sd > 0 else float("nan")


def rank_biserial_independent(u_a: float, n_a: int, n_b: int) -> float:
    """Rank-biserial correlation from the Mann-Whitney U of sample a: ``2 U_a / (n_a n_b) - 1``
    (+1: every a above every b)."""
    return float(2.0 * u_a / (n_a * n_b) - 1.0)


def rank_biserial_paired(differences: np.ndarray) -> float:
    """Matched-pairs rank-biserial correlation ``(W+ - W-) / (W+ + W-)`` over the non-zero
    differences (zeros dropped, as in the Wilcoxon test with zero_method='wilcox')."""
    d = np.asarray(differences, dtype=float)
    d = d[d != 0]
    if d.size == 0:
        return float("nan")
    ranks = stats.rankdata(np.abs(d))
    w_plus, w_minus = ranks[d > 0].sum(), ranks[d < 0].sum()
    return float((w_plus - w_minus) / (w_plus + w_minus))


def partial_eta_squared(f: float, df_effect: float, df_error: float) -> float:
    """``F df1 / (F df1 + df2)``."""
    denom = f * df_effect + df_error
    return float(f * df_effect / denom) if denom > 0 else float("nan")
