"""The type-I rate an exactly calibrated test shows on one finite pool: the band a power run's
rate at spread 0 is read against (docs/power.md, "Reading the rate at spread 0").

A power run's rate is the rate *of its pool*: R studies of N subjects drawn without replacement
from the same M subjects, whose differences are fixed once the pool is simulated. Even for a
test that is exact (a paired t on independent normal differences with no effect), that rate
varies from pool to pool far more than the Clopper-Pearson interval of R draws says, and for N a
sizeable share of M it sits below alpha for most pools: a drawn study's mean then varies less
than its sample SD assumes (the finite-population correction, (M - N) / (M - 1) of the variance),
unless the pool's own mean happens to be far from 0. `null_band` measures this directly: it
simulates `pools` such pools of M normal differences, draws R studies of N from each as
`analysis.power.resample_tests` does (N distinct subjects per study), and returns the central
`level` share of their rates.

    band = null_band(24, [3, 6, 12], simulations=2000)    # columns NULL_BAND_COLUMNS
    band.loc[band["n"] == 12, ["band_low", "band_high"]]  # about [0.005, 0.36] on a pool of 24

A spread-0 rate inside the band is what a calibrated test gives on a pool that size; one below
it says the planned test itself is conservative on the pool's differences (`sign_flip_rates`
measures that apart from the pool's luck), one above it that the null is not a null (or the test
is anti-conservative).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd
from scipy import stats

from tahsc.analysis.power import clopper_pearson
from tahsc.analysis.rules import NEARLY_CONSTANT_RTOL

NULL_BAND_COLUMNS: list[str] = [
    "n",
    "pool",
    "alpha",
    "simulations",
    "pools",
    "band_low",
    "band_median",
    "band_high",
    "ci_holds_alpha",
    "ci_holds_alpha_every_n",
    "flip_low",
    "flip_high",
]
"""Columns of `null_band`: per study size N, the pool size M, alpha, the R studies drawn per
pool, the number of simulated pools, and the `level` quantiles (low, median, high) of their
rates; the share of those pools whose Clopper-Pearson interval of R draws holds alpha, at this N
and at every N of the call at once; and the `level` band of `sign_flip_rates` on the same pools
(what random signs give when the pool's sizes of difference are normal)."""
BAND_LEVEL = 0.95
"""The central share of the simulated pools' rates the band holds."""
BAND_POOLS = 400
"""Simulated pools per band. The band's ends are quantiles of that many rates and move with the
seed: by up to about 0.01 on pools of 24 (the high end at N = 3: 0.119 with seed 0, 0.106 with
seed 1), more at the high end of large N."""


def draw_distinct(rng: np.random.Generator, pool: int, n: int, simulations: int) -> np.ndarray:
    """(simulations, n) indices into a pool of `pool`: each row N distinct subjects, uniformly
    (the N smallest of random keys), as `analysis.power.draw_studies` draws them."""
    keys = rng.random((simulations, pool))
    return np.argpartition(keys, n - 1, axis=1)[:, :n]


def drawn_t_rate(differences: np.ndarray, n: int, simulations: int, rng: np.random.Generator, alpha: float) -> float:
    """The share of `simulations` studies of `n` distinct values drawn from `differences` whose
    two-sided one-sample t (the paired t on the differences) has p < alpha; a study whose t is
    undefined (all values equal) counts as not significant, as in `analysis.power.power_table`."""
    return _rate(differences[draw_distinct(rng, len(differences), n, simulations)], n, alpha)


def _rate(chosen: np.ndarray, n: int, alpha: float) -> float:
    """The share of rows of `chosen` (studies of n differences) with two-sided t p < alpha."""
    sd = chosen.std(axis=1, ddof=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = chosen.mean(axis=1) / (sd / np.sqrt(n))
    p = 2 * stats.t.sf(np.abs(t), n - 1)
    # equal beyond rounding: the planned test does not run (analysis.rules.nearly_constant's rule)
    scale = np.maximum(np.max(np.abs(chosen), axis=1), 1e-300)
    constant = np.ptp(chosen, axis=1) <= NEARLY_CONSTANT_RTOL * scale
    return float(np.mean(np.isfinite(p) & (p < alpha) & ~constant))


def sign_flip_rates(
    differences: np.ndarray, n_values: Sequence[int], *, simulations: int = 2000, alpha: float = 0.05, seed: int = 0
) -> np.ndarray:
    """Per N, the paired t's type-I rate for a population with the pool's *sizes* of difference
    and no effect: `simulations` studies of N distinct pool subjects, each difference given a
    random sign. At spread 0 own and policy-zero are exchangeable, so a difference's sign is a
    fair coin; random signs keep the pool's shape (how many differences are large) and take away
    its luck (where its mean fell). A rate well below alpha here says the test is conservative on
    differences shaped like these."""
    values = np.asarray(differences, dtype=float)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), len(values), int(simulations), 1]))
    return _flip_rates(values, n_values, simulations, alpha, rng)


def _flip_rates(
    values: np.ndarray, n_values: Sequence[int], simulations: int, alpha: float, rng: np.random.Generator
) -> np.ndarray:
    """`sign_flip_rates` on a given random stream."""
    out = np.empty(len(n_values))
    for j, n in enumerate(n_values):
        idx = draw_distinct(rng, len(values), int(n), simulations)
        signs = rng.choice([-1.0, 1.0], size=idx.shape)
        out[j] = _rate(values[idx] * signs, int(n), alpha)
    return out


def null_band(
    pool: int,
    n_values: Sequence[int],
    *,
    simulations: int = 2000,
    alpha: float = 0.05,
    pools: int = BAND_POOLS,
    level: float = BAND_LEVEL,
    seed: int = 0,
) -> pd.DataFrame:
    """The band of type-I rates an exact paired t shows on pools of `pool` subjects with no
    effect (independent standard normal differences), `simulations` studies of each N drawn per
    pool. One row per N (`NULL_BAND_COLUMNS`); reproducible from `seed`.

    Beside the band: how often such a pool's own Clopper-Pearson interval holds alpha (the
    interval a power run prints covers its R draws, not its pool), and the band of the random-sign
    rate on the same pools, the reference `sign_flip_rates` of a real pool is read against (its M
    sizes of difference are a sample too). These use their own random stream, so the band's ends
    are those of a call without them."""
    if pool < max(n_values):
        raise ValueError(f"a pool of {pool} cannot hold a study of {max(n_values)} distinct subjects")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(pool), int(simulations)]))
    flip_rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(pool), int(simulations), 2]))
    rates = np.empty((pools, len(n_values)))
    flips = np.empty((pools, len(n_values)))
    for k in range(pools):
        differences = rng.standard_normal(pool)
        for j, n in enumerate(n_values):
            rates[k, j] = drawn_t_rate(differences, int(n), simulations, rng, alpha)
        flips[k] = _flip_rates(differences, n_values, simulations, alpha, flip_rng)
    holds = np.array([[_holds(rate, simulations, alpha) for rate in row] for row in rates])
    tail = (1 - level) / 2
    low, median, high = np.quantile(rates, [tail, 0.5, 1 - tail], axis=0)
    flip_low, flip_high = np.quantile(flips, [tail, 1 - tail], axis=0)
    return pd.DataFrame(
        {
            "n": [int(n) for n in n_values],
            "pool": int(pool),
            "alpha": alpha,
            "simulations": int(simulations),
            "pools": int(pools),
            "band_low": low,
            "band_median": median,
            "band_high": high,
            "ci_holds_alpha": holds.mean(axis=0),
            "ci_holds_alpha_every_n": float(holds.all(axis=1).mean()),
            "flip_low": flip_low,
            "flip_high": flip_high,
        },
        columns=NULL_BAND_COLUMNS,
    )


def _holds(rate: float, simulations: int, alpha: float) -> bool:
    """Whether the Clopper-Pearson interval of `rate` over `simulations` draws holds alpha."""
    low, high = clopper_pearson(round(rate * simulations), simulations)
    return bool(low <= alpha <= high)


__all__ = [
    "BAND_LEVEL",
    "BAND_POOLS",
    "NULL_BAND_COLUMNS",
    "draw_distinct",
    "drawn_t_rate",
    "null_band",
    "sign_flip_rates",
]
