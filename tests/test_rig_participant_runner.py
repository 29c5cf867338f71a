"""The app's runner and the CLI on the emulated rig: the rig options (emulated available here; the
real rig only when the presence probes find a Dobot port and libHD), a Subject 0 session through
the runner with the app's e-stop reaching the rig, the rig kept open between blocks and closed
when the worker dies, and `tahsc study run --rig emulated`. Wall time: ~45 s."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from app_kit import app, no_exception, texts
from protocol_kit import rig_micro_protocol

from tahsc.protocol.study import create_simulated_study, plan_file
from tahsc.rig.assembly import RigParticipant
from tahsc.rig.dobot.commands import CommandId
from tahsc.study.cli import main
from tahsc.study.runner import Runner, make_participant_for, rig_options
from tahsc.subjects import Store
from tahsc.subjects.tables import episodes_table

# Subject 0: familiarization 2 slots + training 2 + its testing epoch 2; 2 recorded demos and 1
# calibration episode first. Two failed episodes in a row pause the session with an error.
FORCE_STOP = CommandId.QUEUED_CMD_FORCE_STOP_EXEC


def study_dir(tmp_path, fam: int = 1):
    path = tmp_path / "rigapp.toml"
    path.write_text(rig_micro_protocol("rigapp", 5, fam_epochs=fam, max_repeats=2))
    return path, tmp_path / "data"


def wait_for(pred, timeout: float = 60.0, what: str = ""):
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def arm_is_still(emulator, seconds: float = 0.15) -> bool:
    a = emulator.pose_mm()
    time.sleep(seconds)
    return emulator.speed_mm_s() == 0.0 and float(np.linalg.norm(emulator.pose_mm() - a)) < 0.01


def test_rig_options_emulated_here_real_when_the_probes_find_the_devices(tmp_path, monkeypatch):
    from tahsc.rig.emulated import emulated_devices

    monkeypatch.setenv("TAHSC_DOBOT_PORT", str(tmp_path / "no-such-tty"))
    monkeypatch.setenv("TAHSC_LIBHD", str(tmp_path / "no-libHD.so"))
    options = {o.name: o for o in rig_options()}
    assert options["simulated"].available and options["emulated"].available
    real = options["real"]
    assert not real.available
    assert "no Dobot serial port at" in real.note and "no-such-tty" in real.note
    assert "libHD.so not found at" in real.note
    path, data = study_dir(tmp_path)
    create_simulated_study(data, path, 0)
    with Store.open(data) as store:
        p = make_participant_for("emulated", store, "rigapp", "S00")
        assert isinstance(p, RigParticipant) and p.rig_name == "emulated" and p.closed
        assert p.describe()["traits"]["index"] == 0  # the simulated subject, in wall time
        with emulated_devices(touch_stub=True) as env:
            if env["libhd"] is None:
                pytest.skip(env["touch_note"])
            monkeypatch.setenv("TAHSC_DOBOT_PORT", env["port"])
            monkeypatch.setenv("TAHSC_LIBHD", env["libhd"])
            real = {o.name: o for o in rig_options()}["real"]
            assert real.available, real.note
            assert env["port"] in real.note
            p = make_participant_for("real", store, "rigapp", "S01")
            assert p.rig_name == "real" and p.subject is None and p.closed  # nothing opened yet
            d = p.describe()
            assert d["dobot_port"] == env["port"] and d["master"] == "touch"
            assert d["libhd"] == "libHD.so" and not d["emulated"]  # the file name, not its path


def test_the_session_page_offers_the_emulated_rig(tmp_path, monkeypatch):
    monkeypatch.setenv("TAHSC_DOBOT_PORT", str(tmp_path / "no-such-tty"))
    path, data = study_dir(tmp_path)
    create_simulated_study(data, path, 0)
    from tahsc.study.pin import set_pin

    set_pin(data, "2468")
    at = app(data, monkeypatch)
    no_exception(at)
    radio = at.radio(key="session-rig")
    assert radio.options[:3] == [
        "Simulated subject (simulator)",
        "Emulated rig (Dobot emulator + simulated user, real time)",
        "Real rig (Touch + Dobot + webcam) (unavailable)",
    ]
    radio.set_value("emulated").run()
    no_exception(at)
    assert any("records the subject's demonstrations" in c for c in texts(at.caption))
    start = next(b for b in at.button if b.label.startswith("Start the block"))
    assert not start.disabled
    assert at.toggle(key="auto-S00").label == "Auto-label (the rig's verdict)"
    at.radio(key="session-rig").set_value("real").run()
    assert any("not available yet on this computer" in w for w in texts(at.warning))
    start = next(b for b in at.button if b.label.startswith("Start the block"))
    assert start.disabled


def test_an_app_session_on_the_emulated_rig(tmp_path):
    import torch

    torch.set_num_threads(1)
    path, data = study_dir(tmp_path)
    create_simulated_study(data, path, 0)
    runner = Runner(data)
    try:
        run = runner.ensure_run("rigapp", "S00", "emulated")
        run.set_options(auto_label=True)
        run.start_block("tab")
        # the first block opens the session: 2 demos recorded (the live view shows them), x
        wait_for(lambda: getattr(run.view().snapshot, "status", None) == "ready", 60, "the session open")
        ready = time.monotonic()
        participant = run._engine.participant
        rig = participant.rig
        assert rig is not None and not participant.closed

        def in_first_episode():
            v = run.view()
            return (
                v.phase == "running"
                and v.episode_wall_s is not None
                and time.monotonic() - v.episode_wall_s > ready
                and v.live is not None
                and len(v.live) > 30
            )

        wait_for(in_first_episode, 30, "30 steps of the first familiarization episode")
        sent = len(rig.emulator.received())
        assert runner.emergency_stop() == 1
        # from the app's thread, at once: the rig latched, the arm's queue force-stopped
        assert rig.estopped
        assert FORCE_STOP in [r.cmd_id for r in rig.emulator.received()[sent:]]
        run.join(30)
        v = run.view()
        assert v.phase == "paused" and v.message.startswith("Emergency stop"), v
        assert arm_is_still(rig.emulator) and rig.emulator.queue_length() == 0
        with Store.open(data) as store:
            eps = episodes_table(store, "rigapp")
            assert list(eps.outcome) == ["failed"]
            info = store.get_episode(int(eps.episode_id.iloc[0]))["info"]
        assert "e-stop" in info.get("fault", "") or info.get("stopped") == "operator", info
        assert participant.rig is rig  # kept open between blocks, latched
        with pytest.raises(Exception, match="emergency stop is latched"):
            run.start_block("tab", estopped=runner.estop_at is not None)
        runner.release_estop()
        assert not rig.estopped

        # the block again: the stopped slot is repeated, on the same rig
        run.start_block("tab")
        run.join(60)
        v = run.view()
        assert v.phase == "paused" and v.message.startswith("Block done"), v
        assert participant.rig is rig
        with Store.open(data) as store:
            eps = episodes_table(store, "rigapp")
            s = store.list_sessions("S00", study="rigapp")[-1]
        assert list(eps.outcome) == ["failed", "successful", "successful"]
        assert s["rig"] == "emulated" and s["status"] == "paused"

        # the arm stops answering: two failed episodes in a row end the worker with an error,
        # and the rig is closed (arm force-stopped, emulator stopped), the session paused
        emulator = rig.emulator
        emulator.set_answering(False)
        run.start_block("tab")
        run.join(60)
        v = run.view()
        assert v.phase == "error" and "consecutive failed episodes" in v.error, v
        assert participant.closed and emulator._thread is None
        with Store.open(data) as store:
            eps = episodes_table(store, "rigapp")
            s = store.list_sessions("S00", study="rigapp")[-1]
        assert list(eps.outcome[-2:]) == ["failed", "failed"] and s["status"] == "paused"
    finally:
        runner.close()
    assert participant.closed


def test_a_pause_during_the_recording_keeps_nothing_and_closes_the_rig(tmp_path):
    path, data = study_dir(tmp_path)
    create_simulated_study(data, path, 0)
    runner = Runner(data)
    try:
        run = runner.ensure_run("rigapp", "S00", "emulated")
        run.start_block("tab")

        def recording():  # the live view shows the first demonstration being recorded
            v = run.view()
            return v.live is not None and len(v.live) > 30

        wait_for(recording, 30, "30 steps of the first recorded demonstration")
        participant = run._engine.participant
        assert run._engine.status == "idle" and participant.recordings == []  # in the first one
        run.pause("tab")
        run.join(30)
        v = run.view()
        assert v.phase == "paused" and v.error is None, v
        assert "stopped by the operator" in v.message and "nothing of it" in v.message
        assert participant.closed
        assert [r["outcome"] for r in participant.recordings] == ["failed"]
        with Store.open(data) as store:
            s = store.list_sessions("S00", study="rigapp")[-1]
            assert s["status"] == "paused" and s["engine_state"]["demos"] is None
            assert episodes_table(store, "rigapp").empty
            assert not (data / "demos").exists()
    finally:
        runner.close()


def test_the_cli_runs_a_study_on_the_emulated_rig(tmp_path, capsys):
    path, data = study_dir(tmp_path, fam=0)
    args = ["study", "run", "--subjects", "0", "--data", str(data), "--protocol", str(path), "--quiet"]
    assert main(args + ["--rig", "real"]) == 2
    assert "from the app" in capsys.readouterr().err
    assert main(args + ["--rig", "emulated", "--simulated"]) == 2
    assert "cannot go with --rig emulated" in capsys.readouterr().err
    assert not data.exists()

    t0 = time.perf_counter()
    assert main(args + ["--rig", "emulated"]) == 0
    wall = time.perf_counter() - t0
    out = capsys.readouterr().out
    assert "study rigapp in" in out and "on the emulated rig" in out and "complete" in out
    assert json.loads(plan_file(data, "rigapp").read_text())["rig"] == "emulated"
    with Store.open(data) as store:
        s = store.list_sessions("S00", study="rigapp")[-1]
        eps = episodes_table(store, "rigapp")
        assert s["rig"] == "emulated" and s["status"] == "finished"
        assert list(eps.phase) == ["train", "train", "test", "test"]
        assert store.get_episode(int(eps.episode_id.iloc[0]))["info"]["rig"] == "emulated"
        assert store.policy_zero("rigapp") is not None
    # 2 demos + 1 calibration + 4 episodes of ~1.6 s each, in wall time
    assert wall > 7 * 1.5
    assert main(["study", "resume", "--data", str(data), "--quiet"]) == 0
    assert "on the emulated rig" in capsys.readouterr().out
