"""The app's pause reaches the calibration of x: `calibrate_x` takes the stop test and the live
view, and the engine turns a stop into RecordingStopped with nothing stored; continuing the
session calibrates again (on the emulated real-time rig, as an experimenter would see it)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from protocol_kit import rig_micro_protocol

from tahsc.controller.training import CalibrationStopped, TrainConfig, calibrate_x
from tahsc.protocol.engine import SubjectEngine
from tahsc.protocol.schema import parse_protocol
from tahsc.protocol.study import make_rig_participant
from tahsc.rig.assembly import RigConfig
from tahsc.rig.demos import default_demos
from tahsc.rig.interface import RecordingStopped
from tahsc.rig.sim import SimRig
from tahsc.subjects import Store


def test_calibrate_x_stops_when_asked_and_shows_every_step():
    rig = SimRig(default_demos(), seed=0)
    rows = []
    with pytest.raises(CalibrationStopped, match="episode 1"):
        calibrate_x(
            rig, TrainConfig(), should_stop=lambda: len(rows) >= 30, on_step=lambda i, row: rows.append(row.copy())
        )
    assert len(rows) == 30  # the episode ended at the stop, not at the goal
    forces = np.array(rows)[:, 7:10]
    assert np.linalg.norm(forces, axis=1).max() > 0.1  # random forces were on: the calibration ran
    # without a stop it measures x as before
    x = calibrate_x(SimRig(default_demos(), seed=0), TrainConfig())
    assert 50.0 < x < 1000.0


def test_a_pause_during_the_calibration_stores_nothing_and_continuing_calibrates(tmp_path):
    torch.set_num_threads(1)
    micro = rig_micro_protocol("calstop", 4)
    store = Store.open(tmp_path / "data")
    store.add_study("calstop", micro, 4)
    store.add_subject("calstop", "S00")
    participant = make_rig_participant(parse_protocol(micro), 4, "S00", RigConfig(kind="emulated"))
    paused = {"on": False, "steps": 0}

    def on_step(i, row):  # the operator presses pause once the random forces of the calibration start
        paused["steps"] += 1
        if np.linalg.norm(row[7:10]) > 0:
            paused["on"] = True

    participant.observe(should_stop=lambda: paused["on"], on_step=on_step)
    engine = SubjectEngine(store, "calstop", "S00", participant)
    try:
        with pytest.raises(RecordingStopped, match="calibration of x was stopped.*nothing was stored"):
            engine.run()
        state = store.list_sessions("S00", study="calstop")[-1]["engine_state"]
        assert state["demos"]["path"] and state.get("x_mm_s") is None  # demos kept, no x
        assert paused["steps"] > 0
        # continue (pause released): the same session calibrates, without recording again
        participant.observe(should_stop=None, on_step=None)
        engine = SubjectEngine(store, "calstop", "S00", participant)
        demos_before = state["demos"]["sha256"]
        engine.start(takeover=True)
        state = store.list_sessions("S00", study="calstop")[-1]["engine_state"]
        assert 50.0 < state["x_mm_s"] < 1000.0
        assert state["demos"]["sha256"] == demos_before
    finally:
        participant.close()
        store.close()
