"""Backups of a SQLite store, their rotation, restoring one, and verifying a store or a backup.

A backup is one SQLite file: the store's tables as SQLite's online backup API copies them (one
step, under one read transaction: a consistent snapshot even while a session writes, and the
writer is not held up, the store being in WAL mode), plus a table `backup_files` holding the
bytes of every policy and checkpoint file the snapshot names (they live next to the database,
and a checkpoint file is replaced as a session goes on), so a backup restores on its own.

    info = backup_store("runs/pilot")                       # runs/pilot/backups/study-...-manual.sqlite
    backup_store("runs/pilot", automatic=True)              # the end of a block: rotated, AUTO_KEEP kept
    verify("runs/pilot/backups/study-...-manual.sqlite").ok
    restore_backup("runs/pilot/backups/study-...-manual.sqlite", "runs/pilot-restored")

PostgreSQL has its own tools for the same (docs/store.md): `pg_dump` for a consistent logical
backup while sessions write, `pg_basebackup` (with WAL archiving) for point-in-time recovery.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sqlite3
import time
from collections.abc import Callable, Hashable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

from .base import DB_FILENAME, StoreBase
from .check import BACKUP_DIR, check_sqlite_file, damaged_message, list_backups, sqlite_uri, wal_file
from .errors import StoreDamagedError, StoreError, StoreMissingError
from .schema import SCHEMA_VERSION

AUTO_KEEP = 5
"""Automatic backups kept per data dir (the newest; backups taken by hand are never deleted)."""
ATTEMPTS = 3
"""Snapshots tried when a file the snapshot names is replaced before it is copied (a checkpoint
saved meanwhile); the last attempt is kept and says which files it lacks."""
FILES_TABLE = "backup_files"
"""The table of a backup that holds the policy and checkpoint files its rows name."""
PLAN_GLOB = "simulated-study-*.json"
"""The plan files of simulated studies (`protocol.study.plan_file`), copied into a backup too."""
COUNTED = ("studies", "subjects", "sessions", "episodes", "samples", "questionnaires", "policies", "checkpoints")


@dataclass(frozen=True)
class BackupInfo:
    """One backup just taken."""

    path: Path
    """The backup file."""
    taken_at: datetime
    """When the snapshot was taken (UTC)."""
    size_bytes: int
    """Its size on disk."""
    episodes: int
    """Episodes in the snapshot."""
    files: int
    """Policy and checkpoint files copied into it."""
    missing: tuple[str, ...]
    """Files the snapshot names that could not be copied (gone or changed meanwhile)."""
    seconds: float
    """How long the backup took (snapshot, files, check)."""
    removed: tuple[Path, ...] = ()
    """Older automatic backups the rotation deleted."""


@dataclass(frozen=True)
class VerifyReport:
    """What `verify` found in a store or a backup file."""

    path: Path
    """The database file checked."""
    is_backup: bool
    """A backup file (it carries its policy and checkpoint files) rather than a live store."""
    schema_version: int | None
    """The schema version it records (None if unreadable)."""
    counts: Mapping[str, int] = field(default_factory=dict)
    """Rows per table (`COUNTED`)."""
    files_checked: int = 0
    """Policy and checkpoint files whose sha256 was checked."""
    problems: tuple[str, ...] = ()
    """Everything wrong, in plain words; empty when the store is sound."""

    @property
    def ok(self) -> bool:
        return not self.problems


def _stamp(now: datetime) -> str:
    return now.astimezone(UTC).strftime("%Y%m%dT%H%M%S%fZ")


def _db_of(data_dir: Path) -> Path:
    db = Path(data_dir) / DB_FILENAME
    if not db.is_file():
        raise StoreMissingError(
            f"{data_dir} holds no study store ({DB_FILENAME}); nothing was "
            "backed up. Point --data at a study's data directory."
        )
    return db


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _referenced_files(conn: sqlite3.Connection) -> list[tuple[str, str | None]]:
    """(path relative to the data dir, recorded sha256 or None) of every file the rows name:
    policies, checkpoints, the demonstrations a session's engine state names (with their
    sha256), and the episodes' first camera frames (no sha256 recorded: their bytes as read)."""
    rows = {
        (str(p), str(h))
        for p, h in conn.execute("SELECT path, sha256 FROM policies UNION SELECT path, sha256 FROM checkpoints")
    }
    for (state,) in conn.execute("SELECT engine_state FROM sessions"):
        try:
            demos = json.loads(state).get("demos") if state else None
        except (ValueError, AttributeError):
            demos = None
        if isinstance(demos, dict) and demos.get("path") and demos.get("sha256"):
            rows.add((str(demos["path"]), str(demos["sha256"])))
    frames = {
        (str(p), None)
        for (p,) in conn.execute("SELECT DISTINCT first_frame_path FROM episodes WHERE first_frame_path IS NOT NULL")
    }
    return sorted(rows | frames, key=lambda r: r[0])


def backup_store(
    data_dir: str | os.PathLike[str],
    to: str | os.PathLike[str] | None = None,
    *,
    automatic: bool = False,
    keep: int = AUTO_KEEP,
    now: datetime | None = None,
    store: StoreBase | None = None,
) -> BackupInfo:
    """Back up the store in `data_dir` to `to` (default `<data_dir>/backups/study-<UTC
    time>-manual.sqlite`, or `-auto` with `automatic`, after which only the newest `keep`
    automatic backups stay). A damaged store is refused (StoreDamagedError) before anything is
    written, so a good backup is never rotated out by a bad one. The backup is written beside
    its final name and renamed into place once SQLite's integrity check passed on it.

    `store`: the `subjects.Store` this process already has open on `data_dir` (the app's): the
    snapshot and the check are read through its own connection, not a second, read-only one
    (mixing read-only and read-write connections to one WAL file in one process gave SQLite
    "disk I/O error"s in the app)."""
    data_dir = Path(data_dir)
    db = _db_of(data_dir)
    if keep < 1:
        raise ValueError(f"keep must be at least 1 automatic backup, got {keep}")
    if store is None:
        check_sqlite_file(db)
    t0 = time.perf_counter()
    now = now or datetime.now(UTC)
    kind = "auto" if automatic else "manual"
    target = Path(to) if to is not None else data_dir / BACKUP_DIR / f"study-{_stamp(now)}-{kind}.sqlite"
    if target.exists() and target.is_dir():
        raise ValueError(f"--to {target} is a directory; name the backup file to write")
    if target.resolve() in (db.resolve(), wal_file(db).resolve()):
        raise ValueError(f"--to {target} is the store itself; name another file")
    target.parent.mkdir(parents=True, exist_ok=True)
    part = target.with_name(target.name + ".part")
    part.unlink(missing_ok=True)
    for attempt in range(ATTEMPTS):  # a file replaced between snapshot and copy: snapshot again
        part.unlink(missing_ok=True)
        try:
            episodes, copied, missing = _snapshot(db, data_dir, part, store)
        except sqlite3.OperationalError as e:
            # "disk I/O error": a read-only reader of a WAL store that a session is writing in
            # the same process can meet the shared-memory index mid-update (seen in long
            # simulated studies under load); the next attempt reads a settled index
            part.unlink(missing_ok=True)
            if "disk i/o" not in str(e).lower() or attempt == ATTEMPTS - 1:
                raise
            time.sleep(0.05 * (attempt + 1))
            continue
        except BaseException:
            part.unlink(missing_ok=True)
            raise
        if not missing:
            break
    _fsync(part)
    os.replace(part, target)
    removed = rotate_backups(data_dir, keep) if automatic and to is None else []
    return BackupInfo(
        path=target,
        taken_at=now,
        size_bytes=target.stat().st_size,
        episodes=episodes,
        files=copied,
        missing=tuple(missing),
        seconds=time.perf_counter() - t0,
        removed=tuple(removed),
    )


def _snapshot(db: Path, data_dir: Path, part: Path, store: StoreBase | None = None) -> tuple[int, int, list[str]]:
    """Write the backup to `part`: the snapshot, then the files it names. Returns (episodes,
    files copied, files missing or changed since the snapshot)."""
    pooled = None if store is None else store.engine.raw_connection()
    if pooled is None:
        src = sqlite3.connect(sqlite_uri(db), uri=True, timeout=30.0)
    elif isinstance(pooled.driver_connection, sqlite3.Connection):
        src = pooled.driver_connection
    else:  # a store on another database (PostgreSQL has its own tools: docs/store.md)
        pooled.close()
        raise StoreError(
            f"the store open on {data_dir} is not a SQLite file; a backup copies a SQLite store "
            "(for PostgreSQL use pg_dump, docs/store.md)"
        )
    try:
        if pooled is not None:  # the check on open, on the store's own connection
            result = [r[0] for r in src.execute("PRAGMA quick_check(5)").fetchall()]
            if result != ["ok"]:
                problem = f"SQLite's consistency check found damaged pages ({result[0]})"
                raise StoreDamagedError(damaged_message(db, problem), path=str(db), problem=problem)
        dst = sqlite3.connect(part)
        try:
            src.backup(dst)  # one step: one read transaction, a consistent snapshot
        finally:
            if pooled is None:
                src.close()
            else:
                pooled.close()  # back to the store's pool
        try:
            dst.isolation_level = None
            dst.execute("PRAGMA journal_mode = DELETE")  # one self-contained file
            have = {r[0] for r in dst.execute("SELECT name FROM sqlite_master WHERE type='table'")}
            lacking = sorted((set(COUNTED) | {"schema_version"}) - have)
            if lacking:
                raise StoreError(
                    f"{db} is not a complete study store (it lacks the tables "
                    f"{', '.join(lacking)}); nothing was backed up"
                )
            files = _referenced_files(dst) + [
                (p.name, None) for p in sorted(data_dir.glob(PLAN_GLOB))
            ]  # simulated studies' plans
            episodes = int(dst.execute("SELECT count(*) FROM episodes").fetchone()[0])
            dst.execute(
                f"CREATE TABLE {FILES_TABLE} (path TEXT PRIMARY KEY, sha256 TEXT NOT NULL, "
                "size_bytes INTEGER NOT NULL, data BLOB NOT NULL)"
            )
            missing, copied = [], 0
            dst.execute("BEGIN")
            for rel, digest in files:
                try:
                    data = (data_dir / rel).read_bytes()
                except OSError:
                    missing.append(rel)
                    continue
                actual = hashlib.sha256(data).hexdigest()
                if digest is not None and actual != digest:
                    missing.append(rel)
                    continue
                dst.execute(f"INSERT INTO {FILES_TABLE} VALUES (?, ?, ?, ?)", (rel, actual, len(data), data))
                copied += 1
            dst.execute("COMMIT")
            result = dst.execute("PRAGMA integrity_check").fetchone()[0]
            if result != "ok":
                raise StoreError(
                    f"the backup written to {part} failed SQLite's integrity check "
                    f"({result}); it was not kept. Check the disk it is on."
                )
        finally:
            dst.close()
    except sqlite3.DatabaseError as e:
        raise StoreError(f"the backup of {db} failed ({e}); nothing was kept") from None
    return episodes, copied, missing


def rotate_backups(data_dir: str | os.PathLike[str], keep: int = AUTO_KEEP) -> list[Path]:
    """Delete all but the newest `keep` automatic backups of `data_dir`; returns those deleted.
    Backups taken by hand (`-manual`) are never deleted."""
    auto = [p for p in list_backups(Path(data_dir)) if p.name.endswith("-auto.sqlite")]
    doomed = auto[:-keep] if keep > 0 else auto
    for path in doomed:
        path.unlink(missing_ok=True)
    return doomed


class BlockBackups:
    """Automatic backups at the end of every block of a run: call `episode(block_key)` after
    each recorded episode with the key of its block (e.g. subject, stage, block); when the key
    changes, the block before has ended and a backup is taken (rotated, `keep` kept). `end()`
    takes one more when the run stops. A failed backup is reported with `warn` and never stops
    the run (the next block end tries again)."""

    def __init__(
        self,
        data_dir: str | os.PathLike[str],
        *,
        keep: int = AUTO_KEEP,
        warn: Callable[[str], None] | None = None,
        store: StoreBase | None = None,
    ) -> None:
        """store: the store of `data_dir` this process writes through (`backup_store(store=)`):
        the snapshots are read on its own connection, not on a second, read-only one."""
        self.data_dir, self.keep, self.store = Path(data_dir), keep, store
        self.warn = warn or (lambda message: None)
        self.taken: list[BackupInfo] = []
        """The backups taken so far."""
        self._key: Hashable = None
        self._since = 0  # episodes recorded since the last backup

    def episode(self, block_key: Hashable) -> BackupInfo | None:
        ended = self._key is not None and block_key != self._key
        self._key = block_key
        self._since += 1
        return self._take() if ended else None

    def end(self) -> BackupInfo | None:
        return self._take() if self._since else None

    def _take(self) -> BackupInfo | None:
        try:
            info = backup_store(self.data_dir, automatic=True, keep=self.keep, store=self.store)
        except (StoreError, OSError, sqlite3.Error) as e:
            self.warn(
                f"the automatic backup of {self.data_dir} failed ({e}); the study goes on, "
                "and the next block's end tries again"
            )
            return None
        self._since = 0
        self.taken.append(info)
        if info.missing:
            self.warn(
                f"the automatic backup {info.path} lacks files that changed while it ran: {', '.join(info.missing)}"
            )
        return info


def _is_backup(conn: sqlite3.Connection) -> bool:
    return (
        conn.execute("SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = ?", (FILES_TABLE,)).fetchone()
        is not None
    )


def verify(path: str | os.PathLike[str]) -> VerifyReport:
    """Check a store (its data dir, or its `study.sqlite`) or a backup file thoroughly: the file
    (header, `PRAGMA quick_check`), SQLite's full `integrity_check` and `foreign_key_check`, the
    schema version, and every policy and checkpoint file against its sha256 (on disk for a
    store, inside the file for a backup). Reads only."""
    path = Path(path)
    db = _db_of(path) if path.is_dir() else path
    if not db.is_file():
        raise StoreMissingError(f"{db} does not exist; nothing to verify")
    check_sqlite_file(db)  # a damaged file: StoreDamagedError, its paragraph says what to do
    problems: list[str] = []
    conn = sqlite3.connect(sqlite_uri(db), uri=True, timeout=30.0)
    try:
        integrity = [r[0] for r in conn.execute("PRAGMA integrity_check(20)").fetchall()]
        if integrity != ["ok"]:
            problems += [f"SQLite's integrity check: {line}" for line in integrity]
        fk = conn.execute("PRAGMA foreign_key_check").fetchall()
        if fk:
            problems.append(
                f"{len(fk)} row(s) point at rows that do not exist (the first in table {fk[0][0]}, row {fk[0][1]})"
            )
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        version = None
        if "schema_version" not in tables:
            problems.append("it has no schema_version table: it is not a TAHSC study store")
        else:
            version = conn.execute("SELECT max(version) FROM schema_version").fetchone()[0]
            if version is None or version > SCHEMA_VERSION:
                problems.append(
                    f"its schema version {version} is not one this tahsc (schema {SCHEMA_VERSION}) can read"
                )
        counts = {
            name: int(conn.execute(f"SELECT count(*) FROM {name}").fetchone()[0]) for name in COUNTED if name in tables
        }
        backup = _is_backup(conn)
        checked = 0
        if {"policies", "checkpoints"} <= tables:
            for rel, digest in _referenced_files(conn):
                if backup:
                    row = conn.execute(f"SELECT data, sha256 FROM {FILES_TABLE} WHERE path = ?", (rel,)).fetchone()
                    data = None if row is None else bytes(row[0])
                    digest = digest or (None if row is None else row[1])
                    where = "in the backup"
                else:
                    try:
                        data = (db.parent / rel).read_bytes()
                    except OSError:
                        data = None
                    where = f"in {db.parent}"
                if data is None:
                    problems.append(f"file {rel} is missing {where}")
                elif digest is not None and hashlib.sha256(data).hexdigest() != digest:
                    problems.append(f"file {rel} {where} does not match its recorded sha256 (modified or corrupted)")
                checked += 1
    except sqlite3.DatabaseError as e:
        problems.append(f"SQLite could not read it ({e})")
        counts, version, backup, checked = {}, None, False, 0
    finally:
        conn.close()
    return VerifyReport(
        path=db,
        is_backup=backup,
        schema_version=version,
        counts=counts,
        files_checked=checked,
        problems=tuple(problems),
    )


def restore_backup(
    backup: str | os.PathLike[str], data_dir: str | os.PathLike[str], *, now: datetime | None = None
) -> dict[str, object]:
    """Restore `backup` into `data_dir`: verified first (a backup with problems is refused), the
    store there (if any) moved aside into `<data_dir>/replaced-<UTC time>/` (never deleted),
    then the database written and the backup's policy and checkpoint files put back where a file
    is missing or differs. Returns {"db", "moved_aside", "files_written"}. No session may be
    running on the data dir meanwhile (stop the app and every `tahsc study` first)."""
    backup, data_dir = Path(backup), Path(data_dir)
    report = verify(backup)
    if not report.is_backup:
        raise ValueError(
            f"{backup} is not a backup made by `tahsc store backup` (it carries no "
            "policy and checkpoint files); nothing was changed"
        )
    if not report.ok:
        raise StoreError(
            f"the backup {backup} has problems, so it was not restored (nothing was "
            "changed): " + "; ".join(report.problems) + ". Try an older backup."
        )
    data_dir.mkdir(parents=True, exist_ok=True)
    db = data_dir / DB_FILENAME
    moved = None
    if db.exists() or wal_file(db).exists():
        moved = data_dir / f"replaced-{_stamp(now or datetime.now(UTC))}"
        moved.mkdir()
        for p in (db, wal_file(db), db.with_name(db.name + "-shm")):
            if p.exists():
                shutil.move(str(p), moved / p.name)
    part = db.with_name(db.name + ".part")
    part.unlink(missing_ok=True)
    written = []
    src = sqlite3.connect(sqlite_uri(backup), uri=True)
    try:
        dst = sqlite3.connect(part)
        try:
            src.backup(dst)
            dst.isolation_level = None
            files = dst.execute(f"SELECT path, sha256, data FROM {FILES_TABLE}").fetchall()
            dst.execute(f"DROP TABLE {FILES_TABLE}")
            dst.execute("VACUUM")
            dst.execute("PRAGMA journal_mode = WAL")
        finally:
            dst.close()
    finally:
        src.close()
    for rel, digest, data in files:
        target = data_dir / rel
        if target.is_file() and hashlib.sha256(target.read_bytes()).hexdigest() == digest:
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(target.name + ".part")
        tmp.write_bytes(bytes(data))
        os.replace(tmp, target)
        written.append(rel)
    _fsync(part)
    os.replace(part, db)
    return {"db": db, "moved_aside": moved, "files_written": written}


__all__ = [
    "AUTO_KEEP",
    "BackupInfo",
    "BlockBackups",
    "VerifyReport",
    "backup_store",
    "list_backups",
    "restore_backup",
    "rotate_backups",
    "verify",
]
