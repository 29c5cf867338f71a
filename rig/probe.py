"""Can a rig run on this computer? Presence probes only, cheap enough for every page render of the
app: the emulator needs pyserial and a pseudo-terminal (and the Touch stub a C compiler); the real
rig needs the Dobot's serial port (readable and writable: the dialout advice), libHD and the
camera device if one is configured. Nothing is opened here; `tahsc rig check` (`rig.check`) opens
the devices (docs/rig.md, "Connecting the devices").

The environment variables the real rig is configured from are named here (`rig.assembly.RigConfig`
reads them).
"""

from __future__ import annotations

import os
import time

from tahsc.rig.interface import RigFault

PORT_ENV = "TAHSC_DOBOT_PORT"
"""The Dobot's serial port (default `DEFAULT_PORT`)."""
LIBHD_ENV = "TAHSC_LIBHD"
"""libHD.so of OpenHaptics (default: the system's)."""
CAMERA_ENV = "TAHSC_CAMERA"
"""The scene camera: an index or a /dev/videoN path (default: no camera)."""
DEMOS_ENV = "TAHSC_RIG_DEMOS"
"""The geometry demonstrations (.npz) of the real rig's task (default: the shipped demos)."""
DEFAULT_PORT = "/dev/ttyUSB0"

_LIBHD_CACHE: dict[tuple[str | None, str | None], tuple[float, str | None]] = {}
_LIBHD_CACHE_S = 30.0


def find_libhd(path: str | None, env: str | None) -> str | None:
    """Where libHD is (`path`, else `env`, else the system's), or None; cached for 30 s (the
    system lookup runs ldconfig)."""
    key = (path, env)
    hit = _LIBHD_CACHE.get(key)
    if hit is not None and time.monotonic() - hit[0] < _LIBHD_CACHE_S:
        return hit[1]
    # A device module (ctypes, the OpenHaptics lookup): imported only when a real rig is probed.
    from tahsc.rig.touch.hd_api import find_hd_library

    try:
        found: str | None = find_hd_library(path)
    except RigFault:
        found = None
    _LIBHD_CACHE[key] = (time.monotonic(), found)
    return found


def emulator_problems(*, touch_stub: bool = False, libhd: str | None = None) -> list[str]:
    """What keeps the emulated rig from running here, one line each (empty: it can): pyserial and
    a pseudo-terminal for the Dobot emulator; for the Touch stub master without a built libHD
    (`libhd` None), a C compiler."""
    out = _pty_problems()
    if touch_stub and libhd is None:
        # A device module (the stub libHD's build): imported only when the stub master is asked for.
        from tahsc.rig.touch.stub import find_c_compiler

        if find_c_compiler() is None:
            out.append("the Touch stub needs a C compiler (install gcc) or a built libhd")
    return out


def _pty_problems() -> list[str]:
    try:
        import serial  # noqa: F401  (the Dobot driver's pyserial, an optional dependency here)
    except ImportError:
        return ["pyserial is not installed (the Dobot driver needs it)"]
    try:
        master, slave = os.openpty()
    except (AttributeError, OSError) as e:
        return [f"this system gives no pseudo-terminal for the Dobot emulator ({e})"]
    os.close(master)
    os.close(slave)
    return []


def port_problem(port: str) -> str | None:
    """The Dobot's serial port is missing or cannot be opened by this user (with what to do)."""
    if not os.path.exists(port):
        return f"no Dobot serial port at {port} (plug the arm in, see `dmesg | tail`; set ${PORT_ENV} to its port)"
    if not os.access(port, os.R_OK | os.W_OK):
        return (
            f"no permission to open {port}: add your user to the dialout group "
            "(sudo usermod -aG dialout $USER, then log in again)"
        )
    return None


def parse_camera(text: str) -> int | str:
    """A camera as a person types it: an index ("0") or a device path or video file."""
    return int(text) if text.isdigit() else text


def camera_path(camera: int | str) -> str:
    """The device path of a camera index or path."""
    return f"/dev/video{camera}" if isinstance(camera, int) else str(camera)


def real_rig_problems(
    *, port: str, libhd: str | None, geometry_demos: str | None, camera: int | str | None
) -> list[str]:
    """What keeps the real rig from running here, one line each (empty: it can)."""
    out: list[str] = []
    problem = port_problem(port)
    if problem is not None:
        out.append(problem)
    found = find_libhd(libhd, os.environ.get(LIBHD_ENV))
    if found is None:
        out.append(f"libHD.so (OpenHaptics) not found: install OpenHaptics and the Touch driver, or set ${LIBHD_ENV}")
    elif os.sep in found and not os.path.exists(found):
        out.append(f"libHD.so not found at {found} (${LIBHD_ENV})")
    if geometry_demos is not None and not os.path.exists(geometry_demos):
        out.append(f"no geometry demonstrations at {geometry_demos} (${DEMOS_ENV})")
    if camera is not None:
        path = camera_path(camera)
        if not os.path.exists(path):
            out.append(
                f"no camera at {path} (see `v4l2-ctl --list-devices`; set "
                f"${CAMERA_ENV}, or leave it empty for no camera)"
            )
    return out
