"""The real-time loop's clock and its loop-level force watchdog.

`RealTimeClock` paces the control loop on `time.perf_counter()` (the clock of the Touch and Dobot
drivers' time stamps) with absolute deadlines and records how late each tick woke (its jitter).
`WatchdogMaster` wraps a master side so that its force goes to zero when the loop stalls: the
Touch already does this in its 1 kHz servo callback, so the wrapper is for the other master sides
(the simulated user of the emulated rig, any future device without a watchdog of its own).
`hold_realtime_process` is what an open rig does to its process (a 0.2 ms GIL switch interval, a
frozen heap for the garbage collector), so the app's page renders do not stall the loop;
`realtime_tuning` holds the further, optional scheduling knobs (all off by default).
"""

from __future__ import annotations

import gc
import math
import os
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, Protocol

import numpy as np

from tahsc.rig.interface import Clock, ForceLimits, MasterReading, MasterSide, Rearmable, RigFault, SlaveSide


def _default_yield() -> None:
    """One spin iteration: give the GIL (and the CPU) away, so that while the loop spins the other
    Python threads (Dobot I/O, the Touch servo callback, the camera reader) are not held off for a
    whole switch interval (5 ms by default)."""
    os.sched_yield()


class RealTimeClock:
    """`rig.interface.Clock` in wall time: `tick()` blocks until the next deadline.

    Deadlines are absolute, `start + k * period_s` on `time_fn` (perf_counter), so the per-tick
    work never accumulates as drift. Sleeping is hybrid: `time.sleep` until `spin_s` before the
    deadline, then a spin that yields the GIL on every iteration (time.sleep alone wakes up to
    ~0.1 ms late on an idle Linux box and is at the mercy of timer slack; the spin removes that).

    Jitter: for each tick, the time it returned minus its scheduled deadline (>= 0), in s.
    Overrun: a tick *entered* after its deadline (the loop body took longer than the period). It
    returns at once. Resync policy: if it is less than one period late the deadline grid is kept
    (the next period is shorter, so 100 ticks still take 1 s); if it is a whole period or more
    late the missed deadlines are dropped and the grid restarts from now (counted in `resyncs`),
    so a stall is never followed by a burst of back-to-back catch-up ticks. Whoever integrates
    over a tick (the emulated rig's simulated user) uses the real elapsed time, not `period_s`.

    Args:
        period_s: control period, s (0.01 = the paper's 100 Hz).
        spin_s: how long before each deadline to stop sleeping and spin, s (0 = sleep only).
        history: most ticks whose jitter is kept for `jitter_stats` (the newest).
        time_fn, sleep_fn, yield_fn: the time source (s), the sleep, and the spin's yield; tests
            inject a simulated clock here.
    """

    def __init__(
        self,
        period_s: float = 0.01,
        *,
        spin_s: float = 0.001,
        history: int = 360_000,
        time_fn: Callable[[], float] = time.perf_counter,
        sleep_fn: Callable[[float], None] = time.sleep,
        yield_fn: Callable[[], None] = _default_yield,
    ) -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"RealTimeClock period_s must be a positive number of seconds, got {period_s!r}")
        if not (math.isfinite(spin_s) and 0 <= spin_s < period_s):
            raise ValueError(f"RealTimeClock spin_s must be in [0, period_s), got {spin_s!r}")
        self.period_s = float(period_s)
        self.spin_s = float(spin_s)
        self._time = time_fn
        self._sleep = sleep_fn
        self._yield = yield_fn
        self._jitter_s: deque[float] = deque(maxlen=int(history))
        self.overruns = 0
        """Ticks entered after their deadline, since the last reset."""
        self.resyncs = 0
        """Overruns of a whole period or more, after which the deadline grid restarted."""
        self.ticks = 0
        self._next = 0.0
        self.reset()

    def reset(self) -> None:
        """Forget the statistics and start a new deadline grid: the next tick is due one period
        from now (call it where the loop starts, e.g. at the start of each episode)."""
        self._jitter_s.clear()
        self.overruns = self.resyncs = self.ticks = 0
        self._next = self._time() + self.period_s

    def now(self) -> float:
        """Seconds on `time_fn` (perf_counter: the time base of the devices' readings)."""
        return self._time()

    def tick(self) -> None:
        """Block until the next deadline (or return at once, late, after an overrun)."""
        deadline = self._next
        now = self._time()
        if now > deadline:
            self.overruns += 1
            late = now - deadline
            if late >= self.period_s:
                self.resyncs += 1
                self._next = now + self.period_s
            else:
                self._next = deadline + self.period_s
            self._record(late)
            return
        remaining = deadline - now
        if remaining > self.spin_s:
            self._sleep(remaining - self.spin_s)
        while (now := self._time()) < deadline:
            self._yield()
        self._next = deadline + self.period_s
        self._record(now - deadline)

    def _record(self, jitter_s: float) -> None:
        self.ticks += 1
        self._jitter_s.append(jitter_s)

    def jitter_s(self) -> np.ndarray:
        """The kept per-tick jitter values, s, oldest first."""
        return np.fromiter(self._jitter_s, dtype=np.float64, count=len(self._jitter_s))

    def jitter_stats(self) -> dict[str, float]:
        """Loop timing since the last reset: p50_ms, p99_ms, max_ms (jitter percentiles, ms),
        overruns, resyncs, ticks, period_ms. The percentiles are 0.0 before the first tick."""
        j = self.jitter_s() * 1e3
        p50, p99, mx = (
            (float(np.percentile(j, 50)), float(np.percentile(j, 99)), float(j.max())) if len(j) else (0.0, 0.0, 0.0)
        )
        return {
            "p50_ms": p50,
            "p99_ms": p99,
            "max_ms": mx,
            "overruns": self.overruns,
            "resyncs": self.resyncs,
            "ticks": self.ticks,
            "period_ms": self.period_s * 1e3,
        }


class TimedClock(Clock, Protocol):
    """The clock a real-time rig (`rig.real.RealRig`) paces its loop with: a `Clock` that restarts
    its deadline grid per episode and reports the loop's timing (`RealTimeClock`, and the
    emulated rig's `UserPacedClock` around one)."""

    def reset(self) -> None: ...

    def jitter_stats(self) -> dict[str, float]: ...


def episode_timing_info(stats: dict[str, float]) -> dict[str, Any]:
    """`RealTimeClock.jitter_stats()` under the names the episode record uses (flat, prefixed, so
    they sit next to the rest of `EpisodeResult.info`): loop_jitter_p50_ms, loop_jitter_p99_ms,
    loop_jitter_max_ms, loop_overruns, loop_resyncs, loop_ticks, loop_period_ms."""
    return {
        "loop_jitter_p50_ms": stats["p50_ms"],
        "loop_jitter_p99_ms": stats["p99_ms"],
        "loop_jitter_max_ms": stats["max_ms"],
        "loop_overruns": stats["overruns"],
        "loop_resyncs": stats["resyncs"],
        "loop_ticks": stats["ticks"],
        "loop_period_ms": stats["period_ms"],
    }


# ---- the loop-level force watchdog ------------------------------------------------------------


class LoopWatchdogTripped(RigFault):
    """The control loop did not refresh the force for longer than the watchdog timeout: the force
    was zeroed and stays off until `WatchdogMaster.rearm()` (the episode ends as failed-repeat)."""


class ForceWatchdog:
    """A small thread that calls `master.zero_force()` when the last force command is older than
    `timeout_s`.

    `feed()` after each force command, `disarm()` after a zero-force command (nothing to watch),
    `rearm()` after a trip. It sleeps until the expiry of the command it last saw, then re-reads the
    newest one (so it wakes about once per timeout, not once per control period, and takes the GIL
    from the loop that rarely); the force is zeroed within `timeout_s` plus the thread's wake-up
    latency of the last command.

    Args:
        master: the master side whose `zero_force` is called.
        timeout_s: largest age of a force command, s (0.05 = the Touch servo's own watchdog).
        time_fn: time source, s.
    """

    def __init__(
        self, master: MasterSide, timeout_s: float = 0.05, *, time_fn: Callable[[], float] = time.perf_counter
    ) -> None:
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"ForceWatchdog timeout_s must be a positive number of seconds, got {timeout_s!r}")
        self.master = master
        self.timeout_s = float(timeout_s)
        self._time = time_fn
        self._cond = threading.Condition()
        self._last_s: float | None = None  # time of the newest watched force command
        self._closed = False
        self.tripped = False
        """Latched by a trip, cleared by `rearm`."""
        self.trips = 0
        self.trip_latencies_s: list[float] = []
        """Per trip: from the last force command to the return of zero_force, s."""
        self._thread = threading.Thread(target=self._run, name="force-watchdog", daemon=True)
        self._thread.start()

    def feed(self) -> None:
        """A force command was just sent: watch its age."""
        with self._cond:
            arming = self._last_s is None
            self._last_s = self._time()
            if arming:  # else the thread is in a timed wait and re-reads _last_s when it wakes
                self._cond.notify()

    def disarm(self) -> None:
        """Zero force was commanded: nothing to watch until the next `feed`."""
        with self._cond:
            self._last_s = None

    def rearm(self) -> None:
        """Clear a trip (the next force command is watched again)."""
        with self._cond:
            self.tripped = False
            self._last_s = None

    def close(self) -> None:
        """Stop the thread (idempotent)."""
        with self._cond:
            self._closed = True
            self._cond.notify()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)

    def _run(self) -> None:
        with self._cond:
            while not self._closed:
                last = self._last_s
                if last is None or self.tripped:
                    self._cond.wait()
                    continue
                remaining = last + self.timeout_s - self._time()
                if remaining > 0:
                    self._cond.wait(remaining)
                    continue
                self.tripped = True
                self._last_s = None
                try:
                    self.master.zero_force()
                finally:
                    self.trips += 1
                    self.trip_latencies_s.append(self._time() - last)


class WatchdogMaster:
    """A master side with the loop-level force watchdog: forwards the MasterSide calls to `master`
    (the wrapped one is `inner`; nothing else is forwarded) and zeroes its force when
    `command_force` has not been called for `timeout_s`.

    latch: after a trip, `read` and `command_force` raise `LoopWatchdogTripped` until `rearm()`,
        as the Touch does (`rig.touch.WatchdogTripped`), so a stalled episode ends as failed-repeat
        on every master side alike. False: the force is zeroed and the next command simply
        resumes.
    """

    def __init__(
        self,
        master: MasterSide,
        timeout_s: float = 0.05,
        *,
        latch: bool = True,
        time_fn: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.inner = master
        self.latch = latch
        self.watchdog = ForceWatchdog(master, timeout_s, time_fn=time_fn)

    @property
    def limits(self) -> ForceLimits:
        return self.inner.limits

    def _check(self) -> None:
        if self.latch and self.watchdog.tripped:
            raise LoopWatchdogTripped(
                f"loop watchdog: no force command for more than {1000 * self.watchdog.timeout_s:.0f} ms, "
                "so the force was zeroed and stays off; rearm() once the control loop runs again "
                "(the rig does this at the start of each episode)."
            )

    def read(self) -> MasterReading:
        self._check()
        return self.inner.read()

    def command_force(self, force_n: np.ndarray) -> None:
        self._check()
        if self.watchdog.tripped:  # not latched: a new command resumes
            self.watchdog.rearm()
        self.inner.command_force(force_n)
        self.watchdog.feed()

    def zero_force(self) -> None:
        self.watchdog.disarm()
        self.inner.zero_force()

    def rearm(self) -> None:
        """Clear a trip; also rearms the wrapped master if it has a `rearm` of its own."""
        self.watchdog.rearm()
        if isinstance(self.inner, Rearmable):
            self.inner.rearm()

    def close(self) -> None:
        """Zero the force and stop the watchdog thread (the wrapped master is not closed)."""
        self.inner.zero_force()
        self.watchdog.close()


# ---- a loop that moves nothing, for checks and benchmarks ----------------------------------------


def hold_loop(
    clock: RealTimeClock,
    seconds: float,
    master: MasterSide | None = None,
    slave: SlaveSide | None = None,
) -> dict[str, Any]:
    """Run the control loop's device traffic for `seconds` without moving anything: each tick reads
    both sides, commands zero force (`zero_force`) and zero velocity, then ticks, so it is safe on
    the real rig. Zero force goes through `zero_force`, which force watchdogs do not watch: a stall
    of the machine shows in the jitter figures (max_ms, overruns) instead of ending the check as a
    watchdog trip. Returns `clock.jitter_stats()` plus `loop_error` (None, or the fault that ended
    the loop early). Force is zeroed and the arm stopped at the end."""
    clock.reset()
    n = int(round(seconds / clock.period_s))
    error: str | None = None
    zero = np.zeros(3)
    try:
        for _ in range(n):
            if master is not None:
                master.read()
                master.zero_force()
            if slave is not None:
                slave.read()
                slave.command_velocity(zero)
            clock.tick()
    except RigFault as exc:
        error = str(exc)
    finally:
        if master is not None:
            master.zero_force()
        if slave is not None:
            slave.stop()
    return {**clock.jitter_stats(), "loop_error": error}


# ---- the process while a rig is open: GIL switch interval, garbage collector ------------------------

RIG_SWITCH_INTERVAL_S = 0.0002
"""`sys.setswitchinterval` while a real or emulated rig is open (Python's default: 5 ms). The loop
runs in a Python thread beside the app's page renders; with 5 ms, a page re-rendered every second
put the 100 Hz loop's jitter at p99 14.5 ms (median episode) with 81 overruns in 1288 ticks; with
0.2 ms, p99 0.7-1.2 ms and none (`python -m bench.app_jitter`, 2026-12-17)."""

_hold_lock = threading.Lock()
_holders = 0
_saved_interval: float | None = None


def hold_realtime_process(interval_s: float | None = RIG_SWITCH_INTERVAL_S) -> bool:
    """While a rig is open, until the matching `release_realtime_process()`: lower the process's GIL
    switch interval to `interval_s` (never raise it), and `gc.freeze()` what exists, so that a
    full collection (up to 234 ms with the app, torch and pandas loaded: a stall of the loop)
    walks only what was made since. Nested holds share one setting; the last release restores
    the interval and unfreezes. None: nothing (returns False)."""
    global _holders, _saved_interval
    if interval_s is None:
        return False
    with _hold_lock:
        if _holders == 0:
            _saved_interval = sys.getswitchinterval()
            gc.freeze()
        _holders += 1
        if sys.getswitchinterval() > interval_s:
            sys.setswitchinterval(interval_s)
    return True


def release_realtime_process() -> None:
    """Undo one `hold_realtime_process` (the last one restores the switch interval and unfreezes
    the heap); a release without a hold does nothing."""
    global _holders, _saved_interval
    with _hold_lock:
        if _holders == 0:
            return
        _holders -= 1
        if _holders == 0:
            if _saved_interval is not None:
                sys.setswitchinterval(_saved_interval)
            _saved_interval = None
            gc.unfreeze()


# ---- optional process-wide tuning (off by default) ------------------------------------------------


@contextmanager
def realtime_tuning(
    switch_interval_s: float | None = None,
    cpus: set[int] | None = None,
    fifo_priority: int | None = None,
) -> Iterator[dict[str, Any]]:
    """Optional scheduling knobs for the control process, all off by default; restored on exit.

    switch_interval_s: `sys.setswitchinterval` (default 5 ms): how long a Python thread may hold
        the GIL while another waits. 0.0005-0.001 shortens how long the loop waits for the GIL
        behind the Dobot I/O or camera threads, at some throughput cost.
    cpus: `os.sched_setaffinity(0, cpus)` pins the process (all its threads) to these cores; useful
        on a machine with a core kept free for it, harmful on a shared 2-core box.
    fifo_priority: `os.sched_setscheduler(0, SCHED_FIFO, priority)` for the calling thread; needs
        root or CAP_SYS_NICE (else it is reported, not raised). A runaway SCHED_FIFO thread can
        starve the machine: use with care, never on a shared box.

    Yields a dict of what was applied (and, under "errors", what could not be).
    """
    applied: dict[str, Any] = {"errors": {}}
    old_switch = sys.getswitchinterval()
    old_cpus = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    old_policy = None
    try:
        if switch_interval_s is not None:
            sys.setswitchinterval(switch_interval_s)
            applied["switch_interval_s"] = switch_interval_s
        if cpus is not None:
            try:
                os.sched_setaffinity(0, cpus)
                applied["cpus"] = sorted(cpus)
            except (OSError, AttributeError) as exc:
                applied["errors"]["cpus"] = str(exc)
        if fifo_priority is not None:
            try:
                old_policy = (os.sched_getscheduler(0), os.sched_getparam(0))
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
                applied["fifo_priority"] = fifo_priority
            except (OSError, AttributeError) as exc:
                old_policy = None
                applied["errors"]["fifo_priority"] = (
                    f"{exc} (SCHED_FIFO needs root or CAP_SYS_NICE: setcap cap_sys_nice+ep on the "
                    "python binary, or an rtprio limit in /etc/security/limits.conf)"
                )
        yield applied
    finally:
        sys.setswitchinterval(old_switch)
        if cpus is not None and old_cpus is not None:
            try:
                os.sched_setaffinity(0, old_cpus)
            except OSError:
                pass
        if old_policy is not None:
            try:
                os.sched_setscheduler(0, old_policy[0], old_policy[1])
            except OSError:
                pass
