"""The Dobot emulator as a serial port inside the process, on a manual clock: the driver's logic
(`DobotSlave` stepped by hand, `DobotLink`) tested without a pty, a thread or the scheduler
(docs/rig.md, "Tests on a busy machine").

`ManualClock` is the one time base: the emulator's physics and the driver's stamps and timeouts
read it, and only the port moves it, by what the exchange takes on the wire. A write of a request
moves it by the request's bytes at the baud rate, the emulator's `reply_delay_s` and the answer's
bytes (the emulator's own timing model, `EmulatorConfig`); a read with nothing to read moves it by
`idle_step_s`, so a silent arm times the driver out as it would in wall time.
"""

from __future__ import annotations

from dataclasses import dataclass

from tahsc.rig.dobot.emulator import DobotEmulator
from tahsc.rig.dobot.protocol import FrameParser


@dataclass
class ManualClock:
    """Time that moves only when told, s."""

    t: float = 0.0

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        if dt < 0:
            raise ValueError(f"a clock does not go back (dt = {dt})")
        self.t += float(dt)


class EmulatorPort:
    """A pyserial-like port (`write`, `read`, `in_waiting`, `reset_input_buffer`, `close`,
    `is_open`) whose other end is `emulator.request` at the clock's time. Pass `open_port` to
    `DobotLink` / `DobotSlave`."""

    def __init__(self, emulator: DobotEmulator, clock: ManualClock, *, idle_step_s: float = 0.001) -> None:
        self.emulator = emulator
        self.clock = clock
        self.idle_step_s = float(idle_step_s)
        self.is_open = True
        self._parser = FrameParser()
        self._rx = bytearray()

    def open_port(self, port: str, baudrate: int, timeout_s: float) -> EmulatorPort:
        """`DobotLink`'s `open_port`: this port, whatever the path."""
        return self

    def _wire_s(self, n_bytes: int) -> float:
        baud = self.emulator.config.baudrate
        return n_bytes * 10.0 / baud if baud > 0 else 0.0

    def write(self, data: bytes) -> int:
        if not self.is_open:
            raise OSError("the port is closed")
        for frame in self._parser.feed(bytes(data)):
            self.clock.advance(self._wire_s(len(frame.params) + 6) + self.emulator.config.reply_delay_s)
            answer = self.emulator.request(frame, at=self.clock())
            if answer is not None:
                self.clock.advance(self._wire_s(len(answer)))
                self._rx += answer
        return len(data)

    @property
    def in_waiting(self) -> int:
        return len(self._rx)

    def read(self, size: int = 1) -> bytes:
        if not self._rx:
            self.clock.advance(self.idle_step_s)
            return b""
        out = bytes(self._rx[:size])
        del self._rx[:size]
        return out

    def reset_input_buffer(self) -> None:
        self._rx.clear()

    def close(self) -> None:
        self.is_open = False
