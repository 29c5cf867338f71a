"""A stand-in libHD.so (hd_stub.c) for running rig.touch without a Touch: build it, drive it.

`build_stub(dir)` compiles hd_stub.c with the system C compiler; `StubControl` wraps the stub's
test-only functions (read back rendered forces, inject HD errors, press buttons, stall the servo).
The stub implements OpenHaptics' signatures and constants, a 1 kHz servo thread, a stylus on a
known path and nominal limits of 3.3 N / 0.88 N; see the header of hd_stub.c.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np

STUB_SOURCE = Path(__file__).with_name("hd_stub.c")


def find_c_compiler() -> str | None:
    """The C compiler to use: $CC if set, else cc, gcc or clang on PATH; None if there is none."""
    for candidate in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if candidate and shutil.which(candidate):
            return candidate
    return None


def build_stub(out_dir: str | os.PathLike[str], compiler: str | None = None) -> Path:
    """Compile hd_stub.c into `out_dir`/libHD.so and return its path.

    Raises RuntimeError if no C compiler is found or the compilation fails.
    """
    cc = compiler or find_c_compiler()
    if cc is None:
        raise RuntimeError("no C compiler found to build the libHD stub: install gcc (apt-get install gcc) or set CC.")
    out = Path(out_dir) / "libHD.so"
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = [cc, "-O2", "-shared", "-fPIC", "-pthread", "-o", str(out), str(STUB_SOURCE), "-lm"]
    result = subprocess.run(cmd, capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(f"building the libHD stub failed ({' '.join(cmd)}):\n{result.stderr}")
    return out


class StubControl:
    """The stub's test-only functions, on a stub libHD.so built by `build_stub`.

    Loading the same path as the TouchDevice shares the one loaded library (and its state).
    Times are CLOCK_MONOTONIC seconds, the clock of time.perf_counter() on Linux.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = os.fspath(path)
        lib = ctypes.CDLL(self.path)
        d, i = ctypes.c_double, ctypes.c_int
        dp, ip = ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_int)
        signatures = {
            "stub_reset": (i, []),
            "stub_now": (d, []),
            "stub_get_last_force": (None, [dp]),
            "stub_max_force_seen": (d, []),
            "stub_force_log": (i, [dp, i]),
            "stub_set_error": (None, [ctypes.c_uint, i]),
            "stub_fail_next_init": (None, [ctypes.c_uint]),
            "stub_set_buttons": (None, [i]),
            "stub_stall_servo": (None, [d]),
            "stub_position_at": (None, [d, dp]),
            "stub_velocity_at": (None, [d, dp]),
            "stub_tick_count": (ctypes.c_long, []),
            "stub_callback_count": (ctypes.c_long, []),
            "stub_state": (None, [ip]),
        }
        for name, (restype, argtypes) in signatures.items():
            fn = getattr(lib, name)
            fn.restype, fn.argtypes = restype, argtypes
        self._lib = lib

    def reset(self) -> None:
        """Forget errors, log, counters and buttons. Raises RuntimeError if the device is open."""
        if self._lib.stub_reset() != 0:
            raise RuntimeError("stub_reset: the stub device is still open; close the TouchDevice first")

    def now(self) -> float:
        """The stub's clock, s."""
        return self._lib.stub_now()

    def last_force(self) -> np.ndarray:
        """The force (N) the simulated motors rendered at the last servo tick."""
        out = (ctypes.c_double * 3)()
        self._lib.stub_get_last_force(out)
        return np.array(out)

    def max_force_seen(self) -> float:
        """The largest force magnitude (N) rendered since reset; NaN if a NaN got through."""
        return self._lib.stub_max_force_seen()

    def force_log(self, max_entries: int = 16384) -> np.ndarray:
        """Rendered forces, one row per servo tick, oldest first: (time_s, fx_n, fy_n, fz_n)."""
        out = (ctypes.c_double * (4 * max_entries))()
        n = self._lib.stub_force_log(out, max_entries)
        return np.array(out[: 4 * n]).reshape(n, 4)

    def set_error(self, code: int, internal: int = 0) -> None:
        """Report an HD error: the next hdGetError (on any thread) returns it."""
        self._lib.stub_set_error(code, internal)

    def fail_next_init(self, code: int) -> None:
        """Make the next hdInitDevice fail with this HD error code."""
        self._lib.stub_fail_next_init(code)

    def set_buttons(self, buttons: int) -> None:
        """Press (bit set) or release the stylus buttons."""
        self._lib.stub_set_buttons(buttons)

    def stall_servo(self, seconds: float) -> None:
        """Hang the servo thread once for `seconds`."""
        self._lib.stub_stall_servo(seconds)

    def position_at(self, time_s: float) -> np.ndarray:
        """The stylus path's position (mm) at `time_s` on the stub's clock."""
        out = (ctypes.c_double * 3)()
        self._lib.stub_position_at(time_s, out)
        return np.array(out)

    def velocity_at(self, time_s: float) -> np.ndarray:
        """The stylus path's velocity (mm/s) at `time_s` on the stub's clock."""
        out = (ctypes.c_double * 3)()
        self._lib.stub_velocity_at(time_s, out)
        return np.array(out)

    def tick_count(self) -> int:
        """Servo ticks since reset."""
        return self._lib.stub_tick_count()

    def callback_count(self) -> int:
        """Scheduled-callback calls since reset."""
        return self._lib.stub_callback_count()

    def state(self) -> dict[str, int]:
        """Device flags: initialized, force_output, scheduler_running, callbacks_scheduled."""
        out = (ctypes.c_int * 4)()
        self._lib.stub_state(out)
        names = ("initialized", "force_output", "scheduler_running", "callbacks_scheduled")
        return dict(zip(names, out))
