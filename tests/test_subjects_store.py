"""Store basics: opening, schema version, pragmas, studies, subject codes, episodes + samples
(round trip and atomicity), questionnaires."""

from __future__ import annotations

import sqlite3
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from sqlalchemy import text
from sqlalchemy.exc import IntegrityError

from bench.store import synthetic_episode_meta, synthetic_samples
from tahsc.subjects import (
    SAMPLE_VALUE_COLUMNS,
    SUBJECT_CODE_RULE,
    NotFoundError,
    SchemaVersionError,
    SessionNotOwnedError,
    Store,
    next_subject_code,
    schema,
)

TLX = dict(mental=10, physical=20, temporal=30, performance=40, effort=50, frustration=60)


@pytest.fixture
def store(tmp_path: Path):
    s = Store.open(tmp_path)
    s.add_study("pilot", "[protocol]\nepochs = 25\n", seed=7)
    s.add_subject("pilot")  # S01
    yield s
    s.close()


@pytest.fixture
def session_id(store: Store) -> int:
    return store.open_session("S01", rig="sim", condition_order=["none", "policy-zero"])


def raw_count(db: Path, table: str) -> int:
    """Counted with the stdlib driver, independent of the store's own code."""
    con = sqlite3.connect(db)
    try:
        return con.execute(f"SELECT count(*) FROM {table}").fetchone()[0]
    finally:
        con.close()


# ---- opening, schema, pragmas ------------------------------------------------------------------
def test_open_creates_sqlite_file_in_wal_mode_with_foreign_keys(tmp_path: Path) -> None:
    with Store.open(tmp_path / "data") as s:
        db = tmp_path / "data" / "study.sqlite"
        assert db.is_file()
        with s.engine.connect() as conn:
            assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
            assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
            assert conn.exec_driver_sql("PRAGMA synchronous").scalar() == 2  # FULL
    con = sqlite3.connect(db)  # WAL is a property of the file, seen by any client
    assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert con.execute("SELECT version FROM schema_version").fetchall() == [(schema.SCHEMA_VERSION,)]
    con.close()


def test_foreign_keys_are_enforced(store: Store) -> None:
    with pytest.raises(IntegrityError):
        with store._write() as conn:
            conn.execute(
                schema.episodes.insert().values(
                    session_id=999,
                    stage="pre",
                    block=0,
                    condition="none",
                    epoch=1,
                    phase="test",
                    episode=0,
                    direction=1,
                    outcome="successful",
                    timeout=False,
                    duration_s=1.0,
                    reward=0.0,
                    mean_speed_mm_s=1.0,
                    mean_force_n=0.0,
                    x_mm_s=1.0,
                    started_at=datetime.now(UTC),
                    n_samples=0,
                    info={},
                    created_at=datetime.now(UTC),
                )
            )


def test_store_accepts_sqlite_url_and_file_path(tmp_path: Path) -> None:
    db = tmp_path / "x" / "lab.sqlite"
    with Store(db) as s:
        s.add_study("a", "", seed=1)
        assert s.data_dir == db.parent
    with Store(url=f"sqlite:///{db}") as s:
        assert [r["name"] for r in s.list_studies()] == ["a"]
        assert s.data_dir == db.parent


def test_non_sqlite_url_needs_a_data_dir() -> None:
    with pytest.raises(ValueError, match="data_dir"):
        Store(url="postgresql+psycopg://lab@localhost/tahsc")


def test_the_schema_compiles_for_postgresql() -> None:
    from sqlalchemy.dialects import postgresql
    from sqlalchemy.schema import CreateIndex, CreateTable

    ddl = [str(CreateTable(table).compile(dialect=postgresql.dialect())) for table in schema.metadata.sorted_tables]
    ddl += [
        str(CreateIndex(index).compile(dialect=postgresql.dialect()))
        for table in schema.metadata.sorted_tables
        for index in table.indexes
    ]
    assert any("WHERE status = 'running'" in d for d in ddl)
    assert any("WHERE is_policy_zero" in d for d in ddl)
    assert any("DOUBLE PRECISION" in d for d in ddl)


def test_newer_schema_version_is_refused_with_a_clear_message(tmp_path: Path) -> None:
    Store.open(tmp_path).close()
    con = sqlite3.connect(tmp_path / "study.sqlite")
    con.execute("INSERT INTO schema_version VALUES (99, '2030-01-01 00:00:00', '9.9.9')")
    con.commit()
    con.close()
    with pytest.raises(SchemaVersionError, match=r"schema version 99, newer.*Upgrade tahsc") as err:
        Store.open(tmp_path)
    assert "9.9.9" in str(err.value)


def test_older_schema_version_is_refused(tmp_path: Path) -> None:
    Store.open(tmp_path).close()
    con = sqlite3.connect(tmp_path / "study.sqlite")
    con.execute("UPDATE schema_version SET version = 0")
    con.commit()
    con.close()
    with pytest.raises(SchemaVersionError, match="older"):
        Store.open(tmp_path)


def test_a_foreign_database_is_refused(tmp_path: Path) -> None:
    con = sqlite3.connect(tmp_path / "study.sqlite")
    con.execute("CREATE TABLE stuff (x INTEGER)")
    con.commit()
    con.close()
    with pytest.raises(SchemaVersionError, match="not a TAHSC study store"):
        Store.open(tmp_path)


# ---- studies and subjects ----------------------------------------------------------------------
def test_study_round_trip_and_protocol_hash(store: Store) -> None:
    import hashlib

    study = store.get_study("pilot")
    assert study["protocol_toml"] == "[protocol]\nepochs = 25\n"
    assert study["protocol_sha256"] == hashlib.sha256(b"[protocol]\nepochs = 25\n").hexdigest()
    assert study["seed"] == 7
    assert store.add_study("pilot", "[protocol]\nepochs = 25\n", seed=7, exist_ok=True) == "pilot"
    with pytest.raises(ValueError, match="already exists"):
        store.add_study("pilot", "[protocol]\nepochs = 30\n", seed=7, exist_ok=True)


def test_generated_subject_codes_count_up(store: Store) -> None:
    assert [store.add_subject("pilot") for _ in range(9)] == [f"S{i:02d}" for i in range(2, 11)]
    assert next_subject_code(["S00"]) == "S01"
    assert next_subject_code(["S99", "P7"]) == "S100"


@pytest.mark.parametrize(
    "code",
    [
        "S 01",
        "../x",
        "a/b",
        "a\\b",
        "john.smith",
        "Jane Doe",
        ".",
        "..",
        "",
        "-S01",
        "_x",
        "x" * 17,
        "S01\n",
        "Müller",
        "a:b",
        "CON",
        "nul",
    ],
)
def test_bad_subject_codes_are_refused_naming_code_and_rule(store: Store, code: str) -> None:
    with pytest.raises(ValueError) as err:
        store.add_subject("pilot", code)
    assert repr(code) in str(err.value)
    if code.lower() not in ("con", "nul"):
        assert SUBJECT_CODE_RULE in str(err.value)
    assert [s["code"] for s in store.list_subjects("pilot")] == ["S01"]


def test_bad_codes_are_refused_on_lookup_too(store: Store) -> None:
    with pytest.raises(ValueError, match="refused"):
        store.open_session("../S01", rig="sim")


@pytest.mark.parametrize("code", ["S00", "P-3_b", "a" * 16, "7"])
def test_good_subject_codes_are_accepted(store: Store, code: str) -> None:
    assert store.add_subject("pilot", code) == code
    assert store.get_subject(code)["study"] == "pilot"


def test_duplicate_code_refused_but_same_code_allowed_in_another_study(store: Store) -> None:
    with pytest.raises(ValueError, match="already exists"):
        store.add_subject("pilot", "S01")
    store.add_study("second", "", seed=1)
    store.add_subject("second", "S01")
    with pytest.raises(ValueError, match="pass study="):
        store.get_subject("S01")
    assert store.get_subject("S01", study="second")["study"] == "second"


def test_demographics_are_validated_and_stored(store: Store) -> None:
    store.add_subject(
        "pilot", "S02", age_band="25-29", handedness="left", sex="female", consent_at="2026-03-01T09:00:00Z"
    )
    row = store.get_subject("S02")
    assert (row["age_band"], row["handedness"], row["sex"]) == ("25-29", "left", "female")
    assert row["consent_at"] == datetime(2026, 3, 1, 9, tzinfo=UTC)
    for kwargs in (
        {"age_band": "27"},
        {"age_band": "30-20"},
        {"handedness": "both"},
        {"sex": "x"},
        {"consent_at": datetime(2026, 3, 1)},
    ):
        with pytest.raises(ValueError):
            store.add_subject("pilot", "S03", **kwargs)
    assert "S03" not in [s["code"] for s in store.list_subjects()]


def test_no_person_name_fields_in_any_table() -> None:
    suspicious = {"name", "surname", "firstname", "lastname", "initials", "email", "phone", "birth", "dob", "address"}
    offenders = [
        f"{table.name}.{c.name}"
        for table in schema.metadata.tables.values()
        for c in table.columns
        if suspicious & set(c.name.lower().split("_"))
    ]
    assert offenders == ["studies.name"]  # the study's name, not a person's


# ---- episodes and samples ----------------------------------------------------------------------
def test_episode_and_samples_round_trip(store: Store, session_id: int) -> None:
    samples = synthetic_samples(300, seed=3)
    meta = synthetic_episode_meta(
        session_id,
        stage="training",
        phase="train",
        condition="own",
        epoch=4,
        episode=1,
        direction=-1,
        outcome="unsuccessful",
        timeout=True,
        reward=-210.25,
        mean_force_n=0.42,
        info={"jitter_p99_ms": np.float64(0.7), "missing": float("nan")},
        first_frame_path="frames/S01/ep1.png",
    )
    eid = store.add_episode(meta, samples)
    row = store.get_episode(eid)
    for key in (
        "stage",
        "phase",
        "condition",
        "epoch",
        "episode",
        "direction",
        "outcome",
        "timeout",
        "reward",
        "mean_force_n",
        "duration_s",
        "mean_speed_mm_s",
        "x_mm_s",
    ):
        assert row[key] == meta[key], key
    assert (row["study"], row["subject"], row["session"]) == ("pilot", "S01", 1)
    assert row["started_at"] == meta["started_at"]
    assert row["info"] == {"jitter_p99_ms": 0.7, "missing": None}
    assert row["first_frame_path"] == "frames/S01/ep1.png"
    assert row["n_samples"] == 300
    from tahsc.subjects.tables import samples_table

    got = samples_table(store, [eid])
    assert got["step"].tolist() == list(range(300))
    np.testing.assert_array_equal(got[list(SAMPLE_VALUE_COLUMNS)].to_numpy(), samples)


def test_samples_as_dataframe(store: Store, session_id: int) -> None:
    arr = synthetic_samples(20)
    df = pd.DataFrame(arr, columns=list(SAMPLE_VALUE_COLUMNS)).iloc[:, ::-1]  # column order is free
    eid = store.add_episode(synthetic_episode_meta(session_id), df)
    from tahsc.subjects.tables import samples_table

    np.testing.assert_array_equal(samples_table(store, [eid])[list(SAMPLE_VALUE_COLUMNS)].to_numpy(), arr)
    with pytest.raises(ValueError, match=r"missing columns \['force_x_n'\]"):
        store.add_episode(synthetic_episode_meta(session_id), df.drop(columns="force_x_n"))


def test_episode_named_by_subject_and_session_number(store: Store, session_id: int) -> None:
    meta = synthetic_episode_meta(session_id)
    del meta["session_id"]
    eid = store.add_episode({**meta, "subject": "S01", "session": 1, "study": "pilot"}, synthetic_samples(5))
    assert store.get_episode(eid)["session_id"] == session_id
    with pytest.raises(ValueError, match="subject='S02'"):
        store.add_episode({**synthetic_episode_meta(session_id), "subject": "S02"}, synthetic_samples(5))


@pytest.mark.parametrize(
    "override, match",
    [
        ({"stage": "warmup"}, "stage"),
        ({"outcome": "ok"}, "outcome"),
        ({"direction": 0}, "direction"),
        ({"episode": 2}, "episode"),
        ({"epoch": 0}, "epoch"),
        ({"reward": float("nan")}, "reward"),
        ({"timeout": "no"}, "timeout"),
        ({"started_at": datetime(2026, 1, 1)}, "time zone"),
        ({"policy_id": "abc"}, "condition 'none'"),
        ({"speed": 3.0}, "unknown key"),
        ({"block": True}, "block"),
    ],
)
def test_bad_episode_meta_is_refused(store: Store, session_id: int, override: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        store.add_episode(synthetic_episode_meta(session_id, **override), synthetic_samples(5))
    assert raw_count(store.data_dir / "study.sqlite", "episodes") == 0


def test_episode_naming_an_unknown_policy_is_refused(store: Store, session_id: int) -> None:
    with pytest.raises(NotFoundError, match="policy"):
        store.add_episode(synthetic_episode_meta(session_id, condition="own", policy_id="f" * 32), synthetic_samples(5))


def test_episode_on_a_paused_session_is_refused(store: Store, session_id: int) -> None:
    store.pause_session(session_id)
    with pytest.raises(SessionNotOwnedError, match="paused, not running; continue"):
        store.add_episode(synthetic_episode_meta(session_id), synthetic_samples(5))


# ---- atomicity ---------------------------------------------------------------------------------
def test_wrong_shape_samples_leave_neither_episode_nor_samples(store: Store, session_id: int) -> None:
    db = store.data_dir / "study.sqlite"
    first = store.add_episode(synthetic_episode_meta(session_id), synthetic_samples(300))
    store.set_engine_state(session_id, {"episode": 1})
    with pytest.raises(ValueError, match=r"shape \(n_steps, 14\).*got shape \(300, 13\)"):
        store.add_episode(
            synthetic_episode_meta(session_id, epoch=2), synthetic_samples(300)[:, :13], engine_state={"episode": 2}
        )
    assert raw_count(db, "episodes") == 1
    assert raw_count(db, "samples") == 300
    assert store.get_engine_state(session_id) == {"episode": 1}
    # the failed attempt did not poison the next one
    second = store.add_episode(synthetic_episode_meta(session_id, epoch=2), synthetic_samples(300))
    assert second > first and raw_count(db, "samples") == 600


def test_non_finite_sample_rolls_back_the_episode(store: Store, session_id: int) -> None:
    samples = synthetic_samples(300)
    samples[123, 8] = np.inf
    with pytest.raises(ValueError, match="force_y_n at step 123"):
        store.add_episode(synthetic_episode_meta(session_id), samples)
    db = store.data_dir / "study.sqlite"
    assert raw_count(db, "episodes") == 0 and raw_count(db, "samples") == 0


def test_database_failure_halfway_through_the_samples_rolls_everything_back(store: Store, session_id: int) -> None:
    # A trigger makes the database itself fail on the 151st sample row, after the episode row
    # and 150 sample rows were written inside the transaction.
    db = store.data_dir / "study.sqlite"
    con = sqlite3.connect(db)
    con.execute(
        "CREATE TRIGGER boom BEFORE INSERT ON samples WHEN NEW.step = 150 "
        "BEGIN SELECT RAISE(ABORT, 'disk on fire'); END"
    )
    con.commit()
    con.close()
    with pytest.raises(Exception, match="disk on fire"):
        store.add_episode(synthetic_episode_meta(session_id), synthetic_samples(300), engine_state={"after": "episode"})
    assert raw_count(db, "episodes") == 0 and raw_count(db, "samples") == 0
    assert store.get_engine_state(session_id) == {}


# ---- questionnaires ----------------------------------------------------------------------------
def test_a_declined_questionnaire_is_stored_as_declined_and_excludes_scores(store: Store) -> None:
    from tahsc.subjects.tables import questionnaires_table

    store.decline_questionnaire("S01", "pre", "none", reason="too tired")
    [d] = store.list_declined_questionnaires()
    assert (d["subject"], d["stage"], d["condition"], d["reason"]) == ("S01", "pre", "none", "too tired")
    with pytest.raises(ValueError, match="declined"):
        store.add_questionnaire("S01", "pre", "none", TLX)
    with pytest.raises(ValueError, match="already declined"):
        store.decline_questionnaire("S01", "pre", "none")
    store.add_questionnaire("S01", "post", "own", TLX)
    with pytest.raises(ValueError, match="already filled in"):
        store.decline_questionnaire("S01", "post", "own")
    assert questionnaires_table(store)[["stage", "condition"]].values.tolist() == [["post", "own"]]


def test_consent_recorded_later_once(store: Store) -> None:
    code = store.add_subject("pilot", "S09")
    assert store.get_subject(code)["consent_at"] is None
    store.record_consent("pilot", code, "2026-12-18T08:00:00Z")
    assert store.get_subject(code)["consent_at"].isoformat() == "2026-12-18T08:00:00+00:00"
    with pytest.raises(ValueError, match="already has consent"):
        store.record_consent("pilot", code, "2026-12-18T09:00:00Z")


def test_questionnaire_round_trip_and_validation(store: Store) -> None:
    from tahsc.subjects.tables import questionnaires_table

    store.add_questionnaire("S01", "pre", "none", TLX)
    with pytest.raises(ValueError, match="already has a NASA-TLX"):
        store.add_questionnaire("S01", "pre", "none", TLX)
    store.add_questionnaire("S01", "pre", "none", {**TLX, "effort": 80}, replace=True)
    for bad in (
        {**TLX, "mental": 101},
        {**TLX, "mental": -1},
        {**TLX, "mental": float("nan")},
        {k: v for k, v in TLX.items() if k != "effort"},
        {**TLX, "fun": 3},
    ):
        with pytest.raises(ValueError, match="NASA-TLX"):
            store.add_questionnaire("S01", "post", "own", bad)
    df = questionnaires_table(store)
    assert len(df) == 1
    assert df.loc[0, "effort"] == 80
    assert df.loc[0, "raw_tlx"] == pytest.approx((10 + 20 + 30 + 40 + 80 + 60) / 6)


def test_questionnaire_range_is_also_a_database_constraint(store: Store) -> None:
    with store._read() as conn:
        subject_id = conn.execute(text("SELECT id FROM subjects WHERE code = 'S01'")).scalar()
    with pytest.raises(IntegrityError):
        with store._write() as conn:
            conn.execute(
                schema.questionnaires.insert().values(
                    subject_id=subject_id,
                    stage="pre",
                    condition="none",
                    created_at=datetime.now(UTC),
                    **{**TLX, "mental": 150},
                )
            )
