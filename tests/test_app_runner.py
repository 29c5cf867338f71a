"""The app's runner and PIN without Streamlit: one tab drives a session at a time, the e-stop
ends the episode in progress and latches, a session survives the app's process being killed
mid-episode (and replays exactly what an uninterrupted run records), a session left running by a
dead engine of this process is taken over, failing background jobs say why."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
from app_kit import ROOT, copy_of, new_data_dir, s00_done

from tahsc.study import runner as runner_mod
from tahsc.study.pin import PinError, check_pin, pin_path, set_pin
from tahsc.study.runner import NotDriverError, Runner, RunnerError
from tahsc.study.services import subject_position
from tahsc.subjects import Store
from tahsc.subjects.tables import episodes_table

__all__ = ["s00_done"]
COLUMNS = ["subject", "stage", "block", "condition", "epoch", "phase", "episode", "outcome", "duration_s", "reward"]


def _wait(pred, timeout=60.0, what=""):
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def _episodes(data):
    with Store.open(data) as store:
        return episodes_table(store, "apptiny")[COLUMNS].reset_index(drop=True)


def test_pin(tmp_path):
    with pytest.raises(PinError, match="4 to 64"):
        set_pin(tmp_path, "123")
    set_pin(tmp_path, "4711")
    record = json.loads(pin_path(tmp_path).read_text())
    assert record["kdf"] == "scrypt" and len(bytes.fromhex(record["salt"])) == 16
    assert "4711" not in pin_path(tmp_path).read_text()
    assert os.stat(pin_path(tmp_path)).st_mode & 0o777 == 0o600
    assert check_pin(tmp_path, "4711") and not check_pin(tmp_path, "4712")
    assert not check_pin(tmp_path, "") and not check_pin(tmp_path / "elsewhere", "4711")
    with pytest.raises(PinError, match="give the current PIN"):
        set_pin(tmp_path, "9999")
    with pytest.raises(PinError, match="give the current PIN"):
        set_pin(tmp_path, "9999", old_pin="1234")
    set_pin(tmp_path, "9999", old_pin="4711")
    assert check_pin(tmp_path, "9999") and not check_pin(tmp_path, "4711")
    set_pin(tmp_path, "9999", old_pin="9999")  # a new salt each time
    assert json.loads(pin_path(tmp_path).read_text())["salt"] != record["salt"]
    pin_path(tmp_path).write_text("{not json")
    with pytest.raises(PinError, match="unreadable"):
        check_pin(tmp_path, "9999")


def test_one_tab_drives_and_the_estop(tmp_path, monkeypatch):
    data = new_data_dir(tmp_path)
    runner = Runner(data)
    run = runner.ensure_run("apptiny", "S00", "simulated")
    run.set_options(pace=True)  # the simulator at a person's speed, so the stop lands mid-episode
    run.start_block("tab-a")
    with pytest.raises(NotDriverError, match="another tab"):
        run.pause("tab-b")
    with pytest.raises(RunnerError, match="already"):
        run.start_block("tab-a")
    _wait(lambda: run.view().phase == "awaiting_label", what="the first episode")
    token = run.view().awaiting.token
    with pytest.raises(NotDriverError):
        run.label("tab-b", "successful", token)
    with pytest.raises(RunnerError, match="no longer waiting"):
        run.label("tab-a", "successful", "stale-token")
    first_steps = len(run.view().last_samples)
    run.label("tab-a", "successful", token)
    _wait(lambda: run.view().awaiting is None, what="the label taken")
    # the live view starts empty for the next episode: not the labelled one's trace (paced, the
    # next episode has at most a few steps by now)
    live = run.view().live
    assert first_steps > 50 and (live is None or len(live) < first_steps // 2), (first_steps, live)
    _wait(
        lambda: run.view().phase == "running" and run.view().live is not None and len(run.view().live) > 5,
        what="the second episode running",
    )

    # the e-stop from anywhere: the episode stops now, is kept as failed, the session pauses
    assert runner.emergency_stop() == 1
    run.join(10)
    view = run.view()
    assert view.phase == "paused" and "Emergency stop" in view.message
    e = _episodes(data)
    assert list(e.outcome) == ["successful", "failed"]
    with Store.open(data) as store:
        last = store.get_episode(int(episodes_table(store, "apptiny").episode_id.iloc[-1]))
        assert last["info"]["stopped"] == "e-stop"  # not a pause: a different event
        assert store.list_sessions("S00", study="apptiny")[-1]["status"] == "paused"
    with pytest.raises(RunnerError, match="latched"):
        run.start_block("tab-a", estopped=runner.estop_at is not None)
    runner.release_estop()

    # a lease not renewed for LEASE_S passes to whoever acts next
    monkeypatch.setattr(runner_mod, "LEASE_S", 0.0)
    run.set_options(auto_label=True, pace=False)
    run.start_block("tab-b")
    run.join(30)
    assert run.view().phase == "paused" and run.driver == "tab-b"
    assert list(_episodes(data).stage) == ["familiarization"] * 3
    # what the pages read of the run: the episodes it committed as the store has them, the
    # engine's state, and the block it continues with (the subject's next slot in the store)
    view, table = run.view(), _episodes(data)
    assert [(h.stage, h.condition, h.phase, h.outcome, h.duration_s) for h in view.history] == [
        (r.stage, r.condition, r.phase, r.outcome, round(r.duration_s, 3)) for r in table.itertuples()
    ]
    assert view.snapshot is not None and view.snapshot.status == "paused" and view.snapshot.session_id is not None
    with Store.open(data) as store:
        after = subject_position(store, "apptiny", "S00")
    assert view.snapshot.done == after.done and view.snapshot.next == after.next
    assert view.block is not None and (view.block.stage, view.block.condition) == (
        after.next.stage,
        after.next.condition,
    )
    # the block's end (not the e-stop before it) backed the store up, rotated as automatic
    from tahsc.subjects.backup import list_backups, verify

    [backup] = list_backups(data)
    assert backup.name.endswith("-auto.sqlite") and run.view().backup.error is None
    assert verify(backup).ok and verify(backup).counts["episodes"] == 3
    runner.close()


def test_pause_is_stored_as_a_pause(tmp_path):
    data = new_data_dir(tmp_path)
    runner = Runner(data)
    run = runner.ensure_run("apptiny", "S00", "simulated")
    run.set_options(pace=True)
    run.start_block("tab")
    _wait(
        lambda: run.view().phase == "running" and run.view().live is not None and len(run.view().live) > 5,
        what="the first episode running",
    )
    run.pause("tab")
    run.join(10)
    view = run.view()
    assert view.phase == "paused" and "Paused at" in view.message
    with Store.open(data) as store:
        e = episodes_table(store, "apptiny")
        last = store.get_episode(int(e.episode_id.iloc[-1]))
    assert last["outcome"] == "failed" and last["info"]["stopped"] == "pause"
    runner.close()


CRASH = textwrap.dedent("""
    import sys, time, torch
    torch.set_num_threads(1)
    from tahsc.study.runner import Runner
    runner = Runner(sys.argv[1])
    run = runner.ensure_run("apptiny", "S00", "simulated")
    run.set_options(pace=False)
    run.start_block("tab")
    labelled, seen = 0, None
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        v = run.view()
        if v.phase == "error":
            print("ERROR " + str(v.error), flush=True)
            sys.exit(1)
        # a new episode is waiting when its token changes: an unpaced episode can run and wait
        # again between two polls, so the phase alone may never be seen to leave awaiting_label
        if v.phase == "awaiting_label" and v.awaiting.token != seen:
            if labelled == 1:
                print("WAITING", flush=True)   # the second episode waits: kill me now
                time.sleep(600)
            seen = v.awaiting.token
            run.label("tab", v.awaiting.rig_outcome, seen)
            labelled += 1
        time.sleep(0.005)
    print("TIMEOUT in phase " + str(run.view().phase), flush=True)
""")


def test_killed_mid_episode_resumes_exactly(s00_done, tmp_path):
    data = new_data_dir(tmp_path)
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-c", CRASH, str(data)], stdout=subprocess.PIPE, text=True, env=env)
    try:
        line = proc.stdout.readline().strip()  # the child gives up after 120 s, so this returns
        assert line == "WAITING", line
        # a second app (another process) on the same data cannot drive S00 meanwhile
        other = Runner(data)
        run = other.ensure_run("apptiny", "S00", "simulated")
        run.start_block("tab")
        run.join(30)
        assert run.view().phase == "error" and "its owner is alive" in run.view().error
        other.close()
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    assert len(_episodes(data)) == 1  # the episode awaiting its label was never committed
    with Store.open(data) as store:
        assert store.list_sessions("S00", study="apptiny")[-1]["status"] == "running"  # dead owner

    runner = Runner(data)  # the restarted app
    run = runner.ensure_run("apptiny", "S00", "simulated")
    run.set_options(auto_label=True, pace=False)
    for _ in range(2):  # the rest of familiarization, then training
        run.start_block("tab")
        run.join(60)
        assert run.view().phase in ("paused", "finished"), run.view().error
    assert run.view().phase == "finished"
    runner.close()
    # the same episodes as the uninterrupted run of the fixture (the CLI's loop)
    expected = _episodes(s00_done)
    got = _episodes(data)
    assert got[COLUMNS[:8]].equals(expected[COLUMNS[:8]])
    assert got.duration_s.tolist() == pytest.approx(expected.duration_s.tolist())
    assert got.reward.tolist() == pytest.approx(expected.reward.tolist())


def test_takes_over_a_session_its_process_left_running(s00_done, tmp_path):
    from tahsc.protocol.engine import SubjectEngine
    from tahsc.protocol.schema import parse_protocol
    from tahsc.protocol.study import make_participant

    data = copy_of(s00_done, tmp_path)
    with Store.open(data) as store:
        row = store.get_study("apptiny")
        engine = SubjectEngine(
            store, "apptiny", "S01", make_participant(parse_protocol(row["protocol_toml"]), int(row["seed"]), "S01")
        )
        engine.start()  # running, owned by this process; then this engine is dropped
    del engine
    runner = Runner(data)
    run = runner.ensure_run("apptiny", "S01", "simulated")
    run.set_options(auto_label=True, pace=False)
    run.start_block("tab")
    run.join(60)
    assert run.view().phase == "paused", run.view().error
    assert list(_episodes(data).query("subject == 'S01'").stage) == ["familiarization"] * 2
    runner.close()


def test_refusals_and_jobs(tmp_path):
    data = new_data_dir(tmp_path)
    runner = Runner(data)
    with pytest.raises(RunnerError, match="not available yet"):
        runner.ensure_run("apptiny", "S00", "real")
    with pytest.raises(LookupError, match="S42"):
        runner.ensure_run("apptiny", "S42", "simulated")
    # S01 before Subject 0 has trained policy-zero: the engine's refusal, shown as the run's error
    with Store.open(data) as store:
        store.add_subject("apptiny", "S01")
    run = runner.ensure_run("apptiny", "S01", "simulated")
    run.start_block("tab")
    run.join(30)
    assert run.view().phase == "error" and "no policy-zero yet" in run.view().error
    job = runner.submit("boom", lambda: 1 / 0).wait(10)
    # an error nobody expected: in the operator's words, no class name (the log has the rest)
    assert job.status == "failed" and job.error == "An unexpected problem: division by zero"
    assert runner.submit("fine", lambda: 42).wait(10).result == 42
    runner.close()


def test_a_run_works_on_one_torch_thread(tmp_path):
    # the app's process may start with torch on every core; the session's worker sets one thread
    # (two stall at random on the 2-core lab PCs) before the engine builds anything
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        data = new_data_dir(tmp_path)
        runner = Runner(data)
        run = runner.ensure_run("apptiny", "S00", "simulated")
        run.set_options(auto_label=True, pace=False)
        run.start_block("tab")
        _wait(lambda: len(_episodes(data)) >= 1, what="the first episode")
        assert run.view().torch_threads == 1  # OpenMP's setting is per thread: the worker's
        try:
            run.pause("tab")
        except RunnerError as e:  # the tiny block may have ended already
            assert "nothing is running" in str(e)
        run.join(30)
        runner.close()
    finally:
        torch.set_num_threads(before)
