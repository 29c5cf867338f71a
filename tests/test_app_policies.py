"""The Policies page: the table (subject, lineage, checksum, training episodes, test results),
marking policy-zero (the PIN when it replaces one), comparing two policies, exporting a policy
file and importing one (a tampered file is refused)."""

from __future__ import annotations

import io
import json
import uuid
import zipfile

from app_kit import PIN, app, button, copy_of, downloads, no_exception, s00_done, study_done, texts

from tahsc.subjects import Store

__all__ = ["downloads", "s00_done", "study_done"]


def _rezip(data: bytes, *, meta: dict | None = None, policy: bytes | None = None) -> bytes:
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        m = json.loads(zf.read("metadata.json"))
        p = zf.read("policy.pt")
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("metadata.json", json.dumps({**m, **(meta or {})}))
        zf.writestr("policy.pt", p if policy is None else policy)
    return buf.getvalue()


def test_policies_page(study_done, tmp_path, monkeypatch, downloads):
    data = copy_of(study_done, tmp_path)
    with Store.open(data) as store:
        zero = store.policy_zero("apptiny")
        own = next(p["id"] for p in store.list_policies("S01", study="apptiny"))
    at = app(data, monkeypatch, "app_pages/policies.py")
    no_exception(at)

    table = at.dataframe[0].value
    assert list(table["subject"]) == ["S00", "S01"]
    assert list(table["policy_zero"]) == [True, False]
    s00, s01 = table.iloc[0], table.iloc[1]
    assert s00["training_episodes"] == 2 and s01["training_episodes"] == 2
    assert len(s00["sha256"]) == 64
    assert s00["tested_on"] == "S01" and s00["test_epochs"] == 1  # S01's pre block
    assert s01["tested_on"] == "S01" and s01["test_epochs"] == 1  # S01's post block
    assert s01["lineage"] == "(trained from scratch)"
    assert s00["test_time_per_epoch_s"] > 0

    # compare: both policies' test results on S01, side by side
    cmp = at.dataframe[1].value
    row = cmp[(cmp.subject == "S01") & (cmp.measure == "time_per_epoch_s (s)")]
    assert len(row) == 1 and row.iloc[0, 2] > 0 and row.iloc[0, 3] > 0

    # export: the download is the store's export file
    at.selectbox(key="policy-pick").set_value(own).run()
    exported = next(v for k, v in downloads.items() if k.startswith("policy-apptiny-S01-v1"))
    with zipfile.ZipFile(io.BytesIO(exported)) as zf:
        assert json.loads(zf.read("metadata.json"))["id"] == own

    # policy-zero exists, so replacing it needs the PIN
    assert any("replaces it" in w for w in texts(at.warning))
    button(at, "Mark as policy-zero").click().run()
    assert any("Type the experimenter PIN" in e for e in texts(at.error))
    at.text_input(key="pin-policy-zero").input("9999")
    button(at, "Mark as policy-zero").click().run()
    assert any("Wrong PIN" in e for e in texts(at.error))
    with Store.open(data) as store:
        assert store.policy_zero("apptiny") == zero
    at.text_input(key="pin-policy-zero").input(PIN)
    button(at, "Mark as policy-zero").click().run()
    no_exception(at)
    assert any("is now the policy-zero" in s for s in texts(at.success))
    with Store.open(data) as store:
        assert store.policy_zero("apptiny") == own

    # import: a tampered file is refused and writes nothing; a good one (another store's policy,
    # here a new id over the same bytes) is imported
    at.file_uploader(key="import-file").set_value(
        ("bad.zip", _rezip(exported, policy=b"not the policy"), "application/zip")
    ).run()
    at.selectbox(key="import-subject").set_value("S01")
    button(at, "Import").click().run()
    assert any("Not imported" in e and "sha256" in e for e in texts(at.error))
    new_id = uuid.uuid4().hex
    at.file_uploader(key="import-file").set_value(
        ("other.zip", _rezip(exported, meta={"id": new_id, "parent_id": None}), "application/zip")
    )
    at.run()
    button(at, "Import").click().run()
    no_exception(at)
    assert any(f"Imported policy {new_id[:8]}" in s for s in texts(at.success))
    with Store.open(data) as store:
        ids = [p["id"] for p in store.list_policies(study="apptiny")]
    assert len(ids) == 3 and new_id in ids


def test_no_policy_yet(tmp_path, monkeypatch):
    from app_kit import new_data_dir

    at = app(new_data_dir(tmp_path), monkeypatch, "app_pages/policies.py")
    no_exception(at)
    assert any("No policy-zero yet" in i for i in texts(at.info))
