"""The safety layer of the Touch's servo callback: what force one 1 kHz servo tick renders.

Pure Python on floats (no numpy, no allocation beyond tuples): it runs on the HD servo thread
holding the GIL, so it must stay small. `TouchDevice` calls `ServoSafety.step` once per tick;
the tests drive it with a synthetic clock too.
"""

from __future__ import annotations

import math
import threading

from tahsc.rig.touch.config import TouchConfig

SERVO_PERIOD_S = 0.001
"""Nominal HD servo period (1 kHz)."""
_MAX_TICK_DT_S = 0.01
"""The rate limit never credits more than this much time to one tick, so a long stall of the servo
thread cannot become one large jump of force."""


def clamp_force(fx: float, fy: float, fz: float, limit_n: float) -> tuple[float, float, float]:
    """Limit a force (N) by its magnitude to `limit_n`, direction kept; non-finite -> zero."""
    if not (math.isfinite(fx) and math.isfinite(fy) and math.isfinite(fz)):
        return 0.0, 0.0, 0.0
    n = math.hypot(fx, fy, fz)  # no overflow for huge finite components
    if n > limit_n:
        s = limit_n / n
        return fx * s, fy * s, fz * s
    return fx, fy, fz


class ServoSafety:
    """Turns the latest setpoint into the force of one servo tick, enforcing, in this order:

    1. e-stop: a pressed e-stop button zeroes the force at once and latches;
    2. watchdog: a watched setpoint older than `watchdog_timeout_s` latches a trip, and the force
       ramps to zero (at `ramp_rate_n_s`) and stays there, whatever is commanded, until `rearm`;
    3. magnitude clamp to `limit_n` (non-finite -> zero);
    4. rate limit: the force vector moves towards its target by at most `rate_n_s * dt` per tick.

    Thread use: `set_setpoint`/`clear_setpoint` from the control thread (one tuple assignment,
    atomic under the GIL), `step` from the servo thread, `rearm` from the control thread; `step`
    and `rearm` share a lock so a rearm is never lost to a tick that was mid-way.
    """

    def __init__(
        self,
        limit_n: float,
        rate_n_s: float,
        watchdog_timeout_s: float,
        watchdog_ramp_s: float,
        estop_mask: int = 0,
    ) -> None:
        """`limit_n` force magnitude limit (N); `rate_n_s` rate limit (N/s); `watchdog_timeout_s`
        setpoint age that trips the watchdog (s); `watchdog_ramp_s` longest ramp to zero from
        `limit_n` (s); `estop_mask` button bits that act as e-stop (0 = none)."""
        if not (math.isfinite(limit_n) and limit_n > 0):
            raise ValueError(f"force limit must be positive and finite, got {limit_n!r} N")
        self.limit_n = float(limit_n)
        self.rate_n_s = float(rate_n_s)
        self.ramp_rate_n_s = max(self.rate_n_s, self.limit_n / watchdog_ramp_s)
        self.watchdog_timeout_s = float(watchdog_timeout_s)
        self.estop_mask = int(estop_mask)
        self._lock = threading.Lock()
        self._setpoint: tuple[float, float, float, float, bool] = (0.0, 0.0, 0.0, 0.0, False)
        self._output: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._last_time_s: float | None = None
        self.tripped = False
        """The watchdog has tripped (latched until rearm)."""
        self.trip_time_s: float | None = None
        self.estop = False
        """The e-stop button was pressed (latched until rearm)."""
        self.ticks = 0
        self.first_tick_s: float | None = None
        self.max_gap_s = 0.0
        """Longest time between two ticks seen, s."""

    @classmethod
    def from_config(cls, config: TouchConfig, device_continuous_n: float) -> ServoSafety:
        """The safety layer for `config` on a device whose continuous limit is given (N)."""
        return cls(
            limit_n=min(config.max_force_n, device_continuous_n),
            rate_n_s=config.max_force_rate_n_s,
            watchdog_timeout_s=config.watchdog_timeout_s,
            watchdog_ramp_s=config.watchdog_ramp_s,
            estop_mask=config.estop_button_mask,
        )

    @property
    def output(self) -> tuple[float, float, float]:
        """The force (N) the last tick rendered."""
        return self._output

    @property
    def watching(self) -> bool:
        """A command_force setpoint is in force, so the watchdog is watching its age."""
        return self._setpoint[4]

    def set_setpoint(self, fx: float, fy: float, fz: float, time_s: float) -> None:
        """Command a force (N) at `time_s` (the servo clock); the watchdog watches its age."""
        self._setpoint = (float(fx), float(fy), float(fz), float(time_s), True)

    def clear_setpoint(self, time_s: float) -> None:
        """Command zero force; nothing for the watchdog to watch until the next set_setpoint."""
        self._setpoint = (0.0, 0.0, 0.0, float(time_s), False)

    def rearm(self, time_s: float) -> None:
        """Clear the watchdog and e-stop latches; the setpoint restarts from zero (unwatched)."""
        with self._lock:
            self._setpoint = (0.0, 0.0, 0.0, float(time_s), False)
            self.tripped = False
            self.trip_time_s = None
            self.estop = False

    def step(self, time_s: float, buttons: int) -> tuple[float, float, float]:
        """One servo tick at `time_s` (s) with the stylus `buttons`: the force (N) to render."""
        with self._lock:
            last = self._last_time_s
            self._last_time_s = time_s
            self.ticks += 1
            if last is None:
                self.first_tick_s = time_s
                dt = SERVO_PERIOD_S
            else:
                dt = time_s - last
                if dt > self.max_gap_s:
                    self.max_gap_s = dt
                dt = min(max(dt, 0.0), _MAX_TICK_DT_S)

            if buttons & self.estop_mask:
                self.estop = True
            if self.estop:
                self._output = (0.0, 0.0, 0.0)
                return self._output

            fx, fy, fz, set_time_s, watching = self._setpoint
            if watching and not self.tripped and time_s - set_time_s > self.watchdog_timeout_s:
                self.tripped = True
                self.trip_time_s = time_s
            if self.tripped:
                tx = ty = tz = 0.0
                max_step = self.ramp_rate_n_s * dt
            else:
                tx, ty, tz = clamp_force(fx, fy, fz, self.limit_n)
                max_step = self.rate_n_s * dt

            ox, oy, oz = self._output
            dx, dy, dz = tx - ox, ty - oy, tz - oz
            d = math.hypot(dx, dy, dz)
            if d > max_step:
                s = max_step / d
                out = (ox + dx * s, oy + dy * s, oz + dz * s)
            else:
                out = (tx, ty, tz)
            # The output is a convex mix of forces inside the ball; re-clamp against round-off.
            self._output = clamp_force(out[0], out[1], out[2], self.limit_n)
            return self._output
