"""`tahsc study run / resume`, `tahsc export`, `tahsc demo` and `tahsc subject withdraw`: argument
parsing and printing only; every operation is `study.services` (docs/study.md)."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tqdm import tqdm

from tahsc.study import store_cmds
from tahsc.study.cli_groups import db_option, protocol_path
from tahsc.vocabulary import RigKind

if TYPE_CHECKING:
    from tahsc.protocol.commits import EpisodeRecord
    from tahsc.protocol.study import StudySummary
    from tahsc.subjects import Store

DEMO_SUBJECTS = 2


def register(sub: argparse._SubParsersAction) -> None:
    study = sub.add_parser("study", help="run a study of simulated subjects through the protocol's stages")
    ssub = study.add_subparsers(dest="study_command", required=True)

    run = ssub.add_parser(
        "run",
        help="create a study and run Subject 0 and N simulated subjects through it",
        description="Simulated subjects on the simulator (--simulated), or on the emulated real-time "
        "rig (--rig emulated: the real rig's code on the Dobot emulator, 100 Hz in wall "
        "time, so a block takes real seconds). People at the real rig run from the app "
        "(make app), which records consent and asks the operator for each outcome.",
    )
    run.add_argument(
        "--simulated", action="store_true", help="simulated subjects on the simulator (the same as --rig sim)"
    )
    run.add_argument(
        "--rig",
        choices=["sim", "emulated", "real"],
        default=None,
        help="where the simulated subjects run: sim (the simulator, as --simulated) or "
        "emulated (the Dobot emulator + the simulated user, in wall time); real is "
        "refused here: a person at the real rig runs from the app",
    )
    run.add_argument("--subjects", type=int, default=2, help="subjects besides Subject 0 (default 2)")
    run.add_argument("--data", required=True, help="data dir of the study store (created)")
    run.add_argument(
        "--protocol",
        default="paper",
        help="protocol file, or a shipped one by name: paper (default), quick, quick-camera",
    )
    run.add_argument("--seed", type=int, default=None, help="study seed (default: the protocol's)")
    run.add_argument("--study", default=None, help="study name (default: the protocol's name)")
    _population_options(run)
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    run.set_defaults(func=_cmd_study_run)

    resume = ssub.add_parser("resume", help="continue the studies in a data dir from where they stopped")
    resume.add_argument("--data", required=True, help="data dir of the study store")
    resume.add_argument("--study", default=None, help="only this study")
    resume.add_argument("--quiet", action="store_true", help="no progress bar")
    resume.set_defaults(func=_cmd_study_resume)

    export = sub.add_parser("export", help="export the tidy tables (episodes, samples) of a store")
    export.add_argument("--data", required=True, help="data dir of the study store")
    export.add_argument("--out", required=True, help="output directory")
    export.add_argument(
        "--format",
        choices=["csv", "bids"],
        default="csv",
        help="csv (episodes.csv, samples.csv + JSON sidecars; default) or bids",
    )
    export.add_argument("--study", default=None, help="only this study")
    export.set_defaults(func=_cmd_export)

    subject = sub.add_parser("subject", help="subjects of a study: withdraw consent, fit a simulated twin")
    subsub = subject.add_subparsers(dest="subject_command", required=True)
    withdraw = subsub.add_parser(
        "withdraw",
        help="a subject withdraws consent: delete all their data, keep a tombstone",
        description="Deletes, in one database transaction, every row of the subject (sessions, "
        "episodes, samples, NASA-TLX, policies, checkpoints), then their files under "
        "the data dir (policies, checkpoints, demonstrations, task images) and their "
        "entry in the simulated study's plan. Keeps only a tombstone (code, time, "
        "reason), so the code is never reused. Refused while a session of theirs is "
        "running, or while other subjects' data depend on their policies (e.g. Subject "
        "0's policy-zero). Running it again finishes an interrupted withdrawal.",
    )
    withdraw.add_argument("--data", required=True, help="data dir of the study store")
    withdraw.add_argument("--study", required=True, help="the study")
    withdraw.add_argument("--code", required=True, help="the subject's code, e.g. S03")
    withdraw.add_argument("--reason", default=None, help="why (optional; never a name)")
    withdraw.add_argument("--yes", action="store_true", help="do not ask for confirmation")
    withdraw.set_defaults(func=_cmd_subject_withdraw)

    demo = sub.add_parser("demo", help="a quick simulated study end to end: data, CSV export, report")
    demo.add_argument("--out", default="runs/demo", help="output directory (default runs/demo)")
    demo.add_argument("--protocol", default="quick", help="protocol (default: the shipped quick.toml)")
    demo.add_argument(
        "--subjects", type=int, default=DEMO_SUBJECTS, help=f"subjects besides Subject 0 (default {DEMO_SUBJECTS})"
    )
    demo.add_argument("--seed", type=int, default=None, help="study seed (default: the protocol's)")
    _population_options(demo)
    demo.add_argument("--quiet", action="store_true", help="no progress bar")
    demo.set_defaults(func=_cmd_demo)

    for p in (run, resume, export, withdraw, demo):
        db_option(p)
    store_cmds.register(sub)  # `tahsc store ...` and `tahsc study status`


def _population_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--spread",
        type=float,
        default=None,
        help="how far the simulated subjects differ from Subject 0 (0: Subject 0's "
        "twins; default: the protocol's [simulation] spread)",
    )
    p.add_argument(
        "--population-from",
        default=None,
        metavar="DIR",
        help="draw the simulated subjects around the fitted subjects in DIR "
        "(`tahsc subject fit`) instead of around Subject 0",
    )


def _population_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """`--spread` / `--population-from`, only the ones given (checked by the service)."""
    return {k: v for k, v in (("spread", args.spread), ("population_from", args.population_from)) if v is not None}


# ---- helpers ---------------------------------------------------------------------------------
def _one_thread() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch  # deferred: torch costs start-up time (`tahsc --help`)

    torch.set_num_threads(1)


class _Bar:
    """A tqdm bar over episode slots (nothing when quiet)."""

    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.bar: tqdm | None = None

    def __call__(self, code: str, record: EpisodeRecord | None, done: int, total: int) -> None:
        if self.quiet:
            return
        if self.bar is None:
            self.bar = tqdm(total=total, initial=done, unit="episode", desc="study", dynamic_ncols=True)
        self.bar.n = done
        if record is not None:
            s = record.slot
            self.bar.set_postfix_str(f"{code} {s.stage} {s.condition} e{s.epoch} {s.phase}", refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


class Interrupted(Exception):
    """Ctrl-C during a run: the episode in flight was discarded, the session paused."""


def _run(store: Store, study: str | None, quiet: bool) -> list[StudySummary]:
    """`services.run_studies` with the progress bar; a failed automatic backup is a warning.
    Ctrl-C raises Interrupted once the engine has paused the session (the episode in flight is
    not recorded)."""
    from tahsc.study import services  # deferred: the engine imports torch

    bar = _Bar(quiet)
    try:
        return services.run_studies(
            store, study, progress=bar, warn=lambda m: print(f"tahsc: warning: {m}", file=sys.stderr)
        )
    except KeyboardInterrupt:
        raise Interrupted() from None
    finally:
        bar.close()


def _interrupted(data: str) -> int:
    print(
        f"\ntahsc: interrupted: the episode in progress was discarded and the session paused; "
        f"every episode before it is kept. Continue with: tahsc study resume --data {data}",
        file=sys.stderr,
    )
    return 130


def _print_summaries(summaries: list[StudySummary], data: str) -> None:
    """One line per `protocol.study.StudySummary`."""
    for s in summaries:
        state = (
            "complete"
            if s.complete
            else "NOT complete: " + ", ".join(f"{c} {st}" for c, st in s.statuses.items() if st != "finished")
        )
        where = "the simulator" if s.rig == RigKind.SIMULATOR else f"the {s.rig} rig"
        zero, *others = s.subjects
        print(
            f"study {s.study} in {data} on {where}: Subject 0 ({zero}) and {len(others)} "
            f"simulated subject{'s' if len(others) != 1 else ''}"
            + (f" ({', '.join(others)})" if others else "")
            + f", {state}; policy-zero {s.policy_zero}; {s.wall_s:.1f} s"
        )


# ---- commands --------------------------------------------------------------------------------
def _cmd_study_run(args: argparse.Namespace) -> int:
    rig = args.rig or ("sim" if args.simulated else None)
    if rig is None:
        raise ValueError(
            "only simulated studies can run for now from the command line: pass "
            "--simulated (the simulator) or --rig emulated (the emulated real-time "
            "rig). People at the real rig (Touch + Dobot) run from the app (make app)."
        )
    if args.simulated and rig != "sim":
        raise ValueError(f"--simulated runs on the simulator; it cannot go with --rig {rig}")
    if rig == "real":
        raise ValueError(
            "the CLI runs simulated subjects only; a person at the real rig runs "
            "from the app (make app): it records their consent, shows the live "
            "view and the e-stop, and asks the operator for each outcome"
        )
    if args.subjects < 0:
        raise ValueError(f"--subjects must be >= 0, got {args.subjects}")
    _one_thread()
    from tahsc.study import services  # deferred: the engine imports torch

    # checked before the store is opened, which creates the data directory: bad input writes nothing
    services.check_new_study(
        args.data,
        protocol_path(args.protocol),
        args.subjects,
        seed=args.seed,
        study=args.study,
        rig=rig,
        **_population_kwargs(args),
    )
    with services.open_study_store(args.data, args.db) as store:
        plan = services.create_study(
            store,
            protocol_path(args.protocol),
            args.subjects,
            seed=args.seed,
            study=args.study,
            rig=rig,
            **_population_kwargs(args),
        )
        try:
            _print_summaries(_run(store, plan["study"], args.quiet), args.data)
        except Interrupted:
            return _interrupted(args.data)
    return 0


def _cmd_study_resume(args: argparse.Namespace) -> int:
    _one_thread()
    from tahsc.study import services  # deferred: the engine imports torch

    with services.open_study_store(args.data, args.db, must_exist=True) as store:
        try:
            _print_summaries(_run(store, args.study, args.quiet), args.data)
        except Interrupted:
            return _interrupted(args.data)
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from tahsc.study import services  # deferred: the engine imports torch

    with services.open_study_store(args.data, args.db, read_only=True) as store:
        written = services.export_tables(store, args.out, args.format, args.study)
    if args.format == "csv":
        print("wrote " + ", ".join(str(p) for k, p in written.items() if not k.endswith("sidecar")))
    else:
        print(f"wrote a BIDS dataset to {written['root']} ({len(written['files'])} files)")
    return 0


def _cmd_subject_withdraw(args: argparse.Namespace) -> int:
    from tahsc.study import services  # deferred: the engine imports torch

    with services.open_study_store(args.data, args.db, must_exist=True) as store:
        if not args.yes:
            print(
                f"Withdraw subject {args.code} of study {args.study}: ALL their data (sessions, "
                "episodes, samples, questionnaires, policies, checkpoints, files) will be "
                "deleted for good; only the code, the time and the reason are kept."
            )
            try:
                answer = input(f"Type the code ({args.code}) to confirm: ").strip()
            except EOFError:
                answer = ""
            if answer != args.code:
                print("not confirmed: nothing was deleted")
                return 1
        report = services.withdraw_subject(store, args.study, args.code, args.reason)
        n = len(store.list_withdrawals(args.study))
    rows = ", ".join(f"{k} {v}" for k, v in report["deleted"].items() if v)
    if report["already_withdrawn"]:
        print(f"subject {args.code} had already withdrawn; finished: {len(report['files'])} file(s) deleted")
    else:
        print(
            f"subject {args.code} withdrew from study {args.study}: deleted {rows or 'no rows'}; "
            f"{len(report['files'])} file(s) deleted; tombstone kept"
        )
    if report["policy_zero_deleted"]:
        print(f"the study's policy-zero was theirs and is deleted: study {args.study} has none now")
    print(f"study {args.study}: {n} subject{'s' if n != 1 else ''} withdrew")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    _one_thread()
    from tahsc.protocol.schema import load_protocol  # deferred: imports torch
    from tahsc.protocol.study import plan_file
    from tahsc.study import services

    out = Path(args.out)
    data, export_dir, report_dir = out / "data", out / "export", out / "report"
    protocol_file = protocol_path(args.protocol)
    protocol = load_protocol(protocol_file)
    name = protocol.name
    population = _population_kwargs(args)
    t0 = time.perf_counter()
    with services.open_study_store(data, args.db) as store:
        if plan_file(data, name).exists():
            print(f"{data} already holds the demo study {name!r}: continuing it (delete {out} for a fresh one)")
        else:
            services.create_study(store, protocol_file, args.subjects, seed=args.seed, **population)
        try:
            summaries = _run(store, name, args.quiet)
        except Interrupted:
            return _interrupted(str(data))
        _print_summaries(summaries, str(data))
        written = services.export_tables(store, export_dir, "csv", name)
        table = services.condition_table(export_dir / "episodes.csv")
        if table is not None:
            print("mean epoch time of the subjects (test episodes, s):")
            print(table.round(3).to_string())
        paths = services.write_study_report(store, report_dir, name)
    print(f"report: {paths['html']}")
    seed = args.seed if args.seed is not None else protocol.seed
    zero, *others = summaries[0].subjects
    backups = sorted((data / "backups").glob("*.sqlite"))
    dirs = [d for d in ("policies", "checkpoints", "demos", "frames") if (data / d).is_dir()]
    tables = [p for k, p in written.items() if not k.endswith("sidecar")]
    files = [p for k, p in paths.items() if isinstance(p, Path) and p.is_file() and p.parent == report_dir]
    figures = sorted((report_dir / "figures").glob("*.png"))
    print(
        f"demo done in {time.perf_counter() - t0:.1f} s (this computer): protocol {name} "
        f"({protocol_file}), seed {seed}; Subject 0 ({zero}) and {len(others)} simulated "
        f"subject{'s' if len(others) != 1 else ''} ({', '.join(others)}) on the simulator, "
        "exported and reported. It wrote:"
    )
    print(
        f"  study data  {data}: study.sqlite (the store), "
        + ", ".join(f"{d}/" for d in dirs)
        + f", backups/ ({len(backups)} automatic backups of the store)"
    )
    print(
        f"  export      {export_dir}: "
        + ", ".join(p.name for p in tables)
        + " (each with a JSON sidecar of its columns)"
    )
    print(
        f"  report      {report_dir}: " + ", ".join(sorted(p.name for p in files)) + f"; figures/ ({len(figures)} PNG)"
    )
    return 0
