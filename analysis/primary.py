"""The study's primary contrast and its planned test.

The primary contrast is the one pre-registered comparison a study stands or falls on. It is the
protocol's ``[analysis] primary`` when given (one of `valid_primary_names`), else
``post:own vs post:policy-zero`` when the post-test holds policy-zero (personal vs generic
assistance at the same stage) and ``post:own vs post:none`` otherwise (the paper's design).

Its planned test is the group-level paired t on log time per epoch (each subject's value per
cell is the mean of the log epoch times), with d_z and its noncentral-t CI and the ratio of
geometric means with its CI. It is a Holm family of its own (p_adj = p); every other test is in a
secondary, model or descriptive family (`assign_families`).

    contrast = resolve_primary(cells_of(epochs))
    row = primary_test(episodes)             # the row stats.csv holds for it
"""

from __future__ import annotations

import dataclasses
import tomllib
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
import pandas as pd

from tahsc.analysis.apa import apa
from tahsc.analysis.design import (
    PERSONALIZATION_CONTRAST,
    PLANNED_CONTRASTS,
    PRIMARY_CONTRAST,
    TEST_STAGES,
    TIME,
    Cell,
    Contrast,
)
from tahsc.analysis.group import cell_means, paired_t_row, paired_values
from tahsc.analysis.metrics import epoch_metrics
from tahsc.analysis.rows import STATS_COLUMNS
from tahsc.analysis.rules import StatsRules

PRIMARY_MEASURE = TIME
"""The measure of the primary test: time per epoch, on the log scale."""


def valid_primary_names() -> list[str]:
    """The names a protocol's ``[analysis] primary`` may take: the planned contrasts."""
    return [c.name for c in PLANNED_CONTRASTS]


def cells_of(table: pd.DataFrame | None) -> set[Cell]:
    """The (stage, condition) cells that occur in a table."""
    if table is None or len(table) == 0:
        return set()
    return set(zip(table["stage"].astype(str), table["condition"].astype(str)))


def resolve_primary(cells: set[tuple[str, str]], declared: str | None = None) -> Contrast:
    """The primary contrast (role ``primary``) of a study whose test stages hold `cells`.

    declared: the protocol's ``[analysis] primary``, e.g. ``"post:own vs post:policy-zero"``;
        must be one of `valid_primary_names` (ValueError naming them otherwise). A declared
        contrast is kept even when the data lack its cells (its test then says "not enough
        data"), so the primary test is never silently replaced by another one.
    """
    by_name = {c.name: c for c in PLANNED_CONTRASTS}
    if declared is not None and str(declared).strip():
        name = " ".join(str(declared).split())
        if name not in by_name:
            raise ValueError(
                f"the primary contrast {declared!r} is not a planned contrast; "
                f"use one of: {', '.join(valid_primary_names())}"
            )
        chosen = by_name[name]
    elif PERSONALIZATION_CONTRAST.a in cells and PERSONALIZATION_CONTRAST.b in cells:
        chosen = PERSONALIZATION_CONTRAST
    else:
        chosen = PRIMARY_CONTRAST
    return dataclasses.replace(chosen, role="primary")


def primary_from_protocol(protocol: str | Mapping[str, Any] | None) -> str | None:
    """The ``[analysis] primary`` of a protocol given as TOML text or as a dict; None when the
    protocol does not name one (or is not TOML: free-text protocol descriptions name none)."""
    if protocol is None:
        return None
    if isinstance(protocol, str):
        try:
            protocol = tomllib.loads(protocol)
        except tomllib.TOMLDecodeError:
            return None
    section = protocol.get("analysis") if isinstance(protocol, Mapping) else None
    value = section.get("primary") if isinstance(section, Mapping) else None
    return str(value) if value else None


def with_roles(contrasts: Iterable[Contrast], primary: Contrast) -> list[Contrast]:
    """`contrasts` with the primary one's role set to ``primary`` (and the default ``primary``
    role of any other one demoted to ``secondary``)."""
    out = []
    for c in contrasts:
        if c.name == primary.name:
            out.append(dataclasses.replace(c, role="primary"))
        elif c.role == "primary":
            out.append(dataclasses.replace(c, role="secondary"))
        else:
            out.append(c)
    return out


def is_primary_row(row: Mapping[str, Any], primary: Contrast) -> bool:
    """Whether a stats row is the primary test: the group paired t of the primary contrast on
    the primary measure."""
    return (
        row["measure"] == PRIMARY_MEASURE.name
        and row["level"] == "group"
        and row["contrast"] == primary.name
        and str(row["test"]).startswith("paired t")
    )


def assign_families(table: pd.DataFrame, primary: Contrast) -> pd.DataFrame:
    """Prefix each row's family with its tier: ``primary`` (the primary test alone),
    ``secondary`` (other group-level contrast tests), ``model`` (RM-ANOVA, MixedLM) or
    ``descriptive`` (within one subject's epochs)."""
    out = table.copy()
    tiers = []
    for row in out.to_dict("records"):
        if row["level"] != "group":
            tiers.append("descriptive")
        elif row["role"] == "model":
            tiers.append("model")
        elif is_primary_row(row, primary):
            tiers.append("primary")
        else:
            tiers.append("secondary")
    out["family"] = [f"{tier} | {family}" for tier, family in zip(tiers, out["family"])]
    return out


def primary_values(epochs: pd.DataFrame, primary: Contrast) -> tuple[list[str], np.ndarray, np.ndarray]:
    """The subjects with both cells of the primary contrast, and their values in cell a and
    cell b as the planned test takes them (the mean of log epoch times for time)."""
    means = cell_means(epochs, PRIMARY_MEASURE.name, log=PRIMARY_MEASURE.log)
    return paired_values(means, primary)


def primary_row(tests: pd.DataFrame, primary: Contrast, rules: StatsRules) -> dict[str, Any]:
    """The primary test's row from the test-stage epochs (before Holm and APA text)."""
    _, a, b = primary_values(tests, primary)
    return paired_t_row(a, b, PRIMARY_MEASURE, primary, rules)


def primary_test(
    episodes: pd.DataFrame, *, primary: str | None = None, rules: StatsRules | None = None
) -> dict[str, Any]:
    """The group-level planned test of the primary contrast, as stats.csv holds it.

    episodes: the tidy episodes table (docs/data-tables.md).
    primary: the declared primary contrast (the protocol's ``[analysis] primary``), or None for
        the default (`resolve_primary`).
    rules: thresholds (`StatsRules()`); no resampling is involved.

    Returns a dict with every column of `analysis.rows.STATS_COLUMNS` (``contrast, test, n, p,
    p_adj, estimate, ci_low, ci_high, effect_size, note, apa`` ...), computed by the same
    functions `analysis.stats.stats_table` uses for that row; p_adj = p (a family of one).
    """
    rules = rules or StatsRules()
    epochs = epoch_metrics(episodes)
    tests = epochs[epochs["stage"].isin(TEST_STAGES)] if len(epochs) else epochs
    contrast = resolve_primary(cells_of(tests), primary)
    row = primary_row(tests, contrast, rules)
    row["family"] = f"primary | {row['family']}"
    row["p_adj"] = row["p"] if np.isfinite(row["p"]) else np.nan
    row["apa"] = apa(row, ci_level=rules.ci_level)
    return {column: row[column] for column in STATS_COLUMNS}
