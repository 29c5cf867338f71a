"""`tahsc store backup / verify / restore` and `tahsc study status`: wiring only; the backups and
checks are `subjects.backup` and `subjects.check`, the status table `study.app_data.study_status`.
Registered by `study.study_cmds.register` (docs/store.md)."""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from tahsc.study.cli_groups import command_group


def register(sub: argparse._SubParsersAction) -> None:
    store = sub.add_parser("store", help="the study store: backups, checks, restoring a backup",
                           description="Backups of a data directory's study store (SQLite's "
                                       "online backup: safe while a session runs), a thorough "
                                       "check of a store or a backup, and restoring one. "
                                       "docs/store.md explains recovery.")
    ssub = store.add_subparsers(dest="store_command", required=True)
    backup = ssub.add_parser("backup", help="back up the store now (safe while a session runs)")
    backup.add_argument("--data", required=True, help="the study's data directory")
    backup.add_argument("--to", default=None,
                        help="the backup file to write (default: <data>/backups/study-<UTC time>-manual.sqlite)")
    backup.set_defaults(func=_cmd_backup)
    verify = ssub.add_parser("verify", help="check a store or a backup file thoroughly (reads only)")
    where = verify.add_mutually_exclusive_group(required=True)
    where.add_argument("--data", help="the study's data directory")
    where.add_argument("--file", help="a backup file (or a study.sqlite)")
    verify.set_defaults(func=_cmd_verify)
    restore = ssub.add_parser("restore", help="restore a backup into a data directory",
                              description="Verifies the backup, moves the data directory's store "
                                          "(if any) aside into replaced-<UTC time>/ (never "
                                          "deleted), writes the backup's database and puts back "
                                          "its policy, checkpoint and demonstration files. Stop "
                                          "the app and every running `tahsc study` first.")
    restore.add_argument("--from", dest="source", required=True, help="the backup file")
    restore.add_argument("--data", required=True, help="the data directory to restore into")
    restore.set_defaults(func=_cmd_restore)

    status = command_group(sub, "study").add_parser(
        "status", help="where each subject of a study is: plan position, last episode, consent, policy",
        description="Reads the store only (opened read-only: an archived study on a read-only "
                    "medium works).")
    status.add_argument("--data", required=True, help="the study's data directory")
    status.add_argument("--study", default=None, help="which study, when the data directory holds several")
    status.set_defaults(func=_cmd_status)


def _cmd_backup(args: argparse.Namespace) -> int:
    from tahsc.subjects.backup import backup_store

    info = backup_store(args.data, args.to)
    print(f"backup: {info.path} ({info.size_bytes / 1e6:.1f} MB, {info.episodes} episodes, "
          f"{info.files} files, {info.seconds:.1f} s); check it with "
          f"`tahsc store verify --file {info.path}`")
    if info.missing:
        print(f"not in the backup (gone or changed while it ran; take another): "
              f"{', '.join(info.missing)}")
        return 1
    return 0


def _cmd_verify(args: argparse.Namespace) -> int:
    from tahsc.subjects.backup import verify

    report = verify(args.data if args.data is not None else Path(args.file))
    what = "backup" if report.is_backup else "store"
    counts = ", ".join(f"{n} {k}" for k, n in report.counts.items())
    if report.ok:
        print(f"{what} {report.path}: ok (schema {report.schema_version}; {counts}; "
              f"{report.files_checked} files match their checksums)")
        return 0
    print(f"{what} {report.path}: {len(report.problems)} problem(s):")
    for line in report.problems:
        print(f"  - {line}")
    print("restore the newest backup that verifies (`tahsc store restore`); docs/store.md")
    return 1


def _cmd_restore(args: argparse.Namespace) -> int:
    from tahsc.subjects.backup import restore_backup

    done = restore_backup(args.source, args.data)
    if done["moved_aside"] is not None:
        print(f"the store that was in {args.data} is kept in {done['moved_aside']}")
    print(f"restored {args.source} into {done['db']} ({len(done['files_written'])} files put back)")
    return 0


def _cmd_status(args: argparse.Namespace) -> int:
    import pandas as pd

    from tahsc.study.app_data import study_status
    from tahsc.subjects import Store

    with Store.open(args.data, read_only=True) as store:
        studies = [s["name"] for s in store.list_studies()]
        study = pick_study(args.data, studies, args.study)
        table = study_status(store, study)
        withdrawn = len(store.list_withdrawals(study))
    print(f"study {study} in {args.data}: {len(table)} subject{'s' if len(table) != 1 else ''}"
          + (f", {withdrawn} withdrew" if withdrawn else ""))
    with pd.option_context("display.max_colwidth", 80, "display.width", 250):
        print(table.to_string(index=False) if len(table) else "no subject registered yet")
    return 0


def pick_study(data: str, studies: list[str], study: str | None) -> str:
    """The study a read-only command works on: the one named, or the only one."""
    if not studies:
        raise ValueError(f"{data} holds a study store with no study in it; nothing to read")
    if study is None:
        if len(studies) > 1:
            raise ValueError(f"{data} holds several studies ({', '.join(studies)}): choose one "
                             "with --study")
        return studies[0]
    if study not in studies:
        raise ValueError(f"{data} has no study {study!r} (it has {', '.join(studies)})")
    return study


@contextmanager
def open_for_reading(data: str | Path, store: Any = None) -> Iterator[Any]:
    """The store of `data` for a command that only reads: `store` when the caller has it open
    already (the app: one store per process, never a second, read-only connection beside a
    writing one), else opened read-only (checked; nothing created) and closed after."""
    if store is not None:
        yield store
        return
    from tahsc.subjects import Store

    with Store.open(data, read_only=True) as opened:
        yield opened
