"""The webcam code path, driven by video files written with cv2.VideoWriter: order, newest-frame
semantics, loss detection (end of file, deleted file, frozen source) and reopening with backoff."""

import os
import sys
import threading
import time

import cv2
import numpy as np
import pytest

from tahsc.rig.camera import CameraResolutionWarning, WebcamCamera, default_backend
from tahsc.rig.interface import Camera, RigFault

BITS, BLOCK_W, BLOCK_H = 12, 40, 40


def counter_frame(i: int, size=(640, 480)) -> np.ndarray:
    """A frame with its number drawn in: 12 black/white blocks (binary) and as text."""
    w, h = size
    img = np.full((h, w, 3), (90, 120, 60), np.uint8)
    for b in range(BITS):
        on = (i >> b) & 1
        x0 = 10 + b * (BLOCK_W + 10)
        cv2.rectangle(img, (x0, 10), (x0 + BLOCK_W, 10 + BLOCK_H), (255, 255, 255) if on else (0, 0, 0), -1)
    cv2.putText(img, f"frame {i}", (20, h - 40), cv2.FONT_HERSHEY_SIMPLEX, 1.5, (255, 255, 255), 3)
    return img


def decode_counter(img: np.ndarray) -> int:
    value = 0
    for b in range(BITS):
        x0 = 10 + b * (BLOCK_W + 10)
        if img[20 : 10 + BLOCK_H - 10, x0 + 10 : x0 + BLOCK_W - 10].mean() > 128:
            value |= 1 << b
    return value


def write_video(path, n_frames: int, fps: float = 100.0, size=(640, 480)) -> str:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    assert writer.isOpened()
    for i in range(n_frames):
        writer.write(counter_frame(i, size))
    writer.release()
    return str(path)


def wait_until(condition, timeout_s=5.0, poll_s=0.005):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(poll_s)
    return False


def camera_lost(cam) -> bool:
    try:
        cam.frame()
        return False
    except RigFault:
        return True


def test_counter_survives_mjpeg(tmp_path):
    path = write_video(tmp_path / "c.avi", 5)
    cap = cv2.VideoCapture(path, cv2.CAP_FFMPEG)
    got = [decode_counter(cap.read()[1]) for _ in range(5)]
    cap.release()
    assert got == [0, 1, 2, 3, 4]


def test_frames_come_in_order_and_the_newest_is_returned(tmp_path):
    path = write_video(tmp_path / "v.avi", 300, fps=100.0)
    with WebcamCamera(path, backend=cv2.CAP_FFMPEG, warmup_frames=5, stale_timeout_s=0.5) as cam:
        assert isinstance(cam, Camera)
        assert cam.actual_size == (640, 480) and cam.actual_fourcc == "MJPG"
        assert cam.source_fps == pytest.approx(100.0)
        seen = []
        for _ in range(20):
            f = cam.read(fresh=True)
            assert f.image.shape == (480, 640, 3) and f.image.dtype == np.uint8
            # every frame the thread read is the next one in the file: none skipped, none repeated
            assert decode_counter(f.image) == 5 + f.index  # 5 discarded by the warm-up
            seen.append(f.index)
        assert seen == sorted(seen) and len(set(seen)) == len(seen)
        # latest-frame semantics: after a pause we get the newest frame, not the next queued one
        before = cam.read()
        time.sleep(0.3)
        after = cam.read()
        assert after.index - before.index >= 10
        assert decode_counter(cam.frame()) >= 5 + after.index
        assert after.time_s > before.time_s
        assert cam.info()["frames_read"] >= after.index + 1


def test_end_of_file_is_a_loss_then_the_camera_reopens(tmp_path):
    path = write_video(tmp_path / "short.avi", 30, fps=100.0)
    with WebcamCamera(
        path, backend=cv2.CAP_ANY, warmup_frames=2, reopen_initial_delay_s=0.05, reopen_max_attempts=3
    ) as cam:
        assert cam.read().connection == 0
        assert wait_until(lambda: camera_lost(cam))  # end of the video
        with pytest.raises(RigFault, match="lost"):
            cam.frame()
        assert wait_until(lambda: cam.reconnects >= 1)
        f = cam.read(timeout_s=2.0)
        assert f.connection >= 1
        assert cam.reopen_attempts >= 1 and not cam.gave_up


def test_deleted_file_is_a_loss_and_reopening_backs_off_then_gives_up(tmp_path):
    path = write_video(tmp_path / "gone.avi", 20, fps=100.0)
    opened_at = []

    def factory(source, backend):
        opened_at.append(time.monotonic())
        return cv2.VideoCapture(source, backend)

    cam = WebcamCamera(
        path,
        backend=cv2.CAP_FFMPEG,
        warmup_frames=1,
        capture_factory=factory,
        reopen_max_attempts=4,
        reopen_initial_delay_s=0.04,
        reopen_max_delay_s=1.0,
    )
    try:
        cam.read()
        os.remove(path)
        assert wait_until(lambda: cam.gave_up, timeout_s=5.0)
        assert cam.reopen_attempts == 4 and cam.reconnects == 0
        assert len(opened_at) == 5  # the first opening and four attempts
        gaps = np.diff(opened_at[1:])
        assert all(later > 1.5 * earlier for earlier, later in zip(gaps, gaps[1:])), gaps  # 0.08, 0.16, 0.32 s
        with pytest.raises(RigFault, match="gave up after 4 reopen attempts"):
            cam.frame()
        assert not cam.connected
    finally:
        cam.close()


class FreezingCapture:
    """A real capture that stops delivering after `n` reads (a camera whose stream froze): each
    further read blocks for 0.6 s, then fails, as a V4L2 read does at its select timeout."""

    def __init__(self, source, backend, n):
        self._cap, self._n, self._released = cv2.VideoCapture(source, backend), n, threading.Event()

    def read(self):
        if self._n <= 0:
            self._released.wait(0.6)
            return False, None
        self._n -= 1
        return self._cap.read()

    def release(self):
        self._released.set()
        self._cap.release()

    def __getattr__(self, name):
        return getattr(self._cap, name)


def test_a_frozen_stream_is_detected_as_stale(tmp_path):
    path = write_video(tmp_path / "frozen.avi", 50, fps=100.0)
    cam = WebcamCamera(
        path,
        backend=cv2.CAP_FFMPEG,
        warmup_frames=0,
        stale_timeout_s=0.2,
        capture_factory=lambda s, b: FreezingCapture(s, b, n=5),
    )
    try:
        assert wait_until(lambda: cam.frames_read == 5)
        cam.frame()  # fresh enough
        time.sleep(0.3)
        with pytest.raises(RigFault, match="old"):
            cam.frame()
    finally:
        cam.close()


def test_a_missing_camera_fails_clearly(tmp_path):
    with pytest.raises(RigFault, match="did not open"):
        WebcamCamera(str(tmp_path / "no-such-video.avi"), backend=cv2.CAP_ANY)


def test_resolution_is_checked(tmp_path):
    path = write_video(tmp_path / "small.avi", 40, size=(320, 240))
    with pytest.warns(CameraResolutionWarning, match="320x240"):
        cam = WebcamCamera(path, backend=cv2.CAP_FFMPEG, warmup_frames=1)
    cam.close()
    assert cam.actual_size == (320, 240)
    with pytest.raises(RigFault, match="not the 640x480"):
        WebcamCamera(path, backend=cv2.CAP_FFMPEG, warmup_frames=1, strict_resolution=True)


def test_close_is_idempotent_and_final(tmp_path):
    path = write_video(tmp_path / "c.avi", 100)
    cam = WebcamCamera(path, backend=cv2.CAP_FFMPEG, warmup_frames=0)
    cam.frame()
    cam.close()
    cam.close()
    with pytest.raises(RigFault, match="closed"):
        cam.frame()


def test_default_backend():
    if sys.platform.startswith("linux"):
        assert default_backend(0) == cv2.CAP_V4L2
        assert default_backend("/dev/video2") == cv2.CAP_V4L2
    assert default_backend("session.avi") == cv2.CAP_ANY


class StuckCapture:
    """A real capture whose reads block, after `n`, until the test lets them go (a frozen
    V4L2 stream with no timeout); it records any release() that comes while a read runs."""

    def __init__(self, source, backend, n):
        self._cap, self._n = cv2.VideoCapture(source, backend), n
        self.go = threading.Event()
        self.in_read = threading.Event()
        self.released_during_read = False
        self.released = threading.Event()
        self.props: dict[int, float] = {}

    def read(self):
        if self._n <= 0:
            self.in_read.set()
            self.go.wait(30.0)
            self.in_read.clear()
            return False, None
        self._n -= 1
        return self._cap.read()

    def set(self, prop, value):
        self.props[prop] = value
        return self._cap.set(prop, value)

    def release(self):
        self.released_during_read = self.in_read.is_set()
        self.released.set()
        self._cap.release()

    def __getattr__(self, name):
        return getattr(self._cap, name)


class StepClock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


def test_a_frozen_read_is_caught_by_the_watchdog_and_close_never_releases_during_it(tmp_path):
    path = write_video(tmp_path / "stuck.avi", 50, fps=100.0)
    made: list[StuckCapture] = []

    def factory(s, b):
        made.append(StuckCapture(s, b, n=3))
        return made[-1]

    clock = StepClock()
    cam = WebcamCamera(
        path,
        backend=cv2.CAP_FFMPEG,
        warmup_frames=0,
        stale_timeout_s=100.0,
        read_timeout_s=0.5,
        close_timeout_s=0.2,
        clock=clock,
        capture_factory=factory,
    )
    cap = made[0]
    try:
        # the backend's own read timeout is asked for
        assert cap.props[cv2.CAP_PROP_READ_TIMEOUT_MSEC] == 500.0
        assert cap.in_read.wait(5.0), "the reader reached the frozen read"
        cam.frame()  # the newest frame is still fresh on the clock: no loss yet
        assert cam.connected
        clock.t += 0.6  # the read has now run longer than read_timeout_s
        with pytest.raises(RigFault, match=r"one read has not returned for 0\.60 s"):
            cam.frame()
        assert not cam.connected and cam.watchdog_trips == 1
        t0 = time.monotonic()
        cam.close()
        assert time.monotonic() - t0 < 2.0, "close() is bounded"
        assert not cap.released.is_set(), "not released while its read runs"
    finally:
        cap.go.set()  # the read returns ...
    assert cap.released.wait(5.0), "... and the reader thread releases the capture then"
    assert not cap.released_during_read
    assert wait_until(lambda: cam.released)
