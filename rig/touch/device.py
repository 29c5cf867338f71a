"""`TouchDevice`: the 3D Systems Touch as the master side, driven through OpenHaptics' HD API.

A 1 kHz servo callback on the HD scheduler thread reads the stylus and renders the force; the
safety layer (`rig.touch.servo`) runs inside that callback, so the limits hold even when the
control loop stalls. The rig's clock is `time.perf_counter()` (CLOCK_MONOTONIC on Linux).
"""

from __future__ import annotations

import atexit
import ctypes
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from tahsc.rig.interface import ForceLimits, MasterReading, RigFault, safe_force
from tahsc.rig.touch.config import TouchConfig
from tahsc.rig.touch.errors import EStopPressed, HDError, ServoStalled, WatchdogTripped
from tahsc.rig.touch.hd_api import (
    HD_CALLBACK_CONTINUE,
    HD_CALLBACK_DONE,
    HD_CURRENT_BUTTONS,
    HD_CURRENT_FORCE,
    HD_CURRENT_POSITION,
    HD_CURRENT_VELOCITY,
    HD_DEFAULT_SCHEDULER_PRIORITY,
    HD_FORCE_OUTPUT,
    HD_INVALID_HANDLE,
    HD_MAX_WORKSPACE_DIMENSIONS,
    HD_NOMINAL_MAX_CONTINUOUS_FORCE,
    HD_NOMINAL_MAX_FORCE,
    HD_SUCCESS,
    HD_USABLE_WORKSPACE_DIMENSIONS,
    HD_WARNINGS,
    HDErrorInfo,
    HDLibrary,
    HDSchedulerCallback,
    error_name,
)
from tahsc.rig.touch.servo import ServoSafety


@dataclass(frozen=True)
class WorkspaceBox:
    """An axis-aligned box in the device's base frame, mm."""

    min_mm: np.ndarray
    """Lower corner (x, y, z), shape (3,)."""
    max_mm: np.ndarray
    """Upper corner (x, y, z), shape (3,)."""


@dataclass(frozen=True)
class TouchStatus:
    """Diagnostics of the servo loop and the safety layer (never raises; for logs and the UI)."""

    servo_ticks: int
    """Servo callbacks run since the device was opened."""
    servo_rate_hz: float
    """Mean servo callback rate since opening, Hz (1000 nominal)."""
    max_servo_gap_s: float
    """Longest time between two servo callbacks, s."""
    output_force_n: np.ndarray
    """Force the last tick rendered, N, shape (3,)."""
    force_limit_n: float
    """Magnitude limit the servo enforces, N."""
    watchdog_tripped: bool
    estop_latched: bool
    buttons: int
    """Stylus buttons at the last tick."""
    fault: str | None
    """Description of an HD error or callback failure that stopped the servo callback."""


class TouchDevice:
    """The Touch haptic device as `rig.interface.MasterSide`.

    Opening it (the constructor) loads libHD (`library`, else $TAHSC_LIBHD, else
    find_library("HD")), initialises the device, reads its nominal limits and workspace, enables
    force output and starts a 1 kHz servo callback. Use as a context manager or call `close()`.

    Faults are latched and raised by `read()` and `command_force()`: `EStopPressed` (stylus e-stop
    button), `WatchdogTripped` (setpoint went stale), `HDError` (OpenHaptics error, with its
    hdGetErrorString text), `ServoStalled` (no servo tick for `servo_timeout_s`). All are
    `RigFault`. After an e-stop or a watchdog trip the force stays off until `rearm()`; after an
    HDError the device must be closed and reopened. `zero_force()` and `close()` never raise for
    a latched fault.

    Attributes: `limits` (the device's nominal ForceLimits, N), `force_limit_n` (what the servo
    enforces: min(config.max_force_n, nominal continuous)), `usable_workspace` and
    `max_workspace` (WorkspaceBox, mm), `config`.
    """

    limits: ForceLimits

    def __init__(
        self,
        config: TouchConfig | None = None,
        library: str | os.PathLike[str] | None = None,
        *,
        hd: HDLibrary | None = None,
    ) -> None:
        """`config` driver settings (TouchConfig defaults if None); `library` path of libHD.so
        (else $TAHSC_LIBHD, else the system's); `hd` an already loaded HDLibrary (overrides
        `library`)."""
        self.config = config if config is not None else TouchConfig()
        self._hd = hd if hd is not None else HDLibrary.load(library)
        self._handle = HD_INVALID_HANDLE
        self._sched_handle: int | None = None
        self._callback: object | None = None  # the CFUNCTYPE: must outlive the schedule
        self._scheduler_started = False
        self._closed = False
        self._closing = False
        # the servo's newest sample: position x, y, z (mm), velocity x, y, z (mm/s), buttons,
        # time (s, perf_counter), rendered force x, y, z (N)
        self._latest: tuple[float, float, float, float, float, float, int, float, float, float, float] | None = None
        self._servo_error: tuple[int, int, int] | None = None
        self._warnings: dict[int, int] = {}  # HD warning code -> times seen (servo thread)
        self._servo_exception: BaseException | None = None
        # ctypes buffers reused by every servo tick
        self._pos = (ctypes.c_double * 3)()
        self._vel = (ctypes.c_double * 3)()
        self._force = (ctypes.c_double * 3)()
        self._btn = ctypes.c_int(0)
        self._btn_ref = ctypes.byref(self._btn)
        try:
            self._open()
        except BaseException:
            self._shutdown(raise_errors=False)
            raise
        atexit.register(self.close)

    # ---- opening ---------------------------------------------------------------------------
    def _open(self) -> None:
        hd = self._hd
        name = None if self.config.device_name is None else self.config.device_name.encode()
        handle = hd.hdInitDevice(name)
        hd.check("hdInitDevice (opening the Touch)")
        if handle == HD_INVALID_HANDLE:
            raise RigFault(
                "hdInitDevice returned HD_INVALID_HANDLE without an HD error: check that the "
                "Touch is connected and configured (Touch_Setup), then retry."
            )
        self._handle = handle

        peak_n = self._get_doubles(HD_NOMINAL_MAX_FORCE, 1, "HD_NOMINAL_MAX_FORCE")[0]
        continuous_n = self._get_doubles(HD_NOMINAL_MAX_CONTINUOUS_FORCE, 1, "HD_NOMINAL_MAX_CONTINUOUS_FORCE")[0]
        plausible = math.isfinite(peak_n) and math.isfinite(continuous_n)
        if not (plausible and 0 < continuous_n <= peak_n):
            raise RigFault(
                f"the device reports implausible force limits (peak {peak_n} N, continuous "
                f"{continuous_n} N): check the device model and calibration in Touch_Setup."
            )
        self.limits = ForceLimits(max_force_n=peak_n, max_continuous_force_n=continuous_n)
        self.usable_workspace = self._workspace(HD_USABLE_WORKSPACE_DIMENSIONS, "HD_USABLE_WORKSPACE_DIMENSIONS")
        self.max_workspace = self._workspace(HD_MAX_WORKSPACE_DIMENSIONS, "HD_MAX_WORKSPACE_DIMENSIONS")
        self._safety = ServoSafety.from_config(self.config, continuous_n)
        self.force_limit_n = self._safety.limit_n

        hd.hdEnable(HD_FORCE_OUTPUT)
        hd.check("hdEnable(HD_FORCE_OUTPUT)")
        self._callback = HDSchedulerCallback(self._servo_callback)
        self._sched_handle = hd.hdScheduleAsynchronous(self._callback, None, HD_DEFAULT_SCHEDULER_PRIORITY)
        hd.check("hdScheduleAsynchronous (the servo callback)")
        hd.hdStartScheduler()
        self._scheduler_started = True
        hd.check("hdStartScheduler")

        deadline = time.perf_counter() + self.config.start_timeout_s
        while self._latest is None:
            self._raise_servo_fault()
            if time.perf_counter() > deadline:
                raise ServoStalled(
                    f"the HD servo loop did not run the Touch callback within "
                    f"{self.config.start_timeout_s} s of hdStartScheduler: check the device with "
                    "Touch_Diagnostic, or raise TouchConfig.start_timeout_s."
                )
            time.sleep(0.001)

    def _get_doubles(self, pname: int, n: int, what: str) -> list[float]:
        buf = (ctypes.c_double * n)(*([math.nan] * n))
        self._hd.hdGetDoublev(pname, buf)
        self._hd.check(f"hdGetDoublev({what})")
        return list(buf)

    def _workspace(self, pname: int, what: str) -> WorkspaceBox:
        v = self._get_doubles(pname, 6, what)  # min x, y, z, max x, y, z
        return WorkspaceBox(min_mm=np.array(v[:3]), max_mm=np.array(v[3:]))

    # ---- the servo callback (HD servo thread, 1 kHz, holds the GIL: keep it small) ----------
    def _servo_callback(self, _user_data: int | None) -> int:
        fn = self._hd.servo
        handle = self._handle
        try:
            fn.hdBeginFrame(handle)
            now = time.perf_counter()
            fn.hdGetDoublev(HD_CURRENT_POSITION, self._pos)
            fn.hdGetDoublev(HD_CURRENT_VELOCITY, self._vel)
            fn.hdGetIntegerv(HD_CURRENT_BUTTONS, self._btn_ref)
            buttons = self._btn.value
            fx, fy, fz = (0.0, 0.0, 0.0) if self._closing else self._safety.step(now, buttons)
            force = self._force
            force[0] = fx
            force[1] = fy
            force[2] = fz
            fn.hdSetDoublev(HD_CURRENT_FORCE, force)
            fn.hdEndFrame(handle)
            for _ in range(8):  # the pending errors, most recent first
                err: HDErrorInfo = fn.hdGetError()
                if err.errorCode == HD_SUCCESS:
                    break
                if err.errorCode in HD_WARNINGS:  # the device protects itself: log, go on
                    self._warnings[err.errorCode] = self._warnings.get(err.errorCode, 0) + 1
                    continue
                self._servo_error = (err.errorCode, err.internalErrorCode, err.hHD)
                fn.hdDisable(HD_FORCE_OUTPUT)
                return HD_CALLBACK_DONE
            p, v = self._pos, self._vel
            self._latest = (p[0], p[1], p[2], v[0], v[1], v[2], buttons, now, fx, fy, fz)
            return HD_CALLBACK_CONTINUE
        except BaseException as exc:  # noqa: BLE001 - nothing may escape into C
            self._servo_exception = exc
            try:
                fn.hdDisable(HD_FORCE_OUTPUT)
            except BaseException:  # noqa: BLE001
                pass
            return HD_CALLBACK_DONE

    # ---- faults ----------------------------------------------------------------------------
    def _raise_servo_fault(self) -> None:
        """Raise what stopped the servo callback, if anything did."""
        if self._servo_error is not None:
            code, internal, handle = self._servo_error
            info = HDErrorInfo(code, internal, handle)
            raise self._hd.make_error("the servo callback (force output is now disabled)", info)
        if self._servo_exception is not None:
            raise RigFault(
                f"the Touch servo callback failed ({self._servo_exception!r}) and force output "
                "was disabled: close and reopen the device."
            ) from self._servo_exception

    def _check_running(self) -> None:
        if self._closed:
            raise RigFault("the Touch device is closed: open a new TouchDevice.")
        self._raise_servo_fault()
        if self._safety.estop:
            raise EStopPressed(
                "e-stop: a stylus e-stop button was pressed, force is off; release it and call rearm() to continue."
            )
        if self._safety.tripped:
            raise WatchdogTripped(
                f"force watchdog: the setpoint was not refreshed for more than "
                f"{1000 * self.config.watchdog_timeout_s:.0f} ms, so the force was ramped to zero "
                "and stays off; call rearm() once the control loop runs again."
            )
        latest = self._latest
        age_s = math.inf if latest is None else time.perf_counter() - latest[7]
        if age_s > self.config.servo_timeout_s:
            raise ServoStalled(
                f"no HD servo tick for {1000 * age_s:.0f} ms (limit "
                f"{1000 * self.config.servo_timeout_s:.0f} ms): the OpenHaptics scheduler stalled; "
                "check the device (Touch_Diagnostic) and restart the rig."
            )

    def warnings(self) -> dict[str, int]:
        """The HD warnings the servo callback logged since opening (it carried on after them):
        name -> times seen, e.g. {"HD_WARM_MOTORS": 3}. See `rig.touch.hd_api.HD_WARNINGS`."""
        return {error_name(code): n for code, n in sorted(dict(self._warnings).items())}

    # ---- MasterSide ------------------------------------------------------------------------
    def read(self) -> MasterReading:
        """The latest servo sample: tip position (mm), velocity (mm/s), buttons, time (s, on
        perf_counter). Raises a RigFault subclass on a latched fault (see the class docstring)."""
        self._check_running()
        latest = self._latest
        assert latest is not None  # _check_running saw a recent one
        position = np.array(latest[0:3])
        velocity = np.array(latest[3:6])
        if not (np.all(np.isfinite(position)) and np.all(np.isfinite(velocity))):
            raise RigFault(
                f"the Touch returned a non-finite reading (position {position} mm, velocity "
                f"{velocity} mm/s): re-calibrate the device (inkwell) and restart the rig."
            )
        return MasterReading(
            position_mm=position,
            velocity_mm_s=velocity,
            time_s=latest[7],
            buttons=latest[6],
            force_n=np.array(latest[8:11]),
        )

    def command_force(self, force_n: np.ndarray) -> None:
        """Set the assistive force f_H (N, shape (3,)), timestamped for the watchdog. Its magnitude
        is limited to `force_limit_n` (non-finite -> zero) here and again in the servo. Raises a
        RigFault subclass on a latched fault, ValueError on a wrong shape."""
        f = np.asarray(force_n, dtype=np.float64).reshape(-1)
        if f.shape != (3,):
            raise ValueError(f"command_force needs a force of shape (3,) in N, got shape {f.shape}")
        self._check_running()
        f = safe_force(f, self.force_limit_n)
        self._safety.set_setpoint(f[0], f[1], f[2], time.perf_counter())

    def zero_force(self) -> None:
        """Command zero force (reached at the rate limit); the watchdog stops watching. Never
        raises."""
        if not self._closed:
            self._safety.clear_setpoint(time.perf_counter())

    def rearm(self) -> None:
        """Clear a watchdog trip or an e-stop so forces can be commanded again, from zero.

        Raises EStopPressed if an e-stop button is still held, HDError if an HD error stopped the
        servo (close and reopen instead), RigFault if closed.
        """
        if self._closed:
            raise RigFault("the Touch device is closed: open a new TouchDevice.")
        self._raise_servo_fault()
        latest = self._latest
        if latest is not None and latest[6] & self.config.estop_button_mask:
            raise EStopPressed("cannot rearm while the e-stop button is held: release it first.")
        self._safety.rearm(time.perf_counter())

    def status(self) -> TouchStatus:
        """Servo and safety diagnostics; never raises."""
        s = self._safety if hasattr(self, "_safety") else None
        latest = self._latest
        ticks = s.ticks if s else 0
        rate = 0.0
        if s and s.first_tick_s is not None and latest is not None and ticks > 1:
            span = latest[7] - s.first_tick_s
            rate = (ticks - 1) / span if span > 0 else 0.0
        fault = None
        try:
            self._raise_servo_fault()
        except RigFault as exc:
            fault = str(exc)
        return TouchStatus(
            servo_ticks=ticks,
            servo_rate_hz=rate,
            max_servo_gap_s=s.max_gap_s if s else 0.0,
            output_force_n=np.array(s.output if s else (0.0, 0.0, 0.0)),
            force_limit_n=s.limit_n if s else 0.0,
            watchdog_tripped=bool(s and s.tripped),
            estop_latched=bool(s and s.estop),
            buttons=latest[6] if latest else 0,
            fault=fault,
        )

    # ---- closing ---------------------------------------------------------------------------
    def close(self) -> None:
        """Cut the force (no ramp), stop the servo loop and release the device. Idempotent.

        Raises HDError if OpenHaptics reports an error while shutting down (all steps are still
        attempted)."""
        if self._closed:
            return
        atexit.unregister(self.close)
        self._shutdown(raise_errors=True)

    def _shutdown(self, raise_errors: bool) -> None:
        self._closed = True
        hd = self._hd
        if self._scheduler_started and self._servo_error is None and self._servo_exception is None:
            self._closing = True  # the callback renders zero from its next tick
            ticks = self._safety.ticks
            deadline = time.perf_counter() + 0.02
            while self._safety.ticks < ticks + 2 and time.perf_counter() < deadline:
                time.sleep(0.001)
        failures: list[HDError] = []

        def step(operation: str, call: Callable[[], None]) -> None:
            call()
            errors = hd.pop_errors()
            if errors:
                failures.append(hd.make_error(operation, errors[0], more=len(errors) - 1))

        if self._scheduler_started:
            step("hdStopScheduler", hd.hdStopScheduler)
            self._scheduler_started = False
        if self._sched_handle is not None:
            handle = self._sched_handle
            step("hdUnschedule (the servo callback)", lambda: hd.hdUnschedule(handle))
            self._sched_handle = None
        self._callback = None  # safe now: the scheduler will not call it again
        if self._handle != HD_INVALID_HANDLE:
            device = self._handle
            step("hdDisableDevice", lambda: hd.hdDisableDevice(device))
            self._handle = HD_INVALID_HANDLE
        if failures and raise_errors:
            raise failures[0]

    def __enter__(self) -> TouchDevice:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        limit = getattr(self, "force_limit_n", None)
        return f"TouchDevice({state}, library={self._hd.path!r}, force_limit_n={limit})"
