"""Episode and epoch measures against hand-computed values."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from tahsc.analysis.metrics import EPOCH_KEY, episode_metrics, epoch_metrics, subject_summary
from tahsc.analysis.smoothness import log_dimensionless_jerk, sparc

try:
    from test_analysis_synth import make_study
except ImportError:  # pragma: no cover - package-style test collection
    from tests.test_analysis_synth import make_study


def _straight_episode(episode_id=1, n=101, duration=1.0, force=(0.0, 0.0, 0.0)):
    t = np.linspace(0, duration, n)
    x = 100.0 * t / duration  # 100 mm at constant speed
    return pd.DataFrame(
        {
            "episode_id": episode_id,
            "step": np.arange(n),
            "time_s": t,
            "haptic_x_mm": x,
            "haptic_y_mm": 0.0,
            "haptic_z_mm": 0.0,
            "haptic_vx_mm_s": 100.0 / duration,
            "haptic_vy_mm_s": 0.0,
            "haptic_vz_mm_s": 0.0,
            "force_x_n": force[0],
            "force_y_n": force[1],
            "force_z_n": force[2],
            "reward": -0.1,
        }
    )


def test_straight_constant_speed_episode():
    m = episode_metrics(_straight_episode(force=(0.3, 0.4, 0.0))).iloc[0]
    assert m["path_length_mm"] == pytest.approx(100.0)
    assert m["path_efficiency"] == pytest.approx(1.0)
    assert m["mean_speed_mm_s"] == pytest.approx(100.0)
    assert m["mean_force_n"] == pytest.approx(0.5)
    assert m["duration_s"] == pytest.approx(1.0)
    assert m["sampling_rate_hz"] == pytest.approx(100.0)
    assert m["force_velocity_angle_deg"] == pytest.approx(np.degrees(np.arccos(0.6)))
    assert m["opposing_share"] == 0.0
    assert m["reward_sum"] == pytest.approx(-0.1 * 101)


def test_opposing_share_and_no_force():
    s = _straight_episode(force=(-0.5, 0.0, 0.0))
    s.loc[s.index[:25], "force_x_n"] = 0.5  # a quarter of the time the force helps
    m = episode_metrics(s).iloc[0]
    assert m["opposing_share"] == pytest.approx(76 / 101)
    none = episode_metrics(_straight_episode(episode_id=2)).iloc[0]
    assert none["mean_force_n"] == 0.0
    assert np.isnan(none["opposing_share"]) and np.isnan(none["force_velocity_angle_deg"])


def test_smoothness_prefers_the_smooth_profile():
    fs = 100.0
    t = np.linspace(0, 1, 101)
    smooth = np.sin(np.pi * t) ** 2 * 100
    jerky = smooth + 8 * np.sin(2 * np.pi * 7 * t)
    assert sparc(smooth, fs) > sparc(np.abs(jerky), fs)
    v_smooth = np.stack([smooth, 0 * t, 0 * t], 1)
    v_jerky = np.stack([jerky, 0 * t, 0 * t], 1)
    assert log_dimensionless_jerk(v_smooth, fs) > log_dimensionless_jerk(v_jerky, fs)
    assert np.isnan(sparc(np.zeros(50), fs))
    assert np.isnan(log_dimensionless_jerk(np.zeros((3, 3)), fs))


def test_epoch_time_is_the_sum_of_the_two_non_failed_episodes():
    episodes, samples = make_study(2, epochs_per_cell=3, training_epochs=5, n_samples=20, fail_every=7)
    epochs = epoch_metrics(episodes, episode_metrics(samples))
    assert not epochs.duplicated(EPOCH_KEY).any()
    ok = episodes[episodes["outcome"] != "failed"]
    expected = ok.groupby(EPOCH_KEY)["duration_s"].sum()
    got = epochs.set_index(EPOCH_KEY)["time_per_epoch_s"]
    pd.testing.assert_series_equal(got.sort_index(), expected.sort_index(), check_names=False)
    assert epochs["n_failed"].sum() == (episodes["outcome"] == "failed").sum()
    assert epochs["complete"].all()
    # speed from the samples, time-weighted over the two episodes
    row = epochs.iloc[0]
    key = tuple(row[k] for k in EPOCH_KEY)
    pair = ok.set_index(EPOCH_KEY).loc[[key]]
    weighted = np.average(pair["mean_speed"], weights=pair["duration_s"])
    assert row["mean_speed_mm_s"] == pytest.approx(weighted, rel=1e-9)


def test_incomplete_epoch_has_no_time_and_summary_counts():
    episodes, _ = make_study(1, epochs_per_cell=3, training_epochs=5, n_samples=20, fail_every=0)
    drop = episodes[
        (episodes["stage"] == "pre")
        & (episodes["condition"] == "none")
        & (episodes["epoch"] == 2)
        & (episodes["episode"] == 1)
    ].index
    epochs = epoch_metrics(episodes.drop(drop))
    incomplete = epochs[~epochs["complete"]]
    assert len(incomplete) == 1 and incomplete["time_per_epoch_s"].isna().all()
    summary = subject_summary(epochs)
    pre_none = summary[
        (summary["stage"] == "pre") & (summary["condition"] == "none") & (summary["measure"] == "time_per_epoch_s")
    ]
    assert pre_none["n"].item() == 2
    assert epoch_metrics(episodes.iloc[:0]).empty
