"""RealTimeClock: jitter statistics and overrun counting checked exactly on an injected clock, the
resync policy, and a short real run on this (shared, loaded) machine."""

from __future__ import annotations

import gc
import sys
import time

import numpy as np
import pandas as pd
import pytest

from tahsc.analysis.stats import holm_adjust
from tahsc.rig.emulated import EmulatedRig
from tahsc.rig.interface import Clock, ForceLimits, MasterReading, RigFault, SlaveReading
from tahsc.rig.realtime import (
    RIG_SWITCH_INTERVAL_S,
    RealTimeClock,
    episode_timing_info,
    hold_loop,
    hold_realtime_process,
    realtime_tuning,
    release_realtime_process,
)


class FakeTime:
    """Simulated time: every read moves it on by 1 us; `sleep(d)` moves it by d plus the next
    injected oversleep; a spin yield moves it by 10 us."""

    def __init__(self, oversleep_s=()):
        self.t = 1000.0
        self.oversleep_s = list(oversleep_s)
        self.sleeps: list[float] = []

    def time(self) -> float:
        self.t += 1e-6
        return self.t

    def sleep(self, d: float) -> None:
        self.sleeps.append(d)
        self.t += d + (self.oversleep_s.pop(0) if self.oversleep_s else 0.0)

    def yield_(self) -> None:
        self.t += 1e-5

    def clock(self, period_s=0.01, spin_s=0.0) -> RealTimeClock:
        return RealTimeClock(period_s, spin_s=spin_s, time_fn=self.time, sleep_fn=self.sleep, yield_fn=self.yield_)


def test_it_is_a_clock():
    assert isinstance(RealTimeClock(), Clock)


def test_jitter_stats_are_the_oversleeps():
    late = [0.0, 0.0004, 0.0021, 0.0, 0.0009, 0.0002, 0.0035, 0.0001, 0.0, 0.0007] * 10
    ft = FakeTime(late)
    clk = ft.clock(spin_s=0.0)  # sleep only: each tick's jitter is its oversleep (+ a few us of reads)
    for _ in range(len(late)):
        clk.tick()
    st = clk.jitter_stats()
    want = np.array(late) * 1e3
    assert st["ticks"] == 100 and st["overruns"] == 0 and st["resyncs"] == 0
    assert st["p50_ms"] == pytest.approx(np.percentile(want, 50), abs=0.01)
    assert st["p99_ms"] == pytest.approx(np.percentile(want, 99), abs=0.01)
    assert st["max_ms"] == pytest.approx(want.max(), abs=0.01)
    assert st["period_ms"] == 10.0


def test_deadlines_are_absolute_so_work_does_not_drift():
    ft = FakeTime()
    clk = ft.clock()
    start = ft.t
    for _ in range(500):
        ft.t += 0.004  # 4 ms of loop body per tick
        clk.tick()
    assert ft.t - start == pytest.approx(5.0, abs=1e-3)  # 500 ticks = 5 s, no accumulated drift
    assert clk.overruns == 0


def test_spin_absorbs_an_oversleep_shorter_than_the_spin():
    ft = FakeTime([0.0006] * 50)
    clk = ft.clock(spin_s=0.001)
    for _ in range(50):
        clk.tick()
    st = clk.jitter_stats()
    assert st["max_ms"] < 0.05  # woke early (1 ms - 0.6 ms) and spun to the deadline
    assert all(d == pytest.approx(0.009, abs=1e-4) for d in ft.sleeps)


def test_overrun_keeps_the_grid_when_less_than_a_period_late():
    ft = FakeTime()
    clk = ft.clock()
    clk.tick()
    deadline = ft.t  # ~ the first deadline
    ft.t += 0.013  # the loop body took 13 ms: the next tick starts 3 ms after its deadline
    before = ft.t
    clk.tick()
    assert clk.overruns == 1 and clk.resyncs == 0
    assert ft.t - before < 1e-4  # an overrun returns at once
    assert clk.jitter_s()[-1] == pytest.approx(0.003, abs=1e-4)
    clk.tick()  # the grid is kept: this one is due 20 ms after the first
    assert ft.t == pytest.approx(deadline + 0.02, abs=1e-4)
    assert clk.overruns == 1


def test_overrun_of_a_period_or_more_restarts_the_grid():
    ft = FakeTime()
    clk = ft.clock()
    clk.tick()
    ft.t += 0.2  # a 200 ms stall: 19 deadlines missed
    clk.tick()
    late_at = ft.t
    assert clk.overruns == 1 and clk.resyncs == 1
    assert clk.jitter_s()[-1] == pytest.approx(0.19, abs=1e-3)
    clk.tick()  # no burst of catch-up ticks: the next is a full period later
    assert ft.t - late_at == pytest.approx(0.01, abs=1e-4)
    assert clk.overruns == 1 and clk.ticks == 3


def test_reset_forgets_and_restarts():
    ft = FakeTime([0.002] * 5)
    clk = ft.clock()
    for _ in range(5):
        clk.tick()
    ft.t += 1.0
    clk.reset()
    assert clk.jitter_stats() == {
        "p50_ms": 0.0,
        "p99_ms": 0.0,
        "max_ms": 0.0,
        "overruns": 0,
        "resyncs": 0,
        "ticks": 0,
        "period_ms": 10.0,
    }
    t = ft.t
    clk.tick()  # due one period after the reset, not an overrun
    assert clk.overruns == 0 and ft.t - t == pytest.approx(0.01, abs=1e-4)


def test_episode_timing_info_names():
    info = episode_timing_info(FakeTime().clock().jitter_stats())
    assert set(info) == {
        "loop_jitter_p50_ms",
        "loop_jitter_p99_ms",
        "loop_jitter_max_ms",
        "loop_overruns",
        "loop_resyncs",
        "loop_ticks",
        "loop_period_ms",
    }


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="period_s"):
        RealTimeClock(0.0)
    with pytest.raises(ValueError, match="spin_s"):
        RealTimeClock(0.01, spin_s=0.02)


def test_a_real_second_at_100_hz():
    clk = RealTimeClock(0.01)
    t0 = time.perf_counter()
    for _ in range(100):
        clk.tick()
    elapsed = time.perf_counter() - t0
    st = clk.jitter_stats()
    assert st["ticks"] == 100
    # thresholds for a shared, loaded 2-core machine (an idle one gives p50 ~0.01 ms)
    assert st["p50_ms"] < 2.0
    assert 0.99 <= elapsed < 1.3


class _Counting:
    def __init__(self):
        self.limits = ForceLimits(1.0, 1.0)
        self.calls: list[str] = []
        self._m, self._s = MasterReading, SlaveReading

    def read(self):
        self.calls.append("read")
        return self._m(np.zeros(3), np.zeros(3), 0.0)

    def command_force(self, f):
        assert np.all(np.asarray(f) == 0)
        self.calls.append("force")

    def zero_force(self):
        self.calls.append("zero")

    def command_velocity(self, v):
        assert np.all(np.asarray(v) == 0)
        self.calls.append("velocity")

    def stop(self):
        self.calls.append("stop")


def test_hold_loop_moves_nothing_and_stops_both_sides():
    ft = FakeTime()
    m, s = _Counting(), _Counting()
    out = hold_loop(ft.clock(), 0.1, master=m, slave=s)
    assert out["ticks"] == 10 and out["loop_error"] is None
    assert m.calls.count("read") == 10 and m.calls.count("zero") == 11 and "force" not in m.calls
    assert s.calls.count("velocity") == 10 and s.calls[-1] == "stop"


def test_hold_loop_reports_a_fault():
    class Failing(_Counting):
        def read(self):
            raise RigFault("unplugged")

    out = hold_loop(FakeTime().clock(), 0.1, slave=Failing())
    assert out["loop_error"] == "unplugged"


def test_tuning_is_off_by_default_and_restored():
    before = sys.getswitchinterval()
    with realtime_tuning() as applied:
        assert applied == {"errors": {}}
        assert sys.getswitchinterval() == before
    with realtime_tuning(switch_interval_s=0.0005) as applied:
        assert sys.getswitchinterval() == pytest.approx(0.0005)
        assert applied["switch_interval_s"] == 0.0005
    assert sys.getswitchinterval() == before


def test_an_open_rig_holds_a_short_switch_interval_and_a_frozen_heap_until_the_last_close():
    before = sys.getswitchinterval()
    assert before > RIG_SWITCH_INTERVAL_S and gc.get_freeze_count() == 0
    assert hold_realtime_process(None) is False and sys.getswitchinterval() == before
    a = EmulatedRig("simulated", seed=0)
    try:
        assert sys.getswitchinterval() == pytest.approx(RIG_SWITCH_INTERVAL_S)
        assert gc.get_freeze_count() > 0  # a full collection walks only what came after
        b = EmulatedRig("simulated", seed=1)
        b.close()
        b.close()  # idempotent: releases once
        assert sys.getswitchinterval() == pytest.approx(RIG_SWITCH_INTERVAL_S)  # a is still open
        assert hold_realtime_process(0.01)  # a coarser request never raises the interval
        assert sys.getswitchinterval() == pytest.approx(RIG_SWITCH_INTERVAL_S)
        release_realtime_process()
    finally:
        a.close()
    assert sys.getswitchinterval() == pytest.approx(before) and gc.get_freeze_count() == 0
    release_realtime_process()  # an extra release is harmless
    assert sys.getswitchinterval() == pytest.approx(before)


def test_a_report_built_while_a_rig_is_open_neither_collects_nor_thaws_its_heap(monkeypatch):
    """The app builds reports in the process that holds an open rig: Holm's adjustment must not
    run a full collection (statsmodels' multipletests calls gc.collect() each time: a stall of
    the loop) nor touch the rig's frozen heap (gc.freeze does not nest)."""

    collections = []
    collect = gc.collect
    monkeypatch.setattr(gc, "collect", lambda *a: collections.append(a) or collect(*a))
    table = pd.DataFrame({"family": ["a", "a", "b", "b"], "p": [0.01, 0.04, 0.2, 0.03]})
    rig = EmulatedRig("simulated", seed=0)
    try:
        frozen = gc.get_freeze_count()
        assert frozen > 0
        adjusted = holm_adjust(table)
        # still frozen for the loop (objects freed since leave the count, so not all of it)
        assert gc.get_freeze_count() > frozen // 2
    finally:
        rig.close()
    assert collections == [] and gc.get_freeze_count() == 0
    np.testing.assert_allclose(adjusted["p_adj"], [0.02, 0.04, 0.2, 0.06])
