"""The faults the Touch driver raises; each is a `rig.interface.RigFault`, so the episode loop
zeroes the force and ends the episode as failed-repeat."""

from __future__ import annotations

from tahsc.rig.interface import RigFault


class TouchUnavailable(RigFault):
    """The OpenHaptics HD library cannot be found or loaded, or lacks a function the driver
    needs."""


class HDError(RigFault):
    """An error reported by OpenHaptics' hdGetError, with its hdGetErrorString text.

    Attributes: `code` (HD_ error code), `name` (its HD_ name, `rig.touch.hd_api.error_name`),
    `internal_code` (the device's own code), `handle` (HHD of the device), `operation` (what the
    driver was doing), `text` (hdGetErrorString).
    """

    def __init__(
        self,
        operation: str,
        code: int,
        internal_code: int,
        handle: int,
        text: str,
        hint: str,
        name: str = "unknown HD error",
    ) -> None:
        self.operation = operation
        self.code = code
        self.internal_code = internal_code
        self.handle = handle
        self.text = text
        self.hint = hint
        self.name = name
        super().__init__(
            f"OpenHaptics error during {operation}: {text} ({name} = 0x{code:04x}, device code {internal_code}). {hint}"
        )


class EStopPressed(RigFault):
    """The stylus e-stop button was pressed: force is off until the button is released and
    `TouchDevice.rearm()` is called."""


class WatchdogTripped(RigFault):
    """The force setpoint went stale (the control loop stopped refreshing it): the servo ramped the
    force to zero and keeps it off until `TouchDevice.rearm()` is called."""


class ServoStalled(RigFault):
    """The HD servo loop stopped running the driver's callback, so readings are stale."""
