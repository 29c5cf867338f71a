"""The commit-time benchmark (`bench.store`) times real commits: the episodes are in the store after
it. Whether the store meets its budget (< 20 ms per 300-sample episode) is `make bench`'s figure,
not a test's (a loaded machine would fail it)."""

from __future__ import annotations

from pathlib import Path

from bench.store import bench_commit_episode
from tahsc.subjects import Store
from tahsc.subjects.tables import episodes_table, samples_table


def test_commit_one_episode_within_budget(tmp_path: Path) -> None:
    result = bench_commit_episode(tmp_path, n_episodes=40, warmup=5)
    assert result["n_episodes"] == 40 and result["n_steps"] == 300
    assert 0 < result["median_ms"] <= result["p95_ms"] <= result["max_ms"]
    assert result["budget_ms"] == 20.0
    with Store.open(tmp_path / "bench-commit-episode") as store:  # it really wrote them
        assert len(episodes_table(store)) == 45
        assert len(samples_table(store)) == 45 * 300
