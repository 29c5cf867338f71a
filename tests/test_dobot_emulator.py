"""Round trips through the real driver (`DobotLink`, pyserial) to the emulator over a real pty."""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest

from tahsc.rig.dobot import commands as cmd
from tahsc.rig.dobot.alarms import Alarm
from tahsc.rig.dobot.commands import CPMode, CPParams, decode_alarms
from tahsc.rig.dobot.emulator import HOME_POSE_MM, DobotEmulator, EmulatorConfig
from tahsc.rig.dobot.link import DobotLink, DobotTimeout
from tahsc.rig.dobot.protocol import decode
from tahsc.rig.interface import RigFault

START_MM = (220.0, 0.0, 30.0)


@pytest.fixture
def emulator() -> Iterator[DobotEmulator]:
    with DobotEmulator(EmulatorConfig(start_pose_mm=START_MM)) as emu:
        yield emu


@pytest.fixture
def link(emulator: DobotEmulator) -> Iterator[DobotLink]:
    assert emulator.port is not None and emulator.port.startswith("/dev/")
    lk = DobotLink(emulator.port, reply_timeout_s=1.0)  # generous: the test machine is shared
    yield lk
    lk.close()


def wait_index(link: DobotLink, index: int, timeout_s: float = 3.0) -> None:
    deadline = time.perf_counter() + timeout_s
    while link.current_index() < index:
        assert time.perf_counter() < deadline, f"queued command {index} not done in {timeout_s} s"
        time.sleep(0.01)


def test_get_pose_round_trip_and_latency(link: DobotLink, emulator: DobotEmulator) -> None:
    pose = link.get_pose()
    assert np.allclose(pose.position_mm, START_MM, atol=1e-4)
    assert all(np.isfinite(pose.joints_deg))
    for _ in range(30):
        link.get_pose()
    rtt = np.median(list(link.round_trips_s))
    # 6 + 38 bytes at 115200 baud (3.8 ms) + 2 ms processing: about 6 ms; a real pty in between
    assert 0.004 < rtt < 0.02, f"GetPose round trip {rtt * 1e3:.1f} ms"
    assert emulator.received()[-1].cmd_id == 10


def test_home_moves_to_home_pose(link: DobotLink) -> None:
    index = link.home()
    assert index >= 1
    wait_index(link, index)
    assert np.allclose(link.get_pose().position_mm, HOME_POSE_MM, atol=1e-3)


def test_cp_command_moves_the_pose_and_queue_ops(link: DobotLink, emulator: DobotEmulator) -> None:
    link.set_cp_params(CPParams(2000.0, 100.0, 2000.0, False))
    assert link.get_cp_params() == CPParams(2000.0, 100.0, 2000.0, False)
    space = link.left_space()
    assert space == emulator.config.queue_capacity

    link.queue_stop()
    index = link.cp_cmd(10.0, -5.0, 2.0, 100.0)
    assert link.left_space() == space - 1
    time.sleep(0.1)
    assert np.allclose(link.get_pose().position_mm, START_MM, atol=1e-6), "queue stopped: no motion"
    assert link.current_index() < index

    link.queue_start()
    wait_index(link, index)
    assert np.allclose(link.get_pose().position_mm, np.add(START_MM, (10.0, -5.0, 2.0)), atol=1e-3)
    assert link.left_space() == space

    # absolute mode, then force-stop half way and clear
    index = link.cp_cmd(220.0, 0.0, 30.0, 20.0, mode=CPMode.ABSOLUTE)
    link.cp_cmd(0.0, 40.0, 0.0, 20.0)
    time.sleep(0.15)
    link.queue_force_stop()
    link.queue_clear()
    assert link.left_space() == space and emulator.queue_length() == 0
    time.sleep(0.02)  # 20 mm/s comes to rest in 5 ms
    stopped = link.get_pose().position_mm
    assert emulator.speed_mm_s() == 0.0
    time.sleep(0.05)
    assert np.allclose(link.get_pose().position_mm, stopped, atol=1e-9)
    assert not np.allclose(stopped, START_MM, atol=0.5), "it had started moving"


class ManualClock:
    """The emulator's injected clock: time moves only when the test says so."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def model(**config) -> tuple[DobotEmulator, ManualClock]:
    """The emulator's model on an injected clock (no pty, no thread): deterministic physics."""
    clock = ManualClock()
    return DobotEmulator(EmulatorConfig(start_pose_mm=START_MM, **config), clock=clock), clock


def ask(emu: DobotEmulator, clock: ManualClock, request) -> bytes:
    """Send one request at the clock's time; the answer's params."""

    answer = emu.request(request.to_bytes(), at=clock.t)
    assert answer is not None, f"no answer to {request.name}"
    return decode(answer).params


def run_until(emu: DobotEmulator, clock: ManualClock, done, step_s: float = 0.001, limit_s: float = 5.0) -> None:
    end = clock.t + limit_s
    while not done():
        assert clock.t < end, "the model never got there"
        clock.t += step_s
        emu.advance_to(clock.t)


def test_force_stop_aborts_at_once_and_comes_to_rest_at_its_deceleration() -> None:
    emu, clock = model()
    d = emu.config.force_stop_decel_mm_s2
    first = cmd.decode_index(ask(emu, clock, cmd.cp_cmd_request(0.0, 100.0, 0.0, 150.0)))
    ask(emu, clock, cmd.cp_cmd_request(0.0, 20.0, 0.0, 150.0))
    run_until(emu, clock, lambda: emu.speed_mm_s() >= 150.0)
    v, p = emu.speed_mm_s(), emu.pose_mm()
    ask(emu, clock, cmd.queue_force_stop_request())
    clock.t += 0.002
    # aborted at once, but not a dead stop: the tip is still braking 2 ms later
    assert 0.0 < emu.speed_mm_s() < v
    assert emu.queue_length() == 1  # the second segment stays queued, not executed
    assert cmd.decode_index(ask(emu, clock, cmd.current_index_request())) == first  # counts as done
    clock.t += v / d + 0.01
    rest = emu.pose_mm()
    assert emu.speed_mm_s() == 0.0
    braking = v * v / (2 * d)  # 2.8 mm from 150 mm/s
    travelled = rest[1] - p[1]
    assert travelled == pytest.approx(braking, abs=1e-9), (travelled, braking)
    assert np.allclose(rest[[0, 2]], np.asarray(START_MM)[[0, 2]], atol=1e-9), "along its path"
    clock.t += 0.05
    assert np.allclose(emu.pose_mm(), rest, atol=1e-12), "the queue stays stopped"
    # after clear + start, a relative segment starts from where the arm came to rest
    ask(emu, clock, cmd.queue_clear_request())
    assert emu.queue_length() == 0
    ask(emu, clock, cmd.queue_start_request())
    index = cmd.decode_index(ask(emu, clock, cmd.cp_cmd_request(0.0, 0.0, 5.0, 50.0)))
    run_until(emu, clock, lambda: cmd.decode_index(ask(emu, clock, cmd.current_index_request())) >= index)
    assert np.allclose(emu.pose_mm(), rest + (0.0, 0.0, 5.0), atol=1e-9)


def test_stop_exec_finishes_the_current_command_and_clear_keeps_it() -> None:
    emu, clock = model()
    first = cmd.decode_index(ask(emu, clock, cmd.cp_cmd_request(0.0, 10.0, 0.0, 50.0)))
    ask(emu, clock, cmd.cp_cmd_request(0.0, 10.0, 0.0, 50.0))
    clock.t += 0.05
    ask(emu, clock, cmd.queue_stop_request())  # 241: the current command is finished, the next waits
    index_now = lambda: cmd.decode_index(ask(emu, clock, cmd.current_index_request()))  # noqa: E731
    run_until(emu, clock, lambda: index_now() >= first)
    clock.t += 0.05
    assert np.allclose(emu.pose_mm(), np.add(START_MM, (0.0, 10.0, 0.0)), atol=1e-9)
    assert emu.speed_mm_s() == 0.0 and emu.queue_length() == 1
    ask(emu, clock, cmd.queue_clear_request())
    ask(emu, clock, cmd.queue_start_request())
    # 245 while a command executes: it goes on to its end, the ones queued behind it are dropped
    index = cmd.decode_index(ask(emu, clock, cmd.cp_cmd_request(0.0, 0.0, 10.0, 50.0)))
    ask(emu, clock, cmd.cp_cmd_request(0.0, 0.0, 10.0, 50.0))
    clock.t += 0.05
    assert emu.queue_length() == 2
    ask(emu, clock, cmd.queue_clear_request())
    run_until(emu, clock, lambda: index_now() >= index)
    clock.t += 0.05
    assert np.allclose(emu.pose_mm(), np.add(START_MM, (0.0, 10.0, 10.0)), atol=1e-9)
    assert emu.queue_length() == 0


def test_a_ptp_move_runs_at_the_set_speed_on_the_injected_clock() -> None:
    emu, clock = model()
    ask(emu, clock, cmd.ptp_coordinate_params_request(cmd.PTPCoordinateParams(100.0, 100.0, 400.0, 400.0)))
    ask(emu, clock, cmd.ptp_common_params_request(cmd.PTPCommonParams(50.0, 100.0)))  # 50 mm/s
    target = (220.0, 40.0, 30.0)  # 40 mm along +y
    index = cmd.decode_index(ask(emu, clock, cmd.ptp_cmd_request(cmd.PTPCmd(cmd.PTPMode.MOVL_XYZ, *target, 0.0))))
    speeds, path = [], []
    while cmd.decode_index(ask(emu, clock, cmd.current_index_request())) < index:
        clock.t += 0.001
        speeds.append(emu.speed_mm_s())
        path.append(emu.pose_mm())
        assert clock.t < 3.0
    assert max(speeds) == pytest.approx(50.0, rel=1e-6)  # the ratio applies to the speed
    # trapezoid: 40 mm at 50 mm/s with 400 mm/s^2 takes 40/50 + 50/400 = 0.925 s
    assert clock.t == pytest.approx(0.925, abs=0.003)
    pts = np.array(path)
    assert np.allclose(pts[:, [0, 2]], [220.0, 30.0], atol=1e-6), "MOVL: a straight line"
    assert np.allclose(emu.pose_mm(), target, atol=1e-9)
    # the real joint limits: a target the rear arm cannot reach is refused, and nothing moves
    index = cmd.decode_index(
        ask(emu, clock, cmd.ptp_cmd_request(cmd.PTPCmd(cmd.PTPMode.MOVJ_XYZ, 150.0, 0.0, 140.0, 0.0)))
    )
    clock.t += 0.1
    assert Alarm.PLAN_INV_LIMIT in cmd_alarms(ask(emu, clock, cmd.get_alarms_request()))
    assert np.allclose(emu.pose_mm(), target, atol=1e-12)


def cmd_alarms(params: bytes) -> frozenset[int]:
    return decode_alarms(params)


def test_end_effectors(link: DobotLink) -> None:
    assert link.get_suction_cup() == (False, False)
    link.set_suction_cup(True)
    assert link.get_suction_cup() == (True, True)
    link.set_gripper(True)
    assert link.get_gripper() == (True, True)
    # a queued command takes effect when the queue reaches it, after the motion before it
    link.cp_cmd(20.0, 0.0, 0.0, 50.0)
    index = link.set_suction_cup(False, queued=True)
    assert index is not None and link.get_suction_cup() == (True, True)
    wait_index(link, index)
    assert link.get_suction_cup() == (True, False)


def test_unreachable_target_is_refused_with_an_alarm(link: DobotLink) -> None:
    assert Alarm.COMMON_RESETTED in link.get_alarms()  # set at power-on, as on the arm
    link.clear_alarms()
    assert link.get_alarms() == frozenset()
    index = link.cp_cmd(400.0, 0.0, 30.0, 50.0, mode=CPMode.ABSOLUTE)  # beyond L1 + L2
    wait_index(link, index)
    assert link.get_alarms() == {Alarm.PLAN_INV_CALC}
    assert np.allclose(link.get_pose().position_mm, START_MM, atol=1e-6)
    index = link.cp_cmd(150.0, 0.0, 120.0, 50.0, mode=CPMode.ABSOLUTE)  # rear arm behind vertical
    wait_index(link, index)
    assert Alarm.PLAN_INV_LIMIT in link.get_alarms()


def test_silent_arm_raises_timeout(emulator: DobotEmulator) -> None:
    assert emulator.port is not None
    link = DobotLink(emulator.port, reply_timeout_s=0.1)
    try:
        link.get_pose()
        emulator.set_answering(False)
        t0 = time.perf_counter()
        with pytest.raises(DobotTimeout, match=r"did not answer GET_POSE \(id 10\) within 0.100 s"):
            link.get_pose()
        assert time.perf_counter() - t0 < 0.5
        assert isinstance(DobotTimeout("x"), RigFault)
        emulator.set_answering(True)
        assert np.allclose(link.get_pose().position_mm, START_MM, atol=1e-6)
    finally:
        link.close()


def test_opening_a_missing_port_names_it() -> None:
    with pytest.raises(RigFault, match=r"'/dev/does-not-exist'.*dialout"):
        DobotLink("/dev/does-not-exist")
