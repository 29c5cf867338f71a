"""The Dobot Magician as the slave side: velocity commands in, tip position out, over a serial link.

The Magician has no velocity mode on its serial protocol, so `DobotSlave` turns the velocity
command v_M into a stream of short relative continuous-path (CP) segments. A background I/O
thread runs one cycle per `DobotConfig.segment_period_s`: it reads the pose and the queue's
current index and, while at most `lookahead_segments` segments are still queued, sends the next
segment, which takes the arm from the end of the last one to the commanded position (the
integral of v_M, clamped to the workspace box). Sending the difference to the integral, instead
of v_M * period, means a skipped or late cycle is made up rather than lost.

Stopping. The arm's CP planner looks ahead over the queued path and only runs at a speed v with at
least v^2 / 2a of path queued ahead of it (11 mm at 150 mm/s with the default 1000 mm/s^2), so
the commanded position runs ahead of the arm by that much and more (the queued segments, the
latency: 5 mm at 70 mm/s, 18 mm at 150 mm/s). Letting that lead run out when the commands stop
took the arm 4 mm (70 mm/s) to 16 mm (150 mm/s) past where it was (measured against the
emulator). So neither `stop()` nor the hold timeout lets it run out: an arm with motion queued is
force-stopped (242: the command being executed is aborted at once), its queue cleared (245), and
once it is at rest the queue is restarted (240) and its rest pose becomes the commanded position.
It comes to rest within v * latency + v^2 / 2d of where it was at the request, d being how fast a
force stop decelerates it (the emulator: 4000 mm/s^2; measured 0.7-1.6 mm at 70 mm/s, 3.2-4.3 mm
at 150 mm/s). A fault (alarm, malformed answer) force-stops the arm the same way and is reported
once the arm is at rest.

Safety layer (each a few lines below, each tested):
- every commanded position stays inside `WorkspaceBox` (an arm already outside may only move
  back towards it);
- a non-finite velocity becomes zero and is counted, it never reaches the arm; the speed is
  capped at `max_speed_mm_s`;
- a velocity command is held for at most `command_timeout_s`; at that moment nothing more is sent
  and an arm still moving is force-stopped where it is (the I/O thread wakes for it);
- alarms are polled every `alarm_poll_period_s`; an alarm, a serial timeout or a malformed answer
  force-stops the arm (242), clears its queue (245) and surfaces as `RigFault` on the next
  `read` / `command_velocity`; `close()` does the same force-stop and clear.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tahsc.rig.dobot import commands as cmd
from tahsc.rig.dobot.alarms import describe_alarms
from tahsc.rig.dobot.commands import CPMode, CPParams, Pose
from tahsc.rig.dobot.link import BAUDRATE, DobotLink, DobotProtocolError, DobotTimeout, OpenPort
from tahsc.rig.interface import RigFault, SlaveReading


class DobotAlarm(RigFault):
    """The arm reported one or more alarms (the message names them)."""

    def __init__(self, message: str, alarms: frozenset[int]) -> None:
        super().__init__(message)
        self.alarms = alarms
        """The alarm codes that were set (see `rig.dobot.alarms.Alarm`)."""


@dataclass(frozen=True)
class WorkspaceBox:
    """The box, in the arm's base frame, that every commanded tip position is kept inside.

    Defaults suit a Magician with the suction cup on a table-top pick-and-place: in front of the
    base, within reach, above the table. Measure your own set-up and narrow it.
    """

    x_mm: tuple[float, float] = (150.0, 300.0)
    """Forward reach from the base axis (min, max)."""
    y_mm: tuple[float, float] = (-150.0, 150.0)
    """Sideways (min, max); +y is to the arm's left."""
    z_mm: tuple[float, float] = (-50.0, 120.0)
    """Height (min, max); z = 0 is roughly the shoulder height, the table is usually near -60."""

    def __post_init__(self) -> None:
        for name in ("x_mm", "y_mm", "z_mm"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"WorkspaceBox.{name} must be finite with min < max, got {(lo, hi)}")

    @property
    def lower_mm(self) -> np.ndarray:
        """Lower corner, shape (3,)."""
        return np.array([self.x_mm[0], self.y_mm[0], self.z_mm[0]], dtype=np.float64)

    @property
    def upper_mm(self) -> np.ndarray:
        """Upper corner, shape (3,)."""
        return np.array([self.x_mm[1], self.y_mm[1], self.z_mm[1]], dtype=np.float64)

    def contains(self, position_mm: np.ndarray, tolerance_mm: float = 1e-6) -> bool:
        """Whether a position lies inside the box (within `tolerance_mm`)."""
        p = np.asarray(position_mm, dtype=np.float64)
        return bool(np.all(p >= self.lower_mm - tolerance_mm) and np.all(p <= self.upper_mm + tolerance_mm))

    def clip(self, position_mm: np.ndarray) -> np.ndarray:
        """The nearest point of the box."""
        return np.clip(np.asarray(position_mm, dtype=np.float64), self.lower_mm, self.upper_mm)

    def step(self, position_mm: np.ndarray, displacement_mm: np.ndarray) -> np.ndarray:
        """Move by a displacement without leaving the box. Per axis, a position already outside
        may move back towards the box but no further out (no jump to the wall)."""
        p = np.asarray(position_mm, dtype=np.float64)
        q = p + np.asarray(displacement_mm, dtype=np.float64)
        return np.clip(q, np.minimum(self.lower_mm, p), np.maximum(self.upper_mm, p))


@dataclass
class DobotConfig:
    """How to connect to and drive one Dobot Magician."""

    port: str = "/dev/ttyUSB0"
    """Serial device (``/dev/ttyUSB0``, ``/dev/ttyACM0``, an emulator pty) or pyserial URL."""
    baudrate: int = BAUDRATE
    """Serial speed; the Magician uses 115200 (8N1)."""
    workspace: WorkspaceBox = field(default_factory=WorkspaceBox)
    """Every commanded position is clamped to this box."""
    max_speed_mm_s: float = 150.0
    """Largest tip speed commanded; faster velocity commands are scaled down to it."""
    segment_period_s: float = 0.01
    """Period of the I/O cycle, and so the duration of travel in one CP segment."""
    lookahead_segments: int = 4
    """Most segments queued on the arm at once: bounds the command latency (about this many
    periods) and how far the arm keeps going after the stream stops."""
    command_timeout_s: float = 0.1
    """A velocity command is held this long; after it, v = 0 until the next command."""
    reply_timeout_s: float = 0.25
    """A request (or one cycle's batch) unanswered for this long is a RigFault."""
    alarm_poll_period_s: float = 0.1
    """How often the alarm bits (and free queue space) are read."""
    stale_reading_s: float = 0.3
    """`read` raises RigFault when the last pose is older than this (the I/O thread died)."""
    stop_timeout_s: float = 1.0
    """After a force stop (`stop`, `abort`, the hold timeout) the arm must be at rest within this
    long, else it is a RigFault."""
    rest_tolerance_mm: float = 0.01
    """Two pose readings in a row after a force stop (~6 ms apart) this close together mean the
    arm is at rest."""
    min_segment_mm: float = 0.01
    """Commanded motion shorter than this waits for the next cycle instead of being sent."""
    cp_params: CPParams = field(default_factory=CPParams)
    """CP planner limits sent at connect (planAcc, junction velocity, acceleration)."""
    pipeline: bool = True
    """Send a cycle's requests back to back before reading the answers (about half the cycle
    time at 115200 baud). Turn off if a firmware drops pipelined frames."""
    home_on_connect: bool = False
    """Run the homing procedure when connecting (a real Magician needs it after power-on)."""
    home_timeout_s: float = 40.0
    """How long homing may take."""

    def __post_init__(self) -> None:
        positive = (
            "max_speed_mm_s",
            "segment_period_s",
            "command_timeout_s",
            "reply_timeout_s",
            "alarm_poll_period_s",
            "stale_reading_s",
            "stop_timeout_s",
            "home_timeout_s",
            "rest_tolerance_mm",
        )
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"DobotConfig.{name} must be a positive number, got {value}")
        if self.lookahead_segments < 1:
            raise ValueError(f"DobotConfig.lookahead_segments must be >= 1, got {self.lookahead_segments}")


class DobotSlave:
    """`rig.interface.SlaveSide` on a Dobot Magician (real or emulated) over serial.

    Connecting force-stops and clears the queue, clears the alarms (and refuses to go on if any
    persists), sets the CP parameters, starts the queue and reads the pose. Use as a context
    manager, or call `close`.

    Args:
        config: port, workspace, timing; see `DobotConfig`.
        clock: time source in s for reading stamps and timeouts (the rig's clock).
        open_port: opens the serial port (`DobotLink`'s); None = pyserial.
        threaded: True (the rig): an I/O thread runs a cycle every `segment_period_s`. False:
            no thread; whoever drives the slave calls `step()` for each cycle, and the waits of
            `home` / `move_to` step it themselves. With `rig.dobot.inprocess` (the emulator as
            an in-process port on a manual clock) the driver's logic runs without the
            scheduler (docs/rig.md, "Tests on a busy machine").
        sleep: how a wait of `home` / `move_to` lets time pass (a manual clock's `advance`
            when not threaded).
    """

    def __init__(
        self,
        config: DobotConfig | None = None,
        *,
        clock: Callable[[], float] = time.perf_counter,
        open_port: OpenPort | None = None,
        threaded: bool = True,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.config = config or DobotConfig()
        self._clock = clock
        self._threaded = bool(threaded)
        self._sleep = sleep
        self._next_alarm_poll = -math.inf
        self._last_start = -math.inf
        self._lock = threading.Lock()
        self._cycle_lock = threading.Lock()  # one I/O cycle, or one force stop, at a time
        self._fault: RigFault | None = None
        self._closed = False
        self._stop_evt = threading.Event()
        self._thread: threading.Thread | None = None
        self._paused = 0
        # commanded motion (the integral of v_M, clamped to the box)
        self._target = np.zeros(3)
        self._velocity = np.zeros(3)
        self._velocity_time = -math.inf
        self._integrated_to = -math.inf
        # what the arm has been sent and has done
        self._sent_end = np.zeros(3)
        self._last_sent_index: int | None = None
        self._current_index = 0
        self._left_space: int | None = None
        self._pose: Pose | None = None
        self._pose_time = -math.inf
        self._cycle_s = self.config.segment_period_s
        self._epoch = 0  # bumped by _resync, so an in-flight cycle cannot undo it
        # diagnostics
        self.alarms_at_connect: frozenset[int] = frozenset()
        """Alarms found (and cleared) when connecting."""
        self.nonfinite_commands = 0
        """Velocity commands that were not finite and were replaced by zero."""
        self.segments_sent = 0
        self.forced_stops = 0
        """Force stops with resync (`stop` and `abort` with motion queued, hold timeouts)."""
        self.hold_timeouts = 0
        """Of those, the ones the hold timeout (`command_timeout_s`) made."""
        self.cycles = 0
        self.cycle_times_s: list[float] = []
        """Duration of each I/O cycle's serial exchange (last 5000), in s."""
        link_options: dict[str, Any] = {} if open_port is None else {"open_port": open_port}
        self._link = DobotLink(
            self.config.port,
            baudrate=self.config.baudrate,
            reply_timeout_s=self.config.reply_timeout_s,
            clock=clock,
            **link_options,
        )
        try:
            self._connect()
        except BaseException:
            self._link.close()
            raise
        self._start_thread()

    # ---------------------------------------------------------------------------------------
    # SlaveSide

    def read(self) -> SlaveReading:
        """The latest tip position (read by the I/O thread every cycle) and its time stamp.

        Raises:
            RigFault: the arm faulted (alarm, timeout) or the reading is stale.
        """
        now = self._clock()
        with self._lock:
            self._raise_if_faulted()
            pose, t = self._pose, self._pose_time
        if pose is None or now - t > self.config.stale_reading_s:
            raise RigFault(
                f"no fresh pose from the Dobot on {self.config.port!r} for {now - t:.3f} s "
                f"(limit {self.config.stale_reading_s} s): its I/O thread stalled or stopped"
            )
        return SlaveReading(position_mm=pose.position_mm, time_s=t)

    def command_velocity(self, velocity_mm_s: np.ndarray) -> None:
        """Set the tip velocity v_M in mm/s, shape (3,), held for at most `command_timeout_s`.

        A non-finite velocity is replaced by zero; the speed is capped at `max_speed_mm_s`.

        Raises:
            ValueError: the velocity is not 3 numbers.
            RigFault: the arm faulted.
        """
        v = np.asarray(velocity_mm_s, dtype=np.float64).reshape(-1)
        if v.shape != (3,):
            raise ValueError(f"velocity_mm_s must have shape (3,), got {np.shape(velocity_mm_s)}")
        if not np.all(np.isfinite(v)):
            self.nonfinite_commands += 1
            v = np.zeros(3)
        speed = float(np.sqrt(v @ v))
        if speed > self.config.max_speed_mm_s:
            v = v * (self.config.max_speed_mm_s / speed)
        now = self._clock()
        with self._lock:
            self._raise_if_faulted()
            self._commit(now)
            self._velocity = v
            self._velocity_time = now

    def stop(self) -> None:
        """Stop the arm where it is now: zero velocity, nothing more sent; an arm with motion
        queued is force-stopped (242), its queue cleared (245) and, once at rest, its queue
        restarted (240) with the rest pose as the commanded position (`read()` shows it when this
        returns). An arm at rest with nothing queued is not sent anything. Does not raise: a
        faulted arm is already stopped, and a link that fails here faults the arm (`fault`)."""
        self._halt(always=False)

    # ---------------------------------------------------------------------------------------
    # more than the interface

    def abort(self) -> None:
        """Force-stop the arm (242) and clear its queue (245) now, moving or not; once it is at
        rest the queue is restarted and the commanded position is where it stopped. Does not raise:
        a link that fails here faults the arm (`fault`)."""
        self._halt(always=True)

    def close(self) -> None:
        """Stop the I/O thread, force-stop the arm and clear its queue, close the port."""
        if self._closed:
            return
        self._closed = True
        self._stop_thread()
        try:
            self._link.request_many([cmd.queue_force_stop_request(), cmd.queue_clear_request()])
        except RigFault:
            pass
        self._link.close()

    def __enter__(self) -> DobotSlave:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def fault(self) -> RigFault | None:
        """The fault that stopped the arm, or None."""
        with self._lock:
            return self._fault

    def clear_fault(self) -> None:
        """Recover after a RigFault: reconnect as at construction (force-stop, clear queue, clear
        alarms, check none persists, start queue, read pose) and resume streaming.

        Raises:
            RigFault: the arm still does not answer, or an alarm persists after clearing.
        """
        if self._closed:
            raise RigFault(f"the Dobot on {self.config.port!r} was closed; open a new DobotSlave")
        self._stop_thread()
        self._link.discard_input()
        with self._lock:
            self._fault = None
        try:
            self._connect()
        except RigFault as exc:
            with self._lock:
                self._fault = exc
            raise
        self._start_thread()

    def home(self) -> None:
        """Run the homing procedure and wait for it (at most `home_timeout_s`)."""
        self._run_queued(self._link.home, self.config.home_timeout_s, "homing")

    def move_to(self, position_mm: np.ndarray, speed_mm_s: float = 50.0) -> None:
        """Move the tip in a straight line to a position (clamped to the workspace box) and wait.

        Raises:
            ValueError: a non-finite position or a non-positive speed.
            RigFault: the arm faulted or did not arrive in time.
        """
        p = np.asarray(position_mm, dtype=np.float64).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"move_to needs 3 finite coordinates in mm, got {position_mm!r}")
        if not (math.isfinite(speed_mm_s) and speed_mm_s > 0):
            raise ValueError(f"move_to speed must be > 0 mm/s, got {speed_mm_s}")
        target = self.config.workspace.clip(p)
        speed = min(speed_mm_s, self.config.max_speed_mm_s)
        with self._lock:
            start = self._pose.position_mm if self._pose is not None else target
        timeout = 2.0 + 2.0 * float(np.linalg.norm(target - start)) / speed
        self._run_queued(
            lambda: self._link.cp_cmd(target[0], target[1], target[2], speed, mode=CPMode.ABSOLUTE), timeout, "move_to"
        )

    def set_suction_cup(self, on: bool) -> None:
        """Switch the suction cup pump on or off (immediately, not queued)."""
        self._raise_if_faulted_locked()
        self._link.set_suction_cup(on)

    def set_gripper(self, closed: bool) -> None:
        """Close or open the gripper (immediately, not queued)."""
        self._raise_if_faulted_locked()
        self._link.set_gripper(closed)

    def stats(self) -> dict[str, Any]:
        """Diagnostics for the episode record: cycle and round-trip times, counters."""
        cycles = np.asarray(self.cycle_times_s[-5000:]) if self.cycle_times_s else np.zeros(1)
        rtt = np.asarray(self._link.round_trips_s) if self._link.round_trips_s else np.zeros(1)
        return {
            "cycles": self.cycles,
            "segments_sent": self.segments_sent,
            "forced_stops": self.forced_stops,
            "hold_timeouts": self.hold_timeouts,
            "cycle_exchange_mean_s": float(cycles.mean()),
            "cycle_exchange_max_s": float(cycles.max()),
            "round_trip_median_s": float(np.median(rtt)),
            "nonfinite_commands": self.nonfinite_commands,
            "stray_frames": self._link.stray_frames,
            "discarded_bytes": self._link.parser.discarded_bytes,
        }

    # ---------------------------------------------------------------------------------------
    # internals: commanded position

    def _commit(self, now: float) -> None:
        """Fold the held velocity up to `now` (or its timeout) into the commanded position.
        Called with the lock held."""
        t_end = min(now, self._velocity_time + self.config.command_timeout_s)
        if t_end > self._integrated_to:
            self._target = self.config.workspace.step(self._target, self._velocity * (t_end - self._integrated_to))
        self._integrated_to = max(self._integrated_to, now)

    def _target_at(self, now: float) -> np.ndarray:
        """The commanded position at `now`, without committing. Called with the lock held."""
        t_end = min(now, self._velocity_time + self.config.command_timeout_s)
        if t_end <= self._integrated_to:
            return self._target.copy()
        return self.config.workspace.step(self._target, self._velocity * (t_end - self._integrated_to))

    def _occupancy(self) -> int:
        """Segments sent but not finished. Called with the lock held."""
        if self._last_sent_index is None:
            return 0
        return max(0, self._last_sent_index - self._current_index)

    def _resync(self, pose: Pose, index: int, since: float | None = None) -> None:
        """Make the commanded position the arm's actual one (after a stop, home, move). The
        velocity is zeroed, unless a command came after `since` (the stop request): that one is
        kept and integrated from now."""
        with self._lock:
            p = pose.position_mm
            now = self._clock()
            self._pose, self._pose_time = pose, now
            self._target = p.copy()
            self._sent_end = p.copy()
            if since is None or self._velocity_time <= since:
                self._velocity = np.zeros(3)
            self._integrated_to = now
            self._last_sent_index = None
            self._current_index = index
            self._epoch += 1

    # ---------------------------------------------------------------------------------------
    # internals: stopping

    def _halt(self, *, always: bool) -> None:
        """`stop` (always=False: only an arm with motion queued is force-stopped) and `abort`."""
        if self._closed:
            return
        now = self._clock()
        with self._lock:
            if self._fault is not None:
                return
            self._commit(now)
            self._velocity = np.zeros(3)
            self._velocity_time = now
            self._target = self._sent_end.copy()  # what is not sent yet never will be
        try:
            with self._cycle_lock:  # an I/O cycle in flight finishes first
                with self._lock:
                    if self._fault is not None:
                        return
                    queued = self._occupancy() > 0
                if queued or always:
                    self._force_stop(now)
        except RigFault as exc:
            self._on_fault(exc)

    def _force_stop(self, since: float) -> None:
        """Force-stop and clear, wait until the arm is at rest, restart the queue, resync to the
        rest pose. Called with `_cycle_lock` held (so no segment can slip in between)."""
        link = self._link
        link.request_many([cmd.queue_force_stop_request(), cmd.queue_clear_request()])
        pose = self._await_rest(self._clock() + self.config.stop_timeout_s)
        link.queue_start()
        index = link.current_index()
        self._resync(pose, index, since)
        self.forced_stops += 1

    def _await_rest(self, deadline: float) -> Pose:
        """Read the pose until two readings in a row agree within `rest_tolerance_mm`."""
        last = self._link.get_pose()
        while True:
            pose = self._link.get_pose()
            with self._lock:
                self._pose, self._pose_time = pose, self._clock()
            moved = float(np.linalg.norm(pose.position_mm - last.position_mm))
            if moved <= self.config.rest_tolerance_mm:
                return pose
            if self._clock() > deadline:
                raise RigFault(
                    f"the Dobot on {self.config.port!r} was still moving "
                    f"{self.config.stop_timeout_s:.1f} s after a force stop (queue 242)"
                )
            last = pose

    def _hold_deadline(self) -> float:
        """When the held command runs out while motion is queued (inf: nothing to stop)."""
        with self._lock:
            if self._paused or self._fault is not None or self._occupancy() == 0:
                return math.inf
            return self._velocity_time + self.config.command_timeout_s

    # ---------------------------------------------------------------------------------------
    # internals: connection and I/O thread

    def _connect(self) -> None:
        link, cfg = self._link, self.config
        link.discard_input()
        link.request_many([cmd.queue_force_stop_request(), cmd.queue_clear_request()])
        self.alarms_at_connect = link.get_alarms()
        if self.alarms_at_connect:
            link.clear_alarms()
            persisting = link.get_alarms()
            if persisting:
                raise DobotAlarm(
                    f"the Dobot on {cfg.port!r} keeps these alarms after clearing: "
                    f"{describe_alarms(persisting)}. Remove the cause (move the arm away from the "
                    "limit by hand, re-home it) and connect again.",
                    persisting,
                )
        space = link.left_space()
        if space <= cfg.lookahead_segments:
            raise RigFault(
                f"the Dobot on {cfg.port!r} has {space} free queue slots, fewer than "
                f"lookahead_segments + 1 = {cfg.lookahead_segments + 1}; lower lookahead_segments"
            )
        link.set_cp_params(cfg.cp_params)
        link.queue_start()
        pose = link.get_pose()
        if not np.all(np.isfinite(pose.position_mm)):
            raise DobotProtocolError(f"the Dobot on {cfg.port!r} reports a non-finite pose {pose}")
        self._resync(pose, link.current_index())
        if cfg.home_on_connect:
            self._start_thread()
            try:
                self.home()
            finally:
                self._stop_thread()

    def step(self) -> None:
        """One I/O cycle now, as the I/O thread runs one every `segment_period_s` (a slave made
        with threaded=False). Nothing once the arm has faulted (until `clear_fault`)."""
        if self._threaded:
            raise RuntimeError("step() drives a DobotSlave made with threaded=False; this one has its I/O thread")
        with self._lock:
            if self._fault is not None or self._closed:
                return
        self._io_cycle()

    def wake_at(self, next_cycle: float) -> float:
        """When the cycle after this one should run: at `next_cycle` (one `segment_period_s`
        after the last), or, when the held command runs out before that cycle's exchange would
        be over, at that moment instead, so that the arm is stopped then, not an exchange later.
        The I/O thread sleeps until then; a stepped slave's driver steps it then."""
        hold_deadline = self._hold_deadline() + 1e-4
        exchange = max(self.cycle_times_s[-5:], default=self.config.segment_period_s / 2) + 1e-3
        return hold_deadline if hold_deadline < next_cycle + exchange else next_cycle

    def _start_thread(self) -> None:
        self._next_alarm_poll = self._last_start = self._clock()
        if not self._threaded:
            return
        self._stop_evt.clear()
        self._thread = threading.Thread(target=self._run, name="dobot-io", daemon=True)
        self._thread.start()

    def _stop_thread(self) -> None:
        self._stop_evt.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0 + self.config.reply_timeout_s)
        self._thread = None

    def _io_cycle(self) -> bool:
        """One cycle (pose, index, the next segment; the alarms and queue space every
        `alarm_poll_period_s`). False: it faulted (the arm is stopped, `fault` set)."""
        period = self.config.segment_period_s
        start = self._clock()
        self._cycle_s += 0.2 * (min(start - self._last_start, 5 * period) - self._cycle_s)
        self._last_start = start
        poll = start >= self._next_alarm_poll
        if poll:
            self._next_alarm_poll = start + self.config.alarm_poll_period_s
        try:
            with self._cycle_lock:
                self._cycle(poll)
        except RigFault as exc:
            self._on_fault(exc)
            return False
        except Exception as exc:  # a bug must not leave the arm streaming
            self._on_fault(RigFault(f"the Dobot I/O thread failed: {exc!r}"))
            return False
        return True

    def _run(self) -> None:
        period = self.config.segment_period_s
        next_cycle = self._last_start
        while not self._stop_evt.is_set():
            if not self._io_cycle():
                return
            next_cycle += period
            delay = self.wake_at(next_cycle) - self._clock()
            if delay > 0:
                self._stop_evt.wait(delay)
            elif next_cycle - self._clock() < -period:
                next_cycle = self._clock()  # overran: do not burst to catch up

    def _cycle(self, poll_alarms: bool) -> None:
        cfg = self.config
        now = self._clock()
        if now >= self._hold_deadline():
            # the held command ran out with motion still queued: stop the arm where it is
            with self._lock:
                self._commit(now)
                self._velocity = np.zeros(3)
                self._target = self._sent_end.copy()
                since = self._velocity_time
            self.hold_timeouts += 1
            self._force_stop(since)
            return
        segment: np.ndarray | None = None
        with self._lock:
            if now >= self._velocity_time + cfg.command_timeout_s:
                # the hold ran out (with nothing queued): what was not sent by then never will be
                self._commit(now)
                self._target = self._sent_end.copy()
            room = self._left_space is None or self._left_space > 0
            if not self._paused and room and self._occupancy() < cfg.lookahead_segments:
                d = self._target_at(now) - self._sent_end
                if float(np.linalg.norm(d)) >= cfg.min_segment_mm:
                    segment = d
            sent_end = self._sent_end.copy()
            epoch = self._epoch
        requests = [cmd.get_pose_request(), cmd.current_index_request()]
        if segment is not None:
            dist = float(np.linalg.norm(segment))
            speed = min(max(dist / max(self._cycle_s, 1e-3), 0.5), cfg.max_speed_mm_s)
            requests.append(cmd.cp_cmd_request(segment[0], segment[1], segment[2], speed))
        if poll_alarms:
            requests += [cmd.get_alarms_request(), cmd.left_space_request()]
        t0 = self._clock()
        if cfg.pipeline:
            frames = self._link.request_many(requests)
        else:
            frames = [self._link.request(r) for r in requests]
        t1 = self._clock()
        decode = DobotLink._decode
        pose = decode(requests[0], cmd.decode_pose, frames[0])
        index = decode(requests[1], cmd.decode_index, frames[1])
        k = 2
        sent_index: int | None = None
        if segment is not None:
            sent_index = decode(requests[2], cmd.decode_index, frames[2])
            k = 3
        alarms: frozenset[int] = frozenset()
        if poll_alarms:
            alarms = decode(requests[k], cmd.decode_alarms, frames[k])
            left = decode(requests[k + 1], cmd.decode_left_space, frames[k + 1])
        if not np.all(np.isfinite(pose.position_mm)):
            raise DobotProtocolError(f"the Dobot on {cfg.port!r} reports a non-finite pose {pose}")
        with self._lock:
            self._pose, self._pose_time = pose, 0.5 * (t0 + t1)
            self._current_index = index
            if segment is not None and sent_index is not None and epoch == self._epoch:
                self._sent_end = sent_end + segment
                self._last_sent_index = sent_index
                self.segments_sent += 1
            if poll_alarms:
                self._left_space = left
        self.cycles += 1
        self.cycle_times_s.append(t1 - t0)
        if len(self.cycle_times_s) > 10000:
            del self.cycle_times_s[:5000]
        if alarms:
            raise DobotAlarm(
                f"Dobot alarm on {cfg.port!r}: {describe_alarms(alarms)}. The arm was "
                "force-stopped and its queue cleared; clearing the fault (the next episode does it) clears the alarms and resumes.",
                alarms,
            )

    def _on_fault(self, exc: RigFault) -> None:
        # Stop the arm first (force stop, then wait until it is at rest), so that whoever sees
        # the fault finds it already stopped; but a silent link cannot confirm a stop, so that
        # fault is reported at once.
        if isinstance(exc, DobotTimeout):
            self._publish_fault(exc)
        try:
            self._link.request_many([cmd.queue_force_stop_request(), cmd.queue_clear_request()])
            self._await_rest(self._clock() + self.config.stop_timeout_s)
        except RigFault:
            pass  # no answer: the arm stops by itself once its few queued segments are done
        self._publish_fault(exc)

    def _publish_fault(self, exc: RigFault) -> None:
        with self._lock:
            if self._fault is None:
                self._fault = exc

    def _raise_if_faulted(self) -> None:
        """Called with the lock held."""
        if self._fault is not None:
            raise RigFault(str(self._fault)) from self._fault

    def _raise_if_faulted_locked(self) -> None:
        with self._lock:
            self._raise_if_faulted()

    @contextmanager
    def _paused_streaming(self) -> Iterator[None]:
        with self._lock:
            self._paused += 1
        try:
            with self._cycle_lock:
                pass  # a cycle that chose its segment before the pause has sent it by now
            yield
        finally:
            with self._lock:
                self._paused -= 1

    def _run_queued(self, send: Callable[[], int], timeout_s: float, what: str) -> None:
        """Send one queued command with streaming paused, wait until the arm has done it, then
        make the commanded position the arm's new one."""
        self._raise_if_faulted_locked()
        with self._paused_streaming():
            index = send()
            deadline = self._clock() + timeout_s
            while True:
                with self._lock:
                    self._raise_if_faulted()
                    done = self._current_index >= index
                if done:
                    break
                if self._clock() > deadline:
                    self.abort()
                    raise RigFault(
                        f"the Dobot on {self.config.port!r} did not finish {what} within "
                        f"{timeout_s:.1f} s; it was force-stopped"
                    )
                self._sleep(self.config.segment_period_s)
                if not self._threaded:
                    self.step()
            pose = self._link.get_pose()
            self._resync(pose, index)
