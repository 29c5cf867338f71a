"""Settings of the Touch driver and of the safety layer that runs in its servo callback."""

from __future__ import annotations

import math
from dataclasses import dataclass

from tahsc.rig.touch.hd_api import HD_DEVICE_BUTTON_1


@dataclass(frozen=True)
class TouchConfig:
    """Touch (master side) settings. Defaults suit the study: the continuous limit, a 50 ms
    watchdog, stylus button 1 as e-stop."""

    max_force_n: float = 0.88
    """Configured force magnitude limit, N. The servo clamps to the smaller of this and the
    device's nominal continuous force (HD_NOMINAL_MAX_CONTINUOUS_FORCE; 0.88 N on a Touch)."""
    max_force_rate_n_s: float = 50.0
    """Largest change of the rendered force vector per second, N/s (|f(t+dt) - f(t)| <= rate*dt).
    50 N/s takes 0 -> 0.88 N in 18 ms. Applies to every change, zero_force() included."""
    watchdog_timeout_s: float = 0.05
    """A force setpoint older than this (s) trips the watchdog: the force ramps to zero and stays
    off until rearm(). Only a setpoint from command_force() is watched; after zero_force() there
    is nothing to watch."""
    watchdog_ramp_s: float = 0.02
    """Longest time (s) the watchdog's ramp to zero takes from the force limit: it ramps at
    max(max_force_rate_n_s, limit / watchdog_ramp_s)."""
    estop_button_mask: int = HD_DEVICE_BUTTON_1
    """Stylus button bit(s) that act as e-stop (HD_CURRENT_BUTTONS bits; 0 = no e-stop). Pressing
    cuts the force at once (no ramp), and read() and command_force() raise EStopPressed until the
    button is released and rearm() is called."""
    servo_timeout_s: float = 0.1
    """read() raises ServoStalled when the servo callback has not run for this long, s."""
    start_timeout_s: float = 2.0
    """How long opening the device waits for the first servo tick, s."""
    device_name: str | None = None
    """Device name for hdInitDevice, as configured in Touch_Setup; None = HD_DEFAULT_DEVICE."""

    def __post_init__(self) -> None:
        for name in (
            "max_force_n",
            "max_force_rate_n_s",
            "watchdog_timeout_s",
            "watchdog_ramp_s",
            "servo_timeout_s",
            "start_timeout_s",
        ):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"TouchConfig.{name} must be a positive finite number, got {value!r}")
        if not isinstance(self.estop_button_mask, int) or self.estop_button_mask < 0:
            raise ValueError(
                "TouchConfig.estop_button_mask must be a non-negative int bit mask "
                f"(1 = stylus button 1, 0 = no e-stop), got {self.estop_button_mask!r}"
            )
