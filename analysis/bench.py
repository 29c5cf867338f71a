"""Moved to bench/report.py (benchmarks live in bench/, docs/development.md)."""

from bench.report import bench_report  # noqa: F401  # re-export until tests/test_analysis_report.py moves (lead removes)
