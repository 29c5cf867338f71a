"""The database URL end to end (docs/store.md, "Where the rows live"): `--db` and $TAHSC_DB_URL
reach the commands that open a store through one function (`subjects.open_store`), and a bad
URL or an unreachable server is said plainly, naming the URL with its password hidden."""

from __future__ import annotations

from pathlib import Path

import pytest
from protocol_kit import tiny_protocol

from tahsc.study.cli import main
from tahsc.study.runner import AppContext
from tahsc.subjects import DB_URL_ENV, Store, StoreError, database_url, open_store
from tahsc.subjects.errors import StoreMissingError

UNREACHABLE = "postgresql://lab:s3cret-pw@127.0.0.1:1/tahsc"  # port 1: nothing listens there


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_an_unreachable_server_is_named_with_its_password_hidden(tmp_path: Path, capsys) -> None:
    code, _, err = run(capsys, "export", "--data", str(tmp_path), "--out", str(tmp_path / "x"), "--db", UNREACHABLE)
    assert code == 2
    assert "lab:***@127.0.0.1:1/tahsc" in err and "s3cret" not in err
    assert "server is running" in err or "psycopg" in err  # what to do: start it / install the driver
    assert not (tmp_path / "x").exists() and not (tmp_path / "study.sqlite").exists()


def test_tahsc_db_url_is_the_default_of_every_command(tmp_path: Path, capsys, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(DB_URL_ENV, UNREACHABLE)
    for argv in (
        ["export", "--out", str(tmp_path / "x")],
        ["report", "--out", str(tmp_path / "r")],
        ["study", "status"],
        ["study", "resume"],
    ):
        code, _, err = run(capsys, *argv, "--data", str(tmp_path))
        assert code == 2 and "127.0.0.1:1" in err and "s3cret" not in err, (argv, err)
    code, _, err = run(capsys, "store", "backup", "--data", str(tmp_path))
    assert code == 2 and "pg_dump" in err  # the SQLite backup is refused, the server's tool named
    assert not (tmp_path / "study.sqlite").exists()


@pytest.mark.parametrize(
    "url, words",
    [
        ("nonsense", "is not a URL"),
        ("mysql://lab@db/tahsc", "names a mysql database"),
        ("postgresql://lab@db.local", "names no database"),
    ],
)
def test_a_bad_url_says_what_to_write(tmp_path: Path, capsys, url: str, words: str) -> None:
    code, _, err = run(capsys, "study", "status", "--data", str(tmp_path), "--db", url)
    assert code == 2 and words in err, err


def test_db_names_a_sqlite_file_elsewhere(tmp_path: Path, capsys) -> None:
    db = tmp_path / "elsewhere" / "rows.sqlite"
    db.parent.mkdir()
    with Store(url=f"sqlite:///{db}", data_dir=tmp_path / "files") as store:
        store.add_study("tiny", tiny_protocol(5), 5)
        store.add_subject("tiny", "S00")
    code, out, err = run(capsys, "study", "status", "--data", str(tmp_path / "files"), "--db", f"sqlite:///{db}")
    assert code == 0, err
    assert "study tiny" in out and "S00" in out
    assert not (tmp_path / "files" / "study.sqlite").exists()  # the rows are where --db says
    missing = tmp_path / "nowhere.sqlite"
    code, _, err = run(
        capsys, "export", "--data", str(tmp_path), "--out", str(tmp_path / "x"), "--db", f"sqlite:///{missing}"
    )
    assert code == 2 and "does not exist" in err and not missing.exists()


def test_open_store_and_database_url(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(DB_URL_ENV, raising=False)
    assert database_url(None) is None and database_url(" ") is None
    monkeypatch.setenv(DB_URL_ENV, "postgresql://a@b/c")
    assert database_url(None) == "postgresql://a@b/c" and database_url("sqlite:///x") == "sqlite:///x"
    with pytest.raises(StoreMissingError):  # must_exist: nothing is created
        open_store(tmp_path / "new", must_exist=True)
    assert not (tmp_path / "new").exists()
    # open_store itself reads no environment: without a URL it is the SQLite file
    with open_store(tmp_path / "new") as store:
        assert store.db_file == (tmp_path / "new" / "study.sqlite").resolve()


def test_the_app_opens_the_database_tahsc_db_url_names(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    db = tmp_path / "rows" / "lab.sqlite"
    monkeypatch.setenv(DB_URL_ENV, f"sqlite:///{db}")
    (tmp_path / "data").mkdir()
    ctx = AppContext(tmp_path / "data")
    runner = ctx.runner()
    try:
        assert runner.store.db_file == db and runner.store.data_dir == (tmp_path / "data").resolve()
        assert db.is_file() and not (tmp_path / "data" / "study.sqlite").exists()
    finally:
        runner.close()
    monkeypatch.setenv(DB_URL_ENV, UNREACHABLE)
    with pytest.raises(StoreError, match=r"lab:\*\*\*@127\.0\.0\.1:1") as e:
        AppContext(tmp_path / "data").runner()
    assert "s3cret" not in str(e.value)
