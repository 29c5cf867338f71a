"""Two processes on one SQLite file: a reader's open snapshot does not block another process's
commits (WAL), and concurrent writers queue instead of failing."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

from sqlalchemy import text

from tahsc.subjects import Store

ROOT = Path(__file__).resolve().parents[1]

WRITER = """
import sys
from tahsc.subjects import Store
from bench.store import synthetic_episode_meta, synthetic_samples
data_dir, code, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
# A short busy timeout: in a rollback-journal database the reader's lock would make this fail.
store = Store.open(data_dir, busy_timeout_s=2.0)
sid = store.open_session(code, rig="sim")
for i in range(n):
    meta = synthetic_episode_meta(sid, epoch=1 + i // 2, episode=i % 2)
    store.add_episode(meta, synthetic_samples(300, seed=i))
store.finish_session(sid)
print("ok", n)
"""


def writer(data_dir: Path, code: str, n: int) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(WRITER), str(data_dir), code, str(n)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )


def test_a_reader_s_open_snapshot_does_not_block_another_process_writing(tmp_path: Path) -> None:
    store = Store.open(tmp_path)
    store.add_study("pilot", "", seed=1)
    store.add_subject("pilot", "S01")
    try:
        with store.engine.connect() as reader:
            reader.begin()
            # The read transaction holds its snapshot (and, without WAL, a shared lock).
            assert reader.execute(text("SELECT count(*) FROM episodes")).scalar() == 0
            proc = writer(tmp_path, "S01", 5)
            out, err = proc.communicate(timeout=120)
            assert proc.returncode == 0, err
            assert out.strip() == "ok 5"
            # still our snapshot: the other process's commits are invisible to it
            assert reader.execute(text("SELECT count(*) FROM episodes")).scalar() == 0
            assert (tmp_path / "study.sqlite-wal").exists()
        assert Store.open(tmp_path).get_session(1)["status"] == "finished"
        with store.engine.connect() as fresh:
            assert fresh.execute(text("SELECT count(*) FROM episodes")).scalar() == 5
            assert fresh.execute(text("SELECT count(*) FROM samples")).scalar() == 5 * 300
    finally:
        store.close()


def test_two_processes_writing_at_once_both_succeed(tmp_path: Path) -> None:
    with Store.open(tmp_path) as store:
        store.add_study("pilot", "", seed=1)
        store.add_subject("pilot", "S01")
        store.add_subject("pilot", "S02")
    procs = [writer(tmp_path, code, 25) for code in ("S01", "S02")]
    results = [p.communicate(timeout=180) for p in procs]
    for proc, (out, err) in zip(procs, results):
        assert proc.returncode == 0, err
        assert out.strip() == "ok 25"
    from tahsc.subjects.tables import episodes_table, samples_table

    with Store.open(tmp_path) as store:
        episodes = episodes_table(store)
        assert episodes.groupby("subject").size().to_dict() == {"S01": 25, "S02": 25}
        assert len(samples_table(store)) == 50 * 300
        assert episodes["episode_id"].is_unique
