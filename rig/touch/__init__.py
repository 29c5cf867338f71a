"""The 3D Systems Touch haptic device (master side) through OpenHaptics' HD API (libHD.so).

Importing this package loads no library: `TouchDevice(...)` loads libHD when it opens the device
(path argument, else $TAHSC_LIBHD, else ctypes.util.find_library("HD")). The force safety (clamp,
rate limit, watchdog, e-stop) runs in the 1 kHz servo callback (`rig.touch.servo`).
"""

from tahsc.rig.touch.config import TouchConfig
from tahsc.rig.touch.device import TouchDevice, TouchStatus, WorkspaceBox
from tahsc.rig.touch.errors import EStopPressed, HDError, ServoStalled, TouchUnavailable, WatchdogTripped
from tahsc.rig.touch.hd_api import LIBHD_ENV, HDLibrary, find_hd_library
from tahsc.rig.touch.servo import ServoSafety, clamp_force

__all__ = [
    "LIBHD_ENV",
    "EStopPressed",
    "HDError",
    "HDLibrary",
    "ServoSafety",
    "ServoStalled",
    "TouchConfig",
    "TouchDevice",
    "TouchStatus",
    "TouchUnavailable",
    "WatchdogTripped",
    "WorkspaceBox",
    "clamp_force",
    "find_hd_library",
]
