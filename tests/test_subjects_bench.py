"""The commit-time benchmark runs and the store meets its budget (< 20 ms per 300-sample episode)."""

from __future__ import annotations

from pathlib import Path

from tahsc.subjects import Store
from tahsc.subjects.bench import bench_commit_episode
from tahsc.subjects.tables import episodes_table, samples_table


def test_commit_one_episode_within_budget(tmp_path: Path) -> None:
    result = bench_commit_episode(tmp_path, n_episodes=40, warmup=5)
    assert result["n_episodes"] == 40 and result["n_steps"] == 300
    assert 0 < result["median_ms"] <= result["p95_ms"] <= result["max_ms"]
    assert result["median_ms"] < result["budget_ms"] == 20.0
    with Store.open(tmp_path / "bench-commit-episode") as store:  # it really wrote them
        assert len(episodes_table(store)) == 45
        assert len(samples_table(store)) == 45 * 300
