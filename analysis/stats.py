"""The stats table: every planned comparison, within each subject and across subjects, one row
per test, Holm-corrected per family (see `analysis.rows.STATS_COLUMNS` for the columns).

Rules (`analysis.rules.StatsRules`; docs/analysis.md): time is analysed on the log scale
everywhere (ratios reported back-transformed). Within a subject, epochs are the observations and
the rows describe that subject's epochs (Student's t with the difference or ratio and its CI,
no standardized effect size; exact Mann-Whitney U with r_rb); across subjects, each subject's cell mean is one observation (paired t with
d_z, its noncentral-t CI and the CI of the difference or ratio; exact Wilcoxon signed-rank only
where it can reach p < alpha; RM-ANOVA for N >= 3 complete subjects; a mixed model on the
episodes). A test that cannot be run is a row with p = NaN and a "not enough data: ..." note.
The primary test (`analysis.primary`) is a family of its own; Holm runs over the rows of each
other family (tier | measure | scope | kind of test).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from tahsc.analysis.apa import apa
from tahsc.analysis.design import (
    MEASURES,
    PLANNED_CONTRASTS,
    PRIMARY_MEASURES,
    RAW_TLX,
    SAMPLE_MEASURES,
    SUCCESS,
    TEST_STAGES,
    Cell,
    Contrast,
    Measure,
)
from tahsc.analysis.group import cell_means, group_tests
from tahsc.analysis.holm import holm
from tahsc.analysis.metrics import episode_metrics, epoch_metrics
from tahsc.analysis.models import mixed_model_rows, rm_anova_rows
from tahsc.analysis.order import order_rows
from tahsc.analysis.primary import assign_families, cells_of, is_primary_row, resolve_primary, with_roles
from tahsc.analysis.rows import STATS_COLUMNS
from tahsc.analysis.rules import StatsRules
from tahsc.analysis.within import within_subject_tests


def design_contrasts(cells: set[Cell], primary: Contrast | None = None) -> list[Contrast]:
    """The planned contrasts whose two cells both occur in the data, with the study's primary
    contrast (default `analysis.primary.resolve_primary`) given the role ``primary`` and kept
    even when its cells are missing (its tests then say "not enough data"); none when there are
    no test cells at all."""
    if not cells:
        return []
    primary = primary or resolve_primary(cells)
    present = [c for c in PLANNED_CONTRASTS if c.a in cells and c.b in cells]
    if primary.name not in {c.name for c in present}:
        present.insert(0, primary)
    return with_roles(present, primary)


def holm_adjust(table: pd.DataFrame) -> pd.DataFrame:
    """Fill ``p_adj`` with Holm's step-down adjustment (`analysis.holm`) over the finite p of each
    ``family``; the rest NaN."""
    out = table.copy()
    p_all = out["p"].to_numpy(dtype=float)
    p_adj = np.full(len(out), np.nan)
    for index in out.groupby("family", sort=False).indices.values():
        ran = index[np.isfinite(p_all[index])]
        if len(ran):
            p_adj[ran] = holm(p_all[ran])
    out["p_adj"] = p_adj
    return out


def default_measures(epochs: pd.DataFrame, questionnaires: pd.DataFrame | None) -> list[Measure]:
    """The paper's three measures, the sample-derived ones when present, success rate, and the raw
    TLX when a questionnaires table is given."""
    measures = list(PRIMARY_MEASURES)
    measures += [m for m in SAMPLE_MEASURES if m.name in epochs and epochs[m.name].notna().any()]
    measures.append(SUCCESS)
    if questionnaires is not None and len(questionnaires) and "raw_tlx" in questionnaires:
        measures.append(RAW_TLX)
    return measures


def stats_table(
    episodes: pd.DataFrame,
    samples: pd.DataFrame | None = None,
    *,
    questionnaires: pd.DataFrame | None = None,
    rules: StatsRules | None = None,
    measures: list[str | Measure] | None = None,
    epochs: pd.DataFrame | None = None,
    primary: str | None = None,
) -> pd.DataFrame:
    """Every test of the study, one row each (columns `analysis.rows.STATS_COLUMNS`).

    episodes: the tidy episodes table.
    samples: the tidy samples table; adds path efficiency, smoothness and force-velocity
        agreement measures.
    questionnaires: NASA-TLX table (one row per subject, stage, condition); ``raw_tlx`` is tested
        across subjects like the other measures.
    rules: thresholds and seeds (`StatsRules()` by default).
    measures: restrict to these measures (names from `analysis.design.MEASURES`).
    epochs: precomputed `epoch_metrics` (skips recomputing it from episodes/samples).
    primary: the declared primary contrast (a protocol's ``[analysis] primary``); None: the
        default of `analysis.primary.resolve_primary`. ValueError when it is not a planned one.

    >>> table = stats_table(episodes)                                      # doctest: +SKIP
    >>> table.query("scope == 'group' and role == 'primary'")[["measure", "test", "p", "apa"]]
    ...                                                                    # doctest: +SKIP
    """
    rules = rules or StatsRules()
    if epochs is None:
        metrics = episode_metrics(samples) if samples is not None and len(samples) else None
        epochs = epoch_metrics(episodes, metrics)
    if measures is None:
        chosen = default_measures(epochs, questionnaires)
    else:
        chosen = [m if isinstance(m, Measure) else MEASURES[m] for m in measures]
    if questionnaires is None or len(questionnaires) == 0:
        chosen = [m for m in chosen if m.source != "questionnaires"]

    rows: list[dict[str, Any]] = []
    tests = epochs[epochs["stage"].isin(TEST_STAGES)] if len(epochs) else epochs
    primary_contrast = resolve_primary(cells_of(tests), primary)
    if len(epochs):
        epoch_measures = [m for m in chosen if m.source == "epochs" and m.name in tests]
        contrasts = design_contrasts(cells_of(tests), primary_contrast)
        rows += within_subject_tests(tests, epoch_measures, contrasts, rules)
        rows += group_tests(
            {m.name: cell_means(tests, m.name, log=m.log) for m in epoch_measures}, epoch_measures, contrasts, rules
        )
        for measure in epoch_measures:
            rows += rm_anova_rows(tests, measure, rules)
            rows += mixed_model_rows(tests, measure, rules, episodes=episodes)
        if any(m.name == "time_per_epoch_s" for m in epoch_measures):
            rows += order_rows(tests, rules)
    q_measures = [m for m in chosen if m.source == "questionnaires"]
    if q_measures and questionnaires is not None:  # q_measures is empty without questionnaires
        q = questionnaires.copy()
        q["subject"] = q["subject"].astype(str)
        q = q[q["stage"].isin(TEST_STAGES)]
        contrasts = [
            c for c in design_contrasts(cells_of(q), primary_contrast) if c.a in cells_of(q) and c.b in cells_of(q)
        ]
        rows += group_tests(
            {m.name: cell_means(q, m.name, log=m.log) for m in q_measures}, q_measures, contrasts, rules
        )
        for measure in q_measures:
            rows += rm_anova_rows(q, measure, rules)

    if not rows:
        return pd.DataFrame(columns=STATS_COLUMNS)
    table = pd.DataFrame(rows, columns=STATS_COLUMNS)
    table = assign_families(table, primary_contrast)
    table = holm_adjust(table)
    table["apa"] = [apa(r, ci_level=rules.ci_level) for r in table.to_dict("records")]
    return _ordered(table, chosen, primary_contrast)


def _ordered(table: pd.DataFrame, measures: list[Measure], primary: Contrast) -> pd.DataFrame:
    """The primary test first; then by measure, group before subjects, tests before models,
    the primary contrast before the other planned contrasts."""
    measure_order = {m.name: i for i, m in enumerate(measures)}
    contrast_order = {c.name: i + 1 for i, c in enumerate(PLANNED_CONTRASTS)}
    contrast_order[primary.name] = 0
    first = [0 if is_primary_row(r, primary) else 1 for r in table.to_dict("records")]
    keys = pd.DataFrame(
        {
            "first": first,
            "m": table["measure"].map(measure_order).fillna(len(measure_order)),
            "level": (table["level"] != "group").astype(int),
            "model": (table["role"] == "model").astype(int),
            "scope": table["scope"],
            "c": table["contrast"].map(contrast_order).fillna(len(contrast_order)),
        }
    )
    order = keys.sort_values(["first", "m", "level", "model", "scope", "c"], kind="stable").index
    return table.loc[order].reset_index(drop=True)


def primary_results(table: pd.DataFrame) -> pd.DataFrame:
    """The group-level rows of the primary and the paper's contrasts (the headline results); the
    primary test itself is the row whose family starts with ``primary``."""
    if table.empty:
        return table
    return table[(table["level"] == "group") & table["role"].isin(["primary", "paper"])]
