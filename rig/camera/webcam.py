"""The real scene camera: a USB webcam (the paper's Logitech C922) through OpenCV, as a `Camera`.

A background thread reads frames as fast as the camera delivers them and keeps only the newest, so
`frame()` never returns a picture from a queue. A read failure or a frame older than
`stale_timeout_s` is a camera loss: `frame()` raises `RigFault` (the episode loop ends the episode as
failed-repeat) while the thread reopens the camera with exponential backoff.

The same code reads a video file (device = its path): a recorded session replays at its own frame
rate, as a webcam would deliver it, and its end is a camera loss like an unplugged cable.

Bounded reads. OpenCV's V4L2 backend waits 10 s for a frame by default; the capture's
CAP_PROP_READ_TIMEOUT_MSEC (and CAP_PROP_OPEN_TIMEOUT_MSEC) is set to `read_timeout_s` where the
backend takes it. Whether it does or not, a watchdog on the reader (`read`, `frame`, `connected`)
reports the camera lost as soon as one read has been running for longer than `read_timeout_s`
(docs/rig.md: the webcam bounds). VideoCapture is not thread-safe: only the reader thread touches
its capture once it runs, and it alone releases it, after its last read has returned; `close()`
waits at most `close_timeout_s` for that and never calls `release()` itself while a read runs.
"""

from __future__ import annotations

import os
import re
import sys
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from tahsc.rig.interface import RigFault


class CameraResolutionWarning(UserWarning):
    """The camera delivers another resolution than the one asked for."""


@dataclass(frozen=True)
class TimestampedFrame:
    """One frame as the reader thread got it."""

    image: np.ndarray
    """HxWx3 uint8 BGR."""
    time_s: float
    """When the read returned, on the camera's clock (time.monotonic by default)."""
    index: int
    """0-based count of frames read since the camera was first opened (across reopens)."""
    connection: int
    """0 for the first opening, then +1 for each successful reopen."""


def default_backend(device: int | str | os.PathLike[str]) -> int:
    """V4L2 for a camera on Linux (an index or /dev/videoN), otherwise OpenCV's choice (CAP_ANY)."""
    if sys.platform.startswith("linux") and (isinstance(device, int) or _video_index(device) is not None):
        return cv2.CAP_V4L2
    return cv2.CAP_ANY


def _video_index(device: int | str | os.PathLike[str]) -> int | None:
    m = re.fullmatch(r"/dev/video(\d+)", str(device))
    return int(m.group(1)) if m else None


def _open_capture(source: int | str, backend: int) -> cv2.VideoCapture:
    """`cv2.VideoCapture(source, backend)` (the default `capture_factory`)."""
    if isinstance(source, int):
        return cv2.VideoCapture(source, backend)
    return cv2.VideoCapture(source, backend)


def _backend_name(backend: int) -> str:
    try:
        return cv2.videoio_registry.getBackendName(backend)
    except Exception:  # CAP_ANY and unknown ids have no registry name
        return "ANY" if backend == cv2.CAP_ANY else str(backend)


def _fourcc_str(code: float) -> str:
    n = int(code)
    return "".join(chr((n >> (8 * i)) & 0xFF) for i in range(4)) if n > 0 else ""


class WebcamCamera:
    """A webcam (or a video file) read by a latest-frame background thread.

    device: camera index (0 = first camera), "/dev/videoN", or the path of a video file.
    width, height: the resolution to ask for; read back after setting and checked against the
        first frames (mismatch: `CameraResolutionWarning`, or `RigFault` if `strict_resolution`).
    fourcc: pixel format to ask for ("MJPG" lets USB 2 webcams deliver 640x480 at 30 fps).
    warmup_frames: frames read and discarded after each opening (auto-exposure settling).
    backend: OpenCV capture API (cv2.CAP_*); None: `default_backend(device)`.
    fps: frame rate to ask the camera for; None leaves the camera's default.
    stale_timeout_s: a newest frame older than this is a camera loss.
    first_frame_timeout_s: how long `frame()` waits for the first frame after an opening.
    reopen_max_attempts: reopen attempts after a loss before giving up (None: never give up).
    reopen_initial_delay_s, reopen_max_delay_s: backoff before attempt k is
        min(initial * 2**(k-1), max).
    realtime: pace reads to the source's frame rate; None: true for a video file, false for a
        camera (whose reads block until the next frame anyway).
    read_timeout_s: the longest a single read may take before the camera counts as lost (and the
        backend's own read timeout, where it has one).
    close_timeout_s: how long `close()` waits for the reader thread to finish its read and
        release the capture; a reader still inside a frozen read releases it when the read returns.
    clock: the time source of frame timestamps, staleness and the read watchdog.
    capture_factory: builds the capture, `capture_factory(device, backend)`; cv2.VideoCapture.
    """

    def __init__(
        self,
        device: int | str | os.PathLike[str] = 0,
        width: int = 640,
        height: int = 480,
        fourcc: str = "MJPG",
        warmup_frames: int = 5,
        backend: int | None = None,
        *,
        fps: float | None = None,
        strict_resolution: bool = False,
        stale_timeout_s: float = 1.0,
        first_frame_timeout_s: float = 5.0,
        reopen_max_attempts: int | None = 10,
        reopen_initial_delay_s: float = 0.1,
        reopen_max_delay_s: float = 5.0,
        realtime: bool | None = None,
        read_timeout_s: float = 0.5,
        close_timeout_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
        capture_factory: Callable[[int | str, int], cv2.VideoCapture] = _open_capture,
    ) -> None:
        if len(fourcc) != 4:
            raise ValueError(f"fourcc must be 4 characters, e.g. 'MJPG', got {fourcc!r}")
        if warmup_frames < 0 or stale_timeout_s <= 0 or reopen_initial_delay_s < 0:
            raise ValueError("warmup_frames must be >= 0, stale_timeout_s > 0, reopen_initial_delay_s >= 0")
        self.device = device
        is_file = not isinstance(device, int) and _video_index(device) is None
        index = None if isinstance(device, int) else _video_index(device)
        self._source: int | str = (
            device if isinstance(device, int) else index if index is not None else str(Path(device))
        )
        self.is_file = is_file
        self.width, self.height = int(width), int(height)
        self.fourcc = fourcc
        self.warmup_frames = int(warmup_frames)
        self.backend = default_backend(device) if backend is None else int(backend)
        self.fps = fps
        self.strict_resolution = strict_resolution
        self.stale_timeout_s = float(stale_timeout_s)
        self.first_frame_timeout_s = float(first_frame_timeout_s)
        self.reopen_max_attempts = reopen_max_attempts
        self.reopen_initial_delay_s = float(reopen_initial_delay_s)
        self.reopen_max_delay_s = float(reopen_max_delay_s)
        self.realtime = is_file if realtime is None else realtime
        if not (read_timeout_s > 0 and close_timeout_s >= 0):
            raise ValueError("read_timeout_s must be > 0 and close_timeout_s >= 0")
        self.read_timeout_s = float(read_timeout_s)
        self.close_timeout_s = float(close_timeout_s)
        self._read_started: float | None = None  # clock time the running read began, or None
        self.watchdog_trips = 0
        """Times the watchdog reported a read running for longer than read_timeout_s."""
        self._clock = clock
        self._capture_factory = capture_factory

        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._latest: TimestampedFrame | None = None
        self._fault: str | None = None
        self._gave_up = False
        self._closed = False
        self._frames_read = 0
        self._connection = 0
        self.reopen_attempts = 0
        """Reopen attempts made so far (all losses together)."""
        self.reconnects = 0
        """Successful reopens so far."""
        self.actual_size: tuple[int, int] = (0, 0)
        """(width, height) the camera delivers."""
        self.actual_fourcc = ""
        self.source_fps = 0.0

        self._cap: cv2.VideoCapture | None = self._open()  # raises RigFault: a camera missing at start is not retried
        self._thread = threading.Thread(target=self._run, name=f"webcam-{device}", daemon=True)
        self._thread.start()  # from here on only the reader thread touches self._cap

    # -- the Camera protocol and friends ---------------------------------------------------------

    def frame(self) -> np.ndarray:
        """The newest frame, HxWx3 uint8 BGR (a copy). Raises RigFault when the camera is lost."""
        return self.read().image

    def read(self, fresh: bool = False, timeout_s: float | None = None) -> TimestampedFrame:
        """The newest frame with its timestamp and index.

        fresh: wait for a frame read after this call (e.g. the task image, which must show the scene
            as it is now, not as it was a frame ago).
        timeout_s: how long to wait for a (fresh or first) frame; None: `first_frame_timeout_s`.
        """
        timeout = self.first_frame_timeout_s if timeout_s is None else float(timeout_s)
        deadline = time.monotonic() + timeout
        with self._cond:
            after = self._frames_read if fresh else 0
            while True:
                self._raise_if_lost()
                latest = self._latest
                if latest is not None and (not fresh or latest.index >= after):
                    break
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise RigFault(
                        f"camera {self.device!r}: no {'new ' if fresh else ''}frame within {timeout:.2f} s; "
                        "check that it is plugged in and no other program holds it"
                    )
                self._cond.wait(min(remaining, 0.05))
            age = self._clock() - latest.time_s
            if age > self.stale_timeout_s:
                raise RigFault(
                    f"camera {self.device!r}: newest frame is {age:.2f} s old (stale_timeout_s="
                    f"{self.stale_timeout_s}); the camera froze or was unplugged"
                )
            return TimestampedFrame(latest.image.copy(), latest.time_s, latest.index, latest.connection)

    @property
    def connected(self) -> bool:
        """True while frames are coming (no loss being handled, no read frozen, not closed)."""
        with self._cond:
            return self._fault is None and not self._closed and self._frozen_for() is None

    def _frozen_for(self) -> float | None:
        """How long the running read has been running, if longer than read_timeout_s (the
        watchdog); None otherwise. Caller holds self._cond."""
        started = self._read_started
        if started is None:
            return None
        running = self._clock() - started
        return running if running > self.read_timeout_s else None

    @property
    def gave_up(self) -> bool:
        """True once reopening failed `reopen_max_attempts` times; the camera stays lost."""
        return self._gave_up

    @property
    def frames_read(self) -> int:
        return self._frames_read

    def info(self) -> dict[str, Any]:
        """What to store with a session: device, backend, asked and delivered format, losses."""
        return {
            "device": str(self.device),
            "backend": _backend_name(self.backend),
            "requested_size": (self.width, self.height),
            "actual_size": self.actual_size,
            "requested_fourcc": self.fourcc,
            "actual_fourcc": self.actual_fourcc,
            "source_fps": self.source_fps,
            "frames_read": self._frames_read,
            "reopen_attempts": self.reopen_attempts,
            "reconnects": self.reconnects,
        }

    def close(self) -> None:
        """Stop the reader thread; it releases the camera once its read has returned (waited for
        at most `close_timeout_s`; a frozen read is left to return on its own and the capture is
        released then, never while the read runs). Idempotent."""
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._cond.notify_all()
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=self.close_timeout_s)

    @property
    def released(self) -> bool:
        """True once the capture has been released (after close, by the reader thread)."""
        return self._cap is None and not self._thread.is_alive()

    def __enter__(self) -> WebcamCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- opening -----------------------------------------------------------------------------

    def _open(self) -> cv2.VideoCapture:
        """Open, ask for format and resolution, read back, warm up. Raises RigFault."""
        what = f"camera {self.device!r} (backend {_backend_name(self.backend)})"
        cap = self._capture_factory(self._source, self.backend)
        if not cap.isOpened():
            cap.release()
            raise RigFault(
                f"{what} did not open: check the cable and `ls /dev/video*`, that the user may read it "
                "(group 'video'), that no other program holds it, or pass the right index/path"
            )
        try:
            # FOURCC before the size: V4L2 picks the sizes a format offers (YUYV tops out lower).
            cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter.fourcc(*self.fourcc))
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
            if self.fps is not None:
                cap.set(cv2.CAP_PROP_FPS, float(self.fps))
            # a bounded read where the backend takes it (V4L2's default is 10 s)
            cap.set(cv2.CAP_PROP_READ_TIMEOUT_MSEC, 1000.0 * self.read_timeout_s)
            cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # fewer queued frames where the backend allows
            size = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
            self.actual_fourcc = _fourcc_str(cap.get(cv2.CAP_PROP_FOURCC))
            self.source_fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
            last = None
            for i in range(self.warmup_frames):
                ok, img = cap.read()
                if not ok or img is None:
                    raise RigFault(f"{what}: warm-up read {i + 1} of {self.warmup_frames} failed")
                last = img
            if last is not None:  # the frames are the truth; some backends report sizes they do not deliver
                size = (int(last.shape[1]), int(last.shape[0]))
            self.actual_size = size
            if size != (self.width, self.height):
                msg = (
                    f"{what} delivers {size[0]}x{size[1]}, not the {self.width}x{self.height} asked for "
                    f"(format {self.actual_fourcc or '?'}); the task image is resized to 160x160 anyway, "
                    "but a policy trained on one resolution may see another"
                )
                if self.strict_resolution:
                    raise RigFault(msg)
                warnings.warn(msg, CameraResolutionWarning, stacklevel=3)
        except BaseException:
            cap.release()
            raise
        return cap

    # -- the reader thread ---------------------------------------------------------------------

    def _run(self) -> None:
        try:
            self._read_loop()
        finally:  # the reader owns the capture: it releases it, after its last read returned
            cap, self._cap = self._cap, None
            if cap is not None:
                cap.release()

    def _read_loop(self) -> None:
        period = 1.0 / self.source_fps if self.realtime and self.source_fps > 0 else 0.0
        next_due = time.monotonic()
        while not self._stop.is_set():
            cap = self._cap
            with self._cond:
                self._read_started = self._clock()
            try:
                ok, img = (False, None) if cap is None else cap.read()
            finally:
                with self._cond:
                    self._read_started = None
            if self._stop.is_set():
                break
            if not ok or img is None:
                if not self._recover("read failed (end of the video, or the camera was unplugged)"):
                    return
                next_due = time.monotonic()
                continue
            if img.ndim == 2:
                img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
            with self._cond:
                self._latest = TimestampedFrame(img, self._clock(), self._frames_read, self._connection)
                self._frames_read += 1
                self._cond.notify_all()
            if period:
                next_due += period
                delay = next_due - time.monotonic()
                if delay > 0:
                    self._stop.wait(delay)
                else:
                    next_due = time.monotonic()

    def _recover(self, reason: str) -> bool:
        """Mark the camera lost, then reopen with exponential backoff. False: gave up or closing."""
        with self._cond:
            self._fault = reason
            self._latest = None
            self._cond.notify_all()
        cap, self._cap = self._cap, None
        if cap is not None:
            cap.release()
        attempt = 0
        while self.reopen_max_attempts is None or attempt < self.reopen_max_attempts:
            delay = min(self.reopen_initial_delay_s * 2.0**attempt, self.reopen_max_delay_s)
            if self._stop.wait(delay):
                return False
            attempt += 1
            self.reopen_attempts += 1
            with self._cond:
                self._fault = f"{reason}; reopening (attempt {attempt})"
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", CameraResolutionWarning)  # warned at the first opening
                    cap = self._open()
            except RigFault as e:
                with self._cond:
                    self._fault = f"{reason}; reopen attempt {attempt} failed: {e}"
                continue
            if self._stop.is_set():
                cap.release()
                return False
            self._cap = cap
            with self._cond:
                self._connection += 1
                self.reconnects += 1
                self._fault = None
                self._cond.notify_all()
            return True
        with self._cond:
            self._gave_up = True
            self._fault = f"{reason}; gave up after {attempt} reopen attempts"
            self._cond.notify_all()
        return False

    def _raise_if_lost(self) -> None:
        # caller holds self._cond
        if self._closed:
            raise RigFault(f"camera {self.device!r} is closed")
        if self._fault is not None:
            raise RigFault(f"camera {self.device!r} lost: {self._fault}")
        frozen = self._frozen_for()
        if frozen is not None:
            self.watchdog_trips += 1
            raise RigFault(
                f"camera {self.device!r} lost: one read has not returned for {frozen:.2f} s "
                f"(read_timeout_s={self.read_timeout_s}); the camera froze or was unplugged"
            )
