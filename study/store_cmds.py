"""`tahsc store backup / verify / restore` and `tahsc study status`: argument parsing and printing
only; the backups and checks are `subjects.backup` and `subjects.check`, the status table
`study.app_data.study_status` over `study.services`. Registered by `study.study_cmds.register`
(docs/store.md). Backups, verify and restore work on the SQLite file of a data directory; a
store on PostgreSQL is backed up with the server's own tools (docs/store.md, "PostgreSQL")."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from tahsc.study.cli_groups import command_group, db_option

DB_URL_ENV = "TAHSC_DB_URL"  # tahsc.subjects.DB_URL_ENV, named here so `--help` stays fast


def register(sub: argparse._SubParsersAction) -> None:
    store = sub.add_parser(
        "store",
        help="the study store: backups, checks, restoring a backup",
        description="Backups of a data directory's study store (SQLite's "
        "online backup: safe while a session runs), a thorough "
        "check of a store or a backup, and restoring one. "
        "docs/store.md explains recovery.",
    )
    ssub = store.add_subparsers(dest="store_command", required=True)
    backup = ssub.add_parser("backup", help="back up the store now (safe while a session runs)")
    backup.add_argument("--data", required=True, help="the study's data directory")
    backup.add_argument(
        "--to", default=None, help="the backup file to write (default: <data>/backups/study-<UTC time>-manual.sqlite)"
    )
    db_option(backup)
    backup.set_defaults(func=_cmd_backup)
    verify = ssub.add_parser("verify", help="check a store or a backup file thoroughly (reads only)")
    where = verify.add_mutually_exclusive_group(required=True)
    where.add_argument("--data", help="the study's data directory")
    where.add_argument("--file", help="a backup file (or a study.sqlite)")
    verify.set_defaults(func=_cmd_verify)
    restore = ssub.add_parser(
        "restore",
        help="restore a backup into a data directory",
        description="Verifies the backup, moves the data directory's store "
        "(if any) aside into replaced-<UTC time>/ (never "
        "deleted), writes the backup's database and puts back "
        "its policy, checkpoint and demonstration files. Stop "
        "the app and every running `tahsc study` first.",
    )
    restore.add_argument("--from", dest="source", required=True, help="the backup file")
    restore.add_argument("--data", required=True, help="the data directory to restore into")
    restore.set_defaults(func=_cmd_restore)

    status = command_group(sub, "study").add_parser(
        "status",
        help="where each subject of a study is: plan position, last episode, consent, policy",
        description="Reads the store only (opened read-only: an archived study on a read-only medium works).",
    )
    status.add_argument("--data", required=True, help="the study's data directory")
    status.add_argument("--study", default=None, help="which study, when the data directory holds several")
    db_option(status)
    status.set_defaults(func=_cmd_status)


def _sqlite_only(args: argparse.Namespace, what: str) -> None:
    """Refuse a backup command when the study's rows are on a database server."""
    url = (getattr(args, "db", None) or os.environ.get(DB_URL_ENV) or "").strip()
    if url and not url.startswith("sqlite"):
        raise ValueError(
            f"`tahsc store {what}` copies the SQLite file of a data directory; this "
            f"study's rows are in the database --db / ${DB_URL_ENV} names. Back "
            "it up with the server's tools (pg_dump -Fc, or pg_basebackup with WAL "
            "archiving) and copy the data directory's files too: docs/store.md, "
            '"PostgreSQL"'
        )


def _cmd_backup(args: argparse.Namespace) -> int:
    _sqlite_only(args, "backup")
    from tahsc.subjects.backup import backup_store  # deferred: the store's stack is seconds (--help)

    info = backup_store(args.data, args.to)
    print(
        f"backup: {info.path} ({info.size_bytes / 1e6:.1f} MB, {info.episodes} episodes, "
        f"{info.files} files, {info.seconds:.1f} s); check it with "
        f"`tahsc store verify --file {info.path}`"
    )
    if info.missing:
        print(f"not in the backup (gone or changed while it ran; take another): {', '.join(info.missing)}")
        return 1
    return 0


def _cmd_verify(args: argparse.Namespace) -> int:
    from tahsc.subjects.backup import verify  # deferred: the store's stack is seconds (--help)

    report = verify(args.data if args.data is not None else Path(args.file))
    what = "backup" if report.is_backup else "store"
    counts = ", ".join(f"{n} {k}" for k, n in report.counts.items())
    if report.ok:
        print(
            f"{what} {report.path}: ok (schema {report.schema_version}; {counts}; "
            f"{report.files_checked} files match their checksums)"
        )
        return 0
    print(f"{what} {report.path}: {len(report.problems)} problem(s):")
    for line in report.problems:
        print(f"  - {line}")
    print("restore the newest backup that verifies (`tahsc store restore`); docs/store.md")
    return 1


def _cmd_restore(args: argparse.Namespace) -> int:
    from tahsc.subjects.backup import restore_backup  # deferred: the store's stack (--help)

    done = restore_backup(args.source, args.data)
    written = done["files_written"]
    assert isinstance(written, list)  # restore_backup's "files_written": the files it put back
    if done["moved_aside"] is not None:
        print(f"the store that was in {args.data} is kept in {done['moved_aside']}")
    print(f"restored {args.source} into {done['db']} ({len(written)} files put back)")
    return 0


def _cmd_status(args: argparse.Namespace) -> int:
    from tahsc.study import services  # deferred: imports torch (the protocol's settings)
    from tahsc.study.app_data import study_status

    with services.open_study_store(args.data, args.db, read_only=True) as store:
        study = services.pick_study(store, args.study)
        table = study_status(store, study)
        withdrawn = len(store.list_withdrawals(study))
    print(
        f"study {study} in {args.data}: {len(table)} subject{'s' if len(table) != 1 else ''}"
        + (f", {withdrawn} withdrew" if withdrawn else "")
    )
    print(table.to_string(index=False, max_colwidth=80) if len(table) else "no subject registered yet")
    return 0
