"""Sessions: one running per subject (checked and enforced by the database), ownership by
process, resume after the owner died, engine state, checkpoints."""

from __future__ import annotations

import os
import socket
import sqlite3
import subprocess
import sys
import textwrap
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np
import pytest

from bench.store import synthetic_episode_meta, synthetic_samples
from tahsc.subjects import (
    CheckpointChecksumError,
    SessionConflictError,
    SessionNotOwnedError,
    Store,
)
from tahsc.subjects.owner import owner_state, this_process

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def store(tmp_path: Path):
    s = Store.open(tmp_path)
    s.add_study("pilot", "", seed=1)
    s.add_subject("pilot", "S01")
    s.add_subject("pilot", "S02")
    yield s
    s.close()


def child(script: str, *args: str, wait: bool = True) -> subprocess.Popen | subprocess.CompletedProcess:
    """Run `script` in another Python process (the store, opened fresh, is `store` there)."""
    head = "import sys\nfrom tahsc.subjects import Store\nstore = Store.open(sys.argv[1])\n"
    code = head + textwrap.dedent(script)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-c", code, *args]
    if wait:
        return subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=ROOT, env=env)
    return subprocess.Popen(
        cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env
    )


def test_second_running_session_for_a_subject_is_refused(store: Store) -> None:
    sid = store.open_session("S01", rig="sim")
    with pytest.raises(SessionConflictError, match=rf"S01 already has running session {sid}.*This process owns it"):
        store.open_session("S01", rig="sim")
    other = store.open_session("S02", rig="sim")  # another subject is fine
    assert other != sid
    assert [s["status"] for s in store.list_sessions("S01")] == ["running"]


def test_the_database_itself_refuses_two_running_sessions(store: Store) -> None:
    sid = store.open_session("S01", rig="sim")
    con = sqlite3.connect(store.data_dir / "study.sqlite")
    with pytest.raises(sqlite3.IntegrityError, match="UNIQUE"):
        con.execute(
            "INSERT INTO sessions (subject_id, number, status, rig, condition_order, engine_state, "
            "started_at) SELECT subject_id, 2, 'running', 'sim', '[]', '{}', started_at "
            "FROM sessions WHERE id = ?",
            (sid,),
        )
    con.close()


def test_session_numbers_count_up_and_finished_sessions_stay_finished(store: Store) -> None:
    first = store.open_session("S01", rig="sim", condition_order=["policy-zero", "none"])
    store.finish_session(first)
    second = store.open_session("S01", rig="sim")
    sessions = store.list_sessions("S01")
    assert [(s["number"], s["status"]) for s in sessions] == [(1, "finished"), (2, "running")]
    assert sessions[0]["ended_at"] is not None
    assert sessions[0]["condition_order"] == ["policy-zero", "none"]
    with pytest.raises(SessionConflictError, match="finished and cannot be resumed"):
        store.resume_session(first)
    assert store.active_session("S01")["id"] == second
    with pytest.raises(ValueError, match="condition_order"):
        store.open_session("S02", rig="sim", condition_order=["nothing"])


def test_pause_and_resume_in_the_same_process(store: Store) -> None:
    sid = store.open_session("S01", rig="sim")
    store.pause_session(sid)
    assert store.get_session(sid)["status"] == "paused"
    assert store.get_session(sid)["owner_pid"] is None
    with pytest.raises(SessionNotOwnedError, match="paused"):
        store.set_engine_state(sid, {"x": 1})
    assert store.active_session("S01")["id"] == sid
    store.resume_session(sid)
    store.set_engine_state(sid, {"x": 1})
    assert store.get_session(sid)["owner_pid"] == os.getpid()


def test_a_crashed_owner_s_session_is_refused_to_open_again_but_can_be_resumed(store: Store) -> None:
    done = child(
        """
        sid = store.open_session("S01", rig="sim", engine_state={"stage": "pre", "episode": 3})
        store.save_checkpoint(sid, b"replay buffer + nets")
        print(sid)
        # exits without finishing: the session stays 'running' with a dead owner
    """,
        str(store.data_dir),
    )
    assert done.returncode == 0, done.stderr
    sid = int(done.stdout.strip())
    dead_pid = store.get_session(sid)["owner_pid"]
    assert dead_pid != os.getpid()

    with pytest.raises(SessionConflictError, match="owner process is gone: continuing the session takes it over"):
        store.open_session("S01", rig="sim")
    with pytest.raises(SessionNotOwnedError, match=f"pid {dead_pid}"):
        store.add_episode(synthetic_episode_meta(sid), synthetic_samples(5))

    resumed = store.resume_session(sid)
    assert (resumed["status"], resumed["owner_pid"]) == ("running", os.getpid())
    assert store.get_engine_state(sid) == {"stage": "pre", "episode": 3}
    assert store.load_checkpoint(sid) == b"replay buffer + nets"
    store.add_episode(synthetic_episode_meta(sid), synthetic_samples(5))
    assert store.get_session(sid)["number"] == 1  # the same session continues


def test_a_live_owner_is_never_displaced_without_force(store: Store) -> None:
    proc = child(
        """
        sid = store.open_session("S01", rig="sim")
        print(sid, flush=True)
        sys.stdin.readline()          # hold the session until the test says so
        store.finish_session(sid)
        print("finished", flush=True)
    """,
        str(store.data_dir),
        wait=False,
    )
    try:
        sid = int(proc.stdout.readline())
        with pytest.raises(SessionConflictError, match="owner is alive"):
            store.resume_session(sid)
        with pytest.raises(SessionConflictError, match="another live process"):
            store.abort_session(sid)
        with pytest.raises(SessionConflictError, match="owner process is alive"):
            store.open_session("S01", rig="sim")
        with pytest.raises(SessionNotOwnedError):
            store.save_checkpoint(sid, b"not mine")
        assert not (store.data_dir / "checkpoints").exists()
        out, err = proc.communicate("go\n", timeout=60)
        assert proc.returncode == 0, err
        assert "finished" in out
    finally:
        if proc.poll() is None:
            proc.kill()
    assert store.get_session(sid)["status"] == "finished"


def test_force_takes_over_and_fences_the_old_owner(store: Store) -> None:
    sid = store.open_session("S01", rig="sim")
    with store._write() as conn:  # pretend a process on another host owns it, heartbeat fresh
        conn.exec_driver_sql("UPDATE sessions SET owner_host = 'rig-pc-2', owner_pid = 4242 WHERE id = ?", (sid,))
    with pytest.raises(SessionConflictError, match="another host"):
        store.resume_session(sid)
    assert store.resume_session(sid, force=True)["owner_host"] == socket.gethostname()


def test_owner_state_rule() -> None:
    me = this_process()
    now = datetime.now(UTC)
    assert owner_state(me.host, me.pid, me.start, now, now, 300) == "self"
    if me.start is not None:  # a reused pid: same number, another process start time
        assert owner_state(me.host, me.pid, me.start + 1, now, now, 300) == "dead"
    assert owner_state("elsewhere", 1, None, now - timedelta(seconds=10), now, 300) == "remote"
    assert owner_state("elsewhere", 1, None, now - timedelta(seconds=301), now, 300) == "stale"
    assert owner_state(me.host, 2**22 + 12345, None, now, now, 300) == "dead"
    assert owner_state(None, None, None, None, now, 300) == "dead"


def test_engine_state_round_trip(store: Store) -> None:
    sid = store.open_session("S01", rig="sim", engine_state={"stage": "familiarization"})
    assert store.get_engine_state(sid) == {"stage": "familiarization"}
    before = store.get_session(sid)["heartbeat_at"]
    state = {
        "stage": "training",
        "epoch": np.int64(7),
        "x_mm_s": np.float32(140.5),
        "order": ("none", "own"),
        "gap": float("nan"),
    }
    store.set_engine_state(sid, state)
    assert store.get_engine_state(sid) == {
        "stage": "training",
        "epoch": 7,
        "x_mm_s": 140.5,
        "order": ["none", "own"],
        "gap": None,
    }
    assert store.get_session(sid)["heartbeat_at"] >= before
    with pytest.raises(TypeError, match="cannot be stored as JSON"):
        store.set_engine_state(sid, {"bad": object()})
    assert store.get_engine_state(sid)["stage"] == "training"


def test_checkpoint_round_trip_replacement_and_tampering(store: Store) -> None:
    sid = store.open_session("S01", rig="sim")
    assert store.load_checkpoint(sid) is None
    store.save_checkpoint(sid, b"one", engine_state={"epoch": 1})
    store.save_checkpoint(sid, b"two", engine_state={"epoch": 2})
    assert store.load_checkpoint(sid) == b"two"
    assert store.get_engine_state(sid) == {"epoch": 2}
    files = [p for p in (store.data_dir / "checkpoints").rglob("*") if p.is_file()]
    assert len(files) == 1 and files[0].read_bytes() == b"two"  # the old one is removed
    assert files[0].parent.name == "S01"
    files[0].write_bytes(b"twp")
    with pytest.raises(CheckpointChecksumError, match=str(files[0])):
        store.load_checkpoint(sid)


def test_a_failed_checkpoint_commit_keeps_the_previous_checkpoint(store: Store) -> None:
    sid = store.open_session("S01", rig="sim")
    store.save_checkpoint(sid, b"good state", engine_state={"epoch": 1})
    # The database fails after the new file is on disk, when the row would switch to it.
    con = sqlite3.connect(store.data_dir / "study.sqlite")
    con.execute("CREATE TRIGGER boom BEFORE INSERT ON checkpoints BEGIN SELECT RAISE(ABORT, 'power cut'); END")
    con.commit()
    con.close()
    with pytest.raises(Exception, match="power cut"):
        store.save_checkpoint(sid, b"newer state", engine_state={"epoch": 2})
    assert store.load_checkpoint(sid) == b"good state"
    assert store.get_engine_state(sid) == {"epoch": 1}
    files = [p.read_bytes() for p in (store.data_dir / "checkpoints").rglob("*") if p.is_file()]
    assert files == [b"good state"]
