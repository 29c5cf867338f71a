"""The Session page: Subject 0's blocks run in the simulated rig through the outcome buttons, a
failed episode is repeated, a refresh mid-block shows the same episode waiting (and only one
tab drives it), a restart of the app continues where the store says, the NASA-TLX after a test
block, the emergency stop and abort with the PIN."""

from __future__ import annotations

import pytest
from app_kit import (
    PIN,
    app,
    awaiting,
    button,
    copy_of,
    idle_or_awaiting,
    labels,
    new_data_dir,
    no_exception,
    run_block,
    s00_done,
    session_page,
    start_label,
    texts,
    wait_until,
)

from tahsc.subjects import Store
from tahsc.subjects.tables import episodes_table, questionnaires_table

__all__ = ["s00_done"]  # the fixture, imported for pytest


def _episodes(data, subject=None):
    with Store.open(data) as store:
        e = episodes_table(store, "apptiny")
    return e if subject is None else e[e.subject == subject].reset_index(drop=True)


def _session(data, subject):
    with Store.open(data) as store:
        return store.list_sessions(subject, study="apptiny")[-1]


def test_subject0_through_the_outcome_buttons(tmp_path, monkeypatch):
    data = new_data_dir(tmp_path)
    at = session_page(data, monkeypatch, "S00")
    assert start_label(at) == "Start the block: familiarization · none"
    assert [m.value for m in at.metric] == ["familiarization", "1 of 1", "1 of 1", "1 of 2"]

    # familiarization: two episodes, each waits for its outcome button
    assert run_block(at) == 2
    fam = _episodes(data, "S00")
    assert list(fam.stage) == ["familiarization"] * 2 and set(fam.outcome) == {"successful"}
    assert _session(data, "S00")["status"] == "paused"  # between blocks
    assert any("Block done" in i for i in texts(at.info))
    assert start_label(at) == "Start the block: training · own"

    # training: the first episode is failed-repeat, so the same slot runs again
    button(at, start_label(at)).click().run()
    wait_until(at, awaiting, what="the first training episode")
    assert "How did the episode go?" in texts(at.subheader)
    button(at, "Failed: repeat").click().run()
    wait_until(at, awaiting, what="the repeat")
    e = _episodes(data, "S00")
    assert list(e.outcome[-1:]) == ["failed"] and list(e.phase[-1:]) == ["train"]
    assert [m.value for m in at.metric][2:] == ["1 of 1", "1 of 2"]  # still epoch 1, episode 1

    # a refresh (a new tab on the same server) shows the same episode waiting, read-only
    tab2 = app(data, monkeypatch)
    tab2.selectbox(key="session-subject").set_value("S00").run()
    no_exception(tab2)
    assert awaiting(tab2) and "How did the episode go?" in texts(tab2.subheader)
    assert any("Another tab drives" in w for w in texts(tab2.warning))
    assert button(tab2, "Successful").disabled
    # it takes over; the first tab becomes the watcher
    button(tab2, "Take over here").click().run()
    assert not button(tab2, "Successful").disabled
    button(tab2, "Successful").click().run()
    no_exception(tab2)
    at.run()
    wait_until(at, lambda a: any("Another tab drives" in w for w in texts(a.warning)), what="the first tab to watch")

    # the new tab finishes the block; Subject 0's policy becomes policy-zero
    while True:
        wait_until(tab2, idle_or_awaiting)
        if not awaiting(tab2):
            break
        button(tab2, "Successful").click().run()
    assert any("S00 has finished the protocol." in s for s in texts(tab2.success))
    e = _episodes(data, "S00")
    assert list(e.outcome).count("failed") == 1 and len(e) == 7
    with Store.open(data) as store:
        pz = store.policy_zero("apptiny")
        assert pz is not None and store.get_policy(pz)["subject"] == "S00"
    assert _session(data, "S00")["status"] == "finished"


SCALES = ("mental", "physical", "temporal", "performance", "effort", "frustration")


def test_tlx_after_a_test_block_and_restart(s00_done, tmp_path, monkeypatch):
    import tahsc.study.app_state as app_state_module

    data = copy_of(s00_done, tmp_path)
    at = session_page(data, monkeypatch, "S01")
    at.toggle(key="auto-S01").set_value(True).run()  # the simulator labels
    for _ in range(2):  # familiarization, then the first pre block
        button(at, start_label(at)).click().run()
        wait_until(at, lambda a: start_label(a) is not None and not awaiting(a), what="the block's end")
    no_exception(at)
    first = _episodes(data, "S01")
    assert list(first.stage) == ["familiarization"] * 2 + ["pre"] * 2
    stage, condition = "pre", first.condition.iloc[-1]
    form = f"tlx-{stage}-{condition}"
    # the NASA-TLX of that test block is due, and the next block waits for it
    assert f"NASA-TLX: {stage} · {condition}" in texts(at.subheader)
    assert button(at, start_label(at)).disabled
    assert any("NASA-TLX of the last test block comes first" in c for c in texts(at.caption))
    # no defaults: every scale starts unrated, and saving with one left unrated stores nothing
    assert [at.select_slider(key=f"{form}-{k}").value for k in SCALES] == ["not rated"] * 6
    for k in SCALES[:-1]:
        at.select_slider(key=f"{form}-{k}").set_value(70 if k == "mental" else 40)
    button(at, "Save the questionnaire").click().run()
    no_exception(at)
    assert any("frustration still 'not rated'" in e for e in texts(at.error)), texts(at.error)
    with Store.open(data) as store:
        assert questionnaires_table(store, "apptiny").empty
    # the runner refuses the next block too (not only the disabled button)
    run = app_state_module.context().runner().get_run("apptiny", "S01")
    with pytest.raises(Exception, match="NASA-TLX of pre"):
        run.start_block(run.driver)
    for k in SCALES:
        at.select_slider(key=f"{form}-{k}").set_value({"mental": 70, "frustration": 15}.get(k, 40))
    button(at, "Save the questionnaire").click().run()
    no_exception(at)
    assert f"NASA-TLX: {stage} · {condition}" not in texts(at.subheader)
    with Store.open(data) as store:
        q = questionnaires_table(store, "apptiny")
    assert len(q) == 1 and q.iloc[0]["mental"] == 70 and q.iloc[0]["frustration"] == 15
    assert q.iloc[0]["effort"] == 40

    # a restart of the app (a new runner, nothing in memory) shows the subject where they are
    app_state_module._context.clear()
    again = app(data, monkeypatch)
    again.selectbox(key="session-subject").set_value("S01").run()
    no_exception(again)
    assert [m.value for m in again.metric] == ["pre", "2 of 2", "1 of 1", "1 of 2"]
    assert start_label(again).startswith("Start the block: pre · ")
    assert not button(again, start_label(again)).disabled
    again.toggle(key="pace-S01").set_value(False).run()
    assert run_block(again) == 2
    assert list(_episodes(data, "S01").stage) == ["familiarization"] * 2 + ["pre"] * 4

    # the second pre block's questionnaire, declined by the subject: stored as declined
    second = _episodes(data, "S01").condition.iloc[-1]
    assert f"NASA-TLX: pre · {second}" in texts(again.subheader)
    again.text_input(key=f"tlx-pre-{second}-reason").input("too tired")
    button(again, "The subject declines this questionnaire").click().run()
    no_exception(again)
    assert f"NASA-TLX: pre · {second}" not in texts(again.subheader)
    with Store.open(data) as store:
        [d] = store.list_declined_questionnaires("apptiny")
        assert len(questionnaires_table(store, "apptiny")) == 1  # no scores for it
    assert (d["subject"], d["stage"], d["condition"], d["reason"]) == ("S01", "pre", second, "too tired")
    assert not button(again, start_label(again)).disabled  # the training block may start


def test_the_auto_label_choice_is_reachable_during_a_block(s00_done, tmp_path, monkeypatch):
    data = copy_of(s00_done, tmp_path)
    at = session_page(data, monkeypatch, "S01")
    assert at.toggle(key="auto-S01").value is False
    button(at, start_label(at)).click().run()
    wait_until(at, awaiting, what="the first episode to wait for its outcome")
    toggle = at.toggle(key="auto-S01")  # there, and usable, in the middle of the block
    assert not toggle.disabled
    toggle.set_value(True).run()
    no_exception(at)
    # the waiting episode and the rest of the block are labelled by the simulator, no pause
    wait_until(at, lambda a: start_label(a) is not None and not awaiting(a), what="the block's end")
    e = _episodes(data, "S01")
    assert list(e.stage) == ["familiarization"] * 2 and "failed" not in set(e.outcome)
    assert _session(data, "S01")["status"] == "paused"


def test_a_refusal_clears_once_the_session_moves_on(s00_done, tmp_path, monkeypatch):
    import tahsc.study.app_state as app_state_module

    data = copy_of(s00_done, tmp_path)
    at = session_page(data, monkeypatch, "S01")
    # the block starts behind the page's back (as from another window of the same tab), so the
    # page's Start is refused: said in the operator's words
    run = app_state_module.context().runner().ensure_run("apptiny", "S01", "simulated")
    run.start_block(at.session_state["_tab_id"])
    button(at, start_label(at)).click().run()
    no_exception(at)
    refusal = [e for e in texts(at.error) if "already" in e]
    assert refusal == [f"S01's session is already {refusal[0].split('already ')[1]}"], texts(at.error)
    assert not any("Error" in e or "()" in e or "tahsc " in e for e in texts(at.error))
    # once the session has moved on (the episode waits for its outcome), the refusal is gone
    wait_until(at, awaiting, what="the first episode to wait for its outcome")
    assert not any("already" in e for e in texts(at.error)), texts(at.error)


def test_emergency_stop_and_abort(s00_done, tmp_path, monkeypatch):
    data = copy_of(s00_done, tmp_path)
    at = session_page(data, monkeypatch, "S01")
    button(at, start_label(at)).click().run()
    wait_until(at, awaiting, what="the first episode")

    # the e-stop: the episode (here, waiting for its outcome) is kept as failed, the session
    # pauses, and nothing starts until the e-stop is released
    button(at, "EMERGENCY STOP").click().run()
    wait_until(at, lambda a: start_label(a) is not None, what="the stop")
    assert any("Emergency stop" in w for w in texts(at.warning))
    assert any("E-stop latched" in e for e in texts(at.error))
    assert button(at, start_label(at)).disabled
    e = _episodes(data, "S01")
    assert list(e.outcome) == ["failed"]
    assert _session(data, "S01")["status"] == "paused"
    button(at, "Release e-stop").click().run()
    assert not button(at, start_label(at)).disabled
    assert start_label(at) == "Start the block: familiarization · none"  # the slot is repeated

    # abort: a reason and the PIN are needed
    at.text_input(key="abort-reason").input("subject withdrew")
    button(at, "Abort the session").click().run()
    assert any("Type the experimenter PIN" in m for m in texts(at.error))
    at.text_input(key="pin-abort").input("0000")
    button(at, "Abort the session").click().run()
    assert any("Wrong PIN" in m for m in texts(at.error))
    assert _session(data, "S01")["status"] == "paused"
    at.text_input(key="pin-abort").input(PIN)
    button(at, "Abort the session").click().run()
    no_exception(at)
    session = _session(data, "S01")
    assert session["status"] == "aborted" and session["abort_reason"] == "subject withdrew"
    # a new session starts the plan over
    assert start_label(at) == "Start the block: familiarization · none"


@pytest.mark.parametrize(
    "page",
    [
        "app_pages/session.py",
        "app_pages/subjects.py",
        "app_pages/policies.py",
        "app_pages/analysis.py",
        "app_pages/settings.py",
    ],
)
def test_missing_data_directory(tmp_path, monkeypatch, page):
    at = app(tmp_path / "nowhere", monkeypatch, page)
    no_exception(at)
    assert any("does not exist" in e for e in texts(at.error)), texts(at.error)
    assert labels(at)[-1:] == ["EMERGENCY STOP"] or "EMERGENCY STOP" in labels(at)
