"""`tahsc report`: argument parsing and printing only; the report is `study.services.write_study_report`
(the store's tidy tables into `analysis.report.build_report`)."""

from __future__ import annotations

import argparse

from tahsc.study.cli_groups import db_option


def _cmd_report(args: argparse.Namespace) -> int:
    from tahsc.study import services  # deferred: the engine imports torch, the report matplotlib

    # read-only: a report never creates or changes a store (an archived study on a read-only
    # medium works; a directory without a store is an error, nothing is created there)
    with services.open_study_store(args.data, args.db, read_only=True) as store:
        paths = services.write_study_report(store, args.out, args.study)
    print(f"report: {paths['html']}")
    print(f"pdf: {paths['pdf']}; statistics: {paths['stats']}; figures: {paths['figures_dir']}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="the statistical report of a study (HTML, PDF, figures, stats.csv)")
    p.add_argument("--data", required=True, help="the study's data directory")
    p.add_argument("--out", required=True, help="where to write report.html, report.pdf, figures/, stats.csv")
    p.add_argument("--study", default=None, help="which study, when the data directory holds several")
    db_option(p)
    p.set_defaults(func=_cmd_report)
