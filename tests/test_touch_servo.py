"""The Touch servo safety layer on a synthetic clock: clamp, rate limit, watchdog, e-stop."""

from __future__ import annotations

import math

import pytest

from tahsc.rig.touch import ServoSafety, TouchConfig, clamp_force

DT = 0.001  # one servo tick, s


def run(
    safety: ServoSafety,
    t0: float,
    seconds: float,
    buttons: int = 0,
    refresh: bool = False,
    setpoint: tuple[float, float, float] | None = None,
) -> tuple[float, list]:
    """Step `safety` for `seconds` from t0; optionally refresh `setpoint` every tick."""
    outputs = []
    t = t0
    for _ in range(round(seconds / DT)):
        t += DT
        if refresh and setpoint is not None:
            safety.set_setpoint(*setpoint, t)
        outputs.append((t, safety.step(t, buttons)))
    return t, outputs


def norm(f: tuple[float, float, float]) -> float:
    return math.hypot(*f)


def make(limit=0.88, rate=50.0, timeout=0.05, ramp=0.02, estop=1) -> ServoSafety:
    return ServoSafety(limit, rate, timeout, ramp, estop)


def test_clamp_force_limits_magnitude_and_keeps_direction():
    assert clamp_force(0.3, 0.0, 0.4, 1.0) == (0.3, 0.0, 0.4)
    fx, fy, fz = clamp_force(30.0, 0.0, 40.0, 1.0)
    assert math.isclose(math.hypot(fx, fy, fz), 1.0) and math.isclose(fx / fz, 0.75)
    huge = clamp_force(1e300, 1e300, 0.0, 0.88)  # |f| overflows a naive sum of squares
    assert math.isclose(norm(huge), 0.88) and math.isclose(huge[0], huge[1])


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_clamp_force_non_finite_is_zero(bad):
    assert clamp_force(bad, 0.1, 0.1, 0.88) == (0.0, 0.0, 0.0)


def test_output_never_exceeds_limit_and_reaches_clamped_setpoint():
    s = make()
    _, out = run(s, 0.0, 0.1, refresh=True, setpoint=(100.0, -100.0, 0.0))
    assert max(norm(f) for _, f in out) <= 0.88 + 1e-12
    fx, fy, fz = out[-1][1]
    assert math.isclose(norm((fx, fy, fz)), 0.88) and math.isclose(fx, -fy)


def test_rate_limit_bounds_every_step():
    s = make(rate=10.0)
    _, out = run(s, 0.0, 0.2, refresh=True, setpoint=(0.8, 0.0, 0.0))
    forces = [(0.0, 0.0, 0.0)] + [f for _, f in out]
    steps = [norm(tuple(b - a for a, b in zip(f0, f1))) for f0, f1 in zip(forces, forces[1:])]
    assert max(steps) <= 10.0 * DT + 1e-12
    rise_ticks = next(i for i, f in enumerate(forces) if math.isclose(f[0], 0.8))
    assert rise_ticks == pytest.approx(0.8 / 10.0 / DT, abs=1)  # 80 ms


def test_a_long_servo_gap_does_not_become_a_jump():
    s = make(rate=10.0)
    s.set_setpoint(0.8, 0.0, 0.0, 0.0)
    f0 = s.step(0.0, 0)
    s.set_setpoint(0.8, 0.0, 0.0, 1.0)
    f1 = s.step(1.0, 0)  # one tick a whole second later
    assert f1[0] - f0[0] <= 10.0 * 0.01 + 1e-12  # credited at most 10 ms
    assert s.max_gap_s == pytest.approx(1.0)


def test_watchdog_trips_ramps_to_zero_and_latches_until_rearm():
    s = make(rate=1.0, ramp=0.02)  # slow rate limit: the watchdog ramps faster (44 N/s)
    t, _ = run(s, 0.0, 1.0, refresh=True, setpoint=(0.8, 0.0, 0.0))
    assert s.output[0] == pytest.approx(0.8) and not s.tripped
    t_last = t
    t, out = run(s, t, 0.2)  # the setpoint is no longer refreshed
    assert s.tripped and s.trip_time_s == pytest.approx(t_last + 0.05, abs=1.5 * DT)
    before = [f for tt, f in out if tt <= t_last + 0.05]
    assert all(f[0] == pytest.approx(0.8) for f in before)  # untouched until the timeout
    first_zero = next(tt for tt, f in out if f == (0.0, 0.0, 0.0))
    assert first_zero - t_last <= 0.05 + 0.02 + 2 * DT
    assert all(f == (0.0, 0.0, 0.0) for tt, f in out if tt >= first_zero)

    # fresh setpoints do not revive it
    _, out = run(s, t, 0.1, refresh=True, setpoint=(0.5, 0.0, 0.0))
    assert all(f == (0.0, 0.0, 0.0) for _, f in out) and s.tripped

    s.rearm(t)
    assert not s.tripped and not s.watching
    _, out = run(s, t, 0.1, refresh=True, setpoint=(0.05, 0.0, 0.0))
    assert out[-1][1][0] == pytest.approx(0.05)
    assert out[0][1][0] <= 1.0 * DT + 1e-12  # back from zero at the rate limit


def test_zero_force_is_not_watched():
    s = make()
    t, _ = run(s, 0.0, 0.05, refresh=True, setpoint=(0.5, 0.0, 0.0))
    s.clear_setpoint(t)
    _, out = run(s, t, 1.0)
    assert not s.tripped and out[-1][1] == (0.0, 0.0, 0.0)


def test_estop_cuts_force_at_once_and_latches():
    s = make(estop=1)
    t, _ = run(s, 0.0, 0.1, refresh=True, setpoint=(0.8, 0.0, 0.0))
    assert s.step(t + DT, 1) == (0.0, 0.0, 0.0)  # no ramp
    _, out = run(s, t + DT, 0.05, buttons=0, refresh=True, setpoint=(0.8, 0.0, 0.0))
    assert s.estop and all(f == (0.0, 0.0, 0.0) for _, f in out)
    s.rearm(t + 0.06)
    assert not s.estop


def test_other_buttons_and_no_estop_mask_do_not_stop():
    s = make(estop=0)
    _, out = run(s, 0.0, 0.05, buttons=1, refresh=True, setpoint=(0.3, 0.0, 0.0))
    assert not s.estop and out[-1][1][0] == pytest.approx(0.3)
    s = make(estop=1)
    _, out = run(s, 0.0, 0.05, buttons=2, refresh=True, setpoint=(0.3, 0.0, 0.0))
    assert not s.estop


def test_from_config_uses_the_smaller_limit():
    assert ServoSafety.from_config(TouchConfig(max_force_n=5.0), 0.88).limit_n == 0.88
    assert ServoSafety.from_config(TouchConfig(max_force_n=0.5), 0.88).limit_n == 0.5


@pytest.mark.parametrize(
    "field, value",
    [
        ("max_force_n", 0.0),
        ("max_force_rate_n_s", -1.0),
        ("watchdog_timeout_s", math.nan),
        ("watchdog_ramp_s", math.inf),
        ("estop_button_mask", -1),
    ],
)
def test_config_rejects_bad_values_by_name(field, value):
    with pytest.raises(ValueError, match=field):
        TouchConfig(**{field: value})
