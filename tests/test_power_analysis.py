"""analysis.power on synthetic pools built here: a known effect is detected with its analytic
power, a null one at alpha (binomial bounds), the tables' columns, the refusals, the seeding."""

import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from tahsc.analysis.power import (
    DRAW_COLUMNS,
    POWER_COLUMNS,
    analytic_power,
    analytic_sensitivity,
    check_request,
    clopper_pearson,
    distinct_studies,
    draw_studies,
    minimum_n,
    pool_subjects,
    power_figure,
    power_table,
    primary_contrast,
    resample_tests,
    save_figure,
    smallest_n,
)
from tahsc.analysis.primary import primary_test
from tahsc.analysis.rules import StatsRules

PZ = "post:own vs post:policy-zero"


def pool(m: int, d_z: float, *, none_effect: float = 0.0, epochs: int = 1, seed: int = 0) -> pd.DataFrame:
    """A pool of `m` subjects whose log time differences own - policy-zero are exactly normal
    quantiles with mean `d_z` * 0.1 and SD 0.1 (so the pool's d_z is `d_z` exactly), with every
    epoch of a cell equal (the subject's cell value is then known). Subject 0 trains only.
    `none_effect` shifts the post:none cell (a test of the wrong contrast would see it)."""
    rng = np.random.default_rng(seed)
    z = stats.norm.ppf((np.arange(m) + 0.5) / m)
    z = (z - z.mean()) / z.std(ddof=1)
    rng.shuffle(z)
    rows = []
    eid = 0

    def add(subject, stage, condition, epoch_time):
        nonlocal eid
        for epoch in range(1, epochs + 1):
            for episode in (0, 1):
                eid += 1
                rows.append(
                    {
                        "study": "pool",
                        "subject": subject,
                        "session": 1,
                        "stage": stage,
                        "block": 0,
                        "condition": condition,
                        "epoch": epoch,
                        "phase": "test",
                        "episode": episode,
                        "episode_id": eid,
                        "direction": 1 - 2 * episode,
                        "outcome": "successful",
                        "timeout": False,
                        "duration_s": epoch_time / 2,
                        "reward": -50.0,
                        "mean_speed": 80.0,
                        "mean_force": 0.5,
                        "policy_id": "" if condition == "none" else "P",
                        "x_mm_s": 120.0,
                        "started_at": "2026-01-01T00:00:00+00:00",
                        "task_image": "",
                    }
                )

    add("S00", "training", "own", 4.0)
    for i in range(m):
        code = f"S{i + 1:03d}"
        base = float(np.log(4.0) + rng.normal(0, 0.2))
        add(code, "pre", "none", float(np.exp(base + 0.05)))
        add(code, "pre", "policy-zero", float(np.exp(base)))
        add(code, "post", "none", float(np.exp(base + none_effect)))
        add(code, "post", "policy-zero", float(np.exp(base)))
        add(code, "post", "own", float(np.exp(base + 0.1 * d_z + 0.1 * z[i])))
    return pd.DataFrame(rows)


def test_the_pool_helper_has_the_effect_it_claims():
    row = primary_test(pool(40, 0.8))
    assert row["contrast"] == PZ and row["test"].startswith("paired t")
    assert row["effect_size"] == pytest.approx(0.8, abs=1e-6)


def test_a_known_effect_is_detected_with_its_analytic_power():
    episodes = pool(400, 0.8, none_effect=-0.5)
    r = 400
    draws = resample_tests(episodes, [8], simulations=r, seed=1)
    table = power_table(draws, pool=400, spread=1.0)
    expected = analytic_power(0.8, [8])["power"].iloc[0]  # ~0.52
    power = table["power"].iloc[0]
    se = math.sqrt(expected * (1 - expected) / r)
    assert abs(power - expected) < 4 * se, (power, expected)
    assert table["ci_low"].iloc[0] < power < table["ci_high"].iloc[0]
    # the contrast tested is own vs policy-zero, not own vs none (there power would be ~1)
    assert set(draws["contrast"]) == {PZ}


def test_a_null_effect_is_significant_at_about_alpha():
    episodes = pool(400, 0.0, none_effect=-0.5)
    r = 1000
    draws = resample_tests(episodes, [6], simulations=r, seed=2)
    hits = int((draws["p"] < 0.05).sum())
    low, high = stats.binom.ppf([0.0005, 0.9995], r, 0.05)  # 99.9% of Binomial(R, alpha)
    assert low <= hits <= high, hits
    table = power_table(draws, pool=400, spread=0.0)
    assert table["ci_low"].iloc[0] <= 0.05 <= table["ci_high"].iloc[0]


def test_power_rises_with_n_and_the_smallest_n_is_reported():
    episodes = pool(200, 1.5)
    draws = resample_tests(episodes, [3, 8], simulations=150, seed=0)
    table = power_table(draws, pool=200, spread=1.0)
    assert list(table.columns) == POWER_COLUMNS
    assert table.loc[table["n"] == 3, "power"].iloc[0] < table.loc[table["n"] == 8, "power"].iloc[0]
    assert table.loc[table["n"] == 8, "power"].iloc[0] > 0.8
    best = smallest_n(table)
    assert best["n"].iloc[0] == 8
    none = smallest_n(table, target=1.01)
    assert math.isnan(none["n"].iloc[0])


def test_tables_columns_and_values():
    episodes = pool(30, 0.5)
    draws = resample_tests(episodes, [4, 5], simulations=20, seed=0)
    assert list(draws.columns) == DRAW_COLUMNS
    assert len(draws) == 40 and set(draws["n"]) == {4, 5}
    assert all(len(s.split(";")) == n for s, n in zip(draws["subjects"], draws["n"]))
    assert not any("S00" in s.split(";") for s in draws["subjects"])  # Subject 0 never drawn
    table = power_table(draws, pool=30, spread=0.5)
    assert list(table.columns) == POWER_COLUMNS
    assert table["simulations"].tolist() == [20, 20]
    assert table["pool"].tolist() == [30, 30] and table["spread"].tolist() == [0.5, 0.5]
    assert table["alpha"].tolist() == [0.05, 0.05]
    for _, row in table.iterrows():
        hits = int((draws.loc[draws["n"] == row["n"], "p"] < 0.05).sum())
        assert row["power"] == hits / 20


def test_a_drawn_study_gets_the_row_primary_test_gives_its_whole_episodes():
    """The resampling hands the test only the contrast's cells: the row must not change."""
    episodes = pool(20, 0.7, epochs=2)
    draws = resample_tests(episodes, [5], simulations=5, seed=3)
    for _, d in draws.iterrows():
        chosen = d["subjects"].split(";")
        row = primary_test(episodes[episodes["subject"].isin(chosen)])
        assert row["p"] == d["p"] and row["estimate"] == d["estimate"]
        assert row["test"] == d["test"]


def test_nan_p_counts_as_not_significant():
    draws = pd.DataFrame(
        {
            "n": [3, 3, 3, 3],
            "simulation": range(4),
            "subjects": list("abcd"),
            "contrast": PZ,
            "test": "paired t (log)",
            "p": [0.01, np.nan, 0.2, 0.04],
            "estimate": 1.0,
            "effect_size": 1.0,
            "note": "",
        }
    )
    assert power_table(draws, pool=10)["power"].iloc[0] == 0.5


def test_resampling_is_seeded_and_reproducible():
    episodes = pool(25, 0.5)
    a = resample_tests(episodes, [4], simulations=10, seed=7)
    b = resample_tests(episodes, [4], simulations=10, seed=7)
    c = resample_tests(episodes, [4], simulations=10, seed=8)
    pd.testing.assert_frame_equal(a, b)
    assert a["subjects"].tolist() != c["subjects"].tolist()
    # a size's draws do not depend on which other sizes are asked for
    both = resample_tests(episodes, [3, 4], simulations=10, seed=7)
    assert both.loc[both["n"] == 4, "subjects"].tolist() == a["subjects"].tolist()


def test_draws_are_distinct_subjects_and_a_full_pool_is_one_study():
    idx = draw_studies(list("abcdef"), 4, 50, seed=0)
    assert idx.shape == (50, 4)
    assert all(len(set(row)) == 4 for row in idx)
    episodes = pool(6, 0.5)
    draws = resample_tests(episodes, [6], simulations=30, seed=0)
    assert distinct_studies(draws)["distinct"].tolist() == [1]
    assert draws["p"].nunique() == 1


def test_refusals_name_the_problem():
    episodes = pool(10, 0.5)
    with pytest.raises(ValueError, match=r"--n 2 is below the paired t.*minimum of 3"):
        resample_tests(episodes, [2, 4], simulations=10)
    with pytest.raises(ValueError, match=r"pool holds 10 subjects.*--n 12.*--pool 12"):
        resample_tests(episodes, [4, 12], simulations=10)
    with pytest.raises(ValueError, match="not a planned contrast"):
        resample_tests(episodes, [4], simulations=10, primary="post:own vs post:nothing")
    with pytest.raises(ValueError, match="--simulations"):
        check_request([4], 0, 10)
    with pytest.raises(ValueError, match="whole numbers"):
        check_request([4.5], 10, 10)
    with pytest.raises(ValueError, match="at least one"):
        check_request([], 10, 10)


def test_minimum_n_follows_the_rules():
    rules = StatsRules(min_n_paired_t=5, min_n_wilcoxon=9)
    assert minimum_n("paired t (log)", rules) == 5
    assert minimum_n("Wilcoxon signed-rank (exact)", rules) == 9
    with pytest.raises(ValueError, match="minimum of 5"):
        check_request([4], 10, 10, rules=rules)


def test_pool_subjects_and_contrast():
    episodes = pool(5, 0.5)
    assert primary_contrast(episodes).name == PZ
    assert primary_contrast(episodes, "post:own vs post:none").name == "post:own vs post:none"
    assert pool_subjects(episodes, primary_contrast(episodes)) == [f"S{i:03d}" for i in range(1, 6)]


def test_clopper_pearson_is_the_exact_beta_interval():
    for k, n in [(0, 10), (3, 10), (10, 10), (100, 2000)]:
        low, high = clopper_pearson(k, n)
        want_low = 0.0 if k == 0 else stats.beta.ppf(0.025, k, n - k + 1)
        want_high = 1.0 if k == n else stats.beta.ppf(0.975, k + 1, n - k)
        assert low == pytest.approx(want_low, abs=1e-9)
        assert high == pytest.approx(want_high, abs=1e-9)


def test_analytic_sensitivity_is_the_80_percent_d_z_of_a_paired_t():
    table = analytic_sensitivity([3, 8, 24])
    assert list(table["n"]) == [3, 8, 24]
    assert table["d_z"].is_monotonic_decreasing
    for n, d in zip(table["n"], table["d_z"]):
        df = n - 1
        crit = stats.t.ppf(0.975, df)
        nc = d * math.sqrt(n)
        power = stats.nct.sf(crit, df, nc) + stats.nct.cdf(-crit, df, nc)
        assert power == pytest.approx(0.8, abs=1e-4)


def test_power_figure_draws_one_line_per_spread(tmp_path):
    table = pd.DataFrame(
        {
            "n": [3, 6, 3, 6],
            "spread": [0.0, 0.0, 1.0, 1.0],
            "contrast": PZ,
            "test": "paired t (log)",
            "alpha": 0.05,
            "power": [0.05, 0.06, 0.3, 0.7],
            "ci_low": [0.03, 0.04, 0.25, 0.65],
            "ci_high": [0.07, 0.08, 0.35, 0.75],
            "simulations": 100,
            "pool": 12,
        }
    )
    fig = power_figure(table)
    ax = fig.axes[0]
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["spread 0", "spread 1"]
    path = save_figure(fig, tmp_path / "power.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_row_that_differs_from_the_planned_test_stops_the_run(monkeypatch):
    import tahsc.analysis.power as power

    real = power.paired_t_row

    def off_by_a_bit(*args, **kwargs):
        row = real(*args, **kwargs)
        return {**row, "p": row["p"] * 1.01}

    monkeypatch.setattr(power, "paired_t_row", off_by_a_bit)
    with pytest.raises(RuntimeError, match="diverged"):
        resample_tests(pool(12, 0.5), [4], simulations=5, seed=0)
