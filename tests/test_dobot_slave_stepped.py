"""`DobotSlave`'s logic on a manual clock: the emulator as an in-process port
(`rig.dobot.inprocess`), the slave stepped by hand (threaded=False). No pty, no thread, no
scheduler: the figures are the driver's and the emulator's model, the same on any machine
(docs/rig.md, "Tests on a busy machine"). `tests/test_dobot_slave.py` keeps the same driver over
a real pty in wall time."""

from __future__ import annotations

import numpy as np
import pytest

from tahsc.rig.dobot import DobotConfig, DobotEmulator, DobotSlave, EmulatorConfig
from tahsc.rig.dobot.commands import CommandId
from tahsc.rig.dobot.inprocess import EmulatorPort, ManualClock
from tahsc.rig.interface import RigFault

START_MM = (220.0, 0.0, 30.0)


class Stepped:
    """A slave, its emulator and their clock; `run` plays the rig's 100 Hz loop."""

    def __init__(self, **config: object) -> None:
        self.clock = ManualClock(100.0)
        self.emulator = DobotEmulator(EmulatorConfig(start_pose_mm=START_MM), clock=self.clock)
        self.port = EmulatorPort(self.emulator, self.clock)
        self.slave = DobotSlave(
            DobotConfig(port="in-process emulator", **config),
            clock=self.clock,
            open_port=self.port.open_port,
            threaded=False,
            sleep=self.clock.advance,
        )

    def run(self, seconds: float, velocity: tuple[float, float, float] | None = None) -> None:
        """Command `velocity` (None: nothing) every 10 ms (the rig's loop), and step the slave
        when it is due (`wake_at`), as its I/O thread would; time moves in 0.5 ms ticks
        between the two and by the wire time during an exchange."""
        period = self.slave.config.segment_period_s
        end = self.clock() + seconds
        next_command = next_cycle = self.clock()
        while self.clock() < end:
            if velocity is not None and self.clock() >= next_command:
                self.slave.command_velocity(np.asarray(velocity, dtype=float))
                self.last_command = (self.clock(), self.emulator.pose_mm().copy())
                next_command += 0.01
            if self.clock() >= self.slave.wake_at(next_cycle):
                self.slave.step()
                next_cycle += period
                if next_cycle - self.clock() < -period:
                    next_cycle = self.clock()  # overran: no burst to catch up (as the thread)
            self.clock.advance(0.0005)

    def first(self, cmd_id: int, after: float) -> float:
        """When the emulator first received `cmd_id` after time `after`."""
        return min(r.time_s for r in self.emulator.received() if r.cmd_id == cmd_id and r.time_s > after)


@pytest.fixture
def rig() -> Stepped:
    r = Stepped()
    yield r
    r.slave.close()


def test_a_velocity_is_followed_and_the_run_is_the_same_every_time():
    poses = []
    for _ in range(2):
        r = Stepped()
        r.run(1.0, (50.0, 0.0, 0.0))
        poses.append((r.emulator.pose_mm().copy(), r.slave.read().position_mm.copy(), r.slave.segments_sent))
        r.slave.close()
    (arm, read, sent), again = poses[0], poses[1]
    np.testing.assert_array_equal(arm, again[0])  # deterministic to the bit
    np.testing.assert_array_equal(read, again[1])
    assert sent == again[2] and sent > 50
    # 1 s at 50 mm/s along x, behind by the look-ahead's lag (a few segments) and the ramp-up
    assert 50.0 - 5.0 < arm[0] - START_MM[0] <= 50.0
    assert arm[1:] == pytest.approx(START_MM[1:], abs=1e-9)
    assert np.linalg.norm(read - arm) < 50.0 * 0.025  # the reading is at most a cycle (+ its exchange) old


def test_the_hold_runs_out_at_its_deadline_and_the_arm_stops_where_it_is(rig: Stepped):
    v = 50.0
    rig.run(0.5, (v, 0.0, 0.0))
    t_last, p_last = rig.last_command
    rig.run(0.4)  # no more commands
    assert rig.slave.hold_timeouts == 1
    hold = rig.slave.config.command_timeout_s
    t_stop = rig.first(CommandId.QUEUED_CMD_FORCE_STOP_EXEC, t_last)
    # the force stop goes out when the hold runs out, not a cycle later
    assert hold <= t_stop - t_last <= hold + 0.005
    d = rig.emulator.config.force_stop_decel_mm_s2
    travelled = float(np.linalg.norm(rig.emulator.pose_mm() - p_last))
    assert rig.emulator.speed_mm_s() == 0.0
    assert travelled <= v * (t_stop - t_last + 0.003) + v**2 / (2 * d) + 0.3


def test_stop_force_stops_at_once_and_the_reading_is_the_rest_pose(rig: Stepped):
    rig.run(0.5, (0.0, 120.0, 0.0))
    t_req, p_req = rig.clock(), rig.emulator.pose_mm().copy()
    v = rig.emulator.speed_mm_s()  # the arm's speed then (segment by segment, near 120)
    assert 60.0 <= v <= rig.slave.config.max_speed_mm_s
    rig.slave.stop()
    t_stop = rig.first(CommandId.QUEUED_CMD_FORCE_STOP_EXEC, t_req - 1e-9)
    # the next frame on the wire: its bytes at 115200 baud and the firmware's reply delay
    assert t_stop - t_req <= rig.emulator.config.reply_delay_s + 0.001
    d = rig.emulator.config.force_stop_decel_mm_s2
    travelled = float(np.linalg.norm(rig.emulator.pose_mm() - p_req))
    assert 0.0 < travelled <= v * (t_stop - t_req) + v**2 / (2 * d) + 0.3
    assert rig.emulator.speed_mm_s() == 0.0 and rig.emulator.queue_length() == 0
    np.testing.assert_allclose(rig.slave.read().position_mm, rig.emulator.pose_mm(), atol=1e-3)


def test_move_to_waits_by_stepping_and_arrives(rig: Stepped):
    t0 = rig.clock()
    rig.slave.move_to(np.array([240.0, -20.0, 40.0]), speed_mm_s=50.0)
    np.testing.assert_allclose(rig.emulator.pose_mm(), (240.0, -20.0, 40.0), atol=1e-3)
    distance = float(np.linalg.norm(np.subtract((240.0, -20.0, 40.0), START_MM)))
    assert rig.clock() - t0 >= distance / 50.0  # it took the move's time, on the manual clock


def test_a_silent_arm_faults_after_the_reply_timeout():
    r = Stepped(reply_timeout_s=0.15)
    try:
        r.run(0.1, (20.0, 0.0, 0.0))
        r.emulator.set_answering(False)
        t0 = r.clock()
        r.slave.step()
        # the cycle's request times out, then the force stop it sends is not answered either:
        # two reply timeouts (the fault is published after the first: a silent link cannot
        # confirm a stop)
        assert 2 * 0.15 <= r.clock() - t0 <= 2 * 0.15 + 0.01
        with pytest.raises(RigFault, match="did not answer"):
            r.slave.read()
        assert r.slave.fault is not None
        t1 = r.clock()
        r.slave.step()  # a faulted slave sends nothing more
        assert r.clock() == t1
    finally:
        r.slave.close()


def test_step_is_refused_on_a_threaded_slave():
    clock = ManualClock()
    emulator = DobotEmulator(EmulatorConfig(start_pose_mm=START_MM), clock=clock)
    port = EmulatorPort(emulator, clock)
    with pytest.raises(RuntimeError, match="threaded=False"):
        slave = DobotSlave(DobotConfig(port="x"), clock=clock, open_port=port.open_port)
        try:
            slave.step()
        finally:
            slave.close()
