"""The tidy tables: exactly the columns docs/data-tables.md lists, the right types, and the CSV
export."""

from __future__ import annotations

import json
import re
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from bench.store import synthetic_episode_meta, synthetic_samples
from tahsc.subjects import SAMPLE_VALUE_COLUMNS, Store
from tahsc.subjects.tables import (
    EPISODE_COLUMNS,
    QUESTIONNAIRE_COLUMNS,
    SAMPLE_COLUMN_DOCS,
    episodes_table,
    export_csv,
    questionnaires_table,
    samples_table,
)

DOC = Path(__file__).resolve().parents[1] / "docs" / "data-tables.md"
TLX = dict(mental=10, physical=20, temporal=30, performance=40, effort=50, frustration=60)


def documented_columns(section: str) -> list[str]:
    """Column names, in order, from the table under `## <section>` in docs/data-tables.md."""
    text = DOC.read_text()
    body = re.split(r"^## ", text, flags=re.M)
    part = next(p for p in body if p.startswith(section))
    cols: list[str] = []
    for line in part.splitlines():
        if line.startswith("| `"):
            cols += re.findall(r"`([^`]+)`", line.split("|")[1])
    return cols


@pytest.fixture
def filled(tmp_path: Path):
    store = Store.open(tmp_path / "lab")
    store.add_study("pilot", "", seed=1)
    for code in ("S00", "S01"):
        store.add_subject("pilot", code)
    pz = store.add_policy("S00", b"policy-zero")
    sid = store.open_session("S01", rig="sim")
    t0 = datetime(2026, 5, 1, 10, 0, 0, 123456, tzinfo=UTC)
    ids = [
        store.add_episode(synthetic_episode_meta(sid, started_at=t0, reward=-100.0), synthetic_samples(30, seed=1)),
        store.add_episode(
            synthetic_episode_meta(
                sid, condition="policy-zero", policy_id=pz, episode=1, direction=-1, outcome="failed", timeout=True
            ),
            synthetic_samples(20, seed=2),
        ),
    ]
    store.add_questionnaire("S01", "pre", "none", TLX)
    store.add_questionnaire("S01", "pre", "policy-zero", {**TLX, "effort": 20})
    yield store, ids, pz, t0
    store.close()


def test_columns_match_the_documentation_exactly(filled) -> None:
    store, *_ = filled
    assert list(episodes_table(store).columns) == documented_columns("episodes")
    assert list(samples_table(store).columns) == documented_columns("samples")
    assert list(questionnaires_table(store).columns) == documented_columns("questionnaires")
    assert list(EPISODE_COLUMNS) == documented_columns("episodes")
    assert list(SAMPLE_COLUMN_DOCS) == documented_columns("samples")
    assert list(QUESTIONNAIRE_COLUMNS) == documented_columns("questionnaires")


def test_empty_store_gives_empty_tables_with_the_columns(tmp_path: Path) -> None:
    with Store.open(tmp_path) as store:
        assert list(episodes_table(store).columns) == documented_columns("episodes")
        assert list(samples_table(store).columns) == documented_columns("samples")
        assert len(episodes_table(store)) == len(samples_table(store)) == 0


def test_episodes_table_values_and_types(filled) -> None:
    store, ids, pz, t0 = filled
    df = episodes_table(store)
    assert df["episode_id"].tolist() == ids
    first, second = df.iloc[0], df.iloc[1]
    assert (first["study"], first["subject"], first["session"]) == ("pilot", "S01", 1)
    assert first["policy_id"] == "" and second["policy_id"] == pz
    assert first["started_at"] == "2026-05-01T10:00:00.123456Z"
    assert pd.Timestamp(first["started_at"]) == pd.Timestamp(t0)
    assert first["reward"] == -100.0
    assert first["mean_speed"] == 85.0 and first["mean_force"] == 0.0
    assert (second["outcome"], bool(second["timeout"]), int(second["direction"])) == ("failed", True, -1)
    for col in ("session", "block", "epoch", "episode", "episode_id", "direction"):
        assert df[col].dtype == np.int64, col
    assert df["timeout"].dtype == bool
    assert episodes_table(store, study="nope").empty


def test_samples_table_filters_by_episode(filled) -> None:
    store, ids, *_ = filled
    assert len(samples_table(store)) == 50
    only = samples_table(store, [ids[1]])
    assert set(only["episode_id"]) == {ids[1]}
    assert only["step"].tolist() == list(range(20))
    np.testing.assert_array_equal(only[list(SAMPLE_VALUE_COLUMNS)].to_numpy(), synthetic_samples(20, seed=2))
    assert samples_table(store, []).empty


def test_export_csv_round_trip(filled, tmp_path: Path) -> None:
    store, ids, *_ = filled
    paths = export_csv(store, tmp_path / "export")
    episodes = pd.read_csv(paths["episodes"], keep_default_na=False)
    samples = pd.read_csv(paths["samples"])
    assert list(episodes.columns) == documented_columns("episodes")
    assert list(samples.columns) == documented_columns("samples")
    assert episodes["episode_id"].tolist() == ids
    pd.testing.assert_frame_equal(samples, samples_table(store), check_dtype=False)
    expected = episodes_table(store)
    for col in ("reward", "duration_s", "mean_speed", "x_mm_s"):
        np.testing.assert_allclose(episodes[col], expected[col])
    assert episodes["policy_id"].tolist() == expected["policy_id"].tolist()
    q = pd.read_csv(paths["questionnaires"])
    assert sorted(q["raw_tlx"].tolist()) == pytest.approx([30.0, 35.0])
    assert pd.read_csv(paths["questionnaires_declined"]).empty
    store.decline_questionnaire("S01", "post", "own", reason="had to leave")
    paths = export_csv(store, tmp_path / "export2")
    d = pd.read_csv(paths["questionnaires_declined"])
    assert d[["subject", "stage", "condition", "reason"]].values.tolist() == [["S01", "post", "own", "had to leave"]]
    assert len(pd.read_csv(paths["questionnaires"])) == 2  # no scores for a declined one
    sidecar = json.loads(paths["samples_sidecar"].read_text())
    assert "mm/s" in sidecar["columns"]["haptic_vx_mm_s"]
