"""Framing of the Dobot Magician serial protocol (Communication Protocol v1.1.x): encode, decode,
and an incremental stream parser that resynchronises on garbage.

A frame on the wire is ``AA AA | len | id | ctrl | params | checksum`` where ``len`` counts
``id + ctrl + params`` (so ``len = 2 + len(params)``), ``ctrl`` bit 0 is rw (1 = write/set) and
bit 1 is isQueued, and ``checksum`` is the two's complement of the byte sum of ``id, ctrl, params``
(so that ``(id + ctrl + sum(params) + checksum) % 256 == 0``). Multi-byte params are little-endian.
The param layouts of the individual commands live in `rig.dobot.commands`.
"""

from __future__ import annotations

from dataclasses import dataclass

HEADER = b"\xaa\xaa"
"""The two sync bytes that open every frame."""
MAX_PARAMS_LEN = 167
"""Largest params block we send or accept, in bytes. The wire format allows 253, but a length byte
of 0xAA (params of 168 bytes) could not be told apart from a repeated header byte, and no Magician
command comes near it (the largest, ARC/alarm/pose payloads, are 32 bytes)."""
CTRL_WRITE = 0x01
"""ctrl bit 0: rw = 1 (a set/write command; 0 = get/read)."""
CTRL_QUEUED = 0x02
"""ctrl bit 1: isQueued = 1 (the command goes into the arm's command queue)."""


class FrameError(ValueError):
    """Bytes that are not a valid Dobot frame (bad header, bad length, trailing bytes)."""


class ChecksumError(FrameError):
    """A complete frame whose checksum byte does not match its payload."""


class IncompleteFrameError(FrameError):
    """Fewer bytes than the frame's length byte announces (a partial frame)."""


@dataclass(frozen=True)
class Frame:
    """One decoded frame (a request or a response)."""

    cmd_id: int
    """Command id, 0..255 (e.g. 10 = GetPose)."""
    ctrl: int
    """The raw ctrl byte: bit 0 = rw (write), bit 1 = isQueued."""
    params: bytes = b""
    """The params block, little-endian fields as laid out in `rig.dobot.commands`."""

    @property
    def write(self) -> bool:
        """rw bit: True for a set/write command, False for a get/read."""
        return bool(self.ctrl & CTRL_WRITE)

    @property
    def queued(self) -> bool:
        """isQueued bit: True when the command goes into (or came from) the arm's command queue."""
        return bool(self.ctrl & CTRL_QUEUED)

    def to_bytes(self) -> bytes:
        """The frame as it goes on the wire."""
        return _frame_bytes(self.cmd_id, self.ctrl, self.params)


def checksum(payload: bytes) -> int:
    """Two's complement of the byte sum of ``id, ctrl, params``: ``(256 - sum) % 256``."""
    return (256 - (sum(payload) & 0xFF)) & 0xFF


def _frame_bytes(cmd_id: int, ctrl: int, params: bytes) -> bytes:
    if not 0 <= cmd_id <= 255:
        raise ValueError(f"Dobot command id must be 0..255, got {cmd_id}")
    if not 0 <= ctrl <= 255:
        raise ValueError(f"Dobot ctrl byte must be 0..255, got {ctrl}")
    params = bytes(params)
    if len(params) > MAX_PARAMS_LEN:
        raise ValueError(f"Dobot params for command {cmd_id} are {len(params)} bytes; at most {MAX_PARAMS_LEN}")
    payload = bytes((cmd_id, ctrl)) + params
    return HEADER + bytes((len(payload),)) + payload + bytes((checksum(payload),))


def encode(cmd_id: int, params: bytes = b"", *, write: bool = False, queued: bool = False) -> bytes:
    """Encode one frame. ``encode(10)`` (GetPose) is ``AA AA 02 0A 00 F6``.

    Args:
        cmd_id: command id, 0..255.
        params: the params block (already packed little-endian), at most `MAX_PARAMS_LEN` bytes.
        write: the rw bit (set commands).
        queued: the isQueued bit (commands that go into the arm's queue and answer with their
            uint64 queued-command index).
    """
    ctrl = (CTRL_WRITE if write else 0) | (CTRL_QUEUED if queued else 0)
    return _frame_bytes(cmd_id, ctrl, params)


def decode(data: bytes) -> Frame:
    """Decode exactly one complete frame.

    Raises:
        IncompleteFrameError: fewer bytes than the header and length byte announce.
        ChecksumError: the checksum byte does not match.
        FrameError: no ``AA AA`` header, a length byte below 2 or above the maximum, or bytes
            after the checksum.
    """
    data = bytes(data)
    if len(data) < 3:
        if HEADER.startswith(data[:2]):
            raise IncompleteFrameError(f"partial Dobot frame: {len(data)} bytes ({data.hex(' ')}), need at least 6")
        raise FrameError(f"not a Dobot frame: expected header AA AA, got {data[:2].hex(' ')}")
    if data[:2] != HEADER:
        raise FrameError(f"not a Dobot frame: expected header AA AA, got {data[:2].hex(' ')}")
    length = data[2]
    if length < 2 or length > MAX_PARAMS_LEN + 2:
        raise FrameError(f"Dobot frame length byte {length} out of range 2..{MAX_PARAMS_LEN + 2}")
    total = 3 + length + 1
    if len(data) < total:
        raise IncompleteFrameError(f"partial Dobot frame: {len(data)} of {total} bytes (length byte {length})")
    if len(data) > total:
        raise FrameError(
            f"{len(data) - total} trailing bytes after a {total}-byte Dobot frame; use FrameParser for a byte stream"
        )
    payload = data[3 : 3 + length]
    got, want = data[-1], checksum(payload)
    if got != want:
        raise ChecksumError(f"Dobot frame for command {payload[0]}: checksum 0x{got:02X}, expected 0x{want:02X}")
    return Frame(cmd_id=payload[0], ctrl=payload[1], params=bytes(payload[2:]))


class FrameParser:
    """Incremental parser for a byte stream: feed it whatever the port delivered, get whole frames.

    Garbage before a header is skipped; a frame with a bad checksum or an impossible length is
    dropped one byte at a time, so a real frame hidden behind a false ``AA AA`` is still found.
    What was skipped is counted in `discarded_bytes` and the reasons are kept in `errors` (the
    last 32), so a link can tell a noisy cable from a quiet one.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.discarded_bytes = 0
        """Bytes dropped while resynchronising, since construction."""
        self.errors: list[FrameError] = []
        """The most recent (up to 32) frames rejected, as the exception `decode` would raise."""

    @property
    def pending(self) -> int:
        """Bytes held back waiting for the rest of a frame."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget any buffered partial frame (it counts as discarded)."""
        self.discarded_bytes += len(self._buf)
        self._buf.clear()

    def skip_partial(self) -> list[Frame]:
        """Give up on the partial frame at the head of the buffer (e.g. its bytes stopped
        arriving): drop one byte and rescan. Returns any frames that become complete."""
        if self._buf:
            partial = bytes(self._buf).hex(" ")
            self._drop(1, IncompleteFrameError(f"partial Dobot frame abandoned: {partial}"))
        return self._scan()

    def feed(self, data: bytes) -> list[Frame]:
        """Append bytes from the stream; return the complete, valid frames now available."""
        self._buf += data
        return self._scan()

    def _drop(self, n: int, error: FrameError | None = None) -> None:
        del self._buf[:n]
        self.discarded_bytes += n
        if error is not None:
            self.errors.append(error)
            del self.errors[:-32]

    def _scan(self) -> list[Frame]:
        frames: list[Frame] = []
        buf = self._buf
        while True:
            start = buf.find(HEADER)
            if start < 0:
                # keep a trailing 0xAA: it may be the first half of the next header
                keep = 1 if buf[-1:] == HEADER[:1] else 0
                if len(buf) - keep:
                    self._drop(len(buf) - keep)
                return frames
            if start:
                self._drop(start)
            if len(buf) < 3:
                return frames
            length = buf[2]
            if length == HEADER[0]:
                # AA AA AA: read the first AA as garbage, the header starts one byte later
                self._drop(1)
                continue
            if length < 2 or length > MAX_PARAMS_LEN + 2:
                self._drop(1, FrameError(f"Dobot frame length byte {length} out of range"))
                continue
            total = 3 + length + 1
            if len(buf) < total:
                return frames
            try:
                frames.append(decode(bytes(buf[:total])))
            except FrameError as exc:
                self._drop(1, exc)
                continue
            del buf[:total]
