"""Request/answer over the Dobot's serial port: one typed method per command, timeouts as RigFault.

The arm answers every frame it accepts, in order. `DobotLink.request_many` writes several
requests back to back and then collects their answers (matched by command id, in order), which
roughly halves the time of a control cycle at 115200 baud compared with one request at a time.
The same class opens a real port (``/dev/ttyUSB0``), an emulator's pty path, or any pyserial URL.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Protocol, TypeVar

import serial

from tahsc.rig.dobot import commands as cmd
from tahsc.rig.dobot.commands import CPMode, CPParams, Pose, Request
from tahsc.rig.dobot.protocol import Frame, FrameError, FrameParser
from tahsc.rig.interface import RigFault

T = TypeVar("T")

BAUDRATE = 115200
"""The Magician's fixed serial speed (8N1)."""


class DobotTimeout(RigFault):
    """The arm did not answer a request in time (cable, power, port held by another program)."""


class DobotProtocolError(RigFault):
    """The arm answered, but not with what the protocol says it should (wrong size, bad field)."""


class SerialPort(Protocol):
    """What the link uses of a serial port: pyserial's (`serial.serial_for_url`), or the
    in-process emulator's `rig.dobot.inprocess.EmulatorPort`."""

    @property
    def is_open(self) -> bool: ...

    @property
    def in_waiting(self) -> int:
        """Bytes received and not read yet."""
        ...

    def read(self, size: int = 1) -> bytes: ...

    def write(self, data: bytes) -> int | None: ...

    def reset_input_buffer(self) -> None: ...

    def close(self) -> None: ...


OpenPort = Callable[[str, int, float], SerialPort]
"""Opens a port: (path or pyserial URL, baud rate, write timeout in s) -> the port."""


def _default_open(port: str, baudrate: int, write_timeout_s: float) -> SerialPort:
    return serial.serial_for_url(
        port,
        baudrate=baudrate,
        bytesize=serial.EIGHTBITS,
        parity=serial.PARITY_NONE,
        stopbits=serial.STOPBITS_ONE,
        timeout=0.002,
        write_timeout=write_timeout_s,
        exclusive=True,
    )


class DobotLink:
    """A serial connection to one Dobot Magician.

    Thread-safe: each request (or batch) holds the link's lock from write to last answer.

    Args:
        port: device path (``/dev/ttyUSB0``, an emulator's ``/dev/pts/N``) or pyserial URL.
        baudrate: serial speed; the Magician uses 115200.
        reply_timeout_s: how long a request (or a whole batch) may wait for its answers, in s.
        frame_gap_s: a partial frame whose bytes stop arriving for this long is abandoned and the
            stream rescanned, in s.
        clock: monotonic time source in s (used for timeouts and round-trip statistics).
        open_port: opens the port; tests or exotic adapters may pass their own.
    """

    def __init__(
        self,
        port: str,
        *,
        baudrate: int = BAUDRATE,
        reply_timeout_s: float = 0.25,
        frame_gap_s: float = 0.02,
        clock: Callable[[], float] = time.perf_counter,
        open_port: OpenPort = _default_open,
    ) -> None:
        if reply_timeout_s <= 0:
            raise ValueError(f"reply_timeout_s must be > 0 s, got {reply_timeout_s}")
        self.port = port
        self.reply_timeout_s = reply_timeout_s
        self.frame_gap_s = frame_gap_s
        self._clock = clock
        self._lock = threading.RLock()
        self._parser = FrameParser()
        self.stray_frames = 0
        """Answers that matched no outstanding request (late answers to a timed-out request)."""
        self.round_trips_s: deque[float] = deque(maxlen=2000)
        """Recent single-request round trips (write to answer), in s."""
        try:
            self._ser = open_port(port, baudrate, reply_timeout_s)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise RigFault(
                f"cannot open the Dobot serial port {port!r}: {exc}. Check that the arm is powered "
                "and plugged in, that your user is in the 'dialout' group, and that no other "
                "program (DobotStudio, another session) holds the port."
            ) from exc

    # ---------------------------------------------------------------------------------------
    # transport

    @property
    def parser(self) -> FrameParser:
        """The stream parser (its counters tell how noisy the line is)."""
        return self._parser

    def close(self) -> None:
        """Close the port (idempotent)."""
        with self._lock:
            try:
                self._ser.close()
            except (serial.SerialException, OSError):
                pass

    @property
    def is_open(self) -> bool:
        """Whether the port is open."""
        return bool(self._ser.is_open)

    def discard_input(self) -> None:
        """Drop whatever is waiting in the input buffer and any partial frame."""
        with self._lock:
            try:
                self._ser.reset_input_buffer()
            except (serial.SerialException, OSError):
                pass
            self._parser.reset()

    def request(self, request: Request) -> Frame:
        """Send one request and return the arm's answer frame."""
        return self.request_many([request])[0]

    def request_many(self, requests: Sequence[Request]) -> list[Frame]:
        """Send requests back to back and return their answers, in the same order.

        Raises:
            DobotTimeout: not every answer arrived within `reply_timeout_s`.
            RigFault: the port failed (unplugged, closed).
        """
        if not requests:
            return []
        with self._lock:
            try:
                return self._transact(requests)
            except (serial.SerialException, OSError) as exc:
                raise RigFault(f"Dobot serial port {self.port!r} failed: {exc}") from exc

    def _transact(self, requests: Sequence[Request]) -> list[Frame]:
        # answers to an earlier, timed-out request must not be taken for ours
        waiting = self._ser.in_waiting
        if waiting:
            self.stray_frames += len(self._parser.feed(self._ser.read(waiting)))
        answers: list[Frame | None] = [None] * len(requests)
        t_send = self._clock()
        try:
            self._ser.write(b"".join(r.to_bytes() for r in requests))
        except serial.SerialTimeoutException as exc:
            raise DobotTimeout(f"writing {requests[0].name} to the Dobot on {self.port!r} timed out: {exc}") from exc
        deadline = t_send + self.reply_timeout_s
        last_rx = t_send
        missing = len(requests)
        while missing:
            chunk = self._ser.read(max(1, self._ser.in_waiting))
            now = self._clock()
            if chunk:
                last_rx = now
                frames = self._parser.feed(chunk)
            elif self._parser.pending and now - last_rx > self.frame_gap_s:
                frames = self._parser.skip_partial()
            else:
                frames = []
            for frame in frames:
                for i, req in enumerate(requests):
                    if answers[i] is None and req.cmd_id == frame.cmd_id:
                        answers[i] = frame
                        missing -= 1
                        break
                else:
                    self.stray_frames += 1
            if missing and now > deadline:
                unanswered = ", ".join(r.name for r, a in zip(requests, answers) if a is None)
                raise DobotTimeout(
                    f"the Dobot on {self.port!r} did not answer {unanswered} within "
                    f"{self.reply_timeout_s:.3f} s. Check the USB cable and the arm's power; "
                    "an arm in an alarm state still answers, a hung or unplugged one does not."
                )
        if len(requests) == 1:
            self.round_trips_s.append(self._clock() - t_send)
        return [a for a in answers if a is not None]

    @staticmethod
    def _decode(request: Request, decoder: Callable[[bytes], T], frame: Frame) -> T:
        try:
            return decoder(frame.params)
        except (FrameError, ValueError) as exc:
            raise DobotProtocolError(f"unexpected answer to {request.name}: {exc}") from exc

    def _queued(self, request: Request) -> int:
        return self._decode(request, cmd.decode_index, self.request(request))

    # ---------------------------------------------------------------------------------------
    # typed commands

    def get_pose(self) -> Pose:
        """GetPose (10): tip position in mm and joint angles in degrees."""
        req = cmd.get_pose_request()
        return self._decode(req, cmd.decode_pose, self.request(req))

    def get_alarms(self) -> frozenset[int]:
        """GetAlarmsState (20): the set alarm codes (see `rig.dobot.alarms.Alarm`)."""
        req = cmd.get_alarms_request()
        return self._decode(req, cmd.decode_alarms, self.request(req))

    def clear_alarms(self) -> None:
        """ClearAllAlarmsState (20, rw = 1): clear every alarm bit."""
        self.request(cmd.clear_alarms_request())

    def home(self) -> int:
        """SetHOMECmd (31, queued): start homing; returns its queued-command index."""
        return self._queued(cmd.home_request())

    def set_suction_cup(self, on: bool, *, queued: bool = False) -> int | None:
        """SetEndEffectorSuctionCup (62). Returns the queued index when `queued`."""
        req = cmd.suction_cup_request(on, queued=queued)
        if queued:
            return self._queued(req)
        self.request(req)
        return None

    def get_suction_cup(self) -> tuple[bool, bool]:
        """GetEndEffectorSuctionCup (62): (control enabled, sucking)."""
        req = cmd.end_effector_get_request(cmd.CommandId.END_EFFECTOR_SUCTION_CUP)
        return self._decode(req, cmd.decode_end_effector, self.request(req))

    def set_gripper(self, closed: bool, *, queued: bool = False) -> int | None:
        """SetEndEffectorGripper (63). Returns the queued index when `queued`."""
        req = cmd.gripper_request(closed, queued=queued)
        if queued:
            return self._queued(req)
        self.request(req)
        return None

    def get_gripper(self) -> tuple[bool, bool]:
        """GetEndEffectorGripper (63): (control enabled, gripping)."""
        req = cmd.end_effector_get_request(cmd.CommandId.END_EFFECTOR_GRIPPER)
        return self._decode(req, cmd.decode_end_effector, self.request(req))

    def set_cp_params(self, params: CPParams) -> None:
        """SetCPParams (90), not queued: takes effect at once."""
        self.request(cmd.cp_params_request(params))

    def get_cp_params(self) -> CPParams:
        """GetCPParams (90)."""
        req = cmd.get_cp_params_request()
        return self._decode(req, cmd.decode_cp_params, self.request(req))

    def cp_cmd(
        self,
        x_mm: float,
        y_mm: float,
        z_mm: float,
        velocity_mm_s: float,
        *,
        mode: CPMode = CPMode.RELATIVE,
    ) -> int:
        """SetCPCmd (91, queued): one continuous-path segment; returns its queued index."""
        return self._queued(cmd.cp_cmd_request(x_mm, y_mm, z_mm, velocity_mm_s, mode=mode))

    def queue_start(self) -> None:
        """SetQueuedCmdStartExec (240)."""
        self.request(cmd.queue_start_request())

    def queue_stop(self) -> None:
        """SetQueuedCmdStopExec (241): stop after the current command."""
        self.request(cmd.queue_stop_request())

    def queue_force_stop(self) -> None:
        """SetQueuedCmdForceStopExec (242): stop now."""
        self.request(cmd.queue_force_stop_request())

    def queue_clear(self) -> None:
        """SetQueuedCmdClear (245)."""
        self.request(cmd.queue_clear_request())

    def current_index(self) -> int:
        """GetQueuedCmdCurrentIndex (246): index of the last finished queued command."""
        req = cmd.current_index_request()
        return self._decode(req, lambda p: cmd.decode_index(p, req.name), self.request(req))

    def left_space(self) -> int:
        """GetQueuedCmdLeftSpace (247): free queue slots."""
        req = cmd.left_space_request()
        return self._decode(req, cmd.decode_left_space, self.request(req))
