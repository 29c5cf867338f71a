"""The check a SQLite store passes before anything reads it, and how it is opened read-only.

Opening a store (`Store.open`) first looks at the file itself: SQLite's 100-byte header (is it a
SQLite database at all; is the file as long as the header says, else it was truncated), then
SQLite's `PRAGMA quick_check` (every page and b-tree readable and in order). A damaged file is
refused with `StoreDamagedError`: one paragraph naming the file, what is wrong, and what to do
(restore the newest backup, or salvage what is readable). Nothing is written to a damaged file.

Read-only opening (`Store.open(dir, read_only=True)`, for the commands that only read) uses
SQLite's `mode=ro`; on a read-only medium (an archived study) with no write-ahead log left
behind, `immutable=1`, since SQLite cannot create its shared-memory file there. See docs/store.md.
"""

from __future__ import annotations

import os
import sqlite3
import time
from pathlib import Path
from urllib.parse import quote

from .errors import StoreDamagedError, StoreError

BACKUP_DIR = "backups"
"""Where a data dir keeps its backups (`<data_dir>/backups/`), automatic and by hand."""
SQLITE_MAGIC = b"SQLite format 3\x00"


def wal_file(db: Path) -> Path:
    """SQLite's write-ahead log next to `db` (holds commits not yet copied into the file)."""
    return db.with_name(db.name + "-wal")


def medium_read_only(folder: Path) -> bool:
    """True if nothing can be written in `folder` (a read-only mount, or no write permission)."""
    try:
        if os.statvfs(folder).f_flag & os.ST_RDONLY:
            return True
    except (OSError, AttributeError):
        pass
    return not os.access(folder, os.W_OK)


def shm_file(db: Path) -> Path:
    """SQLite's shared-memory index next to `db`: present while a connection has it open."""
    return db.with_name(db.name + "-shm")


def sqlite_uri(db: Path) -> str:
    """The SQLite URI that opens `db` read-only: `mode=ro`, plus `immutable=1` when the medium is
    read-only and no write-ahead log holds commits (then nobody can be writing to it)."""
    uri = f"file:{quote(str(db.resolve()))}?mode=ro"
    wal = wal_file(db)
    if medium_read_only(db.parent) and not (wal.exists() and wal.stat().st_size > 0):
        uri += "&immutable=1"
    return uri


def list_backups(data_dir: Path) -> list[Path]:
    """The backups in `<data_dir>/backups/`, newest last (their names sort by time)."""
    folder = Path(data_dir) / BACKUP_DIR
    return sorted(folder.glob("study-*.sqlite")) if folder.is_dir() else []


def damaged_message(db: Path, problem: str) -> str:
    """The one paragraph a damaged store is refused with: the file, the problem, what to do."""
    data_dir = db.parent
    backups = list_backups(data_dir)
    restore = (
        f"restore the newest backup, {backups[-1]} (copy it over {db.name} after moving "
        "the damaged file aside; keep the damaged file, do not delete it)"
        if backups
        else f"restore the newest backup you have of {db.name} (there is none in "
        f"{data_dir / BACKUP_DIR}); move the damaged file aside first and keep it"
    )
    return (
        f"The study store {db} is damaged: {problem}. Nothing was read from it or written to "
        f"it. To go on: {restore}, then check it with `tahsc store verify --data {data_dir}`. "
        f"To salvage what is still readable, SQLite's own shell copies it into a new file: "
        f"`sqlite3 {db} .recover | sqlite3 salvaged.sqlite` (then verify the new file the same "
        "way). docs/store.md says more."
    )


def _header_problem(db: Path) -> str | None:
    size = db.stat().st_size
    if size == 0:
        return None  # an empty file: SQLite treats it as a new database
    with open(db, "rb") as f:
        head = f.read(100)
    if len(head) < 100 or head[:16] != SQLITE_MAGIC:
        return (
            "its first bytes are not a SQLite database header (the file was overwritten, "
            "zeroed, or is another kind of file)"
        )
    page_size = int.from_bytes(head[16:18], "big")
    page_size = 65536 if page_size == 1 else page_size
    if page_size < 512 or page_size & (page_size - 1):
        return f"its header names an impossible page size ({page_size} bytes): the header is damaged"
    pages = int.from_bytes(head[28:32], "big")
    header_valid = head[24:28] == head[92:96]  # SQLite's rule for trusting the page count
    wal = wal_file(db)
    live_wal = wal.exists() and wal.stat().st_size > 0  # a checkpoint may be extending the file
    if header_valid and pages and size < pages * page_size and not live_wal:
        return (
            f"it is shorter than its header says ({size} of {pages * page_size} bytes): the "
            "file was cut off (a full disk, an interrupted copy)"
        )
    return None


CHECK_ATTEMPTS = 5
"""Reads of a store's check that may meet a transient SQLite error before it is reported."""


def _quick_check(uri: str) -> tuple[str | None, str | None]:
    """(damage found, transient error) of SQLite's quick check through `uri`."""
    try:
        conn = sqlite3.connect(uri, uri=True, timeout=10.0)
    except sqlite3.Error as e:
        return (None, str(e)) if not is_corruption(str(e)) else (f"SQLite cannot open it ({e})", None)
    try:
        rows = [r[0] for r in conn.execute("PRAGMA quick_check(5)").fetchall()]
    except sqlite3.DatabaseError as e:
        if is_corruption(str(e)):
            return f"SQLite cannot read it ({e})", None
        return None, str(e)
    finally:
        conn.close()
    if rows != ["ok"]:
        lines = [ln.strip() for r in rows for ln in str(r).splitlines() if ln.strip() and not ln.startswith("***")]
        return (f"SQLite's consistency check found damaged pages (the first: {lines[0] if lines else rows[0]})"), None
    return None, None


def check_sqlite_file(db: Path) -> None:
    """Refuse a damaged SQLite store file with `StoreDamagedError` (see the module docstring).
    Reads only; creates nothing next to a file it refuses."""
    db = Path(db)
    problem = _header_problem(db)
    if problem is None and db.stat().st_size > 0:
        wal = wal_file(db)
        uri = sqlite_uri(db)
        if not wal.exists() and not shm_file(db).exists() and "immutable" not in uri:
            # No log and no shared memory: no connection has the store open, every commit is in
            # the file, so it is read as it is, and SQLite does not leave a log and shared-memory
            # file behind next to a file that may be refused. While any connection has it open
            # (a session writing, in this process or another), the file may change under the
            # check, so it is read as a normal reader does.
            uri += "&immutable=1"
        for attempt in range(CHECK_ATTEMPTS):
            problem, transient = _quick_check(uri)
            if transient is None:
                break
            # a reader beside a writing session can meet SQLite's shared-memory index mid-update
            # ("disk I/O error", a lock): not damage; read again
            time.sleep(0.05 * (attempt + 1))
        else:
            raise StoreError(
                f"The study store {db} could not be read just now ({transient}); nothing was read "
                "from it or written to it. This happens while a session writes to it heavily: try "
                f"again, and if it persists, check it with `tahsc store verify --data {db.parent}`."
            )
    if problem is not None:
        raise StoreDamagedError(damaged_message(db, problem), path=str(db), problem=problem)


CORRUPTION_SIGNS = ("malformed", "not a database", "file is encrypted", "database corrupt", "could not decode")
"""Words of SQLite's errors that mean the file is damaged (not a constraint or a lock)."""


def is_corruption(message: str) -> bool:
    return any(sign in message.lower() for sign in CORRUPTION_SIGNS)


__all__ = [
    "BACKUP_DIR",
    "check_sqlite_file",
    "damaged_message",
    "is_corruption",
    "list_backups",
    "medium_read_only",
    "shm_file",
    "sqlite_uri",
    "wal_file",
]
