"""Pure functions on the tidy episodes/samples tables: metrics, statistics, figures, the study
report and the BIDS export. Reads tables only (docs/data-tables.md); never imports the engine.

    from tahsc.analysis import epoch_metrics, episode_metrics, stats_table, build_report, write_bids
    from tahsc.analysis import primary_test      # the primary contrast's planned test (one row)
"""

from tahsc.analysis.bids import write_bids
from tahsc.analysis.metrics import episode_metrics, epoch_metrics, subject_summary
from tahsc.analysis.primary import primary_test
from tahsc.analysis.report import build_report
from tahsc.analysis.rules import StatsRules
from tahsc.analysis.stats import stats_table

__all__ = [
    "build_report",
    "episode_metrics",
    "epoch_metrics",
    "primary_test",
    "stats_table",
    "StatsRules",
    "subject_summary",
    "write_bids",
]
