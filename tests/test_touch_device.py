"""TouchDevice against the stub libHD.so (rig/touch/stub/hd_stub.c), built here with the system C
compiler: the binding, the servo callback and its safety layer run for real on a 1 kHz thread."""

from __future__ import annotations

import ctypes.util
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from tahsc.rig.interface import MasterSide, RigFault
from tahsc.rig.touch import (
    EStopPressed,
    HDError,
    ServoStalled,
    TouchConfig,
    TouchDevice,
    TouchUnavailable,
    WatchdogTripped,
    find_hd_library,
)
from tahsc.rig.touch.hd_api import (
    HD_COMM_ERROR,
    HD_DEVICE_ALREADY_INITIATED,
    HD_DEVICE_FAULT,
    HD_WARM_MOTORS,
    is_warning,
)
from tahsc.rig.touch.stub import StubControl, build_stub, find_c_compiler

LIMIT_N = 0.88  # the stub's nominal continuous force


pytestmark = pytest.mark.usefixtures("realtime_process")  # tests/conftest.py: as a rig holds the process


@pytest.fixture(scope="session")
def stub_path(tmp_path_factory) -> str:
    if find_c_compiler() is None:
        pytest.skip("no C compiler to build the libHD stub (install gcc)")
    return str(build_stub(tmp_path_factory.mktemp("libhd_stub")))


@pytest.fixture
def stub(stub_path) -> StubControl:
    control = StubControl(stub_path)
    control.reset()
    return control


@pytest.fixture
def open_device(stub_path, stub):
    """Open TouchDevices on the stub; all are closed at teardown."""
    opened: list[TouchDevice] = []

    def _open(**config) -> TouchDevice:
        device = TouchDevice(TouchConfig(**config), library=stub_path)
        opened.append(device)
        return device

    yield _open
    for device in opened:
        device.close()


def hold(device: TouchDevice, force, seconds: float, period_s: float = 0.005) -> float:
    """Command `force` every `period_s` for `seconds`, as a control loop would; returns the time
    of the last command (perf_counter)."""
    end = time.perf_counter() + seconds
    while True:
        device.command_force(np.asarray(force, dtype=float))
        t = time.perf_counter()
        if t >= end:
            return t
        time.sleep(period_s)


def force_log(stub: StubControl) -> np.ndarray:
    """The stub's rendered forces with time moved onto perf_counter: rows (t_s, fx, fy, fz)."""
    offset = stub.now() - time.perf_counter()
    log = stub.force_log()
    log[:, 0] -= offset
    return log


# ---- loading ----------------------------------------------------------------------------------
def test_importing_rig_touch_loads_no_library(stub_path):
    code = (
        "import tahsc.rig.touch, tahsc.rig.touch.stub, sys\n"
        "maps = open('/proc/self/maps').read()\n"
        "sys.exit(1 if ('libHD' in maps or 'libhd_stub' in maps) else 0)\n"
    )
    env = dict(os.environ, TAHSC_LIBHD=stub_path)
    assert subprocess.run([sys.executable, "-c", code], env=env).returncode == 0
    env["TAHSC_LIBHD"] = "/nonexistent/libHD.so"  # a bad path is harmless until a device opens
    assert subprocess.run([sys.executable, "-c", code], env=env).returncode == 0


def test_library_path_from_argument_then_env(monkeypatch):
    monkeypatch.setenv("TAHSC_LIBHD", "/from/env/libHD.so")
    assert find_hd_library("/from/arg/libHD.so") == "/from/arg/libHD.so"
    assert find_hd_library() == "/from/env/libHD.so"


def test_no_library_anywhere_says_what_to_do(monkeypatch):
    monkeypatch.delenv("TAHSC_LIBHD", raising=False)
    monkeypatch.setattr(ctypes.util, "find_library", lambda name: None)
    with pytest.raises(TouchUnavailable, match="TAHSC_LIBHD"):
        TouchDevice()


def test_bad_library_path_and_wrong_library_are_clear():
    with pytest.raises(TouchUnavailable, match="cannot load .*TAHSC_LIBHD"):
        TouchDevice(library="/nonexistent/libHD.so")

    libm = ctypes.util.find_library("m")
    with pytest.raises(TouchUnavailable, match="no function hdInitDevice"):
        TouchDevice(library=libm)


def test_env_var_opens_the_stub(monkeypatch, stub_path, stub):
    monkeypatch.setenv("TAHSC_LIBHD", stub_path)
    with TouchDevice() as device:
        assert device.read().position_mm.shape == (3,)
    assert stub.state()["initialized"] == 0


# ---- opening, limits, reads ---------------------------------------------------------------------
def test_opens_with_device_limits_and_workspace(open_device, stub):
    device = open_device()
    assert isinstance(device, MasterSide)
    assert device.limits.max_force_n == pytest.approx(3.3)
    assert device.limits.max_continuous_force_n == pytest.approx(0.88)
    assert device.force_limit_n == pytest.approx(0.88)
    np.testing.assert_allclose(device.usable_workspace.min_mm, [-80, -60, -35])
    np.testing.assert_allclose(device.usable_workspace.max_mm, [80, 60, 35])
    np.testing.assert_allclose(device.max_workspace.max_mm, [105, 90, 50])
    state = stub.state()
    assert state == {"initialized": 1, "force_output": 1, "scheduler_running": 1, "callbacks_scheduled": 1}


def test_reads_follow_the_stylus_path_in_mm(open_device, stub):
    device = open_device()
    offset = stub.now() - time.perf_counter()
    stub.set_buttons(0b10)  # button 2: not the e-stop
    time.sleep(0.01)
    times = []
    for _ in range(30):
        r = device.read()
        np.testing.assert_allclose(r.position_mm, stub.position_at(r.time_s + offset), atol=0.5)
        np.testing.assert_allclose(r.velocity_mm_s, stub.velocity_at(r.time_s + offset), atol=5.0)
        assert r.buttons == 0b10
        times.append(r.time_s)
        time.sleep(0.007)
    assert np.all(np.diff(times) >= 0) and len(set(times)) >= 20  # fresh samples, not frozen
    assert abs(time.perf_counter() - times[-1]) < 0.05


def test_servo_callback_runs_at_1khz(open_device, stub):
    device = open_device()
    n0, t0 = stub.callback_count(), time.perf_counter()
    time.sleep(1.0)
    rate_hz = (stub.callback_count() - n0) / (time.perf_counter() - t0)
    status = device.status()
    print(
        f"servo callback rate {rate_hz:.1f} Hz, mean {status.servo_rate_hz:.1f} Hz, "
        f"max gap {1000 * status.max_servo_gap_s:.2f} ms"
    )
    # about 1 kHz; the floor is low because a loaded 2-core machine starves the servo thread
    assert 500 < rate_hz < 1010
    assert 500 < status.servo_rate_hz < 1010


# ---- forces -------------------------------------------------------------------------------------
def test_commanded_force_reaches_the_motors(open_device, stub):
    device = open_device()
    hold(device, [0.3, -0.2, 0.1], 0.1)
    np.testing.assert_allclose(stub.last_force(), [0.3, -0.2, 0.1], atol=1e-12)
    device.zero_force()
    time.sleep(0.05)
    np.testing.assert_array_equal(stub.last_force(), 0.0)


@pytest.mark.parametrize(
    "setpoint, expected",
    [
        ([100.0, 0.0, 0.0], [LIMIT_N, 0.0, 0.0]),
        ([0.0, -30.0, 40.0], [0.0, -0.6 * LIMIT_N, 0.8 * LIMIT_N]),
        ([np.inf, 0.0, 0.0], [0.0, 0.0, 0.0]),
        ([np.nan, 0.1, 0.1], [0.0, 0.0, 0.0]),
        ([-np.inf, np.nan, 1.0], [0.0, 0.0, 0.0]),
    ],
)
def test_magnitude_clamp_whatever_the_setpoint(open_device, stub, setpoint, expected):
    device = open_device()
    hold(device, setpoint, 0.08)
    np.testing.assert_allclose(stub.last_force(), expected, atol=1e-9)
    assert stub.max_force_seen() <= LIMIT_N + 1e-12  # never above it, at any tick


def test_servo_clamps_even_a_setpoint_that_bypassed_command_force(open_device, stub):
    # The servo layer must hold on its own: plant raw setpoints behind command_force's back.
    device = open_device()
    for raw in ([100.0, 100.0, 100.0], [np.nan, 0.0, 0.0], [1e300, 0.0, 0.0]):
        end = time.perf_counter() + 0.06
        while time.perf_counter() < end:
            device._safety.set_setpoint(*raw, time.perf_counter())
            time.sleep(0.005)
        magnitude = np.linalg.norm(stub.last_force())
        assert magnitude <= LIMIT_N + 1e-12
        assert magnitude == pytest.approx(0.0 if np.isnan(raw[0]) else LIMIT_N)
    assert stub.max_force_seen() <= LIMIT_N + 1e-12


def test_configured_limit_below_the_device_wins(open_device, stub):
    device = open_device(max_force_n=0.5)
    assert device.force_limit_n == 0.5
    hold(device, [0.0, 0.0, 10.0], 0.08)
    np.testing.assert_allclose(stub.last_force(), [0.0, 0.0, 0.5], atol=1e-12)
    assert stub.max_force_seen() <= 0.5 + 1e-12


def test_configured_limit_above_the_device_is_capped(open_device, stub):
    device = open_device(max_force_n=5.0)
    assert device.force_limit_n == pytest.approx(LIMIT_N)
    hold(device, [5.0, 0.0, 0.0], 0.08)
    assert stub.max_force_seen() <= LIMIT_N + 1e-12


def test_rate_limit_on_force_changes(open_device, stub):
    rate_n_s = 10.0
    device = open_device(max_force_rate_n_s=rate_n_s)
    t_start = time.perf_counter()
    hold(device, [0.8, 0.0, 0.0], 0.2)
    log = force_log(stub)
    log = log[log[:, 0] >= t_start - 0.002]
    t, f = log[:, 0], log[:, 1:]
    assert np.allclose(f[-1], [0.8, 0.0, 0.0])
    # per tick: never more than the rate times the longest tick the servo credits (10 ms)
    assert np.max(np.linalg.norm(np.diff(f, axis=0), axis=1)) <= rate_n_s * 0.01 + 1e-12
    # over 10-tick windows: the slope stays at the rate (2 ms slack for clock skew)
    span = t[10:] - t[:-10]
    change = np.linalg.norm(f[10:] - f[:-10], axis=1)
    assert np.all(change <= rate_n_s * (span + 0.002))
    # and it takes the 80 ms that 0.8 N at 10 N/s needs
    rising = t[(np.linalg.norm(f, axis=1) > 0.0) & (f[:, 0] < 0.8 - 1e-9)]
    rise_s = rising[-1] - rising[0]
    print(f"0 -> 0.8 N at {rate_n_s} N/s took {1000 * rise_s:.1f} ms")
    # ideal 80 ms; the first logged nonzero sample already carries one tick of rise, which is longer
    # when that tick is late under load, hence the 60 ms floor (without the limit it takes ~1 ms)
    assert 0.06 <= rise_s <= 0.15


# ---- watchdog -----------------------------------------------------------------------------------
def test_watchdog_ramps_to_zero_and_stays_off_until_rearm(open_device, stub):
    cfg = TouchConfig()
    device = open_device()
    t_last = hold(device, [0.8, 0.0, 0.0], 0.2)  # then the control loop "stalls"
    time.sleep(0.2)
    log = force_log(stub)
    after = log[log[:, 0] > t_last]
    magnitude = np.linalg.norm(after[:, 1:], axis=1)
    # untouched until the setpoint is 50 ms old
    early = after[:, 0] < t_last + cfg.watchdog_timeout_s - 0.002
    assert np.allclose(magnitude[early], 0.8)
    first_zero = after[np.argmax(magnitude == 0.0), 0]
    latency_s = first_zero - t_last
    one_ramp_s = 0.8 / max(cfg.max_force_rate_n_s, LIMIT_N / cfg.watchdog_ramp_s)
    print(
        f"watchdog: force zero {1000 * latency_s:.1f} ms after the last setpoint "
        f"(timeout {1000 * cfg.watchdog_timeout_s:.0f} ms + ramp {1000 * one_ramp_s:.1f} ms)"
    )
    assert cfg.watchdog_timeout_s <= latency_s <= cfg.watchdog_timeout_s + one_ramp_s + 0.015
    assert np.all(magnitude[after[:, 0] >= first_zero] == 0.0)  # and stays there

    with pytest.raises(WatchdogTripped, match="rearm"):
        device.command_force(np.array([0.5, 0.0, 0.0]))
    with pytest.raises(WatchdogTripped):
        device.read()
    device._safety.set_setpoint(0.5, 0.0, 0.0, time.perf_counter())  # even a fresh raw setpoint
    time.sleep(0.05)
    np.testing.assert_array_equal(stub.last_force(), 0.0)
    assert device.status().watchdog_tripped

    device.rearm()
    hold(device, [0.0, 0.4, 0.0], 0.08)
    np.testing.assert_allclose(stub.last_force(), [0.0, 0.4, 0.0], atol=1e-12)
    assert not device.status().watchdog_tripped


def test_zero_force_leaves_nothing_to_watch(open_device, stub):
    device = open_device()
    hold(device, [0.5, 0.0, 0.0], 0.05)
    device.zero_force()
    time.sleep(0.2)  # long past the watchdog timeout
    device.read()  # no WatchdogTripped
    np.testing.assert_array_equal(stub.last_force(), 0.0)
    hold(device, [0.2, 0.0, 0.0], 0.05)
    np.testing.assert_allclose(stub.last_force(), [0.2, 0.0, 0.0], atol=1e-12)


# ---- faults -------------------------------------------------------------------------------------
def test_injected_hd_error_becomes_a_clear_exception(open_device, stub):
    device = open_device()
    hold(device, [0.5, 0.0, 0.0], 0.05)
    stub.set_error(HD_COMM_ERROR, 42)
    time.sleep(0.02)
    with pytest.raises(HDError) as info:
        device.read()
    err = info.value
    assert isinstance(err, RigFault)
    assert (err.code, err.internal_code) == (HD_COMM_ERROR, 42)
    message = str(err)
    assert "Communication error with the device" in message  # hdGetErrorString's text
    assert "HD_COMM_ERROR" in message and "cable" in message
    with pytest.raises(HDError):
        device.command_force(np.zeros(3))
    with pytest.raises(HDError):
        device.rearm()  # a device error needs a reopen, not a rearm
    assert stub.state()["force_output"] == 0
    np.testing.assert_array_equal(stub.last_force(), 0.0)
    assert device.status().fault is not None
    device.close()  # still closes cleanly
    assert stub.state()["initialized"] == 0


def test_init_error_is_reported_and_leaves_nothing_open(stub_path, stub):
    stub.fail_next_init(HD_DEVICE_FAULT)
    with pytest.raises(HDError, match="hdInitDevice.*Device fault.*HD_DEVICE_FAULT"):
        TouchDevice(library=stub_path)
    assert stub.state() == {"initialized": 0, "force_output": 0, "scheduler_running": 0, "callbacks_scheduled": 0}


def test_second_open_names_the_holder(open_device, stub_path):
    open_device()
    with pytest.raises(HDError) as info:
        TouchDevice(library=stub_path)
    assert info.value.code == HD_DEVICE_ALREADY_INITIATED
    assert "close it first" in str(info.value)


def test_estop_button_cuts_force_and_needs_release_and_rearm(open_device, stub):
    device = open_device()
    hold(device, [0.8, 0.0, 0.0], 0.05)
    t_press = time.perf_counter()
    stub.set_buttons(1)
    time.sleep(0.02)
    log = force_log(stub)
    magnitude = np.linalg.norm(log[log[:, 0] > t_press - 0.002, 1:], axis=1)
    assert magnitude[-1] == 0.0
    # at once, no ramp: from 0.8 N straight to zero in one tick
    assert np.all(np.isclose(magnitude, 0.8) | (magnitude == 0.0))
    assert np.all(np.diff((magnitude == 0.0).astype(int)) >= 0)
    with pytest.raises(EStopPressed, match="release"):
        device.read()
    with pytest.raises(EStopPressed):
        device.command_force(np.array([0.1, 0.0, 0.0]))
    with pytest.raises(EStopPressed, match="held"):
        device.rearm()
    stub.set_buttons(0)
    time.sleep(0.01)
    with pytest.raises(EStopPressed):  # released, but latched until rearm
        device.read()
    device.rearm()
    hold(device, [0.1, 0.0, 0.0], 0.05)
    np.testing.assert_allclose(stub.last_force(), [0.1, 0.0, 0.0], atol=1e-12)


def test_estop_can_be_disabled(open_device, stub):
    device = open_device(estop_button_mask=0)
    stub.set_buttons(1)
    hold(device, [0.1, 0.0, 0.0], 0.05)
    assert device.read().buttons == 1
    np.testing.assert_allclose(stub.last_force(), [0.1, 0.0, 0.0], atol=1e-12)


def test_stalled_servo_loop_is_detected(open_device, stub):
    device = open_device()
    stub.stall_servo(0.3)
    time.sleep(0.15)
    with pytest.raises(ServoStalled, match="no HD servo tick"):
        device.read()
    time.sleep(0.25)
    device.read()  # the loop is back


# ---- closing ------------------------------------------------------------------------------------
def test_close_releases_everything_and_is_idempotent(stub_path, stub):
    device = TouchDevice(library=stub_path)
    hold(device, [0.5, 0.0, 0.0], 0.05)
    device.close()
    assert stub.state() == {"initialized": 0, "force_output": 0, "scheduler_running": 0, "callbacks_scheduled": 0}
    np.testing.assert_array_equal(stub.last_force(), 0.0)
    device.close()
    device.zero_force()  # never raises
    with pytest.raises(RigFault, match="closed"):
        device.read()
    with pytest.raises(RigFault, match="closed"):
        device.command_force(np.zeros(3))
    with TouchDevice(library=stub_path) as again:  # the device can be opened again
        again.read()


def test_wrong_shape_is_a_value_error(open_device):
    device = open_device()
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        device.command_force(np.zeros(2))


def test_a_warm_motors_warning_is_logged_and_the_servo_carries_on(open_device, stub):
    assert is_warning(HD_WARM_MOTORS) and not is_warning(HD_COMM_ERROR)
    device = open_device()
    hold(device, [0.5, 0.0, 0.0], 0.05)
    stub.set_error(HD_WARM_MOTORS, 7)
    stub.set_error(HD_WARM_MOTORS, 7)
    hold(device, [0.4, 0.0, 0.0], 0.1)  # commanding goes on: no fault raised
    assert device.warnings() == {"HD_WARM_MOTORS": 2}
    assert device.status().fault is None
    assert stub.state()["force_output"] == 1
    np.testing.assert_allclose(stub.last_force(), [0.4, 0.0, 0.0], atol=1e-9)
    reading = device.read()
    np.testing.assert_allclose(reading.force_n, [0.4, 0.0, 0.0], atol=1e-9)  # what was rendered
    # a fault behind a warning is still a fault: force off, raised
    stub.set_error(HD_COMM_ERROR, 1)
    time.sleep(0.02)
    with pytest.raises(HDError, match="HD_COMM_ERROR"):
        device.read()
    assert stub.state()["force_output"] == 0
