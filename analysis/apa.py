"""Results in APA style, from one row of the stats table: ``t(4) = 3.21, p = .032, d_z = 1.43,
95% CI [0.20, 1.90]``."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, TypeGuard

import pandas as pd

BOUNDED_EFFECTS = ("r_rb", "partial eta^2")
"""Effect sizes that cannot exceed 1 in magnitude: printed without the leading zero (APA)."""


def _finite(x: Any) -> TypeGuard[float]:
    """True for a finite number (or numeric text); a table cell may hold None, NaN or text."""
    try:
        return x is not None and math.isfinite(float(x))
    except (TypeError, ValueError):
        return False


def fmt_number(x: float | None, decimals: int = 2, *, leading_zero: bool = True) -> str:
    """``-0.5 -> "-0.50"``; without the leading zero ``-.50``. NaN -> ``"n/a"``."""
    if not _finite(x):
        return "n/a"
    text = f"{float(x):.{decimals}f}"
    if text.startswith("-") and float(text) == 0:
        text = text[1:]
    if not leading_zero:
        text = text.replace("0.", ".", 1) if text.lstrip("-").startswith("0.") else text
    return text


def fmt_p(p: float | None, name: str = "p") -> str:
    """``.0321 -> "p = .032"``, ``.0004 -> "p < .001"``, ``.9999 -> "p > .999"``."""
    if not _finite(p):
        return f"{name} = n/a"
    p = float(p)
    if p < 0.001:
        return f"{name} < .001"
    if p > 0.999:
        return f"{name} > .999"
    return f"{name} = {fmt_number(p, 3, leading_zero=False)}"


def fmt_df(df: float | None) -> str:
    """Integer dfs as integers, Welch's fractional df with two decimals."""
    if not _finite(df):
        return "n/a"
    df = float(df)
    return str(int(round(df))) if abs(df - round(df)) < 1e-9 else f"{df:.2f}"


def fmt_ci(low: float | None, high: float | None, decimals: int = 2, level: float = 0.95) -> str:
    return f"{round(level * 100):d}% CI [{fmt_number(low, decimals)}, {fmt_number(high, decimals)}]"


def _effect_symbol(name: str) -> str:
    name = str(name)
    if name.startswith("Hedges' g"):
        return "g"
    if name.startswith("d_z"):
        return "d_z"
    if name.startswith("r_rb"):
        return "r_rb"
    if name.startswith("partial eta^2"):
        return "partial eta^2"
    return name


def apa(row: pd.Series | Mapping[str, Any], *, decimals: int = 2, ci_level: float = 0.95) -> str:
    """The APA string of one stats-table row; the note when the test was not run.

    >>> apa({"test": "paired t", "statistic": 3.2104, "df": 4, "p": .0324, "effect_size": 1.434,
    ...      "effect_size_name": "d_z", "ci_low": .2, "ci_high": 1.9, "note": ""})
    't(4) = 3.21, p = .032, d_z = 1.43, 95% CI [0.20, 1.90]'
    """
    row = dict(row)
    test = str(row.get("test", ""))
    if not _finite(row.get("p")):
        return str(row.get("note") or "not run")
    stat = row.get("statistic")
    parts: list[str] = []
    if test.startswith(("Welch t", "Student t", "paired t", "period (", "carryover (")):
        parts.append(f"t({fmt_df(row.get('df'))}) = {fmt_number(stat, decimals)}")
    elif test.startswith("Mann-Whitney"):
        parts.append(f"U = {fmt_number(stat, 1).removesuffix('.0')}")
    elif test.startswith("Wilcoxon"):
        parts.append(f"W = {fmt_number(stat, 1).removesuffix('.0')}")
    elif test.startswith("RM-ANOVA"):
        parts.append(f"F({fmt_df(row.get('df'))}, {fmt_df(row.get('df2'))}) = {fmt_number(stat, decimals)}")
    elif test.startswith("MixedLM"):
        parts.append(f"b = {fmt_number(row.get('estimate'), decimals)}, z = {fmt_number(stat, decimals)}")
    else:
        parts.append(f"{test} = {fmt_number(stat, decimals)}")
    parts.append(fmt_p(row.get("p")))
    effect_name = row.get("effect_size_name") or ""
    if _finite(row.get("effect_size")) and not test.startswith("MixedLM"):
        symbol = _effect_symbol(effect_name)
        leading = symbol not in BOUNDED_EFFECTS
        text = f"{symbol} = {fmt_number(row['effect_size'], decimals, leading_zero=leading)}"
        if _finite(row.get("effect_ci_low")) and _finite(row.get("effect_ci_high")):
            text += ", " + fmt_ci(row["effect_ci_low"], row["effect_ci_high"], decimals, ci_level)
        parts.append(text)
    if _finite(row.get("ci_low")) and _finite(row.get("ci_high")):
        estimate_name = str(row.get("estimate_name") or "")
        if estimate_name.startswith("ratio") and _finite(row.get("estimate")):
            parts.append(
                f"ratio = {fmt_number(row['estimate'], decimals + 1)}, "
                + fmt_ci(row["ci_low"], row["ci_high"], decimals + 1, ci_level)
            )
        elif estimate_name.startswith("mean difference") and _finite(row.get("estimate")):
            parts.append(
                f"difference = {fmt_number(row['estimate'], decimals)}, "
                + fmt_ci(row["ci_low"], row["ci_high"], decimals, ci_level)
            )
        elif test.startswith("MixedLM") and _finite(row.get("effect_size")):
            parts.append(
                fmt_ci(row["ci_low"], row["ci_high"], decimals, ci_level)
                + f", ratio exp(b) = {fmt_number(row['effect_size'], decimals + 1)}"
            )
        else:
            parts.append(fmt_ci(row["ci_low"], row["ci_high"], decimals, ci_level))
    return ", ".join(parts)
