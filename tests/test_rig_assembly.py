"""Rig assembly (docs/rig.md, "Rig assembly"): the one entry point protocol/ uses,
`rig.assembly.participant(kind, ...)`, the configuration's kinds and environment, and the
presence probes. Nothing here opens a device (`tests/test_rig_participant_engine.py` runs a
session on the emulated rig)."""

from __future__ import annotations

import pytest

from tahsc.controller.episode import EpisodeConfig
from tahsc.protocol.participant import Participant, SimulatedParticipant
from tahsc.rig.assembly import RigConfig, RigParticipant, participant
from tahsc.rig.interface import FaultLog
from tahsc.rig.probe import CAMERA_ENV, DEMOS_ENV, LIBHD_ENV, PORT_ENV, port_problem
from tahsc.rig.simulated_subject import Population, SimulatedSubject
from tahsc.vocabulary import RigKind


@pytest.fixture
def subject() -> SimulatedSubject:
    return SimulatedSubject(Population(seed=0, spread=1.0).traits(1), seed=11)


@pytest.fixture
def no_rig_env(monkeypatch: pytest.MonkeyPatch) -> pytest.MonkeyPatch:
    for name in (PORT_ENV, LIBHD_ENV, CAMERA_ENV, DEMOS_ENV):
        monkeypatch.delenv(name, raising=False)
    return monkeypatch


def test_the_emulated_rig_gets_the_simulated_user_and_opens_nothing_yet(subject):
    p = participant(
        RigKind.EMULATED,
        episode=EpisodeConfig(time_limit_s=7.0),
        subject=subject,
        rig_seed=5,
        n_intended=3,
        synthetic_camera_seed=9,
    )
    assert isinstance(p, RigParticipant) and isinstance(p, Participant)
    assert p.rig_name == "emulated" and p.config.kind is RigKind.EMULATED and p.closed
    assert p.subject is subject and p.rig_seed == 5 and p.n_intended == 3 and p.has_camera
    assert p.episode.time_limit_s == 7.0
    d = p.describe()
    assert d["rig"] == "emulated" and d["simulated"] and d["demo_seed"] == 11
    assert d["camera"] == {"kind": "synthetic", "seed": 9}
    assert p.rng_state(p.rig) is None  # no rig yet
    p.close()  # idempotent on a rig never built
    assert p.closed


def test_the_real_rig_comes_from_the_environment_and_takes_no_simulated_subject(no_rig_env, subject):
    no_rig_env.setenv(PORT_ENV, "/dev/ttyACM7")
    no_rig_env.setenv(CAMERA_ENV, "2")
    p = participant("real", subject=subject, rig_seed=5, synthetic_camera_seed=9)
    assert p.config.kind is RigKind.REAL and p.config.master == "touch"
    assert p.config.dobot_port == "/dev/ttyACM7" and p.config.camera == 2 and p.has_camera
    assert p.subject is None and p.synthetic_camera_seed is None and p.rig_name == "real"
    assert p.describe()["dobot_port"] == "/dev/ttyACM7" and not p.describe()["simulated"]


def test_the_touch_stub_master_takes_no_subject(subject):
    p = participant(RigConfig(kind="emulated", master="touch-stub"), subject=subject)
    assert p.subject is None and p.config.master == "touch-stub" and not p.simulated


@pytest.mark.parametrize("word", ["sim", "simulated", "robot"])
def test_a_rig_config_is_only_for_the_real_time_rigs(word):
    with pytest.raises(ValueError, match=r"rig kind must be one of emulated, real, got '"):
        RigConfig(kind=word)


def test_the_kind_is_stored_as_the_enum_and_the_master_is_checked_against_it():
    assert RigConfig(kind="emulated").kind is RigKind.EMULATED
    assert RigConfig.for_kind(RigKind.EMULATED) == RigConfig()
    with pytest.raises(ValueError, match="the real rig's master side is one of touch, got 'simulated'"):
        RigConfig(kind=RigKind.REAL)
    with pytest.raises(ValueError, match="needs a SimulatedSubject"):
        RigParticipant(RigConfig())


def test_a_missing_real_rig_is_named_device_by_device(no_rig_env, tmp_path):
    no_rig_env.setenv(LIBHD_ENV, str(tmp_path / "libHD.so"))
    problems = RigConfig.real_from_env(
        port=str(tmp_path / "ttyUSB9"), camera=str(tmp_path / "video3"), geometry_demos=str(tmp_path / "demos.npz")
    ).problems()
    assert len(problems) == 4, problems
    port, libhd, demos, camera = problems
    assert "ttyUSB9" in port and f"${PORT_ENV}" in port
    assert "libHD.so not found at" in libhd and f"${LIBHD_ENV}" in libhd
    assert "demos.npz" in demos and f"${DEMOS_ENV}" in demos
    assert "video3" in camera and f"${CAMERA_ENV}" in camera


def test_a_port_this_user_cannot_open_gets_the_dialout_advice(tmp_path, monkeypatch):
    port = tmp_path / "ttyUSB0"
    port.write_bytes(b"")
    monkeypatch.setattr("tahsc.rig.probe.os.access", lambda path, mode: False)
    problem = port_problem(str(port))
    assert problem is not None and "dialout" in problem and "usermod -aG dialout" in problem
    monkeypatch.setattr("tahsc.rig.probe.os.access", lambda path, mode: True)
    assert port_problem(str(port)) is None


def test_the_simulators_participant_has_the_whole_interface_as_no_ops(subject):
    p = SimulatedParticipant(subject, rig_seed=3)
    assert isinstance(p, Participant) and p.rig_name == RigKind.SIMULATOR == "sim"
    p.observe(should_stop=lambda: True, on_step=lambda k, s: None)
    assert p.should_stop is None and p.on_step is None  # the simulator's calibration runs to its end
    p.estop("test")
    p.clear_estop()
    p.close()
    rig = p.make_rig(p.record_demonstrations(1))
    assert not isinstance(rig, FaultLog)  # the simulator keeps no fault log
    state = p.rng_state(rig)
    first = rig.rng.random()
    p.set_rng_state(rig, state)
    assert rig.rng.random() == first
