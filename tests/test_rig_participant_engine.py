"""The study engine on the emulated rig: `RigParticipant` (the simulated subject at the real rig's
code: RealRig guards, 100 Hz real-time clock, DobotSlave over a pty to the Dobot emulator) through
a whole Subject 0 session, with an arm alarm injected through the emulator in one training
episode; and the real rig's participant on the Touch stub + emulator, whose stylus never comes
to the start point. Everything runs in wall time (the session takes ~25 s)."""

from __future__ import annotations

import hashlib
import threading

import numpy as np
import pytest
from protocol_kit import rig_micro_protocol

from tahsc.protocol.engine import SubjectEngine
from tahsc.protocol.participant import Participant
from tahsc.protocol.plan import plan_slots
from tahsc.protocol.schema import parse_protocol
from tahsc.protocol.study import make_rig_participant, simulated_subject
from tahsc.rig.assembly import RigConfig, RigParticipant
from tahsc.rig.demos import DemoSet
from tahsc.rig.dobot.alarms import Alarm
from tahsc.rig.dobot.commands import CommandId
from tahsc.rig.emulated import emulated_devices
from tahsc.rig.real import RigGeometry
from tahsc.rig.touch.stub import StubControl
from tahsc.subjects import Store
from tahsc.subjects.tables import episodes_table, samples_table

# Subject 0 on it: familiarization 2 + training 2 + its testing epoch 2 = 6 slots; before them
# 2 recorded demonstrations and 1 calibration episode.
MICRO = rig_micro_protocol("rigmicro", 3)
FORCE_STOP = CommandId.QUEUED_CMD_FORCE_STOP_EXEC


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """One Subject 0 session on the emulated rig, run by the engine with the rig's verdict as
    the label; an arm alarm is injected 1 s into the calibration of x (which follows the two
    recorded demonstrations and lasts longer than that), and another at step 40 of the first
    training episode."""
    import torch

    torch.set_num_threads(1)
    data = tmp_path_factory.mktemp("rig_engine") / "data"
    store = Store.open(data)
    store.add_study("rigmicro", MICRO, 3)
    store.add_subject("rigmicro", "S00")
    protocol = parse_protocol(MICRO)
    participant = make_rig_participant(protocol, 3, "S00", RigConfig(kind="emulated"))
    engine = SubjectEngine(store, "rigmicro", "S00", participant)
    seen: dict = {"rigs": set()}

    def on_step(step, row):
        seen["rigs"].add(id(participant.rig))
        slot = engine.position
        if step == 40 and slot.phase == "train" and "alarm_slot" not in seen:
            seen["alarm_slot"] = slot.key
            seen["emulator"] = participant.rig.emulator
            participant.rig.emulator.inject_alarm(Alarm.LIMIT_AXIS2_POS)

    def during_calibration():
        done = lambda: sum(r["outcome"] == "successful" for r in participant.recordings)  # noqa: E731
        while done() < 2 and not stop.is_set():
            stop.wait(0.01)
        if not stop.wait(1.0):
            seen["calibration_alarm_at"] = len(participant.rig.faults)
            participant.rig.emulator.inject_alarm(Alarm.LOSE_STEP_AXIS3)

    stop = threading.Event()
    watcher = threading.Thread(target=during_calibration, daemon=True)
    watcher.start()
    try:
        status = engine.run(on_step=on_step)
        rig = participant.rig
        seen["faults"] = list(rig.faults)
        seen["rig_open_after_run"] = rig is not None
        emulator = rig.emulator
        n_received = len(emulator.received())
        participant.close()
        seen["after_close"] = [r.cmd_id for r in emulator.received()[n_received:]]
        seen["emulator_thread"] = emulator._thread
    finally:
        stop.set()
        participant.close()
    yield {"store": store, "engine": engine, "participant": participant, "status": status, "protocol": protocol, **seen}
    store.close()


def test_the_session_lands_in_the_store_with_the_rig(session):
    store = session["store"]
    assert isinstance(session["participant"], Participant)
    assert session["status"] == "finished"
    s = store.list_sessions("S00", study="rigmicro")[-1]
    assert s["rig"] == "emulated" and s["status"] == "finished"
    who = s["engine_state"]["participant"]
    assert who["rig"] == "emulated" and who["emulated"] is True and who["master"] == "simulated"
    assert who["slave"] == "dobot-emulator" and who["period_s"] == 0.01
    assert not {"name", "first_name", "last_name"} & set(who)
    eps = episodes_table(store, "rigmicro")
    done = eps[eps.outcome != "failed"]
    n_slots = len(plan_slots(s["engine_state"]["plan"]))
    assert n_slots == 6 and len(done) == n_slots
    assert list(done.stage) == ["familiarization"] * 2 + ["training"] * 4
    for eid in eps.episode_id:
        ep = store.get_episode(int(eid))
        info = ep["info"]
        assert info["rig"] == "emulated" and info["master"] == "simulated", info
        assert info["loop_period_ms"] == 10.0 and ep["n_samples"] > 0
        # one sample per tick (a faulted episode's last tick has no reading)
        assert info["loop_ticks"] - ep["n_samples"] == (ep["outcome"] == "failed")
        assert {"loop_jitter_p99_ms", "loop_overruns", "rig_faults_before", "k_u"} <= set(info)
        samples = samples_table(store, [int(eid)])
        assert len(samples) == ep["n_samples"]
        # 100 Hz in wall time: the samples' measured times step by the period on average
        assert np.median(np.diff(samples.time_s)) == pytest.approx(0.01, abs=0.002)
        assert ep["duration_s"] == pytest.approx(samples.time_s.iloc[-1], abs=1e-6)
    assert (done.outcome == "successful").all()  # the simulated user reaches the goal unassisted
    # built once, kept open for the whole session
    assert len(session["rigs"]) == 1 and session["rig_open_after_run"]
    pz = store.policy_zero("rigmicro")
    policy = next(p for p in store.list_policies("S00", study="rigmicro") if p["id"] == pz)
    assert policy["meta"]["trained_on"] == "emulated"


def test_the_demonstrations_are_recorded_from_the_rig(session):
    store = session["store"]
    state = store.list_sessions("S00", study="rigmicro")[-1]["engine_state"]
    path = store.data_dir / state["demos"]["path"]
    assert hashlib.sha256(path.read_bytes()).hexdigest() == state["demos"]["sha256"]
    demos = DemoSet.load(path)
    assert [d.direction for d in demos.demos] == [1, -1] and demos.dt_s == 0.01
    assert demos.meta["source"] == "emulated-rig-recording" and demos.meta["subject"] == "S00"
    assert [a["outcome"] for a in demos.meta["attempts"]] == ["successful", "successful"]
    intended = simulated_subject(session["protocol"], 3, "S00").demonstrations(1)
    for d in (1, -1):
        rec, want = demos.of_direction(d)[0], intended.of_direction(d)[0]
        # a recording of the subject following their intended path, not a copy of it
        assert len(rec.haptic_mm) != len(want.haptic_mm)
        assert np.linalg.norm(rec.haptic_mm[-1] - want.haptic_mm[-1]) < 15.0
        goal = _arm_goal(session, d)
        # reached it: the resampled recording ends at the sample the rig judged within tolerance
        assert np.linalg.norm(rec.manip_mm[-1] - goal) < _geometry(session).goal_tolerance_mm
    # x was calibrated on the rig (random forces, wall time): a speed the user reaches
    assert 100.0 < state["x_mm_s"] < 1000.0


def _geometry(session):
    """The emulated rig's task geometry: from the subject's own demos, under the protocol's map."""
    intended = simulated_subject(session["protocol"], 3, "S00").demonstrations(1)
    return RigGeometry.from_demos(intended)


def _arm_goal(session, direction):
    """The emulated rig's arm-side goal."""
    return _geometry(session).start_goal(direction)[3]


def test_an_arm_alarm_fails_that_episode_and_the_session_goes_on(session):
    store = session["store"]
    eps = episodes_table(store, "rigmicro")
    failed = eps[eps.outcome == "failed"]
    assert len(failed) == 1
    bad = store.get_episode(int(failed.episode_id.iloc[0]))
    key = (bad["stage"], bad["block"], bad["epoch"], bad["phase"], bad["episode"])
    assert key == session["alarm_slot"] == ("training", 0, 1, "train", 0)
    assert "LIMIT_AXIS2_POS" in bad["info"]["fault"]
    assert 40 <= bad["n_samples"] < 60  # cut at the alarm (the slave polls alarms every 100 ms)
    # the same slot ran again, successfully, as the next episode
    redo = store.get_episode(int(failed.episode_id.iloc[0]) + 1)
    assert (redo["stage"], redo["block"], redo["epoch"], redo["phase"], redo["episode"]) == key
    assert redo["outcome"] == "successful" and redo["info"]["repeat"] == 1
    # the policy learned from the repeat, not from the failed episode
    policy = store.list_policies("S00", study="rigmicro")[0]
    assert bad["id"] not in policy["trained_on_episode_ids"]
    assert redo["id"] in policy["trained_on_episode_ids"]


def test_a_fault_during_the_calibration_of_x_runs_it_again(session):
    store = session["store"]
    state = store.list_sessions("S00", study="rigmicro")[-1]["engine_state"]
    k = session["calibration_alarm_at"]
    assert "LOSE_STEP_AXIS3" in session["faults"][k]  # the rig saw the alarm...
    assert state["calibration_attempts"] == 2  # ...the cut calibration was run again
    assert 100.0 < state["x_mm_s"] < 1000.0
    first = store.get_episode(int(episodes_table(store, "rigmicro").episode_id.iloc[0]))
    assert first["info"]["rig_faults_before"] > k  # before the first episode of the plan


def test_close_force_stops_and_releases_the_arm(session):
    participant = session["participant"]
    assert participant.closed and participant.rig is None
    assert FORCE_STOP in session["after_close"]  # DobotSlave.close force-stops the queue
    assert session["emulator_thread"] is None  # EmulatedRig.close stopped the emulator


def test_the_real_rig_waits_for_the_stylus_and_gives_up_recording(tmp_path):
    """RealRig on the Touch stub (its stylus follows a fixed path away from the start) and the
    Dobot emulator: every recording attempt waits for the stylus at the start point, then fails;
    after max_attempts the recording gives up with what to do; close() zeroes the force."""

    with emulated_devices(touch_stub=True) as env:
        if env["libhd"] is None:
            pytest.skip(env["touch_note"])
        config = RigConfig(
            kind="real",
            master="touch",
            port=env["port"],
            libhd=env["libhd"],
            start_timeout_s=0.3,
            max_attempts=2,
            move_speed_mm_s=150.0,
        )
        assert config.problems() == []  # the presence probes find the port and the library
        p = RigParticipant(config, episode=parse_protocol(MICRO).train_config().episode)
        assert p.rng_state(None) is None and p.describe()["dobot_port"] == env["port"]
        stop = threading.Timer(30.0, p.estop)  # never needed; a hung test stops the rig
        stop.start()
        try:
            with pytest.raises(RuntimeError, match="2 attempts in a row .* did not reach the goal"):
                p.record_demonstrations(1)
            assert [r["outcome"] for r in p.recordings] == ["failed", "failed"]
            assert all("bring it to the start platform" in r["fault"] for r in p.recordings)
            assert p.rig.kind == "real" and len(p.rig.faults) == 2
            p.close()
            assert p.closed
            assert float(np.linalg.norm(StubControl(env["libhd"]).last_force())) == 0.0
        finally:
            stop.cancel()
            p.close()
