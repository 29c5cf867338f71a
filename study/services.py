"""The operations a person asks for, one implementation for the command line and the app
(docs/study.md, "One service layer"): create a study, run or resume its simulated subjects,
withdraw a subject, export the tables, build a report, where a subject is in their plan, policy
import and export.

Every function is handed an OPEN store (`tahsc.subjects.open_store(data_dir, url)`: the SQLite
file in the data directory, or the database `--db` / `$TAHSC_DB_URL` names) and never opens one
of its own. The command modules (`study/*_cmds.py`) parse arguments and print what these return;
the app's pages (`study/app_pages/`) render it; neither holds a rule of the domain.

    with open_store("runs/pilot") as store:
        plan = create_study(store, shipped_protocol("quick"), n_subjects=2)
        summaries = run_studies(store, plan["study"])
        export_tables(store, "runs/pilot-csv")
        where = subject_position(store, plan["study"], "S01")     # Position(done=..., next=...)
"""

from __future__ import annotations

import json
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from tahsc.analysis.bids import write_bids
from tahsc.files import atomic_write
from tahsc.protocol.commits import EpisodeRecord
from tahsc.protocol.engine_state import EngineState
from tahsc.protocol.plan import ROLE_POLICY_ZERO, TEST_STAGES, Slot, block_progress, plan_for, plan_slots, role_of
from tahsc.protocol.schema import Protocol, parse_protocol
from tahsc.protocol.study import (
    Progress,
    StudySummary,
    check_simulated_study,
    create_simulated_study,
    plan_file,
    run_simulated_study,
    simulated_studies,
)
from tahsc.subjects import Store, WithdrawalRefusedError
from tahsc.subjects.backup import BlockBackups
from tahsc.subjects.opening import database_url, open_store, shown_url
from tahsc.subjects.tables import episodes_table, export_csv, questionnaires_table, samples_table
from tahsc.vocabulary import Outcome, RigKind


# ---- where the store is -----------------------------------------------------------------------
def open_study_store(
    data_dir: str | Path, db: str | None = None, *, read_only: bool = False, must_exist: bool = False
) -> Store:
    """The store a face (a command, the app) works on: the data directory `data_dir` and the
    database `db` (a `--db` value; None: `$TAHSC_DB_URL`, else the SQLite file in `data_dir`),
    opened by `subjects.open_store` (`read_only` / `must_exist` as there). The caller closes it
    (`with open_study_store(...) as store:`)."""
    return open_store(data_dir, database_url(db), read_only=read_only, must_exist=must_exist)


def store_label(store: Store) -> str:
    """Where a store's rows are, for a message: the data directory for the SQLite file in it,
    else the database URL (password hidden) with the data directory of its files."""
    if store.db_file is not None:
        return str(store.data_dir)
    return f"{shown_url(store.url)} (files in {store.data_dir})"


def pick_study(store: Store, study: str | None) -> str:
    """The study a command works on: the one named, or the only one in the store."""
    studies: list[str] = [s["name"] for s in store.list_studies()]
    where = store_label(store)
    if not studies:
        raise ValueError(f"{where} holds a study store with no study in it; nothing to read")
    if study is None:
        if len(studies) > 1:
            raise ValueError(f"{where} holds several studies ({', '.join(studies)}): choose one with --study")
        return studies[0]
    if study not in studies:
        raise ValueError(f"{where} has no study {study!r} (it has {', '.join(studies)})")
    return study


def study_protocol(store: Store, study: str) -> tuple[Protocol, int]:
    """The protocol a study stores and its seed."""
    row = store.get_study(study)
    return parse_protocol(row["protocol_toml"], f"study {study!r} protocol"), int(row["seed"])


# ---- a simulated study: create, run, resume -----------------------------------------------------
def _check_population_arguments(spread: float | None, population_from: str | Path | None) -> None:
    """The spread and the fitted-population directory a new study is asked for."""
    if spread is not None and not spread >= 0:
        raise ValueError(f"--spread must be a number >= 0, got {spread}")
    if population_from is not None and not Path(population_from).is_dir():
        raise FileNotFoundError(
            f"--population-from {population_from}: no such directory "
            "(it should hold the subjects `tahsc subject fit` wrote)"
        )


def check_new_study(
    data_dir: str | Path,
    protocol_file: str | Path,
    n_subjects: int = 0,
    *,
    seed: int | None = None,
    study: str | None = None,
    rig: str | RigKind = RigKind.SIMULATOR,
    spread: float | None = None,
    population_from: str | Path | None = None,
) -> None:
    """Refuse a new study's bad request (protocol file, subjects, seed, rig, spread, fitted
    population) before anything is written: a face calls it before it opens the store, which
    creates the data directory (`protocol.study.check_simulated_study`)."""
    _check_population_arguments(spread, population_from)
    check_simulated_study(
        data_dir,
        protocol_file,
        n_subjects,
        seed=seed,
        study=study,
        rig=RigKind.parse(rig),
        spread=spread,
        population_from=population_from,
    )


def create_study(
    store: Store,
    protocol_file: str | Path,
    n_subjects: int = 0,
    *,
    seed: int | None = None,
    study: str | None = None,
    rig: str | RigKind = RigKind.SIMULATOR,
    spread: float | None = None,
    population_from: str | Path | None = None,
) -> dict[str, Any]:
    """Register a study from a protocol file in `store` with Subject 0 and `n_subjects`
    simulated subjects (the app creates one with 0: its people are registered by hand); returns
    the plan (`protocol.study.create_simulated_study`, saved next to the store's files; it runs
    `check_simulated_study` itself before it writes)."""
    _check_population_arguments(spread, population_from)
    return create_simulated_study(
        store.data_dir,
        protocol_file,
        n_subjects,
        seed=seed,
        study=study,
        rig=RigKind.parse(rig),
        spread=spread,
        population_from=population_from,
        store=store,
    )


def run_studies(
    store: Store,
    study: str | None = None,
    *,
    progress: Progress | None = None,
    warn: Callable[[str], None] | None = None,
) -> list[StudySummary]:
    """Run (or continue) the simulated studies of the store's data directory (or the one
    named) to their end, with an automatic backup at the end of every block and of the run
    (`subjects.backup.BlockBackups`, read through `store`; a SQLite store only: PostgreSQL is
    backed up with its own tools, docs/store.md). `warn` hears a failed backup (the run goes
    on). Ctrl-C (KeyboardInterrupt) passes through once the engine has paused the session; the
    episode in flight is not recorded. Returns one summary per study."""
    if not simulated_studies(store.data_dir):
        return run_simulated_study(store.data_dir, study=study, store=store)  # refuses, says what to do
    backups = BlockBackups(store.data_dir, store=store, warn=warn) if store.db_file is not None else None

    def each(code: str, record: EpisodeRecord | None, done: int, total: int) -> None:
        if progress is not None:
            progress(code, record, done, total)
        if record is not None and backups is not None:
            backups.episode((code, record.slot.stage_index, record.slot.block))

    summaries = run_simulated_study(store.data_dir, study=study, progress=each, store=store)
    if backups is not None:
        backups.end()
    return summaries


# ---- a subject withdraws ----------------------------------------------------------------------
def withdraw_subject(store: Store, study: str, code: str, reason: str | None = None) -> dict[str, Any]:
    """Withdraw `code` from `study`: `Store.withdraw_subject` (rows in one transaction, then
    files), then the code leaves the simulated study's plan file (`simulated-study-<study>.json`,
    if any) so `tahsc study resume` does not register it again. Also refused: the protocol's
    Subject 0 while others have sessions and no policy-zero exists yet (their pre stage would
    wait for a policy-zero that never comes)."""
    try:
        protocol: Protocol | None = study_protocol(store, study)[0]
    except Exception:  # a study registered without a parseable protocol (tests, imports)
        protocol = None
    zero = protocol is not None and role_of(protocol, code) == ROLE_POLICY_ZERO
    if zero and store.policy_zero(study) is None and code not in store.withdrawn_codes(study):
        others = sorted({s["subject"] for s in store.list_sessions(study=study)} - {code})
        if others:
            raise WithdrawalRefusedError(
                f"{code} is Subject 0 of study {study!r} (their policy becomes policy-zero) and "
                f"subjects {', '.join(others)} have sessions waiting for it. Withdraw them first "
                "(or the whole study), or mark another policy as policy-zero. Nothing was deleted."
            )
    report = store.withdraw_subject(study, code, reason=reason)
    path = plan_file(store.data_dir, study)
    if path.exists():
        plan = json.loads(path.read_text())
        if code in plan.get("subjects", []):
            plan["subjects"] = [c for c in plan["subjects"] if c != code]
            atomic_write(path, json.dumps(plan, indent=2).encode())
            report["files"] = [*report["files"], f"{path.name} (entry {code})"]
    return report


# ---- exports and reports ------------------------------------------------------------------------
def export_tables(store: Store, out: str | Path, fmt: str = "csv", study: str | None = None) -> dict[str, Any]:
    """Write the store's tidy tables to `out` as CSV (episodes.csv, samples.csv and their JSON
    sidecars), or as a BIDS dataset (`analysis.bids`). A named study must be there; a store with
    no study is an error."""
    if study is not None or not store.list_studies():
        pick_study(store, study)
    if fmt == "csv":
        return export_csv(store, out, study=study)
    if fmt != "bids":
        raise ValueError(f"export format must be csv or bids, got {fmt!r}")
    episodes = episodes_table(store, study)
    samples = samples_table(store, episodes["episode_id"].tolist())
    return write_bids(episodes, samples, out, policies=_policies_frame(store, study))


def write_study_report(
    store: Store,
    out: str | Path,
    study: str | None = None,
    *,
    subject: str | None = None,
    require_episodes: bool = False,
) -> dict[str, Path]:
    """Build `out/report.html`, `report.pdf`, `figures/*.png`, `stats.csv` for one study of the
    store (`analysis.report.build_report`), or for one subject's rows (`subject`: an error when
    they have no episode yet; `require_episodes`: the same for the whole study)."""
    from tahsc.analysis.report import build_report  # matplotlib, statsmodels: for a report only

    study = pick_study(store, study)
    episodes = episodes_table(store, study)
    tlx = questionnaires_table(store, study)
    title = f"TAHSC study {study!r}"
    withdrawn = len(store.list_withdrawals(study))
    if subject is not None:
        episodes = episodes[episodes["subject"] == subject].reset_index(drop=True)
    if (subject is not None or require_episodes) and episodes.empty:
        raise ValueError(f"no episodes{' of ' + subject if subject else ''} in study {study!r} yet: run a block first")
    if subject is not None:
        tlx = tlx[tlx["subject"] == subject].reset_index(drop=True)
        title = f"{title}, subject {subject}"
        withdrawn = 0  # a subject's report says nothing of withdrawals (build_report's default)
    samples = samples_table(store, episodes["episode_id"].tolist())
    return build_report(
        episodes,
        samples,
        Path(out),
        protocol_text=store.get_study(study)["protocol_toml"],
        policies=_policies_frame(store, study),
        questionnaires=tlx if len(tlx) else None,
        title=title,
        withdrawn=withdrawn,
    )


def condition_table(episodes_csv: str | Path) -> pd.Series | None:
    """Mean epoch time (two episodes) per stage and condition over the test episodes of an
    exported episodes.csv (what `tahsc demo` prints), or None when it has no test episode."""
    e = pd.read_csv(episodes_csv)
    e = e[(e.outcome != Outcome.FAILED) & (e.phase == "test")]
    if e.empty:
        return None
    return (e.groupby(["stage", "condition"]).duration_s.mean() * 2).rename("epoch_time_s")


def _policies_frame(store: Store, study: str | None) -> pd.DataFrame:
    return pd.DataFrame(store.list_policies(study=study)).rename(columns={"id": "policy_id"})


# ---- where a subject is -------------------------------------------------------------------------
@dataclass(frozen=True)
class Position:
    """Where a subject is in their plan, from the store alone."""

    subject: str
    role: str
    """protocol.plan.ROLE_POLICY_ZERO (Subject 0) or ROLE_SUBJECT."""
    status: str
    """The session's status (running, paused, finished), or "not started"."""
    session: int | None
    """The session's number for this subject (None: no session yet)."""
    session_id: int | None
    rig: str | None
    """The rig the session is stored with (sim, emulated, real)."""
    done: int
    """Episode slots done."""
    total: int
    """Episode slots in the plan."""
    next: Slot | None
    """The slot the next episode fills (None: the plan is done)."""
    plan: list[dict[str, Any]]
    """The plan: the session's own, or the one a new session would follow."""
    slots: list[Slot]
    x_mm_s: float | None
    """The subject's calibrated speed x (None until calibrated)."""


def current_session(store: Store, study: str, code: str) -> dict[str, Any] | None:
    """The subject's session that counts: running or paused, else the last finished one (an
    aborted session is history; a new one starts the plan over)."""
    sessions = store.list_sessions(code, study=study)
    live = [s for s in sessions if s["status"] in ("running", "paused")]
    if live:
        return live[-1]
    done = [s for s in sessions if s["status"] == "finished"]
    return done[-1] if done else None


def subject_position(store: Store, study: str, code: str) -> Position:
    """Where the subject is in their plan: their session's stored plan and cursor, or, with no
    session yet, the plan a new session opens with (`protocol.plan.plan_for`, as the engine)."""
    protocol, seed = study_protocol(store, study)
    session = current_session(store, study, code)
    if session is not None and session["engine_state"].get("plan"):
        state = EngineState.from_dict(session["engine_state"], f"session {session['id']} of {code}")
        plan, cursor, status, x = state.plan, state.cursor, session["status"], state.x_mm_s
    else:
        plan, cursor, status, x = plan_for(protocol, code, seed), 0, "not started", None
    slots = plan_slots(plan)
    return Position(
        subject=code,
        role=role_of(protocol, code),
        status=status,
        session=None if session is None else session["number"],
        session_id=None if session is None else session["id"],
        rig=None if session is None else session["rig"],
        done=min(cursor, len(slots)),
        total=len(slots),
        next=slots[cursor] if cursor < len(slots) else None,
        plan=plan,
        slots=slots,
        x_mm_s=x,
    )


def done_test_blocks(position: Position) -> list[tuple[str, str]]:
    """(stage, condition) of the pre/post blocks the subject has completed, in run order."""
    cells = [
        (b.stage, b.condition)
        for b in block_progress(position.plan, position.done)
        if b.stage in TEST_STAGES and b.complete
    ]
    return list(dict.fromkeys(cells))


def tlx_due(store: Store, study: str, code: str) -> list[tuple[str, str]]:
    """The NASA-TLX forms the subject still owes: one per completed test block's (stage,
    condition) without a questionnaire yet, filled in or declined (the app refuses the next
    block until they are)."""
    q = questionnaires_table(store, study)
    q = q[q["subject"] == code]
    have = set(zip(q["stage"], q["condition"])) | {
        (d["stage"], d["condition"]) for d in store.list_declined_questionnaires(study) if d["subject"] == code
    }
    return [cell for cell in done_test_blocks(subject_position(store, study, code)) if cell not in have]


def block_refusal(store: Store, study: str, code: str, rig: str | RigKind) -> str | None:
    """Why the subject's next block may not start now, or None: the previous test block's
    NASA-TLX is still owed (they would rate it after doing another), or, at the real rig, their
    consent is not recorded (Subject 0 included: at the real rig they are a person too)."""
    due = tlx_due(store, study, code)
    if due:
        cells = ", ".join(f"{stage} · {condition}" for stage, condition in due)
        return (
            f"The NASA-TLX of {cells} is still to be filled in: {code} rates that block "
            "before the next one starts (or mark the questionnaire declined)."
        )
    if RigKind.parse(rig) == RigKind.REAL and store.get_subject(code, study=study)["consent_at"] is None:
        return (
            f"{code} has no consent recorded: record it on the Subjects page before their first block at the real rig."
        )
    return None


# ---- policies between stores ----------------------------------------------------------------------
def export_policy_bytes(store: Store, policy_id: str) -> tuple[str, bytes]:
    """(file name, bytes) of the store's export file for one policy (`Store.export_policy`)."""
    p = store.get_policy(policy_id)
    name = f"policy-{p['study']}-{p['subject']}-v{p['version']}-{policy_id[:8]}.zip"
    with tempfile.TemporaryDirectory() as tmp:
        path = store.export_policy(policy_id, Path(tmp) / name)
        return name, path.read_bytes()


def import_policy_bytes(store: Store, data: bytes, filename: str, subject: str, study: str) -> str:
    """Import an uploaded export file (`Store.import_policy`, which verifies before it writes)."""
    safe = Path(filename).name or "policy.zip"
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / safe
        path.write_bytes(data)
        return store.import_policy(path, subject, study=study)


__all__ = [
    "Position",
    "block_refusal",
    "condition_table",
    "create_study",
    "open_study_store",
    "current_session",
    "done_test_blocks",
    "export_policy_bytes",
    "export_tables",
    "import_policy_bytes",
    "pick_study",
    "run_studies",
    "store_label",
    "study_protocol",
    "subject_position",
    "tlx_due",
    "withdraw_subject",
    "write_study_report",
]
