"""Comparisons within one subject: the subject's epochs in two cells.

These rows describe one subject's epochs, not a population of people: the epochs of a cell are
consecutive epochs of one block, so a difference between two cells mixes the condition with the
block's position in the session (practice). Across subjects the block order is counterbalanced,
and practice is estimated in the mixed model (`analysis.models`); within one subject it is not
separable from the condition, and contrasts across stages (post vs pre) are confounded with it
entirely. The rows are in ``descriptive`` Holm families.

Per contrast and measure: Student's t (pooled SD; on log values for completion time) with the
estimate in the measure's unit (the mean difference, or the ratio of geometric means for log-scale
measures) and its CI, and a Mann-Whitney U test with its rank-biserial r, exact (with ties: an
exact permutation p, or the tie-corrected normal approximation for large samples), run only when
its smallest attainable p is below alpha.

No standardized effect size is reported within a subject (`NO_WITHIN_EFFECT_SIZE`): a
standardized mean difference is in units of the spread of people, and within one subject the only
unit is that subject's epoch-to-epoch SD under one policy, which for measures the policy nearly
determines (mean force, SPARC, force-velocity angle) is close to zero. Such a within-case d is not
on the scale of a between-group d (docs/analysis.md, "Within one subject"); d_z with its
noncentral-t CI is reported across subjects (`analysis.group`).
"""

from __future__ import annotations

from functools import partial
from math import comb
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats

from tahsc.analysis.design import Cell, Contrast, Measure
from tahsc.analysis.effects import rank_biserial_independent, row_rng
from tahsc.analysis.rows import RowMaker, call_noting_warnings, difference_ci, join_notes, new_row
from tahsc.analysis.rules import NOT_ENOUGH, StatsRules, format_p_floor, min_exact_mannwhitney_p, nearly_constant

NO_WITHIN_EFFECT_SIZE = "none: no standardized effect within one subject"
"""``effect_size_name`` of the within-subject Student t rows, whose ``effect_size`` and effect CI are
NaN on purpose: the only unit of a standardized difference within one subject is its
epoch-to-epoch SD, not the spread of people (docs/analysis.md, "Within one subject")."""


def cell_epoch_values(epochs: pd.DataFrame, subject: str, cell: Cell, measure: str) -> np.ndarray:
    """The subject's epoch values of `measure` in `cell` (NaN dropped)."""
    stage, condition = cell
    sel = epochs[(epochs["subject"] == subject) & (epochs["stage"] == stage) & (epochs["condition"] == condition)]
    if measure not in sel:
        return np.array([], dtype=float)
    values: np.ndarray = sel[measure].dropna().to_numpy(dtype=float)
    return values


def student_test_name(measure: Measure) -> str:
    """``"Student t (log)"`` for log-scale measures, else ``"Student t"``."""
    return "Student t (log)" if measure.log else "Student t"


def _all_positive(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(len(a) and len(b) and np.all(a > 0) and np.all(b > 0))


def _descriptives(a: np.ndarray, b: np.ndarray, measure: Measure) -> dict[str, Any]:
    """The sizes, the cell means and the estimate a row of a vs b reports: for a log measure
    with positive values the geometric means and their ratio a / b, otherwise the arithmetic
    means and their difference a - b in the measure's unit (no estimate with an empty cell)."""
    out: dict[str, Any] = dict(n=len(a) + len(b), n_a=len(a), n_b=len(b))
    if measure.log and _all_positive(a, b):
        mean_a, mean_b = float(np.exp(np.mean(np.log(a)))), float(np.exp(np.mean(np.log(b))))
        return dict(
            out, mean_a=mean_a, mean_b=mean_b, estimate=mean_a / mean_b, estimate_name="ratio of geometric means a / b"
        )
    out.update(
        mean_a=float(np.mean(a)) if len(a) else np.nan,
        mean_b=float(np.mean(b)) if len(b) else np.nan,
        estimate_name=f"mean difference a - b ({measure.unit or 'unit'})",
    )
    if len(a) and len(b):
        out["estimate"] = out["mean_a"] - out["mean_b"]
    return out


def student_row(
    a: np.ndarray, b: np.ndarray, measure: Measure, scope: str, contrast: Contrast, rules: StatsRules
) -> dict[str, Any]:
    """Student's t of a vs b (log values when `measure.log`) with the estimate and its CI.

    For a log measure mean_a / mean_b are geometric means and the estimate is their ratio a / b
    with the back-transformed CI of the mean log difference; otherwise the mean difference a - b
    in the unit with the t CI. No standardized effect size: ``effect_size`` and its CI are NaN
    and ``effect_size_name`` is `NO_WITHIN_EFFECT_SIZE` (see the module docstring).
    """
    test = student_test_name(measure)
    unit = measure.unit or "unit"
    positive = _all_positive(a, b)
    common = dict(_descriptives(a, b, measure), effect_size_name=NO_WITHIN_EFFECT_SIZE)
    row: RowMaker = partial(new_row, measure, scope, contrast, test, "t", **common)
    if len(a) < rules.min_n_welch or len(b) < rules.min_n_welch:
        return row(note=f"{NOT_ENOUGH}n_a={len(a)}, n_b={len(b)} epochs (< {rules.min_n_welch} in a cell)")
    if measure.log and not positive:
        return row(note=f"{NOT_ENOUGH}non-positive values cannot be log-transformed")
    xa, xb = (np.log(a), np.log(b)) if measure.log else (a, b)
    if nearly_constant(xa) and nearly_constant(xb):
        return row(note=f"{NOT_ENOUGH}zero variance in both cells (all values equal)")
    res, warned = call_noting_warnings(stats.ttest_ind, xa, xb, equal_var=True)
    ci = res.confidence_interval(confidence_level=rules.ci_level)
    ci_low, ci_high, ci_name = difference_ci(ci, measure.log, rules.ci_level, unit)
    return row(
        statistic=float(res.statistic),
        df=float(res.df),
        p=float(res.pvalue),
        ci_low=ci_low,
        ci_high=ci_high,
        ci_name=ci_name,
        note=warned,
    )


def mannwhitney_row(
    a: np.ndarray, b: np.ndarray, measure: Measure, scope: str, contrast: Contrast, rules: StatsRules
) -> dict[str, Any]:
    """Mann-Whitney U of a vs b: exact without ties; with ties the exact permutation p when all
    arrangements fit in `rules.n_permutations`, else the tie-corrected normal approximation."""
    common = _descriptives(a, b, measure)  # ranks are the same on the log scale
    floor = min_exact_mannwhitney_p(len(a), len(b))
    if floor >= rules.alpha:
        return new_row(
            measure,
            scope,
            contrast,
            "Mann-Whitney U",
            "Mann-Whitney U",
            **common,
            note=f"{NOT_ENOUGH}n_a={len(a)}, n_b={len(b)}: the smallest exact "
            f"two-sided p is {format_p_floor(floor)} "
            f">= {format_p_floor(rules.alpha)}",
        )
    ties = np.unique(np.concatenate([a, b])).size < len(a) + len(b)
    if ties and comb(len(a) + len(b), len(a)) <= rules.n_permutations:
        method = stats.PermutationMethod(
            n_resamples=rules.n_permutations, rng=row_rng(rules.seed, measure.name, scope, contrast.name, "U")
        )
        test, note = "Mann-Whitney U (permutation)", "ties: exact permutation p"
    elif ties:
        # too many arrangements to enumerate: the tie-corrected normal approximation
        method, test = "asymptotic", "Mann-Whitney U (normal approx.)"
        note = "ties: tie-corrected normal approximation"
    else:
        method, test, note = "exact", "Mann-Whitney U (exact)", ""
    res, warned = call_noting_warnings(stats.mannwhitneyu, a, b, alternative="two-sided", method=method)
    note = join_notes(note, warned)
    return new_row(
        measure,
        scope,
        contrast,
        test,
        "Mann-Whitney U",
        **common,
        statistic=float(res.statistic),
        p=float(res.pvalue),
        effect_size=rank_biserial_independent(float(res.statistic), len(a), len(b)),
        effect_size_name="r_rb (rank-biserial)",
        note=note,
    )


def within_subject_tests(
    epochs: pd.DataFrame, measures: list[Measure], contrasts: list[Contrast], rules: StatsRules
) -> list[dict[str, Any]]:
    """Rows of the stats table for every subject x measure x contrast x test.

    epochs: `analysis.metrics.epoch_metrics` output.
    measures: measures to test (those with ``within=False`` are skipped).
    contrasts: contrasts of the design (see `analysis.stats.design_contrasts`).
    """
    rows: list[dict[str, Any]] = []
    subjects = sorted(epochs["subject"].unique()) if len(epochs) else []
    cells = {key: group for key, group in epochs.groupby(["subject", "stage", "condition"])}
    empty = np.array([], dtype=float)

    def values(subject: str, cell: Cell, measure: str) -> np.ndarray:
        group = cells.get((subject, *cell))
        return empty if group is None else group[measure].dropna().to_numpy(dtype=float)

    for measure in measures:
        if not measure.within or measure.source != "epochs" or measure.name not in epochs:
            continue
        for contrast in contrasts:
            if measure.assisted_only and contrast.involves_none:
                continue
            for subject in subjects:
                a = values(subject, contrast.a, measure.name)
                b = values(subject, contrast.b, measure.name)
                rows.append(student_row(a, b, measure, subject, contrast, rules))
                rows.append(mannwhitney_row(a, b, measure, subject, contrast, rules))
    return rows
