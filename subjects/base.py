"""What every part of the store shares: where the database and the files live, the engine, the
schema check on open, transactions, and looking up a subject by its code."""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Self

from sqlalchemy import Connection, func, insert, inspect, select
from sqlalchemy.engine import make_url
from sqlalchemy.exc import DBAPIError, OperationalError

from tahsc.files import code_version

from . import schema as t
from .check import check_sqlite_file, damaged_message, is_corruption, sqlite_uri
from .codes import validate_subject_code
from .db import AnyRow, make_engine
from .errors import NotFoundError, SchemaVersionError, StoreDamagedError, StoreError, StoreMissingError
from .records import study_name, utc_now

DB_FILENAME = "study.sqlite"


def _resolve(
    url_or_path: str | os.PathLike[str] | None,
    url: str | None,
    data_dir: str | os.PathLike[str] | None,
    read_only: bool = False,
) -> tuple[str, Path]:
    if url_or_path is not None and url is not None:
        raise ValueError("pass either url_or_path or url=, not both")
    if url is None and isinstance(url_or_path, str) and "://" in url_or_path:
        url, url_or_path = url_or_path, None
    if url is not None:
        parsed = make_url(url)
        if data_dir is not None:
            return url, Path(data_dir)
        if parsed.get_backend_name() == "sqlite" and parsed.database not in (None, "", ":memory:"):
            return url, Path(parsed.database).resolve().parent
        raise ValueError(
            f"Store(url={parsed.render_as_string(hide_password=True)!r}) needs data_dir= too: "
            "policy and checkpoint files live on disk next to the database"
        )
    if url_or_path is None:
        raise ValueError("Store needs a data dir (Store.open(data_dir)) or a database URL (url=...)")
    path = Path(url_or_path)
    if path.suffix.lower() in (".sqlite", ".sqlite3", ".db") and not path.is_dir():
        db_file, root = path, Path(data_dir) if data_dir is not None else path.parent
    else:
        root = path if data_dir is None else Path(data_dir)
        db_file = path / DB_FILENAME
    if not read_only:
        db_file.parent.mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{db_file.resolve()}", root


def sqlite_file(url: str) -> Path | None:
    """The database file of a SQLite URL (None for another database or an in-memory one)."""
    parsed = make_url(url)
    if parsed.get_backend_name() != "sqlite" or parsed.database in (None, "", ":memory:"):
        return None
    return Path(parsed.database)


def missing_store_message(data_dir: Path) -> str:
    if not data_dir.exists():
        return (
            f"the data directory {data_dir} does not exist; nothing was created. Point --data "
            "at a study's data directory."
        )
    if not data_dir.is_dir():
        return f"{data_dir} is a file, not a data directory; nothing was changed."
    return (
        f"{data_dir} holds no study store ({DB_FILENAME}); nothing was created. Point --data "
        "at a study's data directory (the one `tahsc study run --data` made)."
    )


class StoreBase:
    """Engine, data dir and transactions; the public methods live in `Store` and its mixins."""

    def __init__(
        self,
        url_or_path: str | os.PathLike[str] | None = None,
        *,
        url: str | None = None,
        data_dir: str | os.PathLike[str] | None = None,
        busy_timeout_s: float = 10.0,
        synchronous: str = "FULL",
        read_only: bool = False,
        check: bool = True,
    ) -> None:
        """Open (creating if empty) a study store.

        Args:
            url_or_path: a data dir (the database is `<dir>/study.sqlite`), a `.sqlite` file, or
                a SQLAlchemy URL.
            url: a SQLAlchemy URL, e.g. `postgresql+psycopg://lab@db.local/tahsc`.
            data_dir: where policy and checkpoint files go; required for a non-SQLite URL,
                defaults to the SQLite file's directory.
            busy_timeout_s: SQLite only: how long a writer waits for another's lock.
            synchronous: SQLite only: `FULL` (default; a commit survives a power cut) or
                `NORMAL` (survives a crash of the process, may lose the last commits on power loss).
            read_only: open for reading only (SQLite `mode=ro`; `immutable` on a read-only
                medium): never creates or changes anything; a missing store raises
                StoreMissingError.
            check: SQLite only: check the file before opening it (`subjects.check`: header and
                `PRAGMA quick_check`; a damaged file raises StoreDamagedError).
        """
        self.url, self.data_dir = _resolve(url_or_path, url, data_dir, read_only)
        self.read_only = read_only
        self.db_file = sqlite_file(self.url)
        """The SQLite database file (None on another database server)."""
        self._absent: set[str] = set()  # tables an older schema lacks (read-only opening only)
        engine_url = self.url
        if self.db_file is not None:
            if read_only and not self.db_file.is_file():
                raise StoreMissingError(missing_store_message(self.data_dir))
            if check and self.db_file.is_file():
                check_sqlite_file(self.db_file)
            if read_only:
                engine_url = f"sqlite:///{sqlite_uri(self.db_file)}&uri=true"
        if not read_only:
            self.data_dir.mkdir(parents=True, exist_ok=True)
        self.engine = make_engine(
            engine_url, busy_timeout_s=busy_timeout_s, synchronous=synchronous, read_only=read_only
        )
        self._writer = self.engine.execution_options(sqlite_begin="IMMEDIATE")
        try:
            self._check_schema()
        except BaseException:
            self.engine.dispose()
            raise

    @classmethod
    def open(cls, data_dir: str | os.PathLike[str], *, read_only: bool = False, **kwargs: Any) -> Self:
        """The SQLite store in `data_dir` (`<data_dir>/study.sqlite`), created if missing; with
        `read_only`, a missing one is an error (StoreMissingError) and nothing is created."""
        root = Path(data_dir)
        if read_only:
            if not (root / DB_FILENAME).is_file():
                raise StoreMissingError(missing_store_message(root))
        else:
            root.mkdir(parents=True, exist_ok=True)
        return cls(url=f"sqlite:///{(root / DB_FILENAME).resolve()}", data_dir=root, read_only=read_only, **kwargs)

    def close(self) -> None:
        self.engine.dispose()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        shown = make_url(self.url).render_as_string(hide_password=True)
        return f"{type(self).__name__}({shown!r}, data_dir={str(self.data_dir)!r})"

    @contextmanager
    def _write(self) -> Iterator[Connection]:
        """One write transaction (SQLite: BEGIN IMMEDIATE); commits on exit, rolls back on error."""
        if self.read_only:
            raise StoreError(
                f"the study store {self.db_file or self.data_dir} was opened "
                "read-only, for a command that only reads; nothing was written"
            )
        with self._plain_errors():
            with self._writer.begin() as conn:
                yield conn

    @contextmanager
    def _read(self) -> Iterator[Connection]:
        with self._plain_errors():
            with self.engine.connect() as conn:
                yield conn

    @contextmanager
    def _plain_errors(self) -> Iterator[None]:
        """SQLite's damage and access errors said plainly (StoreDamagedError, StoreError); every
        other error (a constraint, the caller's own) passes unchanged."""
        try:
            yield
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            # bytes changed inside a stored text or JSON value: the b-trees are intact (the
            # check on open passed), the value is not
            if self.db_file is None:
                raise
            problem = f"a value stored in it cannot be read ({e}): bytes inside the file were changed"
            raise StoreDamagedError(
                damaged_message(self.db_file, problem), path=str(self.db_file), problem=problem
            ) from None
        except DBAPIError as e:
            if self.db_file is None:
                raise
            message = " ".join(str(e.orig).split())  # one line, whatever SQLite quoted
            column = re.search(r"decode to UTF-8 column '(\w+)'", message)
            if column is not None:
                problem = (
                    f"a text stored in its column {column.group(1)!r} is no longer text: "
                    "bytes inside the file were changed"
                )
                raise StoreDamagedError(
                    damaged_message(self.db_file, problem), path=str(self.db_file), problem=problem
                ) from None
            message = message if len(message) <= 200 else message[:200] + "..."
            if is_corruption(message):
                problem = f"SQLite could not read it ({message})"
                raise StoreDamagedError(
                    damaged_message(self.db_file, problem), path=str(self.db_file), problem=problem
                ) from None
            if "unable to open" in message or "readonly database" in message:
                raise StoreError(
                    f"the study store {self.db_file} cannot be opened ({message}): check that "
                    f"{self.data_dir} is readable (and writable, for a command that records) and "
                    "that the disk is mounted"
                ) from None
            if isinstance(e, OperationalError):  # a lock held too long, a full disk, I/O
                raise StoreError(
                    f"the study store {self.db_file} could not be read or written ({message}); "
                    "nothing of this operation was kept. If another program holds it, wait for "
                    "it or stop it; if the disk is full or failing, free space or move the data "
                    "directory, then run `tahsc store verify`"
                ) from None
            raise

    def _check_schema(self) -> None:
        shown = make_url(self.url).render_as_string(hide_password=True)
        if self.db_file is not None:
            shown = str(self.db_file)
        with self._read() if self.read_only else self._write() as conn:
            names = set(inspect(conn).get_table_names())
            if not names and self.read_only:
                raise StoreMissingError(
                    f"{shown} is an empty database, not a study store; nothing was changed. "
                    "Point --data at a study's data directory."
                )
            if not names:
                t.metadata.create_all(conn)
                conn.execute(
                    insert(t.schema_version).values(
                        version=t.SCHEMA_VERSION, applied_at=utc_now(), code_version=code_version()
                    )
                )
                return
            if "schema_version" not in names:
                raise SchemaVersionError(
                    f"{shown} holds tables ({', '.join(sorted(names)[:6])}) but no schema_version "
                    "table: it is not a TAHSC study store. Open another data dir or database."
                )
            found = conn.execute(select(func.max(t.schema_version.c.version))).scalar()
            writer = conn.execute(
                select(t.schema_version.c.code_version).where(t.schema_version.c.version == found)
            ).scalar()
        if found is None:
            raise SchemaVersionError(f"{shown} has an empty schema_version table; it is not usable")
        if found > t.SCHEMA_VERSION:
            raise SchemaVersionError(
                f"{shown} has schema version {found}, newer than the version {t.SCHEMA_VERSION} "
                f"this tahsc ({code_version()}) understands; it was written by tahsc {writer}. "
                "Upgrade tahsc to open it; do not let an older version write to it."
            )
        if found < t.SCHEMA_VERSION and self.read_only and self._readable_as_is(found, names):
            return
        if found < t.SCHEMA_VERSION and self._upgrade(found, names):
            return
        if found < t.SCHEMA_VERSION:
            raise SchemaVersionError(
                f"{shown} has schema version {found}, older than this tahsc's {t.SCHEMA_VERSION}, "
                f"and there is no migration from it. Open it with tahsc {writer} and export it."
            )
        missing = sorted(set(t.metadata.tables) - names)
        if missing:
            raise SchemaVersionError(f"{shown} claims schema {found} but lacks tables {missing}")

    def _readable_as_is(self, found: int, names: set[str]) -> bool:
        """Read-only opening of an older store whose every later version only added tables:
        it is read as it is (nothing is upgraded), the added tables read as empty."""
        steps = range(found + 1, t.SCHEMA_VERSION + 1)
        if found < 1 or any(v not in t.ADDED_IN for v in steps):
            return False
        added = {n for v in steps for n in t.ADDED_IN[v]}
        if set(t.metadata.tables) - names - added:
            return False
        self._absent = added - names
        return True

    def _has_table(self, name: str) -> bool:
        """False for a table this (older, read-only) store does not have yet."""
        return name not in self._absent

    def _upgrade(self, found: int, names: set[str]) -> bool:
        """Bring a store of an older schema up to this one when every step since is additive
        (`schema.ADDED_IN`: new tables only); False if some step is not (then it is refused)."""
        steps = range(found + 1, t.SCHEMA_VERSION + 1)
        if found < 1 or any(v not in t.ADDED_IN for v in steps):
            return False
        missing_before = sorted(set(t.metadata.tables) - names - {n for v in steps for n in t.ADDED_IN[v]})
        if missing_before:
            return False
        with self._write() as conn:
            for v in steps:
                for name in t.ADDED_IN[v]:
                    t.metadata.tables[name].create(conn, checkfirst=True)
                conn.execute(
                    insert(t.schema_version).values(version=v, applied_at=utc_now(), code_version=code_version())
                )
        return True

    def _study_row(self, conn: Connection, name: str) -> AnyRow:
        row = conn.execute(select(t.studies).where(t.studies.c.name == study_name(name))).first()
        if row is None:
            raise NotFoundError(f"no study {name!r} in the store in {self.data_dir}")
        return row

    def _subject_row(self, conn: Connection, code: str, study: str | None = None) -> AnyRow:
        """The subject with `code` (in `study`, needed only when the code is in several studies).

        The row has the subject's columns plus `study` (the study's name)."""
        validate_subject_code(code)
        query = (
            select(*t.subjects.c, t.studies.c.name.label("study"))
            .join(t.studies, t.subjects.c.study_id == t.studies.c.id)
            .where(t.subjects.c.code == code)
        )
        if study is not None:
            query = query.where(t.studies.c.name == study)
        rows = conn.execute(query).all()
        if not rows:
            where = f" in study {study!r}" if study is not None else ""
            raise NotFoundError(f"no subject {code!r}{where}; register them first")
        if len(rows) > 1:
            raise ValueError(
                f"subject code {code!r} exists in studies {sorted(r.study for r in rows)}; pass study= to say which"
            )
        return rows[0]
