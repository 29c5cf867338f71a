"""`tahsc report`: the study report from the store (wiring only: the store's tidy tables into
`analysis.report.build_report`)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def write_study_report(data: str, out: str | Path, study: str | None = None, *,
                       store: Any = None) -> dict:
    """Build `out/report.html`, `report.pdf`, `figures/*.png`, `stats.csv` for one study in `data`
    (read through `store` when the caller has it open, else opened read-only)."""
    import pandas as pd

    from tahsc.analysis.report import build_report
    from tahsc.subjects.tables import episodes_table, questionnaires_table, samples_table

    from tahsc.study.store_cmds import open_for_reading, pick_study

    # read-only: a report never creates or changes a store (an archived study on a read-only
    # medium works; a directory without a store is an error, nothing is created there)
    with open_for_reading(data, store) as store:
        study = pick_study(data, [s["name"] for s in store.list_studies()], study)
        episodes = episodes_table(store, study)
        samples = samples_table(store, episodes["episode_id"].tolist())
        tlx = questionnaires_table(store, study)
        policies = pd.DataFrame(store.list_policies(study=study)).rename(columns={"id": "policy_id"})
        protocol_text = store.get_study(study)["protocol_toml"]
        withdrawn = len(store.list_withdrawals(study))
    return build_report(episodes, samples, Path(out), protocol_text=protocol_text, policies=policies,
                        withdrawn=withdrawn,
                        questionnaires=tlx if len(tlx) else None, title=f"TAHSC study {study!r}")


def _cmd_report(args: argparse.Namespace) -> int:
    paths = write_study_report(args.data, args.out, args.study)
    print(f"report: {paths['html']}")
    print(f"pdf: {paths['pdf']}; statistics: {paths['stats']}; figures: {paths['figures_dir']}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("report", help="the statistical report of a study (HTML, PDF, figures, stats.csv)")
    p.add_argument("--data", required=True, help="the study's data directory")
    p.add_argument("--out", required=True, help="where to write report.html, report.pdf, figures/, stats.csv")
    p.add_argument("--study", default=None, help="which study, when the data directory holds several")
    p.set_defaults(func=_cmd_report)
