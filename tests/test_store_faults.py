"""The store under faults, through the command line as a user meets them: a truncated file, a
zeroed header, random bytes over its pages, a read-only data directory, a directory with no store.

Every refusal: a non-zero exit, one paragraph naming the file and the advice (restore a backup,
salvage), no traceback, and nothing created or changed (the directory's files byte for byte, no
output directory). The read-only directory is the opposite case: an archived study there is
exported and its status shown, and nothing is written next to it."""

from __future__ import annotations

import hashlib
import os
import random
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pandas as pd
import pytest
from protocol_kit import tiny_protocol

from bench.store import synthetic_episode_meta, synthetic_samples
from tahsc.subjects import Store
from tahsc.subjects.tables import episodes_table

ROOT = Path(__file__).resolve().parents[1]
TAHSC = str(Path(sys.executable).with_name("tahsc"))
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}
N_EPISODES = 6


def tahsc(*args: str, read_only: Path | None = None) -> subprocess.CompletedProcess:
    """`tahsc *args`; with `read_only`, that directory is a read-only medium for the command: as
    root (whom permissions do not stop) a read-only bind mount in a mount namespace of its own,
    else the directory's write permission taken away (by the caller)."""
    cmd = [TAHSC, *args]
    if read_only is not None and os.geteuid() == 0:
        cmd = [
            "unshare",
            "-m",
            "sh",
            "-c",
            'mount --bind "$0" "$0" && mount -o remount,ro,bind "$0" "$0" && exec "$@"',
            str(read_only),
            *cmd,
        ]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=ENV, timeout=300)


def read_only_medium_available() -> bool:
    if os.geteuid() != 0:
        return True
    probe = Path(tempfile.mkdtemp(prefix="tahsc-ro-probe-"))
    try:
        proc = subprocess.run(
            [
                "unshare",
                "-m",
                "sh",
                "-c",
                'mount --bind "$0" "$0" && mount -o remount,ro,bind "$0" "$0" && ! touch "$0/x" 2>/dev/null',
                str(probe),
            ],
            capture_output=True,
            timeout=30,
        )
        return proc.returncode == 0
    except (OSError, subprocess.SubprocessError):
        return False
    finally:
        shutil.rmtree(probe)


def snapshot(folder: Path) -> dict[str, str]:
    """Every file under `folder` (relative path -> sha256): what must not change."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def good_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real store: one study, one subject, a finished session of N_EPISODES episodes with
    their samples, closed cleanly (no write-ahead log left)."""
    data = tmp_path_factory.mktemp("good") / "data"
    with Store.open(data) as store:
        store.add_study("tiny", tiny_protocol(3), 3)
        store.add_subject("tiny", "S00")
        sid = store.open_session("S00", rig="sim", study="tiny")
        for k in range(N_EPISODES):
            store.add_episode(
                synthetic_episode_meta(sid, epoch=k // 2 + 1, episode=k % 2, direction=1 if k % 2 == 0 else -1),
                synthetic_samples(400, seed=k),
            )
        store.finish_session(sid)
    assert not (data / "study.sqlite-wal").exists()
    return data


def _truncate(db: Path) -> None:
    with open(db, "r+b") as f:
        f.truncate(db.stat().st_size // 2)


def _zero_header(db: Path) -> None:
    with open(db, "r+b") as f:
        f.write(bytes(100))


def _random_bytes(db: Path) -> None:
    """Random bytes over three whole pages past the first (the header stays valid). Random
    bytes sprinkled thinly may land only in stored values (a sample's float changes unseen: no
    check can find that); over whole pages they break b-trees, as a bad sector or a torn copy
    does."""
    data = bytearray(db.read_bytes())
    rng = random.Random(7)
    page = 4096
    n_pages = len(data) // page
    for k in (2, n_pages // 2, n_pages - 2):
        data[k * page : (k + 1) * page] = bytes(rng.randrange(256) for _ in range(page))
    db.write_bytes(bytes(data))


FAULTS = {"truncated": _truncate, "zeroed header": _zero_header, "random bytes": _random_bytes}
PROBLEM = {
    "truncated": ("shorter than its header says",),
    "zeroed header": ("not a SQLite database header",),
    "random bytes": ("damaged pages", "cannot read it", "bytes inside the file were changed"),
}
"""What the paragraph says is wrong. Random bytes either break a b-tree (found by the check on
open) or only a stored value (found when it is read); which, depends on where they land."""
COMMANDS = {
    "export": lambda d, out: ["export", "--data", str(d), "--out", str(out)],
    "report": lambda d, out: ["report", "--data", str(d), "--out", str(out)],
    "status": lambda d, out: ["study", "status", "--data", str(d)],
    "resume": lambda d, out: ["study", "resume", "--data", str(d), "--quiet"],
    "verify": lambda d, out: ["store", "verify", "--data", str(d)],
    "backup": lambda d, out: ["store", "backup", "--data", str(d)],
}


def assert_refused(proc: subprocess.CompletedProcess, *names: str | tuple[str, ...]) -> None:
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr, proc.stderr
    assert proc.stderr.startswith("tahsc: error: "), proc.stderr
    assert proc.stderr.count("\n") == 1, proc.stderr  # one paragraph
    for name in names:
        assert any(n in proc.stderr for n in ((name,) if isinstance(name, str) else name)), (name, proc.stderr)
    assert "complete" not in proc.stdout and "wrote" not in proc.stdout, proc.stdout


CASES = [("truncated", c) for c in COMMANDS] + [
    (f, c) for f in ("zeroed header", "random bytes") for c in ("export", "resume")
]
"""Every command on the truncated file (the check on open is shared), the two reading and
writing ones on the other faults (resume once said "complete" on random bytes)."""


@pytest.mark.parametrize(("fault", "command"), CASES)
def test_a_damaged_store_is_refused_with_the_file_and_the_advice(good_store, tmp_path, fault, command):
    data = tmp_path / "data"
    shutil.copytree(good_store, data)
    FAULTS[fault](data / "study.sqlite")
    before = snapshot(data)
    out = tmp_path / "out"

    proc = tahsc(*COMMANDS[command](data, out))

    assert_refused(
        proc,
        f"{data / 'study.sqlite'} is damaged",
        PROBLEM[fault],
        "restore the newest backup",
        ".recover",
        "tahsc store verify",
    )
    assert snapshot(data) == before  # nothing changed, nothing created beside the file
    assert not out.exists()


def test_the_advice_names_the_newest_backup_when_there_is_one(good_store, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(good_store, data)
    assert tahsc("store", "backup", "--data", str(data)).returncode == 0
    newest = sorted((data / "backups").glob("study-*.sqlite"))[-1]
    _truncate(data / "study.sqlite")
    proc = tahsc("export", "--data", str(data), "--out", str(tmp_path / "out"))
    assert_refused(proc, f"restore the newest backup, {newest}")


@pytest.mark.parametrize("command", ["export", "report", "status", "resume"])
def test_a_directory_without_a_store_is_an_error_and_nothing_is_created(tmp_path, command):
    data = tmp_path / "empty"
    data.mkdir()
    out = tmp_path / "out"
    proc = tahsc(*COMMANDS[command](data, out))
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr
    assert str(data) in proc.stderr and "holds no study store" in proc.stderr, proc.stderr
    assert list(data.iterdir()) == [] and not out.exists()
    # a directory that does not exist is not created either
    missing = tmp_path / "missing"
    proc = tahsc(*COMMANDS[command](missing, out))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert str(missing) in proc.stderr and not missing.exists() and not out.exists()


def test_a_store_with_no_study_is_not_exported_as_empty_tables(tmp_path):
    data = tmp_path / "data"
    Store.open(data).close()  # what `tahsc report` used to leave behind: tables, no study
    proc = tahsc("export", "--data", str(data), "--out", str(tmp_path / "out"))
    assert proc.returncode == 2 and "no study in it" in proc.stderr, proc.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.skipif(
    not read_only_medium_available(),
    reason="as root without mount namespaces nothing here can make a directory read-only",
)
def test_an_archived_study_on_a_read_only_medium_is_exported_and_its_status_shown(good_store, tmp_path):
    """A data directory on a read-only medium: export, status and verify work; a command that
    writes is refused plainly; nothing is written there (SQLite leaves no log or shared-memory
    file beside the database)."""
    data = tmp_path / "data"
    shutil.copytree(good_store, data)
    if os.geteuid() != 0:
        for p in [data, *data.rglob("*")]:
            os.chmod(p, 0o555 if p.is_dir() else 0o444)
    before = snapshot(data)
    out = tmp_path / "out"
    try:
        proc = tahsc("export", "--data", str(data), "--out", str(out), read_only=data)
        assert proc.returncode == 0, proc.stderr
        episodes = pd.read_csv(out / "episodes.csv")
        reference = shutil.copytree(good_store, tmp_path / "reference")
        with Store.open(reference, read_only=True) as store:
            expected = episodes_table(store)
        assert len(episodes) == N_EPISODES
        assert episodes["episode_id"].tolist() == expected["episode_id"].tolist()
        assert episodes["duration_s"].tolist() == pytest.approx(expected["duration_s"].tolist())

        proc = tahsc("study", "status", "--data", str(data), read_only=data)
        assert proc.returncode == 0, proc.stderr
        line = next(ln for ln in proc.stdout.splitlines() if ln.strip().startswith("S00"))
        assert "not recorded" in line and "pre · none · successful" in line, proc.stdout

        proc = tahsc("store", "verify", "--data", str(data), read_only=data)
        assert proc.returncode == 0 and ": ok" in proc.stdout, (proc.stdout, proc.stderr)

        proc = tahsc("study", "resume", "--data", str(data), "--quiet", read_only=data)
        assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
        assert str(data) in proc.stderr, proc.stderr
        assert snapshot(data) == before
        assert sorted(p.name for p in data.iterdir()) == ["study.sqlite"]
    finally:
        for p in [data, *data.rglob("*")]:
            os.chmod(p, 0o755 if p.is_dir() else 0o644)


def test_read_only_opening_never_writes_and_refuses_a_write(good_store, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(good_store, data)
    before = snapshot(data)
    with Store.open(data, read_only=True) as store:
        assert len(store.list_subjects("tiny")) == 1
        with pytest.raises(RuntimeError, match="opened read-only"):
            store.add_subject("tiny", "S01")
    assert {k: v for k, v in snapshot(data).items() if not k.startswith("study.sqlite-")} == before
    assert Store.open(data).list_subjects("tiny")[0]["code"] == "S00"  # and it opens for writing


def test_an_older_store_opened_read_only_is_read_as_it_is(good_store, tmp_path):
    """An archived store of schema 2 (before declined questionnaires): read-only opening does
    not upgrade it (nothing is written) and reads the newer table as empty."""
    import sqlite3

    from tahsc.subjects.tables import export_csv

    data = tmp_path / "data"
    shutil.copytree(good_store, data)
    con = sqlite3.connect(data / "study.sqlite")
    con.execute("DROP TABLE questionnaire_declines")
    con.execute("UPDATE schema_version SET version = 2")
    con.commit()
    con.close()
    before = snapshot(data)
    with Store.open(data, read_only=True) as store:
        assert store.list_declined_questionnaires() == []
        paths = export_csv(store, tmp_path / "out")
    assert pd.read_csv(paths["questionnaires_declined"]).empty
    assert len(pd.read_csv(paths["episodes"])) == N_EPISODES
    assert {k: v for k, v in snapshot(data).items() if not k.startswith("study.sqlite-")} == before
    with Store.open(data) as store:  # opened for writing, it is upgraded (the step only adds)
        assert store.list_declined_questionnaires() == []
    con = sqlite3.connect(data / "study.sqlite")
    assert [v for (v,) in con.execute("SELECT version FROM schema_version ORDER BY version")][-1] == 3
    con.close()


def test_bytes_changed_inside_a_stored_text_are_refused_when_read(good_store, tmp_path):
    """The b-trees intact (the check on open passes), a stored text no longer text: the command
    that reads it refuses with the same paragraph, not a decoding error."""
    data = tmp_path / "data"
    shutil.copytree(good_store, data)
    db = data / "study.sqlite"
    raw = db.read_bytes()
    word = b"demos_per_direction"  # inside the study's protocol text
    assert raw.count(word) == 1
    db.write_bytes(raw.replace(word, b"\xff" * len(word)))
    before = snapshot(data)
    proc = tahsc("study", "status", "--data", str(data))
    assert_refused(proc, f"{db} is damaged", "bytes inside the file were changed", "restore the newest backup")
    assert "codec" not in proc.stderr and "'protocol_toml'" in proc.stderr
    # the file is as it was (a read-only reader past the check leaves SQLite's side files)
    assert {k: v for k, v in snapshot(data).items() if not k.startswith("study.sqlite-")} == before
