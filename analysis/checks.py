"""Checks of a finished stats table: that every reported CI agrees with the test next to it, and
how far out the standardized effect sizes' intervals reach (docs/analysis.md, "Confidence
intervals of d_z").

A row's CI agrees with its test at alpha when the interval excludes its null value (0 for a
difference, a coefficient or a standardized effect; 1 for a ratio) exactly when the test's
p < alpha, and, when it excludes it, lies on the side of the null that the test statistic's sign
says. Both CIs of a row are checked: the effect size's (``effect_ci_low/high``, noncentral t) and
the estimate's (``ci_low/high``, the t or Wald interval). Every CI in the stats table belongs to a
test with a signed statistic (t or z): the rank tests and the ANOVA carry no CI.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

CI_PAIRS: tuple[tuple[str, str, str], ...] = (
    ("effect", "effect_ci_low", "effect_ci_high"),
    ("estimate", "ci_low", "ci_high"),
)
"""The CIs of a stats row: (which, low column, high column)."""


@dataclass(frozen=True)
class Disagreement:
    """One CI of one stats row that does not agree with its test."""

    index: object
    """The row's index label in the table."""
    which: str
    """``"effect"`` (the effect size's CI) or ``"estimate"`` (the estimate's CI)."""
    reason: str
    """What disagrees, in words."""


@dataclass(frozen=True)
class LargestBound:
    """The standardized effect CI bound of largest magnitude in a stats table."""

    value: float
    """The bound (signed); NaN when no row has a finite standardized effect CI."""
    index: object
    """The row's index label (None when there is none)."""


def null_value(ci_name: str) -> float:
    """The value a CI is tested against: 1 for a ratio's CI, else 0."""
    return 1.0 if "ratio" in str(ci_name) else 0.0


def interval_disagreements(table: pd.DataFrame, alpha: float = 0.05) -> list[Disagreement]:
    """Every CI of `table` (`analysis.stats.stats_table` output) that disagrees with its test.

    Rows whose test did not run (p NaN) or without a finite CI pair are skipped. Empty when every
    reported CI excludes its null value exactly when p < alpha, on the statistic's side.
    """
    out: list[Disagreement] = []
    for index, row in zip(table.index, table.to_dict("records")):
        p = float(row.get("p", math.nan))
        if not math.isfinite(p):
            continue
        statistic = float(row.get("statistic", math.nan))
        for which, low_col, high_col in CI_PAIRS:
            low, high = float(row.get(low_col, math.nan)), float(row.get(high_col, math.nan))
            if not (math.isfinite(low) and math.isfinite(high)):
                continue
            null = 0.0 if which == "effect" else null_value(str(row.get("ci_name", "")))
            excludes = low > null or high < null
            if excludes != (p < alpha):
                out.append(
                    Disagreement(
                        index,
                        which,
                        f"CI [{low:.6g}, {high:.6g}] "
                        f"{'excludes' if excludes else 'includes'} {null:g} "
                        f"but p = {p:.6g} {'>=' if p >= alpha else '<'} {alpha}",
                    )
                )
            elif excludes and math.isfinite(statistic) and statistic != 0.0 and (low > null) != (statistic > 0):
                out.append(
                    Disagreement(
                        index,
                        which,
                        f"CI [{low:.6g}, {high:.6g}] lies on the other side of "
                        f"{null:g} from the statistic {statistic:.6g}",
                    )
                )
    return out


def largest_effect_bound(table: pd.DataFrame) -> LargestBound:
    """The finite standardized effect CI bound (d_z, g: ``effect_ci_low/high``) of largest
    magnitude over every row of `table`, any scope."""
    if table.empty or "effect_ci_low" not in table:
        return LargestBound(math.nan, None)
    bounds = table[["effect_ci_low", "effect_ci_high"]].to_numpy(dtype=float)
    magnitude = np.where(np.isfinite(bounds), np.abs(bounds), -1.0)
    if magnitude.max() < 0:
        return LargestBound(math.nan, None)
    row, column = np.unravel_index(int(np.argmax(magnitude)), magnitude.shape)
    return LargestBound(float(bounds[row, column]), table.index[row])
