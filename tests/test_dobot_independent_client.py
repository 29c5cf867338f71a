"""An independent client against `tahsc rig emulate`: written here from Dobot's Communication
Protocol document (frame ``AA AA | len | id | ctrl | params | checksum``, len = 2 + params,
ctrl bit 0 rw and bit 1 isQueued, checksum = two's complement of the byte sum of id, ctrl and
params; little-endian packed structs), not with the project's driver, over the pty the command
prints. The typical use of pydobot / pydobotplus: connect, clear alarms, home, set the PTP speed, a
queued PTP move waited for by polling the current queue index, read the pose, clear the queue."""

from __future__ import annotations

import os
import select
import signal
import struct
import subprocess
import sys
import termios
import time
import tty
from pathlib import Path

import pytest

TAHSC = str(Path(sys.executable).with_name("tahsc"))


def frame(cmd_id: int, params: bytes = b"", rw: int = 0, queued: int = 0) -> bytes:
    payload = bytes((cmd_id, rw | (queued << 1))) + params
    return b"\xaa\xaa" + bytes((len(payload),)) + payload + bytes(((256 - sum(payload)) % 256,))


class Client:
    """One request in flight at a time, as the official DLL does."""

    def __init__(self, path: str) -> None:
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
        tty.setraw(self.fd)
        attrs = termios.tcgetattr(self.fd)
        attrs[4] = attrs[5] = termios.B115200
        termios.tcsetattr(self.fd, termios.TCSANOW, attrs)
        self.buf = b""

    def close(self) -> None:
        os.close(self.fd)

    def _read_frame(self, timeout_s: float) -> tuple[int, int, bytes] | None:
        deadline = time.monotonic() + timeout_s
        while True:
            start = self.buf.find(b"\xaa\xaa")
            if start >= 0 and len(self.buf) >= start + 3:
                n = self.buf[start + 2]
                end = start + 3 + n + 1
                if len(self.buf) >= end:
                    payload = self.buf[start + 3 : end - 1]
                    check = self.buf[end - 1]
                    self.buf = self.buf[end:]
                    assert (sum(payload) + check) % 256 == 0, "bad checksum from the emulator"
                    return payload[0], payload[1], payload[2:]
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            ready, _, _ = select.select([self.fd], [], [], left)
            if ready:
                self.buf += os.read(self.fd, 1024)

    def send(
        self, cmd_id: int, params: bytes = b"", rw: int = 0, queued: int = 0, timeout_s: float = 2.0
    ) -> bytes | None:
        os.write(self.fd, frame(cmd_id, params, rw, queued))
        while True:
            got = self._read_frame(timeout_s)
            if got is None:
                return None
            rid, ctrl, params_back = got
            if rid == cmd_id:
                assert ctrl == rw | (queued << 1), "the answer echoes the request's ctrl byte"
                return params_back

    def index(self) -> int:
        return struct.unpack("<Q", self.send(246))[0]

    def wait(self, index: int, timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        while self.index() < index:
            assert time.monotonic() < deadline, f"queued command {index} never finished"
            time.sleep(0.02)

    def pose(self) -> tuple[float, ...]:
        return struct.unpack("<8f", self.send(10))


@pytest.fixture
def emulated():
    proc = subprocess.Popen([TAHSC, "rig", "emulate"], stdout=subprocess.PIPE, text=True, start_new_session=True)
    try:
        first = proc.stdout.readline().strip()
        assert first.startswith("dobot: /dev/"), first
        client = Client(first.removeprefix("dobot: "))
        yield proc, client
        client.close()
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=10)


def test_a_client_written_from_the_protocol_document_drives_the_emulator(emulated):
    proc, c = emulated
    # a freshly powered arm reports the reset alarm (bit 0); clear it with id 20, rw = 1
    alarms = c.send(20)
    assert alarms is not None and alarms[0] & 1
    assert c.send(20, rw=1) == b""
    assert not any(c.send(20)), "the alarms are cleared"
    c.send(245, rw=1)  # clear the queue, start it, as pydobot does on connect
    c.send(240, rw=1)
    home = c.send(31, struct.pack("<I", 0), rw=1, queued=1)
    assert home is not None and len(home) == 8
    c.wait(struct.unpack("<Q", home)[0])
    x, y, z = c.pose()[:3]
    assert abs(x - 259.1) < 0.5 and abs(y) < 0.5 and abs(z + 8.6) < 0.5
    # PTP speed: coordinate params (81) and common ratios (83), queued as pydobot sends them
    i81 = c.send(81, struct.pack("<4f", 100.0, 100.0, 200.0, 200.0), rw=1, queued=1)
    i83 = c.send(83, struct.pack("<2f", 100.0, 100.0), rw=1, queued=1)
    assert len(i81) == 8 and len(i83) == 8 and struct.unpack("<Q", i83)[0] > struct.unpack("<Q", i81)[0]
    assert struct.unpack("<4f", c.send(81)) == (100.0, 100.0, 200.0, 200.0)
    # a queued MOVL_XYZ (mode 2) move, waited for by polling the current index
    t0 = time.monotonic()
    move = c.send(84, struct.pack("<B4f", 2, 220.0, 40.0, 20.0, 0.0), rw=1, queued=1)
    assert move is not None and len(move) == 8
    c.wait(struct.unpack("<Q", move)[0])
    took = time.monotonic() - t0
    x, y, z = c.pose()[:3]
    assert abs(x - 220.0) < 0.01 and abs(y - 40.0) < 0.01 and abs(z - 20.0) < 0.01
    # 63 mm at 100 mm/s (accelerating at 200 mm/s^2): at least 0.9 s, the set speed is obeyed
    assert took > 0.9, took
    # a MOVJ_XYZ (mode 1) move there and back
    move = c.send(84, struct.pack("<B4f", 1, 240.0, -30.0, 0.0, 0.0), rw=1, queued=1)
    c.wait(struct.unpack("<Q", move)[0])
    x, y, z = c.pose()[:3]
    assert abs(x - 240.0) < 0.01 and abs(y + 30.0) < 0.01 and abs(z) < 0.01
    # unreachable: refused with PLAN_INV_LIMIT (0x12, bit 2 of byte 2); the arm does not move
    move = c.send(84, struct.pack("<B4f", 2, 150.0, 0.0, 140.0, 0.0), rw=1, queued=1)
    c.wait(struct.unpack("<Q", move)[0])
    assert c.send(20)[2] & (1 << 2)
    assert abs(c.pose()[0] - 240.0) < 0.01
    assert c.send(245, rw=1) == b""  # clear the queue
    assert proc.poll() is None


def test_id_21_gets_no_answer_as_on_the_firmware(emulated):
    _, c = emulated
    assert c.send(21, rw=1, timeout_s=0.3) is None
    assert c.send(20)[0] & 1, "the reset alarm is still set: 21 cleared nothing"


def test_sigterm_ends_the_emulator(emulated):
    proc, c = emulated
    assert c.pose() is not None
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=5) == 0
