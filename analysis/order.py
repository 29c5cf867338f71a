"""Counterbalancing: the order in which each subject met the conditions of a test stage, and
the order checks the design allows.

Per test stage with two or more blocks (on log time per epoch, each subject's value per block
being the mean of its log epoch times):

- period effect: the last block vs the first block whatever their conditions, paired over
  subjects (paired t, df = N - 1). With the conditions counterbalanced this is the practice (or
  fatigue) drift between block positions.
- carryover (two blocks only, each order given to at least two subjects): Grizzle's test of a
  2 x 2 crossover, Student's t of the subjects' block totals (sum of the two block means)
  between the two orders. It has little power (Senn 2002); a null result does not show that
  there is no carryover.
"""

from __future__ import annotations

from functools import partial
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats

from tahsc.analysis.design import TEST_STAGES, TIME
from tahsc.analysis.rows import call_noting_warnings, new_row
from tahsc.analysis.rules import NOT_ENOUGH, StatsRules, nearly_constant

ORDER_COLUMNS = ["subject", "stage", "order"]
"""Columns of `condition_orders`: ``order`` lists the stage's conditions in block order,
``"none, own"``."""


def condition_orders(epochs: pd.DataFrame) -> pd.DataFrame:
    """The order of the conditions per subject and test stage, from the block index."""
    if epochs is None or len(epochs) == 0 or "block" not in epochs:
        return pd.DataFrame(columns=ORDER_COLUMNS)
    tests = epochs[epochs["stage"].isin(TEST_STAGES)]
    rows = []
    for (subject, stage), group in tests.groupby(["subject", "stage"], sort=True):
        blocks = group.groupby("block")["condition"].first().sort_index()
        rows.append({"subject": subject, "stage": stage, "order": ", ".join(blocks)})
    out = pd.DataFrame(rows, columns=ORDER_COLUMNS)
    stage_rank = {s: i for i, s in enumerate(TEST_STAGES)}
    return out.sort_values(
        ["stage", "subject"], key=lambda c: c.map(stage_rank) if c.name == "stage" else c, kind="stable"
    ).reset_index(drop=True)


def _block_values(tests: pd.DataFrame, stage: str) -> pd.DataFrame:
    """Per subject and block of `stage`: the mean log time per epoch, and the condition."""
    sel = tests[(tests["stage"] == stage)].dropna(subset=[TIME.name])
    sel = sel[sel[TIME.name] > 0]
    return (
        sel.assign(y=np.log(sel[TIME.name].to_numpy(float)))
        .groupby(["subject", "block"])
        .agg(y=("y", "mean"), condition=("condition", "first"))
        .reset_index()
    )


def order_rows(tests: pd.DataFrame, rules: StatsRules) -> list[dict[str, Any]]:
    """The period-effect and carryover rows of each test stage (see the module docstring)."""
    rows: list[dict[str, Any]] = []
    if tests is None or len(tests) == 0 or "block" not in tests or TIME.name not in tests:
        return rows
    for stage in TEST_STAGES:
        blocks = _block_values(tests, stage)
        if blocks.empty or blocks["block"].nunique() < 2:
            continue
        wide = blocks.pivot(index="subject", columns="block", values="y")
        rows.append(_period_row(stage, wide, rules))
        if wide.shape[1] == 2:
            rows.append(_carryover_row(stage, blocks, wide))
    return rows


def _period_row(stage: str, wide: pd.DataFrame, rules: StatsRules) -> dict[str, Any]:
    """The last block vs the first, paired over the subjects who have both (`wide`: subject x
    block of mean log times)."""
    first, last = wide.columns.min(), wide.columns.max()
    pairs = wide[[first, last]].dropna()
    n = len(pairs)
    row = partial(
        new_row,
        TIME,
        "group",
        None,
        "period (paired t, log)",
        "order",
        n=n,
        n_a=n,
        n_b=n,
        contrast=f"period, {stage}: last block vs first block",
    )
    if n < rules.min_n_paired_t:
        return row(note=f"{NOT_ENOUGH}N={n} < {rules.min_n_paired_t} needed")
    if nearly_constant(pairs[last] - pairs[first], scale=1.0):
        return row(note=f"{NOT_ENOUGH}the N={n} differences are all equal")
    res, warned = call_noting_warnings(stats.ttest_rel, pairs[last], pairs[first])
    ci = res.confidence_interval(confidence_level=rules.ci_level)
    return row(
        statistic=float(res.statistic),
        df=float(res.df),
        p=float(res.pvalue),
        estimate=float(np.exp(np.mean(pairs[last] - pairs[first]))),
        estimate_name="ratio of geometric means last / first block",
        ci_low=float(np.exp(ci.low)),
        ci_high=float(np.exp(ci.high)),
        ci_name=f"{rules.ci_level:.0%} CI of the ratio",
        note=warned,
    )


def _carryover_row(stage: str, blocks: pd.DataFrame, wide: pd.DataFrame) -> dict[str, Any]:
    """Grizzle's test: the subjects' block totals between the two orders (two blocks only)."""
    order = blocks.groupby("subject")["condition"].agg(lambda c: ", ".join(c))
    totals = wide.dropna().sum(axis=1)
    groups = {o: totals[order.loc[totals.index] == o].to_numpy() for o in sorted(set(order.loc[totals.index]))}
    label = f"carryover, {stage}: block totals by order"
    sizes = [len(v) for v in groups.values()]
    row = partial(
        new_row,
        TIME,
        "group",
        None,
        "carryover (Student t, log)",
        "order",
        n=int(sum(sizes)),
        n_a=sizes[0] if sizes else 0,
        n_b=sizes[1] if len(sizes) > 1 else 0,
    )
    if len(groups) != 2 or min(sizes) < 2:
        have = "; ".join(f"{o}: {len(v)}" for o, v in groups.items()) or "none"
        return row(contrast=label, note=f"{NOT_ENOUGH}both orders need >= 2 subjects (subjects per order: {have})")
    (name_a, a), (name_b, b) = groups.items()
    if nearly_constant(a) and nearly_constant(b):
        return row(contrast=label, note=f"{NOT_ENOUGH}zero variance in both orders")
    res, warned = call_noting_warnings(stats.ttest_ind, a, b, equal_var=True)
    return row(
        contrast=f"{label} ({name_a} vs {name_b})",
        statistic=float(res.statistic),
        df=float(res.df),
        p=float(res.pvalue),
        estimate=float(np.mean(a) - np.mean(b)),
        estimate_name="difference of mean block totals (log scale)",
        note=warned,
    )
