"""What a paired test at this N can detect: the sensitivity statement of the report.

For N subjects and a two-sided paired t at alpha: the smallest |d_z| detected with the given
power (statsmodels TTestPower), and the smallest |d_z| that can give p < alpha at all (the
sample d_z equal to the critical t over sqrt(N)); so a reader knows what a null result means.
"""

from __future__ import annotations

import math
import warnings

from scipy import stats

from tahsc.analysis.rules import StatsRules


def detectable_dz(n: int, *, power: float = 0.8, alpha: float = 0.05) -> float:
    """Smallest population |d_z| a two-sided paired t on `n` subjects detects with `power`
    (noncentral t; statsmodels TTestPower). NaN for n < 2."""
    from statsmodels.stats.power import TTestPower

    if n < 2:
        return math.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return float(
            TTestPower().solve_power(effect_size=None, nobs=n, alpha=alpha, power=power, alternative="two-sided")
        )


def significant_dz(n: int, *, alpha: float = 0.05) -> float:
    """Smallest sample |d_z| with two-sided p < alpha on `n` subjects: t_crit(n - 1) / sqrt(n).
    NaN for n < 2."""
    if n < 2:
        return math.nan
    return float(stats.t.ppf(1 - alpha / 2, n - 1) / math.sqrt(n))


def sensitivity_statement(n: int, rules: StatsRules | None = None, *, power: float = 0.8) -> str:
    """One sentence for the report, e.g. for N = 3: "With N = 3 subjects, a two-sided paired
    t test at alpha = .05 detects |d_z| >= 3.07 with 80% power, and no sample with |d_z| <
    2.48 can reach p < .05 ..."."""
    rules = rules or StatsRules()
    alpha = f"{rules.alpha:g}".lstrip("0")
    if n < 2:
        return (
            f"With N = {n} subject{'s' if n != 1 else ''}, no paired test across subjects "
            "can be run: the results describe single subjects only."
        )
    return (
        f"Sensitivity: with N = {n} subjects, a two-sided paired t test at alpha = {alpha} "
        f"detects a true effect of |d_z| >= {detectable_dz(n, power=power, alpha=rules.alpha):.2f} "
        f"with {power:.0%} power, and only a sample |d_z| >= "
        f"{significant_dz(n, alpha=rules.alpha):.2f} can reach p < {alpha} at all; a "
        "non-significant result at this N does not show that there is no effect."
    )
