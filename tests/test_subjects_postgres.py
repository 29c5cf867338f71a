"""The same store on PostgreSQL, by URL. Runs when TAHSC_TEST_PG_URL names a server where the
test may create (and then drop) a scratch database (tests/conftest.py `pg_url`): `.ci/run` and
`make test-postgres` start a throwaway local one (`.ci/postgres.sh`), e.g. by hand

    eval "$(sh .ci/postgres.sh start)"; pytest tests/test_subjects_postgres.py
    sh .ci/postgres.sh stop "$TAHSC_TEST_PG_DIR"

(the driver is psycopg, the `postgres` extra that `make install` installs).
"""

from __future__ import annotations

from pathlib import Path

import pytest
from protocol_kit import PG_ADMIN_URL
from sqlalchemy import update
from sqlalchemy.exc import IntegrityError

from bench.store import synthetic_episode_meta, synthetic_samples
from tahsc.subjects import PolicyChecksumError, SessionConflictError, Store, schema
from tahsc.subjects.tables import episodes_table, samples_table
from tahsc.vocabulary import Samples

pytestmark = pytest.mark.skipif(
    not PG_ADMIN_URL, reason="set TAHSC_TEST_PG_URL (make test-postgres starts a local server)"
)


def test_round_trip_on_postgresql(pg_url: str, tmp_path: Path) -> None:
    with Store(url=pg_url, data_dir=tmp_path) as store:
        store.add_study("pilot", "", seed=1)
        store.add_subject("pilot", "S00")
        code = store.add_subject("pilot")
        sid = store.open_session(code, rig="sim", engine_state={"stage": "pre"})
        with pytest.raises(SessionConflictError):
            store.open_session(code, rig="sim")
        samples = synthetic_samples(300)
        eid = store.add_episode(synthetic_episode_meta(sid), samples)
        with pytest.raises(ValueError):
            store.add_episode(synthetic_episode_meta(sid), samples[:, :5])
        assert episodes_table(store)["episode_id"].tolist() == [eid]
        got = samples_table(store, [eid])
        assert len(got) == 300 and got["haptic_x_mm"].tolist() == samples[:, Samples.HAPTIC_POS][:, 0].tolist()
        pid = store.add_policy("S00", b"weights", {"hyperparameters": {"gamma": 0.99}}, trained_on_episode_ids=[eid])
        store.mark_policy_zero(pid)
        with pytest.raises(IntegrityError):  # the partial unique index holds on PostgreSQL too
            with store._write() as conn:
                other = store.add_policy("S00", b"other")
                conn.execute(update(schema.policies).where(schema.policies.c.id == other).values(is_policy_zero=True))
        (tmp_path / "policies" / "S00" / f"{pid}.pt").write_bytes(b"tampered")
        with pytest.raises(PolicyChecksumError):
            store.load_policy_bytes(pid)
        store.save_checkpoint(sid, b"ckpt", engine_state={"stage": "training"})
        assert store.load_checkpoint(sid) == b"ckpt"
        assert store.get_engine_state(sid) == {"stage": "training"}
    with Store(url=pg_url, data_dir=tmp_path) as again:  # the schema check passes on reopen
        assert again.get_session(sid)["status"] == "running"


def test_many_episodes_commit_whole_on_postgresql(pg_url: str, tmp_path: Path) -> None:
    # a session's worth of commits, each with its samples (how long one takes is a benchmark's
    # figure, not a test's: bench/, the store's commit time)
    with Store(url=pg_url, data_dir=tmp_path) as store:
        store.add_study("bench", "", seed=0)
        code = store.add_subject("bench")
        sid = store.open_session(code, rig="sim")
        samples = synthetic_samples(300)
        ids = [
            store.add_episode(synthetic_episode_meta(sid, epoch=1 + i // 2, episode=i % 2), samples) for i in range(30)
        ]
        table = episodes_table(store)
        assert table["episode_id"].tolist() == ids
        assert table["epoch"].tolist() == [1 + i // 2 for i in range(30)]
        got = samples_table(store, ids)
        assert len(got) == 30 * 300
        assert got[got["episode_id"] == ids[-1]]["reward"].tolist() == samples[:, Samples.REWARD].tolist()
