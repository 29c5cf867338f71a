"""The columns of the stats table, and the helper that builds one row of it."""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

from tahsc.analysis.design import Contrast, Measure, cell_name

STATS_COLUMNS: list[str] = [
    "measure",
    "measure_label",
    "unit",
    "scope",
    "level",
    "contrast",
    "role",
    "cell_a",
    "cell_b",
    "test",
    "family",
    "statistic",
    "df",
    "df2",
    "p",
    "p_adj",
    "effect_size",
    "effect_size_name",
    "effect_ci_low",
    "effect_ci_high",
    "effect_ci_name",
    "ci_low",
    "ci_high",
    "ci_name",
    "estimate",
    "estimate_name",
    "n",
    "n_a",
    "n_b",
    "mean_a",
    "mean_b",
    "note",
    "apa",
]
"""Columns of `analysis.stats.stats_table`:

measure, measure_label, unit: the dependent variable (`analysis.design.MEASURES`).
scope: a subject code (within-subject tests, epochs as observations) or ``group`` (subjects as
    observations). level: ``subject`` or ``group``.
contrast, role, cell_a, cell_b: ``"post:own vs post:none"``; the difference is a - b; role is
    primary (the study's primary contrast, `analysis.primary.resolve_primary`) / paper (the
    paper's post:own vs pre:policy-zero) / secondary / model (model terms).
test: the test as run (``t (log)``, ``Mann-Whitney U (exact)``, ``paired t (log)``,
    ``paired t``, ``Wilcoxon signed-rank (exact)``, ``RM-ANOVA``, ``MixedLM``); ``(log)`` = on
    log values.
family: the Holm family, ``tier | measure | scope | kind of test``; tier is ``primary`` (one
    row: the planned test of the primary contrast on time, adjusted on its own, p_adj = p),
    ``secondary`` (group-level tests of the other contrasts and measures), ``model`` (RM-ANOVA
    effects, MixedLM terms) or ``descriptive`` (one subject's epochs). p_adj is Holm over the
    rows of one family.
statistic, df, df2, p, p_adj: the test statistic, its degrees of freedom (df2: denominator df of
    F), p, Holm-adjusted p. NaN when the test was not run (then `note` says why).
effect_size, effect_size_name: d_z (group paired t), r_rb (rank tests), partial eta^2
    (RM-ANOVA), or the time ratio exp(b) (MixedLM). The within-subject Student t rows have none:
    effect_size NaN and effect_size_name ``"none: no standardized effect within one subject"``
    (`analysis.within.NO_WITHIN_EFFECT_SIZE`; its only unit would be the subject's epoch-to-epoch
    SD, not the spread of people; docs/analysis.md).
effect_ci_low, effect_ci_high, effect_ci_name: the CI of d_z (noncentral t; it excludes 0 exactly
    when the paired t's p < alpha). NaN where none is defined.
ci_low, ci_high, ci_name: the CI of the estimate (the mean difference in the measure's unit; for
    log-scale measures the ratio a / b; a model coefficient).
estimate, estimate_name: the difference a - b in the unit, or for log-scale measures the ratio
    of geometric means a / b (model rows: the coefficient).
n: observations the test used (subjects for group rows, epochs n_a + n_b within a subject,
    epochs or episodes for a model).
n_a, n_b, mean_a, mean_b: observations and means in each cell (epochs or subjects; geometric
    means for log-scale measures).
note: empty, or why the row is as it is (``not enough data: N=2 < 6 needed``, ties, ...).
apa: the result in APA style (the note when not run).
"""

T = TypeVar("T")


RowMaker = Callable[..., dict[str, Any]]
"""`new_row` with the arguments a group of rows shares bound (`functools.partial`): call it with
the values that differ."""


def new_row(
    measure: Measure, scope: str, planned: Contrast | None, test: str, kind: str, **values: object
) -> dict[str, Any]:
    """A row with every column present; `values` override the NaN/empty defaults.

    planned: the planned contrast the row tests, or None for a model term (then pass
        ``contrast=`` the term's name in `values`).
    kind: the kind of test, which with measure and scope makes the Holm family.
    """
    nan = math.nan
    row: dict[str, Any] = {
        "measure": measure.name,
        "measure_label": measure.label,
        "unit": measure.unit,
        "scope": scope,
        "level": "group" if scope == "group" else "subject",
        "contrast": planned.name if planned else "",
        "role": planned.role if planned else "model",
        "cell_a": cell_name(planned.a) if planned else "",
        "cell_b": cell_name(planned.b) if planned else "",
        "test": test,
        "family": f"{measure.name} | {scope} | {kind}",
        "statistic": nan,
        "df": nan,
        "df2": nan,
        "p": nan,
        "p_adj": nan,
        "effect_size": nan,
        "effect_size_name": "",
        "effect_ci_low": nan,
        "effect_ci_high": nan,
        "effect_ci_name": "",
        "ci_low": nan,
        "ci_high": nan,
        "ci_name": "",
        "estimate": nan,
        "estimate_name": "",
        "n": 0,
        "n_a": 0,
        "n_b": 0,
        "mean_a": nan,
        "mean_b": nan,
        "note": "",
        "apa": "",
    }
    row.update(values)
    return row


def call_noting_warnings(fn: Callable[..., T], *args: object, **kwargs: object) -> tuple[T, str]:
    """``fn(*args, **kwargs)`` with its warnings caught: returns the result and a note made of the
    first warning (e.g. scipy's precision-loss warning when values are nearly identical), so the
    table says it instead of the console."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = fn(*args, **kwargs)
    if not caught:
        return result, ""
    message = str(caught[0].message).split(". ")[0].rstrip(".")
    return result, f"warning: {message}"


def join_notes(*notes: str) -> str:
    return "; ".join(n for n in notes if n)


def difference_ci(ci: Any, log: bool, ci_level: float, unit: str) -> tuple[float, float, str]:
    """A t test's CI of the difference a - b on the test's scale, as reported: back-transformed to
    the ratio a / b for log-scale measures, in the unit otherwise; with its name."""
    level = f"{ci_level:.0%}"
    if log:
        return float(np.exp(ci.low)), float(np.exp(ci.high)), f"{level} CI of the ratio a / b"
    return float(ci.low), float(ci.high), f"{level} CI of the mean difference ({unit})"
