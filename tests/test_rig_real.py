"""RealRig without hardware: the Touch driver on the stub libHD (1 kHz servo thread), the Dobot
driver on the emulator's pty, the webcam code on a video file. The stub's stylus follows its own
fixed path, so these episodes end at their time limit; what is checked is the task image, the
loop timing and what each fault does: force zeroed, arm stopped, episode failed, session alive."""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np
import pytest

from tahsc.controller.episode import EpisodeConfig, run_episode
from tahsc.rig.camera import WebcamCamera
from tahsc.rig.demos import default_demos
from tahsc.rig.dobot import DobotConfig, DobotEmulator, DobotSlave
from tahsc.rig.emulated import emulated_arm_config
from tahsc.rig.interface import Rig
from tahsc.rig.real import RealRig, RigGeometry, task_workspace
from tahsc.rig.realtime import RealTimeClock
from tahsc.rig.touch import TouchConfig, TouchDevice
from tahsc.rig.touch.stub import StubControl, build_stub, find_c_compiler

SHORT = EpisodeConfig(time_limit_s=0.6)
# The Touch's own 50 ms servo watchdog is tested in test_touch_device.py; here a longer one keeps a
# shared, loaded test machine's occasional 50 ms stall from failing episodes these tests expect to run.
TOUCH = TouchConfig(watchdog_timeout_s=0.25)
FORCE = np.array([0.0, 0.0, 0.3])


def write_video(path, n_frames=250, fps=25.0, size=(160, 120)) -> str:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    assert writer.isOpened()
    for i in range(n_frames):
        img = np.full((size[1], size[0], 3), (40, 90 + i % 100, 160), np.uint8)
        cv2.putText(img, str(i), (10, 60), cv2.FONT_HERSHEY_SIMPLEX, 1.0, (255, 255, 255), 2)
        writer.write(img)
    writer.release()
    return str(path)


def open_camera(path) -> WebcamCamera:
    return WebcamCamera(path, width=160, height=120, backend=cv2.CAP_FFMPEG, warmup_frames=1)


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    if find_c_compiler() is None:
        pytest.skip("no C compiler to build the libHD stub (install gcc)")
    tmp = tmp_path_factory.mktemp("real_rig")
    libhd = str(build_stub(tmp / "libhd"))
    video = write_video(tmp / "scene.avi")
    demos = default_demos()
    geometry = RigGeometry.from_demos(demos)
    emu = DobotEmulator(emulated_arm_config())
    port = emu.start()
    dobot = DobotSlave(DobotConfig(port=port, workspace=task_workspace(demos, geometry), reply_timeout_s=0.5))
    touch = TouchDevice(TOUCH, library=libhd)
    rig = RealRig(touch, dobot, open_camera(video), RealTimeClock(0.01), geometry, move_speed_mm_s=150.0)
    yield {"rig": rig, "emu": emu, "stub": StubControl(libhd), "video": video}
    rig.close()
    emu.stop()


def rendered_force_n(stub: StubControl) -> float:
    time.sleep(0.03)  # the servo's rate limit takes 0.3 N to zero in 6 ms
    return float(np.linalg.norm(stub.last_force()))


def stop_bound_mm(emu, speed_mm_s: float, latency_s: float = 0.025) -> float:
    """How far the arm may go after a stop request at speed_mm_s: the latency, then the force
    stop's deceleration (see tests/test_dobot_slave.py)."""
    return speed_mm_s * latency_s + speed_mm_s**2 / (2 * emu.config.force_stop_decel_mm_s2) + 0.3


def arm_is_still(emu, seconds=0.15) -> bool:
    a = emu.pose_mm()
    time.sleep(seconds)
    return emu.speed_mm_s() == 0.0 and float(np.linalg.norm(emu.pose_mm() - a)) < 0.01


def test_an_episode_gets_the_task_image_and_the_loop_timing(parts):
    rig, emu = parts["rig"], parts["emu"]
    assert isinstance(rig, Rig)
    seen = {}

    def task(info):
        seen["frame"] = info["first_frame"]
        return np.array([float(info["first_frame"].mean() > 0)])

    def track(i, row):  # the arm's true state at each step; the last one is the stop request's
        seen["pose"], seen["speed"], seen["t"] = emu.pose_mm(), emu.speed_mm_s(), time.perf_counter()

    res = run_episode(rig, 1, lambda obs: FORCE, SHORT, task=task, on_step=track)
    assert res.outcome == "unsuccessful" and res.timeout, res.info  # the stub's stylus ignores the task
    frame = seen["frame"]
    assert isinstance(frame, np.ndarray) and frame.shape == (120, 160, 3) and frame.dtype == np.uint8
    assert "first_frame" not in res.info  # the ndarray never reaches the JSON episode record
    assert res.info["rig"] == "real" and res.info["loop_ticks"] == res.steps == 60
    assert res.info["loop_jitter_p50_ms"] < 2.0
    assert np.all(np.isfinite(res.samples))
    assert res.info["f_max_effective_n"] == pytest.approx(0.88)  # the Touch's continuous limit
    assert rendered_force_n(parts["stub"]) == 0.0 and arm_is_still(emu)
    # the arm was chasing the stylus at speed when the episode ended, and the loop's stop
    # force-stopped it (242) where it was: from there it only braked (no settling move, no
    # run-out of the queued lead), and nothing was sent after it. The emulator records the
    # true pose and speed at the force stop, so this holds whatever the scheduler does; only
    # the stop's latency is the scheduler's (bounded generously: a loaded machine).
    assert seen["speed"] > 50.0, seen
    stops = [r for r in emu.received() if r.cmd_id == 242 and r.time_s >= seen["t"]]
    assert stops, "the loop's stop force-stopped the arm"
    first = stops[0]
    assert first.time_s - seen["t"] < 0.25, first.time_s - seen["t"]
    braking = first.speed_mm_s**2 / (2 * emu.config.force_stop_decel_mm_s2)
    assert np.linalg.norm(emu.pose_mm() - np.array(first.pose_mm)) <= braking + 1e-6, (first, braking)
    assert not [r for r in emu.received() if r.cmd_id == 91 and r.time_s > first.time_s]


def test_the_stylus_estop_fails_the_episode_until_released(parts):
    rig, emu, stub = parts["rig"], parts["emu"], parts["stub"]
    pressed_at = {}

    def press(i, row):
        if i == 20:
            stub.set_buttons(1)
            pressed_at["pose"], pressed_at["speed"] = emu.pose_mm(), emu.speed_mm_s()
            pressed_at["t"] = time.perf_counter()

    try:
        res = run_episode(rig, -1, lambda obs: FORCE, SHORT, on_step=press)
        assert res.outcome == "failed" and "e-stop" in res.info["fault"]
        assert float(np.linalg.norm(stub.last_force())) == 0.0  # cut at once, no ramp
        assert arm_is_still(emu)
        # force-stopped where it was, not moved after: the next loop tick (10 ms) sees the e-stop
        # and force-stops the arm (242), from which it only brakes (the emulator's record of the
        # true pose at the force stop; exact), and nothing is sent after it
        stops = [r for r in emu.received() if r.cmd_id == 242 and r.time_s >= pressed_at["t"]]
        assert stops, "the e-stop force-stopped the arm"
        first = stops[0]
        assert first.time_s - pressed_at["t"] < 0.1, (first.time_s - pressed_at["t"], pressed_at)
        braking = first.speed_mm_s**2 / (2 * emu.config.force_stop_decel_mm_s2)
        assert np.linalg.norm(emu.pose_mm() - np.array(first.pose_mm)) <= braking + 1e-6, (first, braking)
        assert not [r for r in emu.received() if r.cmd_id == 91 and r.time_s > first.time_s]
        res = run_episode(rig, -1, None, SHORT)  # still held: rearm refuses
        assert res.outcome == "failed" and "release" in res.info["fault"]
    finally:
        stub.set_buttons(0)
        time.sleep(0.01)  # a servo tick sees the release
    res = run_episode(rig, -1, lambda obs: FORCE, SHORT)
    assert res.outcome == "unsuccessful", res.info


def test_the_apps_estop_from_another_thread(parts):
    rig, emu, stub = parts["rig"], parts["emu"], parts["stub"]
    try:
        res = run_episode(
            rig,
            1,
            lambda obs: FORCE,
            SHORT,
            on_step=lambda i, r: i == 20 and threading.Thread(target=rig.estop).start(),
        )
        assert res.outcome == "failed" and "e-stop from the app" in res.info["fault"]
        assert rendered_force_n(stub) == 0.0 and arm_is_still(emu)
        assert rig.estopped
        with pytest.raises(Exception, match="clear_estop"):
            rig.begin_episode(1)
    finally:
        rig.clear_estop()
    assert run_episode(rig, 1, None, SHORT).outcome == "unsuccessful"


def test_a_serial_timeout_fails_the_episode_and_the_next_one_works(parts):
    rig, emu, stub = parts["rig"], parts["emu"], parts["stub"]
    try:
        res = run_episode(
            rig,
            1,
            lambda obs: FORCE,
            EpisodeConfig(time_limit_s=2.0),
            on_step=lambda i, r: i == 20 and emu.set_answering(False),
        )
    finally:
        emu.set_answering(True)
    assert res.outcome == "failed" and "Dobot" in res.info["fault"]
    assert res.steps < 150
    assert rendered_force_n(stub) == 0.0 and arm_is_still(emu)
    assert run_episode(rig, 1, lambda obs: FORCE, SHORT).outcome == "unsuccessful"


def test_a_lost_camera_fails_the_episode(parts):
    rig, emu, stub = parts["rig"], parts["emu"], parts["stub"]
    res = run_episode(rig, -1, lambda obs: FORCE, SHORT, on_step=lambda i, r: i == 20 and rig.camera.close())
    assert res.outcome == "failed" and "camera" in res.info["fault"]
    assert rendered_force_n(stub) == 0.0 and arm_is_still(emu)
    res = run_episode(rig, -1, None, SHORT)  # no task image: the next one fails at its start
    assert res.outcome == "failed" and "camera" in res.info["fault"] and res.steps == 0
    rig.camera = open_camera(parts["video"])  # a camera plugged back in
    res = run_episode(rig, -1, None, SHORT)
    assert res.outcome == "unsuccessful", res.info


def test_waiting_for_the_stylus_at_the_start(parts):
    rig = parts["rig"]
    try:
        rig.start_tolerance_mm, rig.start_timeout_s = 1.0, 0.2  # the stub's stylus never gets there
        res = run_episode(rig, 1, None, SHORT)
        assert res.outcome == "failed" and "bring it to the start" in res.info["fault"] and res.steps == 0
        rig.start_tolerance_mm = 500.0
        assert run_episode(rig, 1, None, SHORT).outcome == "unsuccessful"
    finally:
        rig.start_tolerance_mm = None


def test_a_loop_stall_longer_than_the_arms_hold_stops_the_arm(parts):
    rig, emu = parts["rig"], parts["emu"]
    seen = {}
    holds = rig.dobot.hold_timeouts

    def stall(i, row):
        if i == 20:  # the last velocity command went out just before this: the loop stalls 180 ms
            seen["t"], seen["speed"] = time.perf_counter(), emu.speed_mm_s()
            time.sleep(0.18)  # longer than the arm's 100 ms hold, shorter than TOUCH's watchdog
            seen["rest_t"], seen["still"] = emu.last_motion_time_s(), emu.speed_mm_s() == 0.0

    res = run_episode(rig, 1, lambda obs: FORCE, SHORT, on_step=stall)
    assert res.outcome == "unsuccessful", res.info  # the loop resumed after the stall
    assert seen["speed"] > 20.0 and seen["still"], seen
    assert rig.dobot.hold_timeouts == holds + 1
    # at rest within the hold + the stop's latency and deceleration, not after the queued lead
    d = emu.config.force_stop_decel_mm_s2
    cap = rig.dobot.config.max_speed_mm_s
    assert seen["rest_t"] - seen["t"] < 0.1 + 0.025 + cap / d + 0.03, seen
    assert rendered_force_n(parts["stub"]) == 0.0 and arm_is_still(emu)
