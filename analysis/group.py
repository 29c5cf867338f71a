"""Comparisons across subjects: one value per subject and cell, paired over subjects.

Per contrast and measure: a paired t with d_z and its noncentral-t CI, the CI of the mean
difference in the measure's unit (for log-scale measures such as completion time: the subject's
value is the mean of log epoch times, and the difference is reported back-transformed, as the
ratio of geometric means a / b with its CI), and the exact Wilcoxon signed-rank test where N
allows it to reach p < alpha.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats

from tahsc.analysis.design import Cell, Contrast, Measure
from tahsc.analysis.effects import cohens_dz, rank_biserial_paired, row_rng
from tahsc.analysis.intervals import paired_dz_ci
from tahsc.analysis.rows import RowMaker, call_noting_warnings, difference_ci, join_notes, new_row
from tahsc.analysis.rules import NOT_ENOUGH, StatsRules, nearly_constant


def cell_means(table: pd.DataFrame, measure: str, *, log: bool = False) -> pd.DataFrame:
    """One value per subject and cell: the mean of `measure` over the subject's rows (epochs, or
    questionnaires) in that cell; with ``log=True`` the mean of the log values (the log of the
    geometric mean; non-positive values are dropped). Columns ``subject, stage, condition,
    value, n``."""
    cols = ["subject", "stage", "condition", "value", "n"]
    if table is None or len(table) == 0 or measure not in table:
        return pd.DataFrame(columns=cols)
    data = table[["subject", "stage", "condition", measure]].dropna(subset=[measure])
    if log:
        data = data[data[measure] > 0]
        data = data.assign(**{measure: np.log(data[measure].to_numpy(float))})
    out = data.groupby(["subject", "stage", "condition"], sort=True)[measure].agg(value="mean", n="size").reset_index()
    return out[cols]


def paired_values(means: pd.DataFrame, contrast: Contrast) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Subjects with both cells of `contrast`, and their values in cell a and cell b."""

    def pick(cell: Cell) -> pd.Series:
        sel = means[(means["stage"] == cell[0]) & (means["condition"] == cell[1])]
        return sel.set_index("subject")["value"]

    a, b = pick(contrast.a), pick(contrast.b)
    both = sorted(set(a.index) & set(b.index))
    return both, a.loc[both].to_numpy(float), b.loc[both].to_numpy(float)


def paired_test_name(measure: Measure) -> str:
    """``"paired t (log)"`` for log-scale measures, else ``"paired t"``."""
    return "paired t (log)" if measure.log else "paired t"


def _paired_descriptives(
    a: np.ndarray, b: np.ndarray, measure: Measure, center: Callable[[np.ndarray], Any], names: tuple[str, str]
) -> dict[str, Any]:
    """The sizes, cell means and estimate of a paired row: for a log measure (`a`, `b` are log
    values) the geometric means and exp(center(a - b)), named `names[0]`; otherwise the means and
    center(a - b), named `names[1]` with the measure's unit."""
    back = np.exp if measure.log else np.asarray
    diff = a - b
    return dict(
        n=len(a),
        n_a=len(a),
        n_b=len(b),
        mean_a=float(back(np.mean(a))) if len(a) else np.nan,
        mean_b=float(back(np.mean(b))) if len(b) else np.nan,
        estimate=float(back(center(diff))) if len(diff) else np.nan,
        estimate_name=names[0] if measure.log else f"{names[1]} a - b ({measure.unit or 'unit'})",
    )


def paired_t_row(
    a: np.ndarray, b: np.ndarray, measure: Measure, contrast: Contrast, rules: StatsRules
) -> dict[str, Any]:
    """Paired t over subjects, d_z with its noncentral-t CI, and the CI of the difference.

    a, b: the subjects' cell values (`cell_means`; log values when `measure.log`). For a log
    measure the estimate is the ratio of geometric means ``exp(mean(a - b))`` with the
    back-transformed CI of the mean log difference, and mean_a / mean_b are geometric means.
    """
    n = len(a)
    diff = a - b
    unit = measure.unit or "unit"
    test = paired_test_name(measure)
    common = _paired_descriptives(a, b, measure, np.mean, ("ratio of geometric means a / b", "mean difference"))
    row: RowMaker = partial(new_row, measure, "group", contrast, test, "paired t", **common)
    if n < rules.min_n_paired_t:
        return row(
            note=f"{NOT_ENOUGH}N={n} < {rules.min_n_paired_t} needed",
        )
    if nearly_constant(diff, scale=max(np.max(np.abs(a)), np.max(np.abs(b)), 1e-12)):
        return row(
            note=f"{NOT_ENOUGH}the N={n} differences are all equal (zero variance)",
        )
    res, warned = call_noting_warnings(stats.ttest_rel, a, b)
    ci = res.confidence_interval(confidence_level=rules.ci_level)
    es_low, es_high = paired_dz_ci(float(res.statistic), n, rules.ci_level)
    ci_low, ci_high, ci_name = difference_ci(ci, measure.log, rules.ci_level, unit)
    level = f"{rules.ci_level:.0%}"
    return row(
        statistic=float(res.statistic),
        df=float(res.df),
        p=float(res.pvalue),
        effect_size=cohens_dz(diff),
        effect_size_name="d_z (log)" if measure.log else "d_z",
        effect_ci_low=es_low,
        effect_ci_high=es_high,
        effect_ci_name=f"{level} noncentral-t CI of d_z",
        ci_low=ci_low,
        ci_high=ci_high,
        ci_name=ci_name,
        note=warned,
    )


def wilcoxon_row(
    a: np.ndarray, b: np.ndarray, measure: Measure, contrast: Contrast, rules: StatsRules
) -> dict[str, Any]:
    """Exact Wilcoxon signed-rank (zeros dropped). When |differences| tie: the exact permutation
    p if all 2**N sign patterns fit in `rules.n_permutations`, else the tie-corrected normal
    approximation."""
    diff = a - b
    scale = max(np.max(np.abs(a)), np.max(np.abs(b)), 1e-12) if len(a) else 1.0
    nonzero = diff[np.abs(diff) > 1e-10 * scale]  # rounding noise counts as a zero difference
    n = len(nonzero)
    # a, b are log values for a log measure: geometric means and the median ratio
    common = _paired_descriptives(a, b, measure, np.median, ("median ratio a / b", "median difference"))
    if n < rules.min_n_wilcoxon:
        dropped = f" ({len(diff) - n} zero differences dropped)" if n < len(diff) else ""
        return new_row(
            measure,
            "group",
            contrast,
            "Wilcoxon signed-rank",
            "Wilcoxon",
            **common,
            note=f"{NOT_ENOUGH}N={n} < {rules.min_n_wilcoxon} needed{dropped}",
        )
    ties = np.unique(np.abs(nonzero)).size < n
    note = f"{len(diff) - n} zero differences dropped" if n < len(diff) else ""
    if ties and 2**n <= rules.n_permutations:
        method = stats.PermutationMethod(
            n_resamples=rules.n_permutations, rng=row_rng(rules.seed, measure.name, "group", contrast.name, "W")
        )
        test = "Wilcoxon signed-rank (permutation)"
        note = "; ".join(filter(None, [note, "ties: exact permutation p"]))
    elif ties:
        # too many sign patterns to enumerate; at this N the tie-corrected normal
        # approximation is accurate (and a Monte Carlo p would cost seconds per row)
        method, test = "asymptotic", "Wilcoxon signed-rank (normal approx.)"
        note = "; ".join(filter(None, [note, "ties: tie-corrected normal approximation"]))
    else:
        method, test = "exact", "Wilcoxon signed-rank (exact)"
    res, warned = call_noting_warnings(stats.wilcoxon, nonzero, method=method)
    note = join_notes(note, warned, "on log values" if measure.log else "")
    return new_row(
        measure,
        "group",
        contrast,
        test,
        "Wilcoxon",
        **common,
        statistic=float(res.statistic),
        p=float(res.pvalue),
        effect_size=rank_biserial_paired(nonzero),
        effect_size_name="r_rb (matched-pairs rank-biserial)",
        note=note,
    )


def group_tests(
    means_by_measure: dict[str, pd.DataFrame], measures: list[Measure], contrasts: list[Contrast], rules: StatsRules
) -> list[dict[str, Any]]:
    """Rows of the stats table for every measure x contrast x paired test, across subjects.

    means_by_measure: `cell_means` per measure name (log values for log-scale measures).
    """
    rows: list[dict[str, Any]] = []
    for measure in measures:
        means = means_by_measure.get(measure.name)
        if means is None:
            continue
        for contrast in contrasts:
            if measure.assisted_only and contrast.involves_none:
                continue
            _, a, b = paired_values(means, contrast)
            rows.append(paired_t_row(a, b, measure, contrast, rules))
            rows.append(wilcoxon_row(a, b, measure, contrast, rules))
    return rows
