"""The loop-level force watchdog: a stalled control loop (200 ms between ticks) has its force
zeroed within the 50 ms timeout plus one control period of the last force command."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from tahsc.rig.interface import ForceLimits, MasterReading, MasterSide
from tahsc.rig.realtime import LoopWatchdogTripped, RealTimeClock, WatchdogMaster

TIMEOUT_S, PERIOD_S = 0.05, 0.01


class RecordingMaster:
    """A master side that records when each force reached it (perf_counter)."""

    def __init__(self):
        self.limits = ForceLimits(1.0, 1.0)
        self.force = np.zeros(3)
        self.log: list[tuple[float, float]] = []  # (time, |force|)
        self._lock = threading.Lock()

    def read(self):
        return MasterReading(np.zeros(3), np.zeros(3), time.perf_counter())

    def command_force(self, f):
        with self._lock:
            self.force = np.asarray(f, dtype=float)
            self.log.append((time.perf_counter(), float(np.linalg.norm(self.force))))

    def zero_force(self):
        with self._lock:
            self.force = np.zeros(3)
            self.log.append((time.perf_counter(), 0.0))


@pytest.fixture
def wrapped():
    inner = RecordingMaster()
    m = WatchdogMaster(inner, TIMEOUT_S)
    yield inner, m
    m.close()


def run_loop(master, ticks: int, force=(0.5, 0.0, 0.0)) -> float:
    """The control loop's force traffic at 100 Hz on the real-time clock; returns the time of the
    last force command."""
    clk = RealTimeClock(PERIOD_S)
    last = 0.0
    for _ in range(ticks):
        master.read()
        master.command_force(np.asarray(force))
        last = time.perf_counter()
        clk.tick()
    return last


def test_it_is_a_master_side(wrapped):
    assert isinstance(wrapped[1], MasterSide)


def test_a_stalled_loop_has_its_force_zeroed_in_time(wrapped):
    inner, m = wrapped
    last = run_loop(m, 30)
    assert m.watchdog.trips == 0  # a loop that ticks is never tripped
    time.sleep(0.2)  # the stall
    zero_at = [t for t, f in inner.log if f == 0.0 and t > last]
    assert zero_at, "the force was never zeroed during the stall"
    latency = zero_at[0] - last
    assert TIMEOUT_S <= latency <= TIMEOUT_S + PERIOD_S, f"zeroed {1e3 * latency:.1f} ms after the last command"
    assert np.all(inner.force == 0)
    assert m.watchdog.trips == 1 and m.watchdog.trip_latencies_s[0] <= TIMEOUT_S + PERIOD_S


def test_a_trip_is_latched_until_rearm(wrapped):
    inner, m = wrapped
    run_loop(m, 5)
    time.sleep(0.1)
    with pytest.raises(LoopWatchdogTripped, match="rearm"):
        m.command_force(np.array([0.3, 0.0, 0.0]))
    with pytest.raises(LoopWatchdogTripped):
        m.read()
    assert np.all(inner.force == 0)
    m.rearm()
    last = run_loop(m, 5)  # forces flow again and are watched again
    assert inner.force[0] == 0.5
    time.sleep(0.1)
    assert m.watchdog.trips == 2 and np.all(inner.force == 0)
    assert [t for t, f in inner.log if f == 0.0 and t > last][0] - last <= TIMEOUT_S + PERIOD_S


def test_zero_force_disarms(wrapped):
    inner, m = wrapped
    run_loop(m, 5)
    m.zero_force()
    time.sleep(0.12)
    assert m.watchdog.trips == 0
    m.command_force(np.array([0.1, 0.0, 0.0]))  # not latched: nothing tripped


def test_unlatched_watchdog_resumes_with_the_next_command():
    inner = RecordingMaster()
    m = WatchdogMaster(inner, TIMEOUT_S, latch=False)
    try:
        run_loop(m, 5)
        time.sleep(0.1)
        assert m.watchdog.trips == 1 and np.all(inner.force == 0)
        run_loop(m, 5)  # no exception: the loop simply resumes, watched again
        assert inner.force[0] == 0.5
        time.sleep(0.1)
        assert m.watchdog.trips == 2 and np.all(inner.force == 0)
    finally:
        m.close()


def test_close_stops_the_thread():
    m = WatchdogMaster(RecordingMaster(), TIMEOUT_S)
    m.close()
    assert not m.watchdog._thread.is_alive()
