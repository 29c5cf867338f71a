"""The one way the command line, the app and the study code open a study store: from a data
directory and, optionally, a database URL (docs/store.md, "Where the rows live").

    store = open_store("runs/pilot")                                  # runs/pilot/study.sqlite
    store = open_store("runs/pilot", "postgresql://lab@db.local/tahsc")  # rows on the server
    store = open_store("runs/pilot", read_only=True)                  # a command that only reads

The faces (the command line's `--db`, the app) resolve the URL with `database_url`: the `--db`
value, else the environment's `TAHSC_DB_URL`, else none (the SQLite file in the data
directory). `open_store` itself reads no environment: a library caller, or a private store such
as a power analysis's shards, gets the SQLite file unless it passes a URL. The data directory always holds the files the rows name (policies,
checkpoints, demonstrations, task images, the simulated studies' plans, backups), wherever the
rows are.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from sqlalchemy.engine import URL, make_url
from sqlalchemy.exc import ArgumentError, DBAPIError

from .errors import StoreError, StoreMissingError
from .store import Store

DB_URL_ENV = "TAHSC_DB_URL"
"""The environment variable that names the study database for the command line and the app."""


def database_url(given: str | None = None) -> str | None:
    """The database URL to use: `given` (a `--db` value), else `$TAHSC_DB_URL`, else None (the
    SQLite file in the data directory). An empty value counts as none."""
    for value in (given, os.environ.get(DB_URL_ENV)):
        if value is not None and value.strip():
            return value.strip()
    return None


def shown_url(url: str) -> str:
    """`url` for a message: the password hidden (`***`); unparsable text as given, cut short."""
    try:
        return make_url(url).render_as_string(hide_password=True)
    except ArgumentError:
        return url if len(url) <= 80 else url[:77] + "..."


def parse_database_url(url: str) -> URL:
    """`url` parsed and checked: a SQLite or PostgreSQL URL. A bare `postgresql://` gets the
    psycopg driver (the `postgres` extra), which is the one the project installs."""
    try:
        parsed = make_url(url)
    except ArgumentError:
        raise ValueError(
            f"the database URL {shown_url(url)!r} (--db or ${DB_URL_ENV}) is not a URL: write "
            "postgresql://USER[:PASSWORD]@HOST[:PORT]/DATABASE, or leave it out for the SQLite "
            "file in the data directory"
        ) from None
    backend = parsed.get_backend_name()
    if backend == "postgresql" and parsed.drivername == "postgresql":
        parsed = parsed.set(drivername="postgresql+psycopg")
    if backend not in ("sqlite", "postgresql"):
        raise ValueError(
            f"the database URL {shown_url(url)!r} (--db or ${DB_URL_ENV}) names a {backend} "
            "database; the study store runs on SQLite (the default, a file in the data "
            "directory) or PostgreSQL (postgresql://USER@HOST/DATABASE)"
        )
    if backend == "postgresql" and not parsed.database:
        raise ValueError(
            f"the database URL {shown_url(url)!r} (--db or ${DB_URL_ENV}) names no database: "
            "end it with /DATABASE, e.g. postgresql://lab@localhost/tahsc"
        )
    return parsed


def open_store(
    data_dir: str | os.PathLike[str],
    url: str | None = None,
    *,
    read_only: bool = False,
    must_exist: bool = False,
    **kwargs: Any,
) -> Store:
    """The study store of `data_dir`: the rows in the database `url` (None: the SQLite file
    `<data_dir>/study.sqlite`; `database_url` resolves `--db` / `$TAHSC_DB_URL`), the files in
    `data_dir`.

    `read_only`: for a command that only reads (never creates or changes anything; a missing or
    empty store is StoreMissingError). `must_exist`: for a command that writes to a study made
    earlier (`study resume`, `subject withdraw`): a data directory without a store is the same
    error and nothing is created. Other keywords go to `Store` (e.g. `synchronous`). A URL that
    does not parse, names another kind of database, lacks its driver or whose server does not
    answer is a ValueError / StoreError naming the URL (password hidden) and what to do."""
    root = Path(data_dir)
    if url is None:
        if must_exist and not read_only:  # a study store must be there: checked reading first
            Store.open(root, read_only=True, **_reader_kwargs(kwargs)).close()
        return Store.open(root, read_only=read_only, **kwargs)
    parsed = parse_database_url(url)
    shown = parsed.render_as_string(hide_password=True)
    if parsed.get_backend_name() == "sqlite":
        db = Path(parsed.database or "")
        if (read_only or must_exist) and not db.is_file():
            raise StoreMissingError(
                f"the database {shown} (--db or ${DB_URL_ENV}) does not "
                "exist; nothing was created. Point --db at a study's store."
            )
        if not read_only:
            db.parent.mkdir(parents=True, exist_ok=True)
    full = parsed.render_as_string(hide_password=False)
    if must_exist and not read_only:  # a study must be there: checked reading, nothing created
        _connect(full, shown, root, read_only=True, **_reader_kwargs(kwargs)).close()
    return _connect(full, shown, root, read_only=read_only, **kwargs)


def _connect(url: str, shown: str, root: Path, **kwargs: Any) -> Store:
    try:
        return Store(url=url, data_dir=root, **kwargs)
    except ModuleNotFoundError as e:
        raise StoreError(
            f"the database URL {shown} needs the PostgreSQL driver psycopg ({e.name} is not "
            "installed): pip install 'tahsc[postgres]' (make install does)"
        ) from None
    except DBAPIError as e:
        reason = " ".join(str(e.orig).split())
        reason = reason if len(reason) <= 300 else reason[:300] + "..."
        raise StoreError(
            f"cannot open the study database {shown} (--db or ${DB_URL_ENV}): {reason}. Check "
            "that the server is running and reachable from here, that the database exists and "
            "that the user may use it (or leave the URL out for the SQLite file in "
            f"{root})"
        ) from None


def _reader_kwargs(kwargs: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in kwargs.items() if k in ("busy_timeout_s", "check")}


__all__ = ["DB_URL_ENV", "database_url", "open_store", "parse_database_url", "shown_url"]
