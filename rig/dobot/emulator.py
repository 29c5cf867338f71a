"""A Dobot Magician emulator that speaks the serial protocol on a pseudo-terminal.

`DobotEmulator().start()` opens a pty, runs the arm in a background thread and returns the device
path; open it with `rig.dobot.DobotSlave` (or any serial tool) exactly as a real ``/dev/ttyUSB0``.
The model: a command queue with indices and a capacity; continuous-path (CP) segments executed
one after the other by a planner that ramps the speed at the CP acceleration and looks ahead over
the queued path so it comes to rest at its end (so the arm only reaches a speed v with at least
v^2 / 2a of path queued ahead of it); homing; suction cup and gripper state; alarms (an unreachable
target is refused and raises PLAN_INV_CALC / PLAN_INV_LIMIT). Timing: each answer leaves after a
processing delay plus the time its bytes take at 115200 baud.

Point-to-point moves (the DLL's, pydobot's and pydobotplus's `move_to`): SetPTPJointParams (80),
SetPTPCoordinateParams (81), SetPTPJumpParams (82) and SetPTPCommonParams (83) are kept and read
back; SetPTPCmd (84) queues a move that runs at the set speeds with a trapezoidal profile (the
Cartesian speed and acceleration times the common ratios for the XYZ modes; each joint's for the
joint-interpolated ones): MOVL modes move the tip in a straight line, MOVJ modes interpolate the
joint angles, JUMP modes rise by jumpHeight (at most to zLimit), go across and come down, all in
straight legs. Every queued command (rw = 1, isQueued = 1) answers its uint64 queue index. A
target outside the arm's reach or joint ranges is refused with PLAN_INV_CALC / PLAN_INV_LIMIT (it
takes a queue index and does not move), a straight line that leaves the reach with
PLAN_LINE_OUT_SPACE. Ids the firmware does not have (e.g. 21) get no answer at all.

The queue controls, as the protocol (v1.1.x) and the Dobot API describe them:
- SetQueuedCmdStopExec (241): the command being executed is finished, then the queue stops (the
  planner then decelerates to rest at the end of that command);
- SetQueuedCmdForceStopExec (242): the command being executed is aborted at once and the queue
  stops. "At once" is not a dead stop for a real arm (stepper drivers, inertia): the tip comes to
  rest along its direction of travel at d = `EmulatorConfig.force_stop_decel_mm_s2`, i.e.
  v^2 / 2d past where it was; the planner's position for the next command is that rest point;
- SetQueuedCmdClear (245): every queued command not yet started is dropped (a command being
  executed goes on); SetQueuedCmdStartExec (240) resumes executing the queue.
A motion alarm (lost steps, limit) stops the arm like a force stop; leaving the reach while moving
stops it dead.

Time. The physics runs on the emulator's clock (`clock`, default perf_counter). `request(frame,
at=t)` processes one request at time t without the pty or the thread, so tests can run the model
on an injected clock; the pty thread does the same with the wall clock.

Test hooks: `inject_alarm`, `set_answering` (make it go silent), and read-outs of the true
state (`pose_mm`, `speed_mm_s`, `queue_length`, `received`).

Run ``tahsc rig emulate`` (or ``python -m rig.dobot``) to get an emulated arm on a pty to point
other tools at (docs/rig.md).
"""

from __future__ import annotations

import math
import os
import select
import signal
import sys
import threading
import time
import tty
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TextIO

import numpy as np

from tahsc.rig.dobot import commands as cmd
from tahsc.rig.dobot.alarms import Alarm
from tahsc.rig.dobot.commands import (
    CommandId,
    CPMode,
    CPParams,
    Pose,
    PTPCommonParams,
    PTPCoordinateParams,
    PTPJointParams,
    PTPJumpParams,
    PTPMode,
)
from tahsc.rig.dobot.kinematics import (
    MagicianGeometry,
    forward_kinematics,
    inverse_kinematics,
    joints_alarm,
    reach_alarm,
)
from tahsc.rig.dobot.protocol import Frame, FrameError, FrameParser, encode

HOME_POSE_MM = (259.1, 0.0, -8.6)
"""Where a Magician's tip ends up after homing (approximately)."""


@dataclass
class EmulatorConfig:
    """Behaviour of the emulated arm."""

    reply_delay_s: float = 0.002
    """Firmware processing time between a request's last byte and its answer's first, in s."""
    baudrate: int = 115200
    """Serial speed whose wire time is added to every request and answer; 0 = instant."""
    queue_capacity: int = 32
    """Command queue slots. A queued command sent to a full queue gets no answer."""
    max_speed_mm_s: float = 300.0
    """Largest tip speed; faster CP segments are executed at this speed."""
    max_accel_mm_s2: float = 4000.0
    """Largest tip acceleration, whatever the CP parameters ask for."""
    force_stop_decel_mm_s2: float = 4000.0
    """Deceleration of the tip when a force stop (242) or a motion alarm aborts the command being
    executed: it comes to rest v^2 / (2 * this) further along (2.8 mm from 150 mm/s). math.inf
    = a dead stop."""
    home_pose_mm: tuple[float, float, float] = HOME_POSE_MM
    """Tip position after homing."""
    start_pose_mm: tuple[float, float, float] | None = None
    """Tip position at power-on; None = the home pose."""
    home_duration_s: float = 0.3
    """How long the homing command takes (a real Magician takes ~15-20 s)."""
    physics_step_s: float = 0.001
    """Integration step of the kinematic model."""
    power_on_alarms: tuple[int, ...] = (Alarm.COMMON_RESETTED,)
    """Alarm bits set at power-on (the firmware sets the reset bit)."""
    geometry: MagicianGeometry = field(default_factory=MagicianGeometry)
    """Reach and joint ranges used to refuse targets."""


@dataclass
class _Entry:
    """One queued command."""

    index: int
    kind: str  # "cp", "path" (a PTP move), "home", "apply", "noop"
    end: np.ndarray | None = None
    speed: float = 0.0
    length: float = 0.0
    apply: Callable[[], object] | None = None  # "apply": the action
    path: Callable[[float], np.ndarray] | None = None  # "path": tip position at u in [0, 1]
    u_speed: float = 0.0  # "path": the largest du/dt
    u_accel: float = 0.0  # "path": the largest d2u/dt2
    r_end: float = 0.0  # "path": the end-effector rotation at the end


_PARAM_SIZES = {
    CommandId.HOME_PARAMS: 16,
    CommandId.PTP_JOINT_PARAMS: 32,
    CommandId.PTP_COORDINATE_PARAMS: 16,
    CommandId.PTP_JUMP_PARAMS: 8,
    CommandId.PTP_COMMON_PARAMS: 8,
}
"""Params block sizes of the set commands whose layout is a plain float32 struct."""


@dataclass(frozen=True)
class Received:
    """A frame the emulator received (for tests)."""

    time_s: float
    cmd_id: int
    ctrl: int
    params: bytes
    pose_mm: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    """The true tip position when the frame was processed (before its effect)."""
    speed_mm_s: float = math.nan
    """The true tip speed then."""


class DobotEmulator:
    """An emulated Dobot Magician on a pseudo-terminal. Use as a context manager or call
    `start` / `stop`."""

    def __init__(self, config: EmulatorConfig | None = None, *, clock: Callable[[], float] = time.perf_counter) -> None:
        """config: the arm's behaviour; clock: the time base of its physics, s (an injected
        clock makes the model deterministic: see `request`)."""
        self.config = config or EmulatorConfig()
        c = self.config
        if c.queue_capacity < 1:
            raise ValueError(f"queue_capacity must be >= 1, got {c.queue_capacity}")
        if c.physics_step_s <= 0:
            raise ValueError(f"physics_step_s must be > 0 s, got {c.physics_step_s}")
        if not c.force_stop_decel_mm_s2 > 0:
            raise ValueError(f"force_stop_decel_mm_s2 must be > 0, got {c.force_stop_decel_mm_s2}")
        self._lock = threading.RLock()
        self._clock = clock
        self._t = self._clock()
        start = c.start_pose_mm if c.start_pose_mm is not None else c.home_pose_mm
        self._pos = np.array(start, dtype=np.float64)
        self._r_deg = 0.0
        self._speed = 0.0
        self._direction = np.zeros(3)  # unit vector of the last motion
        self._braking = False  # coming to rest after a force stop
        self._last_motion_t = -math.inf
        self._queue: deque[_Entry] = deque()
        self._current: _Entry | None = None
        self._home_from: np.ndarray | None = None
        self._home_t0 = 0.0
        self._planned_end = self._pos.copy()
        self._last_index = 0
        self._current_index = 0
        self._exec_running = True
        self._alarms: set[int] = set(int(a) for a in c.power_on_alarms)
        self._suction = (False, False)
        self._gripper = (False, False)
        self._cp_params = CPParams()
        self._home_params = (*c.home_pose_mm, 0.0)
        self._ptp_joint = PTPJointParams()
        self._ptp_coord = PTPCoordinateParams()
        self._ptp_jump = PTPJumpParams()
        self._ptp_common = PTPCommonParams()
        self._planned_r = 0.0  # end-effector rotation at the end of the queued motion
        self._u = 0.0  # progress of the "path" entry being executed
        self._u_rate = 0.0
        self._path_r0 = 0.0
        self._answering = True
        self.unanswered: list[int] = []
        """Ids of the requests that got no answer because the firmware has no such command."""
        self._received: deque[Received] = deque(maxlen=20000)
        # wire and processing timing
        self._parser = FrameParser()
        self._pending: deque[tuple[float, Frame]] = deque()
        self._outbox: deque[tuple[float, bytes]] = deque()
        self._rx_busy_until = 0.0
        self._proc_busy_until = 0.0
        self._tx_busy_until = 0.0
        self._thread: threading.Thread | None = None
        self._stop_evt = threading.Event()
        self._master = -1
        self._slave = -1
        self.port: str | None = None
        """The pty device path once started."""

    # ---------------------------------------------------------------------------------------
    # lifecycle

    def start(self) -> str:
        """Open the pty and start the arm; returns the device path to open."""
        if self._thread is not None:
            raise RuntimeError(f"the Dobot emulator is already running on {self.port}")
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no line editing: a byte pipe like a USB serial port
        os.set_blocking(self._master, False)
        self.port = os.ttyname(self._slave)
        self._stop_evt.clear()
        with self._lock:
            self._t = self._clock()
        self._thread = threading.Thread(target=self._run, name="dobot-emulator", daemon=True)
        self._thread.start()
        return self.port

    def stop(self) -> None:
        """Stop the thread and close the pty (idempotent)."""
        self._stop_evt.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        for fd in (self._master, self._slave):
            if fd >= 0:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = -1

    def __enter__(self) -> DobotEmulator:
        if self._thread is None:
            self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ---------------------------------------------------------------------------------------
    # test hooks and read-outs (thread-safe)

    def inject_alarm(self, code: int, *, stop_motion: bool = True) -> None:
        """Set an alarm bit as the firmware would. Motion alarms (code >= 0x20) also stop the
        queue and the arm, as the firmware does on a lost step or a limit."""
        with self._lock:
            self._advance(self._clock())
            self._alarms.add(int(code))
            if stop_motion and code >= 0x20:
                self._halt()

    def set_answering(self, answering: bool) -> None:
        """False: keep reading and executing, but send no answers (a hung link)."""
        with self._lock:
            self._answering = answering

    def pose_mm(self) -> np.ndarray:
        """True tip position now, shape (3,)."""
        with self._lock:
            self._advance(self._clock())
            return self._pos.copy()

    def speed_mm_s(self) -> float:
        """True tip speed now."""
        with self._lock:
            self._advance(self._clock())
            return self._speed

    def last_motion_time_s(self) -> float:
        """When the tip last moved (perf_counter time of the end of that physics step); -inf if
        it never has. Unlike polling `speed_mm_s`, not fooled by a test thread that sleeps late."""
        with self._lock:
            self._advance(self._clock())
            return self._last_motion_t

    def queue_length(self) -> int:
        """Queued commands not yet started, plus the one executing."""
        with self._lock:
            self._advance(self._clock())
            return len(self._queue) + (self._current is not None)

    def alarms(self) -> frozenset[int]:
        """Alarm bits currently set."""
        with self._lock:
            return frozenset(self._alarms)

    def suction_cup(self) -> tuple[bool, bool]:
        """(control enabled, sucking)."""
        with self._lock:
            self._advance(self._clock())
            return self._suction

    def gripper(self) -> tuple[bool, bool]:
        """(control enabled, gripping)."""
        with self._lock:
            self._advance(self._clock())
            return self._gripper

    def received(self) -> list[Received]:
        """Every frame received so far (the last 20000), oldest first."""
        with self._lock:
            return list(self._received)

    def request(self, frame: Frame | bytes, at: float | None = None) -> bytes | None:
        """Process one request at time `at` (default: the clock's now) and return the answer
        frame's bytes, or None when the arm would not answer. No pty, no thread, no wire time:
        the model itself, for tests on an injected clock."""
        if isinstance(frame, (bytes, bytearray)):
            frames = FrameParser().feed(bytes(frame))
            if len(frames) != 1:
                raise ValueError(f"expected exactly one Dobot frame, got {len(frames)}")
            frame = frames[0]
        t = self._clock() if at is None else float(at)
        with self._lock:
            self._advance(t)
            self._received.append(self._record(t, frame))
            answer = self._handle(frame)
            if answer is None or not self._answering:
                return None
            return encode(frame.cmd_id, answer, write=frame.write, queued=frame.queued)

    def _record(self, t: float, frame: Frame) -> Received:
        p = self._pos
        return Received(
            t, frame.cmd_id, frame.ctrl, frame.params, (float(p[0]), float(p[1]), float(p[2])), float(self._speed)
        )

    def advance_to(self, t: float) -> None:
        """Run the physics up to time `t` on the emulator's clock."""
        with self._lock:
            self._advance(float(t))

    # ---------------------------------------------------------------------------------------
    # I/O thread

    def _run(self) -> None:
        step = self.config.physics_step_s
        while not self._stop_evt.is_set():
            now = self._clock()
            # the physics is integrated lazily (every frame and read-out advances it to its
            # time), so the thread only has to wake for bytes and for answers falling due
            due = [now + 0.05]
            if self._pending:
                due.append(self._pending[0][0])
            if self._outbox:
                due.append(self._outbox[0][0])
            timeout = max(0.0, min(due) - now)
            try:
                readable, _, _ = select.select([self._master], [], [], timeout)
            except (OSError, ValueError):
                return
            now = self._clock()
            if readable:
                try:
                    data = os.read(self._master, 4096)
                except BlockingIOError:
                    data = b""
                except OSError:
                    data = b""
                    time.sleep(step)
                if data:
                    self._on_bytes(data, now)
            self._process_due(self._clock())
            self._flush_outbox(self._clock())
            with self._lock:
                self._advance(self._clock())

    def _wire_s(self, n_bytes: int) -> float:
        baud = self.config.baudrate
        return n_bytes * 10.0 / baud if baud > 0 else 0.0

    def _on_bytes(self, data: bytes, now: float) -> None:
        for frame in self._parser.feed(data):
            rx_end = max(now, self._rx_busy_until) + self._wire_s(len(frame.params) + 6)
            self._rx_busy_until = rx_end
            process_at = max(rx_end, self._proc_busy_until) + self.config.reply_delay_s
            self._proc_busy_until = process_at
            self._pending.append((process_at, frame))

    def _process_due(self, now: float) -> None:
        while self._pending and self._pending[0][0] <= now:
            t, frame = self._pending.popleft()
            with self._lock:
                self._advance(t)
                self._received.append(self._record(t, frame))
                answer = self._handle(frame)
                answering = self._answering
            if answer is None or not answering:
                continue
            reply = encode(frame.cmd_id, answer, write=frame.write, queued=frame.queued)
            tx_end = max(t, self._tx_busy_until) + self._wire_s(len(reply))
            self._tx_busy_until = tx_end
            self._outbox.append((tx_end, reply))

    def _flush_outbox(self, now: float) -> None:
        while self._outbox and self._outbox[0][0] <= now:
            _, data = self._outbox.popleft()
            view = memoryview(data)
            while view:
                try:
                    n = os.write(self._master, view)
                    view = view[n:]
                except BlockingIOError:
                    time.sleep(0.0005)
                except OSError:
                    return

    # ---------------------------------------------------------------------------------------
    # command handling (called with the lock held)

    def _handle(self, frame: Frame) -> bytes | None:
        """The answer's params for one request, or None for no answer."""
        i, write, queued = frame.cmd_id, frame.write, frame.queued
        p = frame.params
        try:
            if i == CommandId.GET_POSE:
                return cmd.encode_pose(self._pose())
            if i == CommandId.ALARMS_STATE and not write:
                return cmd.encode_alarms(self._alarms)
            if i == CommandId.ALARMS_STATE and write:  # ClearAllAlarmsState: id 20, rw = 1
                self._alarms.clear()
                return b""
            if i == CommandId.HOME_CMD:
                return self._enqueue(_Entry(0, "home"), queued=True)
            if i in _PARAM_SIZES:
                return self._float_params(i, write, queued, p)
            if i == CommandId.PTP_CMD:
                return self._ptp_cmd(p)
            if i in (CommandId.END_EFFECTOR_SUCTION_CUP, CommandId.END_EFFECTOR_GRIPPER):
                return self._end_effector(i, write, queued, p)
            if i == CommandId.CP_PARAMS:
                if not write:
                    return cmd.encode_cp_params(self._cp_params)
                params = cmd.decode_cp_params(p)
                return self._apply(lambda: setattr(self, "_cp_params", params), queued)
            if i == CommandId.CP_CMD:
                return self._cp_cmd(p)
            if i == CommandId.QUEUED_CMD_START_EXEC:
                self._exec_running = True
                return b""
            if i == CommandId.QUEUED_CMD_STOP_EXEC:
                self._exec_running = False
                return b""
            if i == CommandId.QUEUED_CMD_FORCE_STOP_EXEC:
                self._halt()
                return b""
            if i == CommandId.QUEUED_CMD_CLEAR:
                self._queue.clear()
                self._planned_end = (
                    self._current.end.copy()
                    if self._current is not None and self._current.end is not None
                    else self._rest_point()
                )
                return b""
            if i == CommandId.QUEUED_CMD_CURRENT_INDEX:
                return cmd.encode_index(self._current_index)
            if i == CommandId.QUEUED_CMD_LEFT_SPACE:
                return cmd.encode_left_space(self.config.queue_capacity - len(self._queue))
        except FrameError:
            self._alarms.add(Alarm.COMMON_UNDEFINED_INSTRUCTION)
            return b""
        # an id the firmware does not have (ProtocolID.h), e.g. 21: no answer at all
        self.unanswered.append(int(i))
        return None

    def _float_params(self, i: int, write: bool, queued: bool, p: bytes) -> bytes | None:
        """HOME params (30) and the PTP params (80-83): set (queued or not) and get."""
        attr = {
            CommandId.HOME_PARAMS: "_home_params",
            CommandId.PTP_JOINT_PARAMS: "_ptp_joint",
            CommandId.PTP_COORDINATE_PARAMS: "_ptp_coord",
            CommandId.PTP_JUMP_PARAMS: "_ptp_jump",
            CommandId.PTP_COMMON_PARAMS: "_ptp_common",
        }[CommandId(i)]
        # the attribute is named by the command id, so its value (and the codec's) is typed per id
        encoders: dict[CommandId, Callable[[Any], bytes]] = {
            CommandId.HOME_PARAMS: lambda v: cmd.encode_home_params(*v),
            CommandId.PTP_JOINT_PARAMS: cmd.encode_ptp_joint_params,
            CommandId.PTP_COORDINATE_PARAMS: cmd.encode_ptp_coordinate_params,
            CommandId.PTP_JUMP_PARAMS: cmd.encode_ptp_jump_params,
            CommandId.PTP_COMMON_PARAMS: cmd.encode_ptp_common_params,
        }
        decoders: dict[CommandId, Callable[[bytes], object]] = {
            CommandId.HOME_PARAMS: cmd.decode_home_params,
            CommandId.PTP_JOINT_PARAMS: cmd.decode_ptp_joint_params,
            CommandId.PTP_COORDINATE_PARAMS: cmd.decode_ptp_coordinate_params,
            CommandId.PTP_JUMP_PARAMS: cmd.decode_ptp_jump_params,
            CommandId.PTP_COMMON_PARAMS: cmd.decode_ptp_common_params,
        }
        enc, dec = encoders[CommandId(i)], decoders[CommandId(i)]
        if not write:
            return enc(getattr(self, attr))
        value = dec(p)
        return self._apply(lambda: setattr(self, attr, value), queued)

    # ---- point-to-point moves (SetPTPCmd, 84) ----------------------------------------------------

    def _joints_of(self, p: np.ndarray) -> tuple[float, float, float] | None:
        return inverse_kinematics(p, self.config.geometry)

    def _ptp_cmd(self, p: bytes) -> bytes | None:
        c = cmd.decode_ptp_cmd(p)
        g = self.config.geometry
        start = self._planned_end.copy()
        m = c.mode
        values = (c.x, c.y, c.z, c.r)
        if not all(math.isfinite(v) for v in values):
            self._alarms.add(Alarm.PLAN_SPEED_INPUT_PARAM)
            return self._enqueue(_Entry(0, "noop"), queued=True)
        angle_mode = m in (PTPMode.JUMP_ANGLE, PTPMode.MOVJ_ANGLE, PTPMode.MOVL_ANGLE, PTPMode.MOVJ_INC)
        j_start = self._joints_of(start)
        if angle_mode:
            joints = (c.x, c.y, c.z)
            if m == PTPMode.MOVJ_INC:
                if j_start is None:
                    self._alarms.add(Alarm.PLAN_INV_CALC)
                    return self._enqueue(_Entry(0, "noop"), queued=True)
                joints = (j_start[0] + joints[0], j_start[1] + joints[1], j_start[2] + joints[2])
            alarm = joints_alarm(joints, g)
            if alarm is not None:
                self._alarms.add(alarm)
                return self._enqueue(_Entry(0, "noop"), queued=True)
            end = forward_kinematics(joints, g)
            j_end: tuple[float, float, float] | None = (float(joints[0]), float(joints[1]), float(joints[2]))
        else:
            xyz = np.array([c.x, c.y, c.z], dtype=np.float64)
            end = start + xyz if m in (PTPMode.MOVL_INC, PTPMode.MOVJ_XYZ_INC) else xyz
            alarm = reach_alarm(end, g, planning=True)
            if alarm is not None:
                self._alarms.add(alarm)  # refused: it takes a queue index but does not move
                return self._enqueue(_Entry(0, "noop"), queued=True)
            j_end = self._joints_of(end)
        r_end = float(c.r) + (
            self._r_planned() if m in (PTPMode.MOVL_INC, PTPMode.MOVJ_XYZ_INC, PTPMode.MOVJ_INC) else 0.0
        )
        ratio_v = max(self._ptp_common.velocity_ratio, 1e-3) / 100.0
        ratio_a = max(self._ptp_common.acceleration_ratio, 1e-3) / 100.0
        joint_moves = m in (PTPMode.MOVJ_XYZ, PTPMode.MOVJ_ANGLE, PTPMode.MOVJ_INC, PTPMode.MOVJ_XYZ_INC)
        path: Callable[[float], np.ndarray]
        if joint_moves and j_start is not None and j_end is not None:
            js, je = np.array(j_start), np.array(j_end)
            dj = np.abs(je - js)
            vel = np.array(self._ptp_joint.velocity_deg_s[:3]) * ratio_v
            acc = np.array(self._ptp_joint.acceleration_deg_s2[:3]) * ratio_a
            moving = dj > 1e-9
            u_speed = float(np.min(vel[moving] / dj[moving])) if moving.any() else math.inf
            u_accel = float(np.min(acc[moving] / dj[moving])) if moving.any() else math.inf

            def joint_path(u: float, js: np.ndarray = js, je: np.ndarray = je) -> np.ndarray:
                return forward_kinematics(tuple(js + u * (je - js)), g)

            path = joint_path

            length = 0.0
            if moving.any():
                pts = np.array([path(u) for u in np.linspace(0.0, 1.0, 33)])
                length = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
        else:
            if m in (PTPMode.JUMP_XYZ, PTPMode.JUMP_ANGLE, PTPMode.JUMP_MOVL_XYZ):
                jump = self._ptp_jump
                top = max(start[2], end[2]) + max(jump.jump_height_mm, 0.0)
                top = max(min(top, jump.z_limit_mm), start[2], end[2])
                pts = np.array([start, [start[0], start[1], top], [end[0], end[1], top], end])
            else:
                pts = np.array([start, end])
            legs = np.linalg.norm(np.diff(pts, axis=0), axis=1)
            length = float(legs.sum())
            for q in np.linspace(0.0, 1.0, 65)[1:-1]:
                point = _polyline(pts, legs, q)
                if reach_alarm(point, g, planning=True) is not None:
                    self._alarms.add(Alarm.PLAN_LINE_OUT_SPACE)
                    return self._enqueue(_Entry(0, "noop"), queued=True)
            v = min(self._ptp_coord.xyz_velocity_mm_s * ratio_v, self.config.max_speed_mm_s)
            a = min(self._ptp_coord.xyz_acceleration_mm_s2 * ratio_a, self.config.max_accel_mm_s2)
            u_speed = v / length if length > 1e-9 else math.inf
            u_accel = a / length if length > 1e-9 else math.inf

            def line_path(u: float, pts: np.ndarray = pts, legs: np.ndarray = legs) -> np.ndarray:
                return _polyline(pts, legs, u)

            path = line_path

        entry = _Entry(
            0,
            "path",
            end=np.asarray(end, dtype=np.float64).copy(),
            length=length,
            path=path,
            u_speed=max(u_speed, 1e-9),
            u_accel=max(u_accel, 1e-9),
            r_end=r_end,
        )
        answer = self._enqueue(entry, queued=True)
        if answer is not None:
            self._planned_end = entry.end.copy()  # type: ignore[union-attr]
            self._planned_r = r_end
        return answer

    def _r_planned(self) -> float:
        return self._planned_r

    def _pose(self) -> Pose:
        joints = inverse_kinematics(self._pos, self.config.geometry)
        j1, j2, j3 = joints if joints is not None else (float("nan"),) * 3
        return Pose(
            float(self._pos[0]),
            float(self._pos[1]),
            float(self._pos[2]),
            self._r_deg,
            (j1, j2, j3, self._r_deg - j1),
        )

    def _enqueue(self, entry: _Entry, *, queued: bool) -> bytes | None:
        if len(self._queue) >= self.config.queue_capacity:
            return None  # full: the firmware drops it
        self._last_index += 1
        entry.index = self._last_index
        if entry.kind == "home":
            self._planned_end = np.array(self._home_params[:3], dtype=np.float64)
        self._queue.append(entry)
        return cmd.encode_index(entry.index) if queued else b""

    def _apply(self, action: Callable[[], object], queued: bool) -> bytes | None:
        if queued:
            return self._enqueue(_Entry(0, "apply", apply=action), queued=True)
        action()
        return b""

    def _end_effector(self, i: int, write: bool, queued: bool, p: bytes) -> bytes | None:
        attr = "_suction" if i == CommandId.END_EFFECTOR_SUCTION_CUP else "_gripper"
        if not write:
            enabled, on = getattr(self, attr)
            return bytes((int(enabled), int(on)))
        state = cmd.decode_end_effector(p)
        return self._apply(lambda: setattr(self, attr, state), queued)

    def _cp_cmd(self, p: bytes) -> bytes | None:
        mode, x, y, z, v = cmd.decode_cp_cmd(p)
        values = np.array([x, y, z], dtype=np.float64)
        if not (np.all(np.isfinite(values)) and math.isfinite(v) and v > 0):
            self._alarms.add(Alarm.PLAN_SPEED_INPUT_PARAM)
            return self._enqueue(_Entry(0, "noop"), queued=True)
        end = self._planned_end + values if mode == CPMode.RELATIVE else values
        alarm = reach_alarm(end, self.config.geometry, planning=True)
        if alarm is not None:
            self._alarms.add(alarm)  # refused: it takes a queue index but does not move
            return self._enqueue(_Entry(0, "noop"), queued=True)
        length = float(np.linalg.norm(end - self._planned_end))
        entry = _Entry(0, "cp", end=end, speed=v, length=length)
        answer = self._enqueue(entry, queued=True)
        if answer is not None:
            self._planned_end = end.copy()
        return answer

    def _halt(self, *, dead: bool = False) -> None:
        """Force stop: the command being executed is aborted (it counts as done for the queue
        index) and the queue stops executing. A moving CP motion comes to rest along its direction
        at `force_stop_decel_mm_s2` (dead=True, or homing: stops where it is)."""
        e = self._current
        if e is not None:
            self._current_index = e.index
            self._current = None
        moving_cp = (e is not None and e.kind in ("cp", "path")) or self._braking
        if dead or not moving_cp or self._speed <= 0.0 or math.isinf(self.config.force_stop_decel_mm_s2):
            self._speed = 0.0
            self._braking = False
        else:
            self._braking = True
        self._exec_running = False
        self._home_from = None
        self._planned_end = self._rest_point()

    def _rest_point(self) -> np.ndarray:
        """Where the tip will be at rest when nothing more is executed."""
        if not self._braking:
            return self._pos.copy()
        a = self.config.force_stop_decel_mm_s2
        return self._pos + self._direction * (self._speed**2 / (2.0 * a))

    # ---------------------------------------------------------------------------------------
    # kinematic model (called with the lock held)

    def _advance(self, t: float) -> None:
        step = self.config.physics_step_s
        while self._t < t:
            dt = min(step, t - self._t)
            before = self._pos
            self._step(dt)
            self._t += dt
            if self._pos is not before and not np.array_equal(self._pos, before):
                self._last_motion_t = self._t

    def _start_next(self) -> None:
        while self._current is None and self._exec_running and self._queue:
            e = self._queue.popleft()
            if e.kind == "apply":
                assert e.apply is not None  # an "apply" entry is made with its action (_apply)
                e.apply()
                self._current_index = e.index
            elif e.kind == "noop":
                self._current_index = e.index
            elif e.kind == "home":
                self._current = e
                self._home_from = self._pos.copy()
                self._home_t0 = self._t
            elif e.kind == "path":
                self._current = e
                self._u, self._u_rate, self._path_r0 = 0.0, 0.0, self._r_deg
            else:
                self._current = e

    def _acc(self) -> float:
        p = self._cp_params
        acc = p.plan_acc_mm_s2 if p.real_time_track else p.acc_or_period
        return float(min(max(acc, 1.0), self.config.max_accel_mm_s2))

    def _step(self, dt: float) -> None:
        if self._braking:
            self._brake(dt)
            return
        if self._current is None:
            self._start_next()
        e = self._current
        if e is None:
            self._speed = 0.0
            return
        if e.kind == "path":
            self._step_path(e, dt)
            return
        if e.kind == "home":
            frac = (self._t + dt - self._home_t0) / max(self.config.home_duration_s, 1e-9)
            home = np.array(self._home_params[:3], dtype=np.float64)
            start = self._home_from if self._home_from is not None else self._pos
            if frac >= 1.0:
                self._pos = home
                self._r_deg = 0.0
                self._finish_current()
                self._speed = 0.0
            else:
                self._pos = start + frac * (home - start)
                self._speed = float(np.linalg.norm(home - start)) / self.config.home_duration_s
            return
        # CP: speed ramps at acc towards the segment speed, capped so that the arm can stop at
        # the end of the path queued so far (the look-ahead planner)
        assert e.end is not None
        remaining = float(np.linalg.norm(e.end - self._pos))
        if self._exec_running:
            for q in self._queue:
                if q.kind != "cp":
                    break
                remaining += q.length
        acc = self._acc()
        target = min(e.speed, self.config.max_speed_mm_s)
        s = self._speed
        s = min(target, s + acc * dt) if s < target else max(target, s - acc * dt)
        s = min(s, math.sqrt(2.0 * acc * remaining))
        self._speed = s
        dist = s * dt
        while dist > 0.0 and self._current is not None and self._current.kind == "cp":
            end = self._current.end
            assert end is not None
            seg = end - self._pos
            seg_len = float(np.linalg.norm(seg))
            if seg_len > 1e-12:
                self._direction = seg / seg_len
            if dist >= seg_len:
                self._pos = end.copy()
                dist -= seg_len
                self._finish_current()
                if self._exec_running and self._queue and self._queue[0].kind == "cp":
                    self._current = self._queue.popleft()
            else:
                self._pos = self._pos + seg * (dist / seg_len)
                dist = 0.0
        if remaining < 1e-9 and self._current is not None:
            self._pos = self._current.end.copy()  # type: ignore[union-attr]
            self._finish_current()
        if self._current is None:
            self._speed = 0.0
        alarm = reach_alarm(self._pos, self.config.geometry, planning=False)
        if alarm is not None:
            self._alarms.add(alarm)
            self._halt(dead=True)

    def _step_path(self, e: _Entry, dt: float) -> None:
        """A PTP move: u ramps at u_accel up to u_speed and down so that it stops at u = 1."""
        assert e.path is not None
        rem = 1.0 - self._u
        rate = min(e.u_speed, self._u_rate + e.u_accel * dt)
        rate = min(rate, math.sqrt(2.0 * e.u_accel * max(rem, 0.0)))
        du = rate * dt
        before = self._pos
        if du >= rem or rem <= 1e-12:
            self._u, self._u_rate = 1.0, 0.0
            self._pos = np.asarray(e.end, dtype=np.float64).copy()
            self._r_deg = e.r_end
        else:
            self._u += du
            self._u_rate = rate
            self._pos = np.asarray(e.path(self._u), dtype=np.float64)
            self._r_deg = self._path_r0 + self._u * (e.r_end - self._path_r0)
        step = self._pos - before
        dist = float(np.linalg.norm(step))
        self._speed = dist / dt if dt > 0 else 0.0
        if dist > 1e-12:
            self._direction = step / dist
        if self._u >= 1.0:
            self._finish_current()
            self._speed = 0.0
        alarm = reach_alarm(self._pos, self.config.geometry, planning=False)
        if alarm is not None:
            self._alarms.add(alarm)
            self._halt(dead=True)

    def _brake(self, dt: float) -> None:
        """Come to rest after a force stop: constant deceleration along the last direction."""
        a = self.config.force_stop_decel_mm_s2
        s0 = self._speed
        s1 = max(0.0, s0 - a * dt)
        dist = 0.5 * (s0 + s1) * dt if s1 > 0.0 else s0 * s0 / (2.0 * a)
        self._pos = self._pos + self._direction * dist
        self._speed = s1
        if s1 == 0.0:
            self._braking = False
        alarm = reach_alarm(self._pos, self.config.geometry, planning=False)
        if alarm is not None:
            self._alarms.add(alarm)
            self._halt(dead=True)

    def _finish_current(self) -> None:
        if self._current is not None:
            self._current_index = self._current.index
            self._current = None
            self._home_from = None


def _polyline(pts: np.ndarray, legs: np.ndarray, u: float) -> np.ndarray:
    """The point at fraction u of the polyline's length."""
    total = float(legs.sum())
    if total <= 1e-12:
        return pts[-1].copy()
    d = min(max(u, 0.0), 1.0) * total
    for k, leg in enumerate(legs):
        if d <= leg or k == len(legs) - 1:
            f = d / leg if leg > 1e-12 else 1.0
            return pts[k] + min(f, 1.0) * (pts[k + 1] - pts[k])
        d -= leg
    return pts[-1].copy()


def serve(config: EmulatorConfig | None = None, *, out: TextIO | None = None) -> int:
    """Run an emulated Magician on a new pty until SIGINT or SIGTERM. The first line printed is
    ``dobot: <pty path>``; point any Dobot client at that path (115200 baud, 8N1)."""
    out = out or sys.stdout
    stop = threading.Event()
    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        with DobotEmulator(config) as emu:
            print(f"dobot: {emu.port}", file=out, flush=True)
            print("(an emulated Dobot Magician: 115200 baud 8N1; Ctrl-C or SIGTERM stops it)", file=out, flush=True)
            while not stop.wait(0.2):
                pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


def main() -> None:
    """`python -m rig.dobot`: `serve` with the default (real arm's) settings."""
    raise SystemExit(serve())
