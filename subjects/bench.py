"""Moved to bench/store.py (benchmarks live in bench/, docs/development.md)."""

from bench.store import bench_commit_episode, synthetic_episode_meta, synthetic_samples  # noqa: F401  # re-export until tests/test_store_faults.py, test_subjects_postgres.py, test_subjects_tables.py, test_subjects_sessions.py, test_subjects_wal.py, test_subjects_store.py, test_store_backup.py, test_subjects_withdraw.py, test_subjects_policies.py move (lead removes)
