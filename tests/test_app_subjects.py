"""The Subjects page: the first-start PIN, registering pseudonymous subjects (generated or typed
codes, consent, demographics), refusing bad codes, and the list with each subject's progress."""

from __future__ import annotations

from app_kit import (
    PIN,
    app,
    button,
    copy_of,
    new_data_dir,
    no_exception,
    s00_done,  # noqa: F401  (a fixture)
    study_done,  # noqa: F401  (a fixture)
    texts,
)

from tahsc.study.pin import check_pin, pin_is_set
from tahsc.subjects import Store


def test_first_start_asks_for_a_pin(tmp_path, monkeypatch):
    data = new_data_dir(tmp_path, pin=False, study=False)
    at = app(data, monkeypatch, "app_pages/subjects.py")
    no_exception(at)
    assert "First start: set the experimenter PIN" in texts(at.subheader)
    at.text_input(key="first-pin-a").input("12")
    at.text_input(key="first-pin-b").input("12")
    button(at, "Set the PIN").click().run()
    assert any("4 to 64 characters" in e for e in texts(at.error))
    assert not pin_is_set(data)
    at.text_input(key="first-pin-a").input(PIN)
    at.text_input(key="first-pin-b").input(PIN)
    button(at, "Set the PIN").click().run()
    no_exception(at)
    assert check_pin(data, PIN) and not check_pin(data, "0000")
    assert PIN not in (data / "app-pin.json").read_text()
    # no study yet: the page says where to make one
    assert any("no study yet" in i for i in texts(at.info))


def test_register_subjects(tmp_path, monkeypatch):
    data = new_data_dir(tmp_path)
    at = app(data, monkeypatch, "app_pages/subjects.py")
    no_exception(at)
    assert any("S01" in c for c in texts(at.caption))  # the next generated code

    # consent is required: nothing is written without it
    button(at, "Register").click().run()
    assert any("consent" in e.lower() for e in texts(at.error))

    # generated code, with demographics
    at.checkbox(key="reg-consent").check()
    at.selectbox(key="reg-age").set_value("25-29")
    at.selectbox(key="reg-hand").set_value("left")
    at.selectbox(key="reg-sex").set_value("undisclosed")
    button(at, "Register").click().run()
    no_exception(at)
    assert any("Registered subject S01" in s for s in texts(at.success))

    # typed codes: a bad one is refused on the page, before anything is written
    at.text_input(key="reg-code").input("Jane Doe").run()
    assert any("refused" in e for e in texts(at.error))
    at.checkbox(key="reg-consent").check()
    button(at, "Register").click().run()
    no_exception(at)
    assert any("refused" in e for e in texts(at.error))
    at.text_input(key="reg-code").input("S01").run()
    assert any("already exists" in e for e in texts(at.error))
    at.text_input(key="reg-code").input("P-07").run()
    assert not at.error
    at.checkbox(key="reg-consent").check()
    button(at, "Register").click().run()
    no_exception(at)

    with Store.open(data) as store:
        subjects = {s["code"]: s for s in store.list_subjects("apptiny")}
    assert set(subjects) == {"S00", "S01", "P-07"}  # S00: Subject 0, made with the study
    s01 = subjects["S01"]
    assert (s01["age_band"], s01["handedness"], s01["sex"]) == ("25-29", "left", "undisclosed")
    assert s01["consent_at"] is not None and subjects["P-07"]["consent_at"] is not None

    table = at.dataframe[0].value
    assert list(table["subject"]) == ["P-07", "S00", "S01"]
    assert set(table["status"]) == {"not started"}
    assert list(table.loc[table.subject == "S00", "episodes"]) == ["0 / 6"]
    assert list(table.loc[table.subject == "S01", "episodes"]) == ["0 / 14"]


def test_subject0_consent_is_recorded_like_everyones(tmp_path, monkeypatch):
    data = new_data_dir(tmp_path)  # the study was created with Subject 0, without a consent time
    at = app(data, monkeypatch, "app_pages/subjects.py")
    no_exception(at)
    assert "Record consent" in texts(at.subheader)
    assert at.selectbox(key="consent-subject").options == ["S00"]
    button(at, "Record consent").click().run()  # the box is not ticked: nothing recorded
    assert any("Tick the consent box" in e for e in texts(at.error))
    with Store.open(data) as store:
        assert store.get_subject("S00", study="apptiny")["consent_at"] is None
    at.checkbox(key="consent-signed").check()
    button(at, "Record consent").click().run()
    no_exception(at)
    assert any("Consent of S00 recorded" in s for s in texts(at.success))
    assert "Record consent" not in texts(at.subheader)  # nobody left without consent
    with Store.open(data) as store:
        assert store.get_subject("S00", study="apptiny")["consent_at"] is not None
    table = at.dataframe[0].value
    assert table.loc[table.subject == "S00", "consent_at"].iloc[0] != ""


def test_an_unexpected_error_is_said_not_shown_as_a_traceback(tmp_path, monkeypatch):
    import tahsc.study.app_data as app_data_module

    def boom(*args, **kwargs):
        raise RuntimeError("the disk is on fire")

    monkeypatch.setattr(app_data_module, "subjects_overview", boom)
    at = app(new_data_dir(tmp_path), monkeypatch, "app_pages/subjects.py")
    assert not at.exception
    # in the operator's words: no class name, the details in the log
    assert any("This page failed: An unexpected problem: the disk is on fire" in e for e in texts(at.error)), texts(
        at.error
    )
    assert not any("RuntimeError" in e for e in texts(at.error))
    assert "EMERGENCY STOP" in [b.label for b in at.button]  # the sidebar is still there


def test_withdraw_consent_behind_the_pin_and_a_confirmation(s00_done, tmp_path, monkeypatch):
    data = copy_of(s00_done, tmp_path)
    with Store.open(data) as store:
        store.add_subject("apptiny", "S02")
        sid = store.open_session("S02", rig="sim", study="apptiny")
        store.pause_session(sid)
    at = app(data, monkeypatch, "app_pages/subjects.py")
    no_exception(at)
    assert "Withdraw consent" in texts(at.subheader)

    def attempt(code, *, confirm, pin, reason=""):
        at.selectbox(key="wd-subject").set_value(code).run()
        at.text_input(key="wd-reason").input(reason)
        at.checkbox(key="wd-confirm").set_value(confirm)
        at.text_input(key="pin-withdraw").input(pin)
        button(at, "Withdraw consent").click().run()
        no_exception(at)

    attempt("S02", confirm=False, pin=PIN)
    assert any("Tick the confirmation" in e for e in texts(at.error))
    attempt("S02", confirm=True, pin="0000")
    assert any("Wrong PIN" in e for e in texts(at.error))
    with Store.open(data) as store:
        assert "S02" in [s["code"] for s in store.list_subjects("apptiny")]
    # Subject 0 owns policy-zero and S02 has a session: refused, with what to do
    attempt("S00", confirm=True, pin=PIN)
    assert any("owns policy-zero" in e and "S02" in e for e in texts(at.error))
    attempt("S02", confirm=True, pin=PIN, reason="changed their mind")
    assert any("Subject S02 withdrew" in s for s in texts(at.success))
    assert list(at.dataframe[0].value["subject"]) == ["S00", "S01"]
    assert any("Withdrawn so far: 1 (S02)" in c for c in texts(at.caption))
    with Store.open(data) as store:
        assert [s["code"] for s in store.list_subjects("apptiny")] == ["S00", "S01"]
        [w] = store.list_withdrawals("apptiny")
        assert (w["code"], w["reason"]) == ("S02", "changed their mind")
        assert store.list_sessions(study="apptiny")[-1]["subject"] != "S02"
    # the code is never given again, on the page either
    at.text_input(key="reg-code").input("S02").run()
    assert any("withdrew" in e for e in texts(at.error))
    at.text_input(key="reg-code").input("").run()
    assert any("next generated code is **S03**" in c for c in texts(at.caption))


def test_report_and_export_run_with_a_withdrawn_subject(study_done, tmp_path):
    from tahsc.study.cli import main

    data = copy_of(study_done, tmp_path)
    with Store.open(data) as store:
        store.add_subject("apptiny", "S02")
        sid = store.open_session("S02", rig="sim", study="apptiny")
        store.abort_session(sid, "withdrew")
    assert main(["subject", "withdraw", "--data", str(data), "--study", "apptiny", "--code", "S02", "--yes"]) == 0
    assert main(["report", "--data", str(data), "--out", str(tmp_path / "report")]) == 0
    html = (tmp_path / "report" / "report.html").read_text()
    assert "(1 more withdrew consent; their data are deleted)" in html  # the header says so
    assert main(["export", "--data", str(data), "--out", str(tmp_path / "csv")]) == 0
    assert main(["export", "--data", str(data), "--out", str(tmp_path / "bids"), "--format", "bids"]) == 0
    episodes = (tmp_path / "csv" / "episodes.csv").read_text()
    assert ",S01," in episodes and ",S02," not in episodes


def test_a_damaged_store_is_said_in_the_operators_words(tmp_path, monkeypatch):
    data = new_data_dir(tmp_path)
    with open(data / "study.sqlite", "r+b") as f:
        f.write(bytes(100))  # the header zeroed
    before = (data / "study.sqlite").read_bytes()
    at = app(data, monkeypatch, "app_pages/subjects.py")
    assert not at.exception
    [message] = [e for e in texts(at.error) if "Cannot open the study store" in e]
    assert "is damaged" in message and "restores the latest backup" in message
    assert "tahsc" not in message and "sqlite3 " not in message and "Error" not in message
    assert (data / "study.sqlite").read_bytes() == before
