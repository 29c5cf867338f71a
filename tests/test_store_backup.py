"""Backups of the store (subjects.backup, `tahsc store backup / verify / restore`): taken while a
simulated session writes, each is a consistent snapshot that verifies and holds exactly the
episodes the store had up to that moment; automatic backups at block ends are rotated; a damaged
store is never backed up over good backups; verify finds a changed file; restore keeps what it
replaces."""

from __future__ import annotations

import os
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
from protocol_kit import tiny_protocol

from bench.store import synthetic_episode_meta, synthetic_samples
from tahsc.subjects import Store, StoreError
from tahsc.subjects.backup import BlockBackups, backup_store, list_backups, restore_backup, rotate_backups, verify
from tahsc.subjects.tables import episodes_table, samples_table

ROOT = Path(__file__).resolve().parents[1]
TAHSC = str(Path(sys.executable).with_name("tahsc"))
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def tahsc(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([TAHSC, *args], capture_output=True, text=True, cwd=ROOT, env=ENV, timeout=600)


def tables_of(data: Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    with Store.open(data, read_only=True) as store:
        e = episodes_table(store)
        return e, samples_table(store, e["episode_id"].tolist())


@pytest.fixture(scope="module")
def live_backups(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Path]]:
    """A simulated study run by `tahsc study run` in another process, backed up from this one
    every few tenths of a second while it writes. Returns (its data dir, the backups)."""
    tmp = tmp_path_factory.mktemp("live")
    proto = tmp / "tiny.toml"
    proto.write_text(tiny_protocol(11))
    data = tmp / "data"
    proc = subprocess.Popen(
        [
            TAHSC,
            "study",
            "run",
            "--simulated",
            "--protocol",
            str(proto),
            "--subjects",
            "1",
            "--data",
            str(data),
            "--quiet",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        env=ENV,
    )
    backups = []
    try:
        while proc.poll() is None:
            if (data / "study.sqlite").is_file():
                try:
                    backups.append(backup_store(data, tmp / f"b{len(backups):03d}.sqlite").path)
                except StoreError:  # the first moments: the store is being created
                    pass
            time.sleep(0.3)
        out, err = proc.communicate()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    return data, backups


def test_a_backup_taken_while_a_session_writes_verifies_and_matches_up_to_its_moment(live_backups, tmp_path):
    data, backups = live_backups
    final_e, final_s = tables_of(data)
    partial = 0
    for i, backup in enumerate(backups):
        report = verify(backup)
        assert report.ok, (backup, report.problems)
        assert report.is_backup
        restored = restore_backup(backup, tmp_path / f"r{i}")["db"].parent
        e, s = tables_of(restored)
        n = len(e)
        assert n <= len(final_e)
        if n == 0:  # taken before the first episode (an empty table has no column types)
            continue
        # the same episodes, in the same order, with the same values and samples, as the store
        # had when the backup was taken: the first n of the finished study
        pd.testing.assert_frame_equal(e, final_e.iloc[:n].reset_index(drop=True))
        ids = set(e["episode_id"])
        pd.testing.assert_frame_equal(s, final_s[final_s["episode_id"].isin(ids)].reset_index(drop=True))
        partial += 0 < n < len(final_e)
    assert partial >= 2, f"only {partial} of {len(backups)} backups fell inside the run"


def test_a_restored_mid_run_backup_passes_store_verify(live_backups, tmp_path):
    data, backups = live_backups
    mid = [b for b in backups if 0 < verify(b).counts.get("episodes", 0) < verify(data).counts["episodes"]]
    target = tmp_path / "restored"
    proc = tahsc("store", "restore", "--from", str(mid[len(mid) // 2]), "--data", str(target))
    assert proc.returncode == 0, proc.stderr
    proc = tahsc("store", "verify", "--data", str(target))
    assert proc.returncode == 0 and ": ok" in proc.stdout, (proc.stdout, proc.stderr)
    # the policy, checkpoint and demonstration files came back with it
    assert verify(target).files_checked >= 2


def test_the_run_took_automatic_backups_at_block_ends_and_kept_the_newest(live_backups):
    data, _ = live_backups
    auto = [p for p in list_backups(data) if p.name.endswith("-auto.sqlite")]
    assert 1 <= len(auto) <= 5
    assert verify(auto[-1]).counts["episodes"] == verify(data).counts["episodes"]


# ---- rotation, refusals, verify, restore (a small store written here) -----------------------------
@pytest.fixture
def store_dir(tmp_path: Path) -> Path:
    data = tmp_path / "data"
    with Store.open(data) as store:
        store.add_study("tiny", tiny_protocol(3), 3)
        store.add_subject("tiny", "S00")
        sid = store.open_session("S00", rig="sim", study="tiny")
        store.add_episode(synthetic_episode_meta(sid), synthetic_samples(50))
        store.add_policy("S00", b"weights" * 100, study="tiny")
    return data


def test_block_backups_take_one_per_block_end_and_rotate(store_dir):
    warnings: list[str] = []
    auto = BlockBackups(store_dir, keep=3, warn=warnings.append)
    manual = backup_store(store_dir).path
    keys = [("S00", 0, 0)] * 3 + [("S00", 1, 0)] * 2 + [("S00", 1, 1), ("S01", 0, 0)] + [("S01", 1, 0)] * 2
    taken = [auto.episode(k) is not None for k in keys]
    assert taken == [False, False, False, True, False, True, True, True, False]
    assert auto.end() is not None and auto.end() is None  # nothing new since: no second one
    assert len(auto.taken) == 5 and not warnings
    kept = list_backups(store_dir)
    assert manual in kept  # a backup by hand is never rotated out
    assert [p for p in kept if p.name.endswith("-auto.sqlite")] == [i.path for i in auto.taken[-3:]]
    assert rotate_backups(store_dir, keep=1) == [i.path for i in auto.taken[-3:-1]]


def test_a_damaged_store_is_not_backed_up_and_the_good_backups_stay(store_dir):
    good = backup_store(store_dir, automatic=True, keep=1).path
    with open(store_dir / "study.sqlite", "r+b") as f:
        f.write(bytes(100))
    warnings: list[str] = []
    auto = BlockBackups(store_dir, keep=1, warn=warnings.append)
    auto.episode(1)
    assert auto.episode(2) is None  # refused, said, the run goes on
    assert len(warnings) == 1 and "is damaged" in warnings[0]
    assert list_backups(store_dir) == [good] and verify(good).ok
    proc = tahsc("store", "backup", "--data", str(store_dir))
    assert proc.returncode == 2 and "is damaged" in proc.stderr and "Traceback" not in proc.stderr
    assert list_backups(store_dir) == [good]


def test_verify_finds_a_changed_or_missing_file(store_dir):
    assert verify(store_dir).ok
    with Store.open(store_dir) as store:
        policy = store.list_policies("S00", study="tiny")[0]
    path = store_dir / policy["path"]
    path.write_bytes(b"tampered")
    report = verify(store_dir)
    assert not report.ok and policy["path"] in report.problems[0] and "sha256" in report.problems[0]
    proc = tahsc("store", "verify", "--data", str(store_dir))
    assert proc.returncode == 1 and "does not match its recorded sha256" in proc.stdout
    path.unlink()
    assert "is missing" in verify(store_dir).problems[0]


def test_restore_moves_the_store_it_replaces_aside_and_puts_the_files_back(store_dir, tmp_path):
    backup = backup_store(store_dir).path
    with Store.open(store_dir) as store:
        store.add_subject("tiny", "S01")  # after the backup
        policy = store.list_policies("S00", study="tiny")[0]
    (store_dir / policy["path"]).unlink()
    done = restore_backup(backup, store_dir)
    assert done["files_written"] == [policy["path"]]
    aside = done["moved_aside"]
    with Store.open(store_dir, read_only=True) as store:
        assert [s["code"] for s in store.list_subjects("tiny")] == ["S00"]
        store.load_policy_bytes(policy["id"])  # verified against its sha256
    with Store.open(aside, read_only=True) as old:  # the replaced store is all there
        assert [s["code"] for s in old.list_subjects("tiny")] == ["S00", "S01"]
    assert verify(store_dir).ok


def test_restore_refuses_a_file_that_is_not_a_backup(store_dir, tmp_path):
    with pytest.raises(ValueError, match="not a backup"):
        restore_backup(store_dir / "study.sqlite", tmp_path / "other")
    assert not (tmp_path / "other").exists()
    con = sqlite3.connect(tmp_path / "junk.sqlite")
    con.execute("CREATE TABLE x (a)")
    con.close()
    assert not verify(tmp_path / "junk.sqlite").ok
