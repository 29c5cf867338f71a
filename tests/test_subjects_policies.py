"""Policies: versions and lineage, sha256 on every load, policy-zero, export/import, no pickle."""

from __future__ import annotations

import hashlib
import io
import json
import pickle
import sqlite3
import zipfile
from pathlib import Path

import pytest
from sqlalchemy import update
from sqlalchemy.exc import IntegrityError

from bench.store import synthetic_episode_meta, synthetic_samples
from tahsc.subjects import NotFoundError, PolicyChecksumError, PolicyImportError, Store, schema

HYPER = {"batch_size": 64, "gamma": 0.99, "tau": 0.01, "actor_lr": 1e-3, "critic_lr": 1e-4}


@pytest.fixture
def store(tmp_path: Path):
    s = Store.open(tmp_path / "lab")
    s.add_study("pilot", "", seed=1)
    s.add_subject("pilot", "S00")
    s.add_subject("pilot", "S01")
    yield s
    s.close()


def policy_files(store: Store) -> list[Path]:
    return (
        sorted(p for p in (store.data_dir / "policies").rglob("*") if p.is_file())
        if (store.data_dir / "policies").exists()
        else []
    )


def policy_rows(store: Store) -> int:
    con = sqlite3.connect(store.data_dir / "study.sqlite")
    try:
        return con.execute("SELECT count(*) FROM policies").fetchone()[0]
    finally:
        con.close()


def test_policy_round_trip_versions_and_lineage(store: Store) -> None:
    sid = store.open_session("S01", rig="sim")
    eids = [
        store.add_episode(synthetic_episode_meta(sid, epoch=1 + i // 2, episode=i % 2), synthetic_samples(10))
        for i in range(4)
    ]
    v1 = store.add_policy(
        "S01",
        b"weights-1",
        {"hyperparameters": HYPER, "code_version": "abc123", "architecture": {"hidden": [400, 300]}},
        trained_on_episode_ids=eids[:2],
    )
    v2 = store.add_policy("S01", b"weights-2", {"hyperparameters": HYPER}, parent_id=v1, trained_on_episode_ids=eids)
    assert store.load_policy_bytes(v1) == b"weights-1"
    assert store.load_policy_bytes(v2) == b"weights-2"
    row = store.get_policy(v1)
    assert (row["subject"], row["study"], row["version"]) == ("S01", "pilot", 1)
    assert row["sha256"] == hashlib.sha256(b"weights-1").hexdigest()
    assert row["code_version"] == "abc123"
    assert row["hyperparameters"] == HYPER
    assert row["meta"] == {"architecture": {"hidden": [400, 300]}}
    assert row["trained_on_episode_ids"] == eids[:2]
    assert row["is_policy_zero"] is False
    assert (store.data_dir / "policies" / "S01" / f"{v1}.pt").read_bytes() == b"weights-1"
    assert store.get_policy(v2)["version"] == 2
    assert [p["id"] for p in store.policy_lineage(v2)] == [v2, v1]
    assert [p["version"] for p in store.list_policies("S01")] == [1, 2]
    assert store.get_policy(v2)["code_version"]  # filled in when the caller gives none


def test_versions_count_per_subject(store: Store) -> None:
    store.add_policy("S01", b"a")
    assert store.get_policy(store.add_policy("S00", b"b"))["version"] == 1
    assert store.get_policy(store.add_policy("S01", b"c"))["version"] == 2


def test_bad_references_are_refused_and_write_nothing(store: Store) -> None:
    with pytest.raises(NotFoundError, match=r"\[41, 42\]"):
        store.add_policy("S01", b"x", trained_on_episode_ids=[41, 42])
    with pytest.raises(NotFoundError, match="policy"):
        store.add_policy("S01", b"x", parent_id="0" * 32)
    with pytest.raises(ValueError, match="non-empty bytes"):
        store.add_policy("S01", b"")
    assert policy_files(store) == [] and policy_rows(store) == 0


def test_tampered_policy_file_is_refused_naming_file_and_both_hashes(store: Store) -> None:
    pid = store.add_policy("S01", b"genuine weights")
    path = store.data_dir / "policies" / "S01" / f"{pid}.pt"
    path.write_bytes(b"genuine weightz")
    with pytest.raises(PolicyChecksumError) as err:
        store.load_policy_bytes(pid)
    msg = str(err.value)
    assert str(path) in msg
    assert hashlib.sha256(b"genuine weights").hexdigest() in msg
    assert hashlib.sha256(b"genuine weightz").hexdigest() in msg
    with pytest.raises(PolicyChecksumError):
        store.export_policy(pid, store.data_dir / "out.zip")
    assert not (store.data_dir / "out.zip").exists()
    path.unlink()
    with pytest.raises(NotFoundError, match="missing"):
        store.load_policy_bytes(pid)


def test_exactly_one_policy_zero_per_study(store: Store) -> None:
    a = store.add_policy("S00", b"a")
    b = store.add_policy("S00", b"b")
    assert store.policy_zero("pilot") is None
    store.mark_policy_zero(a)
    assert store.policy_zero("pilot") == a
    store.mark_policy_zero(b)
    assert store.policy_zero("pilot") == b
    assert [p["is_policy_zero"] for p in store.list_policies("S00")] == [False, True]
    # the database refuses a second one even if someone bypasses mark_policy_zero
    with pytest.raises(IntegrityError):
        with store._write() as conn:
            conn.execute(update(schema.policies).where(schema.policies.c.id == a).values(is_policy_zero=True))
    # another study has its own
    store.add_study("other", "", seed=2)
    store.add_subject("other", "S00")
    c = store.add_policy("S00", b"c", study="other")
    store.mark_policy_zero(c)
    assert (store.policy_zero("pilot"), store.policy_zero("other")) == (b, c)


def test_a_tampered_policy_cannot_become_policy_zero(store: Store) -> None:
    pid = store.add_policy("S00", b"a")
    (store.data_dir / "policies" / "S00" / f"{pid}.pt").write_bytes(b"evil")
    with pytest.raises(PolicyChecksumError):
        store.mark_policy_zero(pid)
    assert store.policy_zero("pilot") is None


def test_export_import_round_trip(store: Store, tmp_path: Path) -> None:
    parent = store.add_policy("S00", b"generic")
    pid = store.add_policy(
        "S00", b"policy-zero bytes", {"hyperparameters": HYPER, "code_version": "v9"}, parent_id=parent
    )
    store.mark_policy_zero(pid)
    out = store.export_policy(pid, tmp_path / "exports" / "policy-zero.zip")
    with zipfile.ZipFile(out) as zf:
        assert sorted(zf.namelist()) == ["metadata.json", "policy.pt"]
        meta = json.loads(zf.read("metadata.json"))
        assert zf.read("policy.pt") == b"policy-zero bytes"
    assert meta["sha256"] == hashlib.sha256(b"policy-zero bytes").hexdigest()
    assert (meta["id"], meta["subject"], meta["study"], meta["version"]) == (pid, "S00", "pilot", 2)
    assert (meta["parent_id"], meta["is_policy_zero"], meta["code_version"]) == (parent, True, "v9")
    assert meta["hyperparameters"] == HYPER and meta["format"] == "tahsc-policy"

    with Store.open(tmp_path / "site-b") as other:
        other.add_study("replication", "", seed=3)
        other.add_subject("replication", "S04")
        new_id = other.import_policy(out, subject="S04")
        assert new_id == pid  # the same policy keeps its id across stores
        assert other.load_policy_bytes(new_id) == b"policy-zero bytes"
        row = other.get_policy(new_id)
        assert (row["subject"], row["version"], row["sha256"]) == ("S04", 1, meta["sha256"])
        assert row["parent_id"] is None  # the parent is not in this store ...
        assert row["imported_from"]["parent_id"] == parent  # ... but the lineage is kept
        assert row["imported_from"]["study"] == "pilot"
        assert row["is_policy_zero"] is False
        assert other.import_policy(out, subject="S04") == pid  # idempotent
        assert len(other.list_policies()) == 1


def _rewrite_export(src: Path, dst: Path, *, data: bytes | None = None, meta_patch: dict | None = None) -> None:
    with zipfile.ZipFile(src) as zf:
        meta = json.loads(zf.read("metadata.json"))
        blob = zf.read("policy.pt")
    meta.update(meta_patch or {})
    with zipfile.ZipFile(dst, "w") as zf:
        zf.writestr("metadata.json", json.dumps(meta))
        zf.writestr("policy.pt", blob if data is None else data)


@pytest.fixture
def target(tmp_path: Path):
    s = Store.open(tmp_path / "target")
    s.add_study("replication", "", seed=3)
    s.add_subject("replication", "S04")
    yield s
    s.close()


def test_import_of_tampered_bytes_is_refused_and_writes_nothing(store: Store, target: Store, tmp_path: Path) -> None:
    pid = store.add_policy("S00", b"genuine")
    good = store.export_policy(pid, tmp_path / "good.zip")
    bad = tmp_path / "bad.zip"
    _rewrite_export(good, bad, data=b"malicious")  # valid zip, bytes differ from metadata sha256
    with pytest.raises(PolicyChecksumError) as err:
        target.import_policy(bad, subject="S04")
    assert hashlib.sha256(b"genuine").hexdigest() in str(err.value)
    assert hashlib.sha256(b"malicious").hexdigest() in str(err.value)
    assert policy_rows(target) == 0 and policy_files(target) == []


def test_import_of_a_corrupted_zip_is_refused_and_writes_nothing(store: Store, target: Store, tmp_path: Path) -> None:
    pid = store.add_policy("S00", b"genuine bytes of a policy " * 20)
    raw = bytearray(store.export_policy(pid, tmp_path / "good.zip").read_bytes())
    at = raw.find(b"genuine bytes")
    raw[at] ^= 0xFF  # a flipped bit inside the stored policy.pt
    (tmp_path / "flipped.zip").write_bytes(bytes(raw))
    with pytest.raises((PolicyImportError, PolicyChecksumError)):
        target.import_policy(tmp_path / "flipped.zip", subject="S04")
    (tmp_path / "junk.zip").write_bytes(b"not a zip at all")
    with pytest.raises(PolicyImportError, match="not a readable"):
        target.import_policy(tmp_path / "junk.zip", subject="S04")
    assert policy_rows(target) == 0 and policy_files(target) == []


def test_import_refuses_malformed_metadata(store: Store, target: Store, tmp_path: Path) -> None:
    pid = store.add_policy("S00", b"genuine")
    good = store.export_policy(pid, tmp_path / "good.zip")
    for patch in (
        {"id": "../../../etc/x"},
        {"format": "other"},
        {"format_version": 2},
        {"sha256": "abc"},
        {"hyperparameters": "oops"},
    ):
        bad = tmp_path / "bad.zip"
        _rewrite_export(good, bad, meta_patch=patch)
        with pytest.raises(PolicyImportError):
            target.import_policy(bad, subject="S04")
    with zipfile.ZipFile(tmp_path / "extra.zip", "w") as zf:
        with zipfile.ZipFile(good) as src:
            for n in src.namelist():
                zf.writestr(n, src.read(n))
        zf.writestr("../evil.sh", "rm -rf /")
    with pytest.raises(PolicyImportError, match="exactly policy.pt and metadata.json"):
        target.import_policy(tmp_path / "extra.zip", subject="S04")
    assert policy_rows(target) == 0 and policy_files(target) == []
    assert not (tmp_path / "evil.sh").exists()


def test_import_refuses_a_different_policy_under_an_existing_id(store: Store, tmp_path: Path) -> None:
    pid = store.add_policy("S00", b"genuine")
    good = store.export_policy(pid, tmp_path / "good.zip")
    forged = tmp_path / "forged.zip"
    _rewrite_export(good, forged, data=b"other", meta_patch={"sha256": hashlib.sha256(b"other").hexdigest()})
    with pytest.raises(PolicyImportError, match="same id"):
        store.import_policy(forged, subject="S01")
    assert store.load_policy_bytes(pid) == b"genuine" and policy_rows(store) == 1


class _Trap:
    """Unpickling this creates a file: proof that something unpickled the bytes."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def test_the_store_never_unpickles_policy_bytes(store: Store, target: Store, tmp_path: Path) -> None:
    marker = tmp_path / "unpickled.txt"
    data = pickle.dumps(_Trap(marker))
    pid = store.add_policy("S00", data)
    store.mark_policy_zero(pid)
    assert store.load_policy_bytes(pid) == data
    out = store.export_policy(pid, tmp_path / "trap.zip")
    target.import_policy(out, subject="S04")
    assert target.load_policy_bytes(pid) == data
    assert not marker.exists()
    pickle.loads(data).close()  # the trap does work: loading it creates the file
    assert marker.exists()


def test_export_file_is_self_describing_json(store: Store, tmp_path: Path) -> None:
    pid = store.add_policy("S00", b"x", {"hyperparameters": HYPER})
    with zipfile.ZipFile(store.export_policy(pid, tmp_path / "p.zip")) as zf:
        meta = json.load(io.BytesIO(zf.read("metadata.json")))
    for key in (
        "id",
        "subject",
        "study",
        "version",
        "parent_id",
        "trained_on_episode_ids",
        "hyperparameters",
        "code_version",
        "sha256",
        "created_at",
        "is_policy_zero",
        "size_bytes",
        "meta",
        "format_version",
        "exported_at",
    ):
        assert key in meta, key
    assert meta["created_at"].endswith("Z")
