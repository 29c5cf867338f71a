"""The SQLAlchemy engine behind the store: SQLite pragmas (WAL, foreign keys, busy timeout),
explicit `BEGIN IMMEDIATE` for writes, UTC timestamps, and a JSON encoder for numpy values.

Any SQLAlchemy URL works (e.g. `postgresql+psycopg://user@host/tahsc`); the pragmas and the
BEGIN handling apply to SQLite only.
"""

from __future__ import annotations

import json
import math
from datetime import UTC, date, datetime
from pathlib import PurePath
from typing import Any, TypeAlias

import numpy as np
from sqlalchemy import CursorResult, DateTime, Engine, Row, create_engine, event
from sqlalchemy.types import TypeDecorator

from .errors import StoreError

SYNCHRONOUS_MODES = ("OFF", "NORMAL", "FULL", "EXTRA")

AnyRow: TypeAlias = Row[*tuple[Any, ...]]
"""A row of any columns (SQLAlchemy's `Row` is generic over its columns' types; `Row[Any]` is a
row of one column)."""


def inserted_id(result: CursorResult[*tuple[Any, ...]], table: str) -> int:
    """The integer primary key of the one row a single-row `insert(table)` just wrote."""
    key = result.inserted_primary_key
    if key is None or key[0] is None:  # not for our tables (autoincrement keys), but say so if it happens
        raise StoreError(f"the database did not return the id of the row inserted into {table}")
    return int(key[0])


class UTCDateTime(TypeDecorator):
    """A timezone-aware UTC datetime on every backend (SQLite keeps it as naive UTC text)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Any) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError(f"naive datetime {value.isoformat()} refused; use an aware UTC datetime")
        value = value.astimezone(UTC)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect: Any) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


def jsonable(obj: Any) -> Any:
    """`obj` with numpy scalars/arrays, paths and datetimes turned into JSON values, and
    non-finite floats into None (JSON has no NaN; PostgreSQL refuses it)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return jsonable(obj.item())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, (datetime, date)):
        return obj.isoformat()
    if isinstance(obj, PurePath):
        return str(obj)
    if obj is None or isinstance(obj, (str, int, bool)):
        return obj
    raise TypeError(f"{type(obj).__name__} value {obj!r} cannot be stored as JSON")


def json_dict(value: Any, what: str) -> dict[str, Any]:
    """`value` (a mapping) as a JSON-ready dict, checked before it reaches a transaction."""
    if not isinstance(value, dict) and not hasattr(value, "keys"):
        raise TypeError(f"{what} must be a dict, got {type(value).__name__}")
    try:
        return jsonable(dict(value))
    except TypeError as exc:
        raise TypeError(f"{what}: {exc}") from None


def dumps_json(obj: Any) -> str:
    return json.dumps(jsonable(obj), allow_nan=False, separators=(",", ":"))


def make_engine(
    url: str, *, busy_timeout_s: float = 10.0, synchronous: str = "FULL", read_only: bool = False
) -> Engine:
    """An engine for `url`. On SQLite: WAL journal, foreign keys on, `busy_timeout_s` wait for a
    lock, `synchronous` (FULL: a committed episode survives a power cut, not only a crash).
    `read_only` (a `mode=ro` URI, `subjects.check.sqlite_uri`): the journal mode is left as the
    file has it and the connection refuses writes (`PRAGMA query_only`).

    Transactions opened on `engine.execution_options(sqlite_begin="IMMEDIATE")` take SQLite's
    write lock at BEGIN, so two writers queue on the busy timeout instead of failing with
    SQLITE_BUSY when one upgrades a read to a write.
    """
    synchronous = synchronous.upper()
    if synchronous not in SYNCHRONOUS_MODES:
        raise ValueError(f"synchronous {synchronous!r} is not one of {SYNCHRONOUS_MODES}")
    engine = create_engine(url, json_serializer=dumps_json, json_deserializer=json.loads)
    if engine.dialect.name != "sqlite":
        return engine

    @event.listens_for(engine, "connect")
    def _sqlite_pragmas(dbapi_conn: Any, _record: Any) -> None:
        dbapi_conn.isolation_level = None  # the driver must not BEGIN on its own; _begin does
        cur = dbapi_conn.cursor()
        try:
            cur.execute(f"PRAGMA busy_timeout = {int(busy_timeout_s * 1000)}")
            if read_only:
                cur.execute("PRAGMA query_only = ON")
                return
            cur.execute("PRAGMA foreign_keys = ON")
            mode = cur.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise StoreError(
                    f"SQLite database {url} could not switch to WAL journal mode (got {mode!r}); "
                    "an in-memory database or a network file system cannot hold the store: "
                    "put the data dir on a local disk, or pass a PostgreSQL URL"
                )
            cur.execute(f"PRAGMA synchronous = {synchronous}")
        finally:
            cur.close()

    @event.listens_for(engine, "begin")
    def _begin(conn: Any) -> None:
        mode = conn.get_execution_options().get("sqlite_begin", "DEFERRED")
        conn.exec_driver_sql(f"BEGIN {mode}")

    return engine
