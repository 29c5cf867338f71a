"""Omnibus models across subjects.

- Repeated-measures ANOVA (statsmodels AnovaRM) on the subjects' cell means (means of log values
  for log-scale measures), for the 2 x 2 within design stage (pre, post) x assistance (none,
  assisted; assisted = policy-zero before training, the subject's own policy after), from N = 3
  subjects with all four cells (df = (1, N - 1)); and, when the post-test holds three or more
  conditions, a one-way RM-ANOVA over them (df = (k - 1, (k - 1)(N - 1))).
- A linear mixed model (statsmodels MixedLM, REML) on the log time of every analysed episode of
  the test stages: condition, stage, practice (the episode's index within its session), block
  order (the block's position within its stage) and direction as fixed effects, a random
  intercept per subject and, from `StatsRules.min_n_slope` subjects, a random slope of
  assistance (any policy vs none). Its convergence is reported in each row's note; where it cannot
  be fitted, a "not enough data" row says why.
"""

from __future__ import annotations

import warnings
from functools import partial
from typing import Any

import numpy as np
import pandas as pd

from tahsc.analysis.design import TIME, Measure
from tahsc.analysis.effects import partial_eta_squared
from tahsc.analysis.rows import RowMaker, new_row
from tahsc.analysis.rules import NOT_ENOUGH, StatsRules, nearly_constant
from tahsc.vocabulary import Outcome

DESIGN_CELLS: dict[tuple[str, str], tuple[str, str]] = {
    ("pre", "none"): ("pre", "none"),
    ("pre", "policy-zero"): ("pre", "assisted"),
    ("post", "none"): ("post", "none"),
    ("post", "own"): ("post", "assisted"),
}
"""(stage, condition) -> (stage, assistance) of the 2 x 2 design."""

ANOVA_EFFECTS = {
    "stage": "stage (post vs pre)",
    "assistance": "assistance (assisted vs none)",
    "stage:assistance": "stage x assistance",
}
ANOVA_2X2 = "stage x assistance (2 x 2)"
POST_ANOVA = "post-test condition"

MIXED_LABEL = "mixed model (log time, episodes)"
MIXED_TERMS: dict[str, str] = {
    "C(condition, Treatment('none'))[T.policy-zero]": "condition: policy-zero vs none",
    "C(condition, Treatment('none'))[T.own]": "condition: own vs none",
    "C(stage, Treatment('pre'))[T.post]": "stage: post vs pre",
    "practice": "practice (per episode within the session)",
    "block": "block order (per block position within the stage)",
    "back": "direction: back (-1) vs out (+1)",
}
"""MixedLM fixed-effect terms -> the contrast column of their row."""


def _design_rows(table: pd.DataFrame, measure: str) -> pd.DataFrame:
    """Rows of `table` in the four design cells, with ``stage``/``assistance`` columns."""
    cell = list(zip(table["stage"], table["condition"]))
    inside = np.array([c in DESIGN_CELLS for c in cell], dtype=bool)
    data = table.loc[inside, ["subject", "stage", "condition", measure]].dropna(subset=[measure])
    data = data.rename(columns={measure: "value"})
    data["assistance"] = [DESIGN_CELLS[(s, c)][1] for s, c in zip(data["stage"], data["condition"])]
    return data


def _complete_subjects(data: pd.DataFrame, columns: list[str], n_cells: int) -> list[str]:
    cells = data.groupby("subject")[columns].apply(lambda d: len(set(map(tuple, d.to_numpy()))))
    return sorted(cells[cells == n_cells].index)


def _on_scale(data: pd.DataFrame, measure: Measure) -> tuple[pd.DataFrame, str]:
    """Log values for log-scale measures (non-positive values dropped, said in the note)."""
    if not measure.log:
        return data, ""
    positive = data["value"] > 0
    note = "" if positive.all() else f"{int((~positive).sum())} non-positive values left out"
    data = data[positive].copy()
    data["value"] = np.log(data["value"].to_numpy(float))
    return data, note


def _anova(
    means: pd.DataFrame, within: list[str], labels: dict[str, Any], row: RowMaker, scale_note: str
) -> list[dict[str, Any]]:
    from statsmodels.stats.anova import AnovaRM

    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")
        fit = AnovaRM(means, "value", "subject", within=within).fit()
    table_ = fit.anova_table
    rows = []
    for effect, label in labels.items():
        if effect not in table_.index:
            continue
        f, df1, df2, p = (float(table_.loc[effect, c]) for c in ("F Value", "Num DF", "Den DF", "Pr > F"))
        if not (np.isfinite(f) and np.isfinite(p)):
            rows.append(row(contrast=label, df=df1, df2=df2, note=f"{NOT_ENOUGH}zero residual variance, F undefined"))
            continue
        rows.append(
            row(
                contrast=label,
                statistic=f,
                df=df1,
                df2=df2,
                p=p,
                effect_size=partial_eta_squared(f, df1, df2),
                effect_size_name="partial eta^2",
                note=scale_note,
            )
        )
    return rows


def _anova_or_note(
    data: pd.DataFrame,
    factors: list[str],
    n_cells: int,
    measure: Measure,
    rules: StatsRules,
    scale: str,
    *,
    contrast: str,
    effects: dict[str, str],
    cells: str,
) -> list[dict[str, Any]]:
    """One design's AnovaRM rows on the complete subjects' cell means, or its one "not enough
    data" row (too few complete subjects, or all cell means equal)."""
    data, dropped = _on_scale(data, measure)
    note = "; ".join(filter(None, [scale, dropped]))
    subjects = _complete_subjects(data, factors, n_cells)
    n = len(subjects)
    row: RowMaker = partial(new_row, measure, "group", None, "RM-ANOVA", "RM-ANOVA", n=n, n_a=n, estimate_name="")
    means = data[data["subject"].isin(subjects)].groupby(["subject", *factors])["value"].mean().reset_index()
    if n < rules.min_n_anova:
        return [row(contrast=contrast, note=f"{NOT_ENOUGH}N={n} subjects with {cells} < {rules.min_n_anova} needed")]
    if nearly_constant(means["value"]):
        return [row(contrast=contrast, note=f"{NOT_ENOUGH}all cell means are equal (zero variance)")]
    return _anova(means, factors, effects, row, note)


def rm_anova_rows(table: pd.DataFrame, measure: Measure, rules: StatsRules) -> list[dict[str, Any]]:
    """AnovaRM on the subjects' cell means of `measure` (of its log values for log-scale
    measures); subjects without all cells are left out. One row per effect, or one "not enough
    data" row per design. The 2 x 2 design needs the four cells; the post-test one-way design
    runs when the post-test holds three or more conditions."""
    if measure.name not in table or measure.assisted_only:
        return []
    rows: list[dict[str, Any]] = []
    scale = "on log values" if measure.log else ""
    data = _design_rows(table, measure.name)
    if not data.empty:
        rows += _anova_or_note(
            data,
            ["stage", "assistance"],
            4,
            measure,
            rules,
            scale,
            contrast=ANOVA_2X2,
            effects=ANOVA_EFFECTS,
            cells="all four cells",
        )
    post = table[table["stage"] == "post"][["subject", "condition", measure.name]].dropna()
    levels = sorted(set(post["condition"]))
    if len(levels) >= 3:
        label = f"{POST_ANOVA} ({', '.join(levels)})"
        rows += _anova_or_note(
            post.rename(columns={measure.name: "value"}),
            ["condition"],
            len(levels),
            measure,
            rules,
            scale,
            contrast=label,
            effects={"condition": label},
            cells=f"all {len(levels)} post-test conditions",
        )
    return rows


def mixed_model_data(episodes: pd.DataFrame) -> pd.DataFrame:
    """The mixed model's observations: every non-failed episode of the test stages with a
    positive duration. Columns ``subject, stage, condition, y`` (log duration), ``practice``
    (0-based index of the episode among all the subject's episodes of that session, in the
    order recorded), ``block`` (position of the block within its stage), ``back`` (1 for
    direction -1) and ``assisted`` (1 for any policy)."""
    cols = ["subject", "stage", "condition", "y", "practice", "block", "back", "assisted"]
    needed = {"subject", "session", "stage", "condition", "episode_id", "duration_s"}
    if episodes is None or len(episodes) == 0 or not needed <= set(episodes.columns):
        return pd.DataFrame(columns=cols)
    e = episodes.sort_values(["subject", "session", "episode_id"], kind="stable").copy()
    e["practice"] = e.groupby(["subject", "session"]).cumcount().astype(float)
    keep = (
        e["stage"].isin(["pre", "post"])
        & (e.get("outcome", pd.Series(Outcome.SUCCESSFUL.value, index=e.index)) != Outcome.FAILED)
        & (e["duration_s"] > 0)
    )
    if "phase" in e:
        keep &= e["phase"] == "test"
    e = e[keep]
    return pd.DataFrame(
        {
            "subject": e["subject"].astype(str),
            "stage": e["stage"].astype(str),
            "condition": e["condition"].astype(str),
            "y": np.log(e["duration_s"].to_numpy(float)),
            "practice": e["practice"],
            "block": e["block"].astype(float) if "block" in e else 0.0,
            "back": (e["direction"] == -1).astype(float) if "direction" in e else 0.0,
            "assisted": (e["condition"] != "none").astype(float),
        }
    )[cols].reset_index(drop=True)


DROPPABLE = {"block": "block order", "practice": "practice", "back": "direction"}
"""Nuisance terms dropped (in this order) when the design confounds them with the others."""


def _formula(data: pd.DataFrame) -> tuple[str, str]:
    """The fixed-effects formula and a note naming the terms left out because the design makes
    them constant or confounded with the others (e.g. block order when the conditions were not
    counterbalanced)."""
    import statsmodels.formula.api as smf

    terms = []
    if data["condition"].nunique() > 1:
        terms.append("C(condition, Treatment('none'))" if "none" in set(data["condition"]) else "C(condition)")
    if data["stage"].nunique() > 1:
        terms.append("C(stage, Treatment('pre'))")
    for column in ("practice", "block", "back"):
        if data[column].nunique() > 1:
            terms.append(column)
    dropped = []

    def full_rank(ts: list[str]) -> bool:
        x = np.asarray(smf.ols("y ~ " + (" + ".join(ts) if ts else "1"), data).exog)
        return bool(np.linalg.matrix_rank(x) == x.shape[1])

    for column in DROPPABLE:
        if full_rank(terms):
            break
        if column in terms:
            terms.remove(column)
            dropped.append(DROPPABLE[column])
    note = f"{' and '.join(dropped)} left out: confounded with the other terms in this design" if dropped else ""
    return "y ~ " + (" + ".join(terms) if terms else "1"), note


def fit_mixed_model(data: pd.DataFrame, *, slope: bool) -> tuple[Any, str]:
    """Fit MixedLM by REML; returns the fit and its convergence state in words. A failed or
    non-converged random-slope fit is refitted with the random intercept only."""
    import statsmodels.formula.api as smf

    formula, left_out = _formula(data)
    attempts = [True, False] if slope else [False]
    problem = ""
    for with_slope in attempts:
        with warnings.catch_warnings(record=True) as caught, np.errstate(all="ignore"):
            warnings.simplefilter("always")
            try:
                model = smf.mixedlm(
                    formula, data, groups=data["subject"], re_formula="~assisted" if with_slope else None
                )
                fit = model.fit(reml=True)
            except Exception as exc:  # noqa: BLE001 - singular designs raise several types
                problem = f"{'random-slope ' if with_slope else ''}fit failed: {exc}"
                continue
        trouble = [
            str(w.message).splitlines()[0][:120]
            for w in caught
            if "converge" in str(w.message).lower()
            or "boundary" in str(w.message).lower()
            or "singular" in str(w.message).lower()
        ]
        converged = bool(getattr(fit, "converged", True)) and not any(
            "failed to converge" in t.lower() or "did not converge" in t.lower() for t in trouble
        )
        if with_slope and not converged:
            problem = "random slope dropped: the random-slope fit did not converge"
            continue
        random = "random intercept and assistance slope per subject" if with_slope else "random intercept per subject"
        state = "converged" if converged else "did not converge"
        words = "; ".join(filter(None, [f"{random}; {state}", left_out, problem] + trouble[:1]))
        return fit, words
    return None, problem


def mixed_model_rows(
    epochs: pd.DataFrame, measure: Measure, rules: StatsRules, *, episodes: pd.DataFrame | None = None
) -> list[dict[str, Any]]:
    """MixedLM on the log time of the test-stage episodes (only for time per epoch): one row per
    fixed effect (b on the log scale; exp(b) = ratio of times); the note gives the random
    structure, the convergence state and the subjects' intercept SD. `epochs` is unused (the
    model needs episodes, for direction and practice)."""
    if measure.name != TIME.name:
        return []
    data = mixed_model_data(episodes)
    n = int(data["subject"].nunique()) if len(data) else 0
    row: RowMaker = partial(new_row, measure, "group", None, "MixedLM", "MixedLM", n=len(data), n_a=n, n_b=len(data))

    def none_row(note: str) -> list[dict[str, Any]]:
        return [row(contrast=MIXED_LABEL, note=f"{NOT_ENOUGH}{note}")]

    if episodes is None:
        return none_row("the mixed model needs the episodes table")
    if data.empty:
        return []
    if n < rules.min_n_mixed:
        return none_row(f"N={n} subjects < {rules.min_n_mixed} needed")
    if data["condition"].nunique() < 2:
        return none_row("only one condition in the test stages")
    if nearly_constant(data["y"]):
        return none_row("all values are equal (zero variance)")
    fit, state = fit_mixed_model(data, slope=n >= rules.min_n_slope)
    if fit is None:
        return none_row(f"the mixed model could not be fitted ({state})")
    thin = f"N={n} subjects: the between-subject variance rests on {n} groups" if n < rules.min_n_mixed_stable else ""
    variance = float(np.asarray(fit.cov_re)[0, 0]) if np.size(fit.cov_re) else np.nan
    spread = f"subject intercept SD {np.sqrt(max(variance, 0.0)):.3f} (log)"
    note = "; ".join(filter(None, [state, spread, thin]))
    ci = fit.conf_int(alpha=1 - rules.ci_level)
    level = f"{rules.ci_level:.0%}"
    rows = []
    for term, label in MIXED_TERMS.items():
        if term not in fit.params.index:
            continue
        b, z, p = float(fit.params[term]), float(fit.tvalues[term]), float(fit.pvalues[term])
        if not (np.isfinite(z) and np.isfinite(p)):
            rows.append(
                row(
                    contrast=label,
                    estimate=b,
                    note=f"{NOT_ENOUGH}the coefficient's standard error is undefined ({state})",
                )
            )
            continue
        rows.append(
            row(
                contrast=label,
                statistic=z,
                p=p,
                estimate=b,
                estimate_name="coefficient b (log scale; exp(b) = ratio of times)",
                effect_size=float(np.exp(b)),
                effect_size_name="ratio exp(b)",
                ci_low=float(ci.loc[term, 0]),
                ci_high=float(ci.loc[term, 1]),
                ci_name=f"{level} CI of b (log scale)",
                note=note,
            )
        )
    return rows
