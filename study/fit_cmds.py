"""`tahsc subject fit`: a fitted twin of a recorded subject (protocol.fit, docs/fit.md); wiring
and rendering only."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from tahsc.study.cli_groups import command_group, db_option

if TYPE_CHECKING:
    from tahsc.protocol.fit import SubjectFit


def register(sub: argparse._SubParsersAction) -> None:
    fit = command_group(sub, "subject").add_parser(
        "fit",
        help="fit a simulated twin to a subject's recorded unassisted episodes",
        description="Estimates the simulated user's traits of one subject (vigour k_u, compliance "
        "k_s, stiffening, tremor, practice, demonstration style and route) from "
        "their recorded demonstrations and unassisted episodes (familiarization and "
        "the no-assistance test blocks; k_s and stiffening from the episodes with "
        "assistance, where the force is a known input), checks "
        "that the twin's unassisted epoch times match the recorded ones, and writes "
        "the fit to DATA/fits/STUDY/CODE.json. The store is only read. A population "
        "can then be drawn around the fitted subjects (--population-from DATA).",
    )
    fit.add_argument("--data", required=True, help="data dir of the study store")
    fit.add_argument("--study", required=True, help="the study")
    fit.add_argument("--code", required=True, help="the subject's code, e.g. S03")
    fit.add_argument("--seed", type=int, default=0, help="seed of the twin check's simulations (default 0)")
    fit.add_argument(
        "--replicates",
        type=int,
        default=None,
        help="twin check: times the twin runs the recorded unassisted schedule (default 10)",
    )
    db_option(fit)
    fit.set_defaults(func=_cmd_subject_fit)


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3g}"


def describe(fit: SubjectFit) -> str:
    """The fit as the command prints it."""
    from tahsc.protocol.fit import FITTED_TRAITS  # deferred: scipy and pandas stay out of --help

    d = fit.traits.to_dict()
    lines = [
        f"subject {fit.subject} of study {fit.study}: fitted from "
        f"{len(fit.unassisted_episodes)} unassisted episodes ({fit.steps} steps)"
        f" and {len(fit.assisted_episodes)} assisted ones (k_s, stiffening)",
        f"  {'trait':<22} {'fitted':>9} {'std. error':>11}",
    ]
    for name in FITTED_TRAITS:
        value = d["style"][name[6:]] if name.startswith("style.") else d[name]
        lines.append(f"  {name:<22} {value:>9.3g} {_fmt(fit.standard_errors.get(name)):>11}")
    t = fit.twin
    lines += [
        f"velocity model: R^2 = {fit.velocity_r2:.3f}, residual sd {fit.residual_sd_mm_s:.2f} mm/s",
        f"twin check: unassisted epoch time recorded {t.recorded_mean_s:.2f} +- {t.recorded_sd_s:.2f} s "
        f"({t.recorded_epochs} epochs), twin {t.twin_mean_s:.2f} +- {t.twin_sd_s:.2f} s "
        f"({t.twin_epochs}); Kolmogorov-Smirnov D = {t.ks_statistic:.2f}, p = {t.ks_p:.2f}",
    ]
    lines += [f"note: {n}" for n in fit.notes]
    return "\n".join(lines)


def _cmd_subject_fit(args: argparse.Namespace) -> int:
    from tahsc.protocol.fit import TWIN_REPLICATES, fit_subject, save_fit  # deferred: scipy, torch
    from tahsc.subjects import database_url

    replicates = TWIN_REPLICATES if args.replicates is None else args.replicates
    if replicates < 1:
        raise ValueError(f"--replicates must be >= 1, got {replicates}")
    fit = fit_subject(
        args.data, args.study, args.code, seed=args.seed, replicates=replicates, db_url=database_url(args.db)
    )
    print(describe(fit))
    print(f"wrote {save_fit(fit, args.data)}")
    return 0
