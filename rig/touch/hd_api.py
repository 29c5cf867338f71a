"""ctypes binding to the OpenHaptics HD API (libHD.so): constants, signatures, error checking.

Constant values and C signatures are OpenHaptics 3.x's own (HD/hdDefines.h, HD/hdDevice.h,
HD/hdScheduler.h). Nothing here loads a library at import time: `HDLibrary.load()` does, on demand.
"""

from __future__ import annotations

import ctypes
import ctypes.util  # find_library runs ldconfig when called, not on import
import os
from collections.abc import Callable

from tahsc.rig.touch.errors import HDError, TouchUnavailable

# ---- HD/hdDefines.h ----
HD_SUCCESS = 0x0000
HD_INVALID_ENUM = 0x0100
HD_INVALID_VALUE = 0x0101
HD_INVALID_OPERATION = 0x0102
HD_INVALID_INPUT_TYPE = 0x0103
HD_BAD_HANDLE = 0x0104
HD_WARM_MOTORS = 0x0200
HD_EXCEEDED_MAX_FORCE = 0x0201
HD_EXCEEDED_MAX_FORCE_IMPULSE = 0x0202
HD_EXCEEDED_MAX_VELOCITY = 0x0203
HD_FORCE_ERROR = 0x0204
HD_DEVICE_FAULT = 0x0300
HD_DEVICE_ALREADY_INITIATED = 0x0301
HD_COMM_ERROR = 0x0302
HD_COMM_CONFIG_ERROR = 0x0303
HD_TIMER_ERROR = 0x0304
HD_ILLEGAL_BEGIN = 0x0400
HD_ILLEGAL_END = 0x0401
HD_FRAME_ERROR = 0x0402
HD_INVALID_PRIORITY = 0x0500
HD_SCHEDULER_FULL = 0x0501
HD_INVALID_LICENSE = 0x0600

HD_WARNINGS = frozenset({HD_WARM_MOTORS})
"""HD error codes the servo callback logs and carries on after (the device protects itself:
warm motors, it scales its forces down). Every other code is a fault: force output off, the
episode failed (docs/rig.md, the warning / fault table)."""


def is_warning(code: int) -> bool:
    """Whether an HD error code is a warning (see `HD_WARNINGS`), not a fault."""
    return int(code) in HD_WARNINGS


HD_CURRENT_BUTTONS = 0x2000
HD_CURRENT_POSITION = 0x2050
HD_CURRENT_VELOCITY = 0x2051
HD_MAX_WORKSPACE_DIMENSIONS = 0x2550
HD_USABLE_WORKSPACE_DIMENSIONS = 0x2551
HD_UPDATE_RATE = 0x2600
HD_NOMINAL_MAX_FORCE = 0x2603
HD_NOMINAL_MAX_CONTINUOUS_FORCE = 0x2604
HD_CURRENT_FORCE = 0x2700
HD_FORCE_OUTPUT = 0x4000

HD_DEVICE_BUTTON_1 = 1 << 0
HD_DEVICE_BUTTON_2 = 1 << 1
HD_INVALID_HANDLE = 0xFFFFFFFF
HD_DEFAULT_DEVICE = None  # NULL: the device configured as default in Touch_Setup

# ---- HD/hdScheduler.h ----
HD_CALLBACK_DONE = 0
HD_CALLBACK_CONTINUE = 1
HD_MAX_SCHEDULER_PRIORITY = 0xFFFF  # USHRT_MAX
HD_MIN_SCHEDULER_PRIORITY = 0
HD_DEFAULT_SCHEDULER_PRIORITY = (HD_MAX_SCHEDULER_PRIORITY + HD_MIN_SCHEDULER_PRIORITY) // 2

LIBHD_ENV = "TAHSC_LIBHD"
"""Environment variable naming the libHD.so to load (a full path)."""

_ERROR_NAMES = {
    globals()[name]: name
    for name in (
        "HD_SUCCESS",
        "HD_INVALID_ENUM",
        "HD_INVALID_VALUE",
        "HD_INVALID_OPERATION",
        "HD_INVALID_INPUT_TYPE",
        "HD_BAD_HANDLE",
        "HD_WARM_MOTORS",
        "HD_EXCEEDED_MAX_FORCE",
        "HD_EXCEEDED_MAX_FORCE_IMPULSE",
        "HD_EXCEEDED_MAX_VELOCITY",
        "HD_FORCE_ERROR",
        "HD_DEVICE_FAULT",
        "HD_DEVICE_ALREADY_INITIATED",
        "HD_COMM_ERROR",
        "HD_COMM_CONFIG_ERROR",
        "HD_TIMER_ERROR",
        "HD_ILLEGAL_BEGIN",
        "HD_ILLEGAL_END",
        "HD_FRAME_ERROR",
        "HD_INVALID_PRIORITY",
        "HD_SCHEDULER_FULL",
        "HD_INVALID_LICENSE",
    )
}

_HINTS = {
    HD_COMM_ERROR: "Check the Touch's cable and power, and that Touch_Setup / Touch_Diagnostic "
    "sees the device, then restart the rig.",
    HD_COMM_CONFIG_ERROR: "Run Touch_Setup and pair the device (the config file is missing or "
    "wrong), then restart the rig.",
    HD_DEVICE_FAULT: "Power-cycle the Touch and re-calibrate it (inkwell), then restart the rig.",
    HD_DEVICE_ALREADY_INITIATED: "Another program (or another TouchDevice) holds the device: close it first.",
    HD_WARM_MOTORS: "The motors are hot: stop the session and let the device cool for a few minutes.",
    HD_EXCEEDED_MAX_FORCE: "The device cut its forces: lower TouchConfig.max_force_n and restart.",
    HD_EXCEEDED_MAX_FORCE_IMPULSE: "The device cut its forces: lower TouchConfig.max_force_rate_n_s and restart.",
    HD_EXCEEDED_MAX_VELOCITY: "The stylus moved too fast and the device cut its forces: restart the rig.",
    HD_INVALID_LICENSE: "OpenHaptics reports an invalid license: reinstall OpenHaptics.",
    HD_TIMER_ERROR: "The HD servo loop could not keep its timer: close other heavy programs and restart the rig.",
    HD_SCHEDULER_FULL: "Too many HD callbacks are scheduled: close other TouchDevice instances.",
}


def error_name(code: int) -> str:
    """The HD_ name of an error code, e.g. 0x0302 -> 'HD_COMM_ERROR'."""
    return _ERROR_NAMES.get(code, "unknown HD error")


class HDErrorInfo(ctypes.Structure):
    """hdDefines.h HDErrorInfo, returned by value from hdGetError."""

    _fields_ = [
        ("errorCode", ctypes.c_uint),  # HDerror
        ("internalErrorCode", ctypes.c_int),
        ("hHD", ctypes.c_uint),  # HHD
    ]


HDSchedulerCallback = ctypes.CFUNCTYPE(ctypes.c_uint, ctypes.c_void_p)
"""HDCallbackCode (HDCALLBACK *)(void *pUserData); HDCALLBACK is empty (cdecl) on Linux."""

_HHD = ctypes.c_uint
_HDenum = ctypes.c_uint
_DOUBLE_P = ctypes.POINTER(ctypes.c_double)
_INT_P = ctypes.POINTER(ctypes.c_int)

# name: (restype, argtypes); hdDevice.h and hdScheduler.h
_SIGNATURES: dict[str, tuple[object, list[object]]] = {
    "hdInitDevice": (_HHD, [ctypes.c_char_p]),
    "hdDisableDevice": (None, [_HHD]),
    "hdBeginFrame": (None, [_HHD]),
    "hdEndFrame": (None, [_HHD]),
    "hdGetError": (HDErrorInfo, []),
    "hdGetErrorString": (ctypes.c_char_p, [ctypes.c_uint]),
    "hdEnable": (None, [_HDenum]),
    "hdDisable": (None, [_HDenum]),
    "hdGetDoublev": (None, [_HDenum, _DOUBLE_P]),
    "hdGetIntegerv": (None, [_HDenum, _INT_P]),
    "hdSetDoublev": (None, [_HDenum, _DOUBLE_P]),
    "hdStartScheduler": (None, []),
    "hdStopScheduler": (None, []),
    "hdScheduleAsynchronous": (ctypes.c_ulong, [HDSchedulerCallback, ctypes.c_void_p, ctypes.c_ushort]),
    "hdUnschedule": (None, [ctypes.c_ulong]),
}

# Called on the servo thread inside the callback: bound through PyDLL so they keep the GIL (no
# hand-off to other Python threads in the middle of a servo tick).
_SERVO_FUNCTIONS = (
    "hdBeginFrame",
    "hdEndFrame",
    "hdGetDoublev",
    "hdGetIntegerv",
    "hdSetDoublev",
    "hdGetError",
    "hdDisable",
)


def find_hd_library(path: str | os.PathLike[str] | None = None) -> str:
    """Where libHD is: `path` if given, else $TAHSC_LIBHD, else ctypes.util.find_library("HD").

    Raises TouchUnavailable when none gives a library.
    """
    if path is not None:
        return os.fspath(path)
    env = os.environ.get(LIBHD_ENV)
    if env:
        return env
    found = ctypes.util.find_library("HD")
    if found:
        return found
    raise TouchUnavailable(
        "OpenHaptics HD library (libHD.so) not found: install OpenHaptics for Linux "
        f"(it puts libHD.so in /usr/lib), or set {LIBHD_ENV}=/path/to/libHD.so, or pass "
        "library=... to TouchDevice."
    )


_Doubles = ctypes.Array[ctypes.c_double]
"""A ctypes double buffer, `(ctypes.c_double * n)()`."""


class _Functions:
    """The functions called inside the servo callback, bound through PyDLL (`HDLibrary.servo`)."""

    hdBeginFrame: Callable[[int], None]
    hdEndFrame: Callable[[int], None]
    hdGetDoublev: Callable[[int, _Doubles], None]
    hdGetIntegerv: Callable[[int, object], None]
    """(pname, a pointer to a c_int: `ctypes.byref(c_int)`)"""
    hdSetDoublev: Callable[[int, _Doubles], None]
    hdGetError: Callable[[], HDErrorInfo]
    hdDisable: Callable[[int], None]


class HDLibrary:
    """The libHD functions the Touch driver uses, with OpenHaptics' C signatures.

    Attributes named like the C functions (`hd.hdInitDevice(None)`), declared below with the
    Python types ctypes converts their arguments from and results to (`_SIGNATURES`). Those in
    `servo` are the same functions bound so that they keep the GIL, for use inside the servo
    callback only.
    """

    hdInitDevice: Callable[[bytes | None], int]
    hdDisableDevice: Callable[[int], None]
    hdBeginFrame: Callable[[int], None]
    hdEndFrame: Callable[[int], None]
    hdGetError: Callable[[], HDErrorInfo]
    hdGetErrorString: Callable[[int], bytes | None]
    hdEnable: Callable[[int], None]
    hdDisable: Callable[[int], None]
    hdGetDoublev: Callable[[int, _Doubles], None]
    hdGetIntegerv: Callable[[int, object], None]
    hdSetDoublev: Callable[[int, _Doubles], None]
    hdStartScheduler: Callable[[], None]
    hdStopScheduler: Callable[[], None]
    hdScheduleAsynchronous: Callable[[object, int | None, int], int]
    """(an `HDSchedulerCallback`, user data, priority) -> the schedule's handle"""
    hdUnschedule: Callable[[int], None]

    def __init__(self, path: str) -> None:
        """Load libHD from `path` (a file path or a soname). Raises TouchUnavailable."""
        self.path = path
        try:
            cdll = ctypes.CDLL(path)
            pydll = ctypes.PyDLL(path)
        except OSError as exc:
            raise TouchUnavailable(
                f"cannot load the OpenHaptics HD library {path!r}: {exc}. Check the path (set "
                f"{LIBHD_ENV}) and that OpenHaptics' own dependencies (e.g. libPhantomIOLib42.so, "
                "libncurses) are installed."
            ) from exc
        self.servo = _Functions()
        for name, (restype, argtypes) in _SIGNATURES.items():
            setattr(self, name, _bind(cdll, name, restype, argtypes, path))
            if name in _SERVO_FUNCTIONS:
                setattr(self.servo, name, _bind(pydll, name, restype, argtypes, path))

    @classmethod
    def load(cls, path: str | os.PathLike[str] | None = None) -> HDLibrary:
        """Find (see `find_hd_library`) and load libHD."""
        return cls(find_hd_library(path))

    def error_text(self, code: int) -> str:
        """hdGetErrorString for `code`, as str."""
        raw = self.hdGetErrorString(code)
        return raw.decode("utf-8", "replace") if raw else "no description"

    def pop_errors(self, limit: int = 16) -> list[HDErrorInfo]:
        """Drain the HD error stack (most recent first), up to `limit` entries."""
        errors: list[HDErrorInfo] = []
        for _ in range(limit):
            info = self.hdGetError()
            if info.errorCode == HD_SUCCESS:
                break
            errors.append(info)
        return errors

    def make_error(self, operation: str, info: HDErrorInfo, more: int = 0) -> HDError:
        """The HDError for one HDErrorInfo (text from hdGetErrorString)."""
        hint = _HINTS.get(info.errorCode, "See the OpenHaptics HDAPI reference for this code.")
        if more:
            hint += f" ({more} earlier HD error(s) were also pending.)"
        return HDError(
            operation,
            int(info.errorCode),
            int(info.internalErrorCode),
            int(info.hHD),
            self.error_text(info.errorCode),
            hint,
            name=error_name(int(info.errorCode)),
        )

    def check(self, operation: str) -> None:
        """Raise HDError if OpenHaptics reported an error (during `operation`, for the message)."""
        errors = self.pop_errors()
        if errors:
            raise self.make_error(operation, errors[0], more=len(errors) - 1)


def _bind(lib: ctypes.CDLL, name: str, restype: object, argtypes: list[object], path: str) -> object:
    try:
        fn = getattr(lib, name)
    except AttributeError:
        raise TouchUnavailable(
            f"{path!r} has no function {name}: it is not the OpenHaptics HD library (libHD.so) "
            f"or too old a version; point {LIBHD_ENV} at OpenHaptics 3.x's libHD.so."
        ) from None
    fn.restype = restype
    fn.argtypes = argtypes
    return fn
