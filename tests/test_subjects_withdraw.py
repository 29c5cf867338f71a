"""A subject withdraws consent: their rows and files go (one transaction, then the files), a
tombstone keeps the code from reuse, the refusals, crash safety, the CLI, and the tables after."""

from __future__ import annotations

import hashlib
import json
import sqlite3
from pathlib import Path

import pytest

from bench.store import synthetic_episode_meta, synthetic_samples
from tahsc.subjects import (
    NotFoundError,
    SessionConflictError,
    Store,
    WithdrawalIncompleteError,
    WithdrawalRefusedError,
    schema,
)
from tahsc.subjects.tables import episodes_table, export_csv, questionnaires_table

TLX = {k: 40.0 for k in ("mental", "physical", "temporal", "performance", "effort", "frustration")}
TABLES = ("subjects", "sessions", "episodes", "samples", "questionnaires", "policies", "checkpoints")


def populate(
    store: Store, code: str, zero: str | None = None, parent: str | None = None, *, finish: bool = True
) -> dict:
    """One session of `code`: 2 episodes (one with policy-zero if given), samples, a NASA-TLX,
    a checkpoint, a demos file named in the engine state, a task image, and an own policy."""
    sid = store.open_session(code, rig="sim", study="pilot")
    root = store.data_dir
    demos = f"demos/{code}/session-{sid:05d}.npz"
    (root / demos).parent.mkdir(parents=True, exist_ok=True)
    (root / demos).write_bytes(b"demos of " + code.encode())
    frame = f"frames/{code}/episode-{sid:05d}.png"
    (root / frame).parent.mkdir(parents=True, exist_ok=True)
    (root / frame).write_bytes(b"png of " + code.encode())
    e1 = store.add_episode(synthetic_episode_meta(sid, first_frame_path=frame), synthetic_samples(20))
    extra = {} if zero is None else {"condition": "policy-zero", "policy_id": zero, "mean_force_n": 0.5}
    e2 = store.add_episode(synthetic_episode_meta(sid, episode=1, direction=-1, **extra), synthetic_samples(15, seed=1))
    store.set_engine_state(sid, {"cursor": 2, "demos": {"path": demos, "sha256": "x"}})
    store.save_checkpoint(sid, b"checkpoint of " + code.encode())
    store.add_questionnaire(code, "pre", "none", TLX, study="pilot")
    pid = store.add_policy(
        code,
        b"policy of " + code.encode(),
        {"hyperparameters": {}},
        parent_id=parent,
        trained_on_episode_ids=[e1, e2],
        study="pilot",
    )
    if finish:
        store.finish_session(sid)
    return {"session": sid, "policy": pid, "episodes": [e1, e2]}


@pytest.fixture
def lab(tmp_path: Path):
    store = Store.open(tmp_path / "lab")
    store.add_study("pilot", "# protocol\n", seed=1)
    store.add_study("other", "# protocol\n", seed=2)
    for code in ("S00", "S01", "S02"):
        store.add_subject(
            "pilot", code, age_band="25-29", handedness="left", sex="female", consent_at="2024-05-01T10:00:00Z"
        )
    store.add_subject("other", "S01")  # same code in another study: untouched
    made = {"S00": populate(store, "S00")}
    store.mark_policy_zero(made["S00"]["policy"])
    zero = made["S00"]["policy"]
    made["S01"] = populate(store, "S01", zero)
    made["S02"] = populate(store, "S02", zero)
    sid = store.open_session("S01", rig="sim", study="other")
    store.add_episode(synthetic_episode_meta(sid), synthetic_samples(5))
    store.save_checkpoint(sid, b"other study's checkpoint")
    store.finish_session(sid)
    yield store, made
    store.close()


def counts(store: Store, study: str, code: str) -> dict[str, int]:
    con = sqlite3.connect(store.data_dir / "study.sqlite")
    subj = "(SELECT s.id FROM subjects s JOIN studies st ON s.study_id = st.id WHERE st.name = ? AND s.code = ?)"
    sess = f"(SELECT id FROM sessions WHERE subject_id IN {subj})"
    eps = f"(SELECT id FROM episodes WHERE session_id IN {sess})"
    queries = {
        "subjects": f"SELECT count(*) FROM subjects WHERE id IN {subj}",
        "sessions": f"SELECT count(*) FROM sessions WHERE id IN {sess}",
        "episodes": f"SELECT count(*) FROM episodes WHERE id IN {eps}",
        "samples": f"SELECT count(*) FROM samples WHERE episode_id IN {eps}",
        "questionnaires": f"SELECT count(*) FROM questionnaires WHERE subject_id IN {subj}",
        "policies": f"SELECT count(*) FROM policies WHERE subject_id IN {subj}",
        "checkpoints": f"SELECT count(*) FROM checkpoints WHERE session_id IN {sess}",
    }
    try:
        return {k: con.execute(q, (study, code)).fetchone()[0] for k, q in queries.items()}
    finally:
        con.close()


def files(store: Store) -> dict[str, str]:
    """Every file under the data dir but the database, with its sha256."""
    return {
        p.relative_to(store.data_dir).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(store.data_dir.rglob("*"))
        if p.is_file() and not p.name.startswith("study.sqlite")
    }


def of(code: str, names) -> set[str]:
    return {n for n in names if f"/{code}/" in n}


def test_withdrawal_deletes_that_subjects_rows_and_files_and_nothing_else(lab):
    store, made = lab
    before = {(st, c): counts(store, st, c) for st, c in (("pilot", "S00"), ("pilot", "S02"), ("other", "S01"))}
    assert counts(store, "pilot", "S01") == {
        "subjects": 1,
        "sessions": 1,
        "episodes": 2,
        "samples": 35,
        "questionnaires": 1,
        "policies": 1,
        "checkpoints": 1,
    }
    files_before = files(store)
    mine = of("S01", files_before)
    other_study_ckpt = {n for n in mine if "-00004-" in n}  # the other study's S01 session
    mine -= other_study_ckpt
    assert {n.split("/")[0] for n in mine} == {"policies", "checkpoints", "demos", "frames"}

    report = store.withdraw_subject("pilot", "S01", reason="asked by e-mail")

    assert report["deleted"] == {
        "samples": 35,
        "episodes": 2,
        "checkpoints": 1,
        "questionnaires": 1,
        "policies": 1,
        "sessions": 1,
        "subjects": 1,
    }
    assert sorted(report["files"]) == sorted(mine)
    assert counts(store, "pilot", "S01") == dict.fromkeys(TABLES, 0)
    for key, c in before.items():
        assert counts(store, *key) == c  # other subjects, and S01 of the other study, untouched
    after = files(store)
    assert set(after) == set(files_before) - mine
    assert all(after[n] == files_before[n] for n in after)  # no other file changed
    assert not (store.data_dir / "policies" / "S01").exists()
    assert (store.data_dir / "checkpoints" / "S01").is_dir()  # still holds the other study's
    [w] = store.list_withdrawals("pilot")
    assert (w["code"], w["reason"], w["pending_files"]) == ("S01", "asked by e-mail", [])
    assert w["withdrawn_at"] is not None
    # the tombstone holds no data of the subject: only these columns exist
    assert [c.name for c in schema.withdrawals.c] == [
        "id",
        "study_id",
        "code",
        "withdrawn_at",
        "reason",
        "pending_files",
    ]
    with pytest.raises(NotFoundError):
        store.get_policy(made["S01"]["policy"])
    assert [s["code"] for s in store.list_subjects("pilot")] == ["S00", "S02"]
    # the tidy tables: a withdrawn subject simply has no rows
    assert set(episodes_table(store, "pilot")["subject"]) == {"S00", "S02"}
    assert set(questionnaires_table(store, "pilot")["subject"]) == {"S00", "S02"}


def test_the_tombstone_blocks_reuse_of_the_code(lab):
    store, _ = lab
    store.withdraw_subject("pilot", "S02")
    with pytest.raises(ValueError, match="withdrew consent.*never reused"):
        store.add_subject("pilot", "S02")
    assert store.add_subject("pilot") == "S03"  # the generator skips the withdrawn code too
    assert store.withdrawn_codes("pilot") == {"S02"}
    assert store.add_subject("other", "S02") == "S02"  # another study's codes are its own
    # withdrawing again only finishes what was left: nothing to do
    again = store.withdraw_subject("pilot", "S02")
    assert again["already_withdrawn"] and again["files"] == []
    assert len(store.list_withdrawals("pilot")) == 1


def test_refusals_delete_nothing(lab):
    store, made = lab
    rows = {c: counts(store, "pilot", c) for c in ("S00", "S01", "S02")}
    before = files(store)
    with pytest.raises(NotFoundError, match="no subject 'S09' in study 'pilot'"):
        store.withdraw_subject("pilot", "S09")
    with pytest.raises(ValueError, match="refused"):
        store.withdraw_subject("pilot", "../S01")
    # Subject 0 owns policy-zero, which S01's and S02's sessions use
    with pytest.raises(
        WithdrawalRefusedError,
        match=r"owns policy-zero.*S01, S02.*Mark another "
        r"policy as policy-zero.*whole study",
    ):
        store.withdraw_subject("pilot", "S00")
    # a running session
    sid = store.open_session("S02", rig="sim", study="pilot")
    with pytest.raises(SessionConflictError, match="running session.*abort it first"):
        store.withdraw_subject("pilot", "S02")
    store.abort_session(sid, "test")
    rows["S02"]["sessions"] += 1
    # lineage: a policy of S02 derives from S01's
    store.add_policy("S02", b"derived", parent_id=made["S01"]["policy"], study="pilot")
    rows["S02"]["policies"] += 1
    with pytest.raises(WithdrawalRefusedError, match=r"derive from policies of S01.*S02"):
        store.withdraw_subject("pilot", "S01")
    assert {c: counts(store, "pilot", c) for c in ("S00", "S01", "S02")} == rows
    assert set(before) <= set(files(store))
    assert store.list_withdrawals() == []


def test_policy_zero_used_by_others_episodes_after_a_replacement_is_still_refused(lab):
    store, made = lab
    store.mark_policy_zero(made["S02"]["policy"])  # S00 no longer owns policy-zero ...
    with pytest.raises(
        WithdrawalRefusedError,
        match=r"episodes of subjects S01, S02 were run "
        r"with policies of S00",
    ):
        store.withdraw_subject("pilot", "S00")  # ... but S01's and S02's episodes name it


def test_the_whole_study_can_withdraw_subject_zero_last(lab):
    store, _ = lab
    store.withdraw_subject("pilot", "S01")
    store.withdraw_subject("pilot", "S02")
    report = store.withdraw_subject("pilot", "S00")
    assert report["policy_zero_deleted"] and store.policy_zero("pilot") is None
    assert store.list_subjects("pilot") == []
    assert [w["code"] for w in store.list_withdrawals("pilot")] == ["S01", "S02", "S00"]
    assert not any(of(c, files(store)) - of("S01", {n for n in files(store) if "-00004-" in n}) for c in ("S00", "S02"))
    assert len(episodes_table(store, "pilot")) == 0
    written = export_csv(store, store.data_dir / "export", study="pilot")
    assert written["episodes"].read_text().count("\n") == 1  # the header only


def test_a_failure_inside_the_transaction_deletes_nothing(lab):
    store, _ = lab
    rows, before = counts(store, "pilot", "S01"), files(store)
    con = sqlite3.connect(store.data_dir / "study.sqlite")
    # a real SQLite failure half-way: samples, episodes, checkpoints and questionnaires are
    # already deleted in the transaction when the sessions' DELETE aborts
    con.execute(
        "CREATE TRIGGER no_session_delete BEFORE DELETE ON sessions BEGIN SELECT RAISE(ABORT, 'disk says no'); END"
    )
    con.commit()
    with pytest.raises(Exception, match="disk says no"):
        store.withdraw_subject("pilot", "S01")
    assert counts(store, "pilot", "S01") == rows
    assert files(store) == before
    assert store.list_withdrawals() == []
    con.execute("DROP TRIGGER no_session_delete")
    con.commit()
    con.close()
    store.withdraw_subject("pilot", "S01")
    assert counts(store, "pilot", "S01") == dict.fromkeys(TABLES, 0)


def test_a_file_that_cannot_be_deleted_is_finished_by_a_rerun(lab):
    store, made = lab
    policy = store.data_dir / "policies" / "S01" / f"{made['S01']['policy']}.pt"
    policy.unlink()
    policy.mkdir()  # unlink() of a non-empty directory fails, whoever runs the test
    (policy / "keep").write_bytes(b"x")
    with pytest.raises(WithdrawalIncompleteError, match="rows are deleted.*run the withdrawal again"):
        store.withdraw_subject("pilot", "S01")
    # the database part committed: the rows are gone, the tombstone lists what is left
    assert counts(store, "pilot", "S01") == dict.fromkeys(TABLES, 0)
    [w] = store.list_withdrawals("pilot")
    assert w["pending_files"] == [f"policies/S01/{made['S01']['policy']}.pt"]
    assert not of("S01", {n for n in files(store) if not n.startswith(("policies/", "checkpoints/"))})
    (policy / "keep").unlink()
    policy.rmdir()
    policy.write_bytes(b"policy of S01")  # as it was before the failure
    report = store.withdraw_subject("pilot", "S01")
    assert report["already_withdrawn"] and report["files"] == [w["pending_files"][0]]
    assert not policy.exists() and not policy.parent.exists()
    assert store.list_withdrawals("pilot")[0]["pending_files"] == []


def test_a_version_1_store_gains_the_withdrawals_table_on_open(tmp_path):
    Store.open(tmp_path).close()
    con = sqlite3.connect(tmp_path / "study.sqlite")
    con.execute("DROP TABLE withdrawals")
    con.execute("UPDATE schema_version SET version = 1")
    con.commit()
    con.close()
    with Store.open(tmp_path) as store:
        store.add_study("pilot", "", seed=1)
        store.add_subject("pilot", "S01")
        store.withdraw_subject("pilot", "S01")
    con = sqlite3.connect(tmp_path / "study.sqlite")
    assert [v for (v,) in con.execute("SELECT version FROM schema_version ORDER BY version")] == [1, 2, 3]
    con.close()


# ---- the command line ------------------------------------------------------------------------
def test_cli_withdraw(lab, monkeypatch, capsys):
    from tahsc.study.cli import main

    store, _ = lab
    data = str(store.data_dir)
    plan = store.data_dir / "simulated-study-pilot.json"
    plan.write_text(
        json.dumps(
            {"format": "tahsc-simulated-study/1", "study": "pilot", "seed": 1, "subjects": ["S00", "S01", "S02"]}
        )
    )
    # without --yes it asks; a wrong answer deletes nothing
    monkeypatch.setattr("builtins.input", lambda prompt: "no")
    assert main(["subject", "withdraw", "--data", data, "--study", "pilot", "--code", "S02"]) == 1
    assert "nothing was deleted" in capsys.readouterr().out
    assert counts(store, "pilot", "S02")["episodes"] == 2
    monkeypatch.setattr("builtins.input", lambda prompt: "S02")
    assert (
        main(
            [
                "subject",
                "withdraw",
                "--data",
                data,
                "--study",
                "pilot",
                "--code",
                "S02",
                "--reason",
                "changed their mind",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "subject S02 withdrew from study pilot" in out and "1 subject withdrew" in out
    assert counts(store, "pilot", "S02") == dict.fromkeys(TABLES, 0)
    assert json.loads(plan.read_text())["subjects"] == ["S00", "S01"]
    # refusals come back as errors with what to do
    assert main(["subject", "withdraw", "--data", data, "--study", "pilot", "--code", "S00", "--yes"]) == 2
    assert "owns policy-zero" in capsys.readouterr().err
    assert main(["subject", "withdraw", "--data", data, "--study", "pilot", "--code", "S07", "--yes"]) == 2
    assert "no subject 'S07'" in capsys.readouterr().err
    assert main(["subject", "withdraw", "--data", data, "--study", "pilot", "--code", "S01", "--yes"]) == 0
    assert "2 subjects withdrew" in capsys.readouterr().out
    assert main(["export", "--data", data, "--out", str(store.data_dir / "csv"), "--study", "pilot"]) == 0
    exported = (store.data_dir / "csv" / "episodes.csv").read_text()
    assert ",S01," not in exported and ",S02," not in exported and ",S00," in exported


def test_a_fitted_twin_of_the_subject_is_deleted_with_them_and_no_other_fit(lab):
    store, _ = lab
    fits = store.data_dir / "fits"
    for study, code in (("pilot", "S01"), ("pilot", "S02"), ("other", "S01")):
        (fits / study).mkdir(parents=True, exist_ok=True)
        (fits / study / f"{code}.json").write_text(f'{{"code": "{code}", "study": "{study}"}}')

    report = store.withdraw_subject("pilot", "S01")

    assert "fits/pilot/S01.json" in report["files"]
    assert not (fits / "pilot" / "S01.json").exists()
    assert (fits / "pilot" / "S02.json").is_file()  # another subject's fit
    assert (fits / "other" / "S01.json").is_file()  # the same code in another study
