"""Loop jitter of the 100 Hz real-time loop with the emulated rig (`make bench`, "Control loop").

python -m bench.loop            # 5 s with the emulated arm; target p99 < 1 ms
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import numpy as np

from tahsc.rig.demos import default_demos
from tahsc.rig.emulated import EmulatedRig, RealTimeUser, UserPacedClock
from tahsc.rig.realtime import RealTimeClock, WatchdogMaster
from tahsc.rig.sim import SimConfig, SimulatedUser


def bench_loop_jitter(
    seconds: float = 5.0,
    *,
    arm: bool = True,
    period_s: float = 0.01,
    spin_s: float = 0.001,
    k_m: float = 10.0,
    verbose: bool = False,
) -> dict[str, Any]:
    """Loop jitter of the real-time loop at 1/period_s (100 Hz), training not running.

    arm=True: the emulated rig with the simulated user following a demo of direction +1 and the
    arm (emulated Dobot, over the pty) tracking it: each tick does the device calls run_episode
    does (read both sides, zero force, v_M = k_m (xi p_H + offset - p_M), eq. 3 through the rig's
    geometry since rig/ cannot import the controller). arm=False: the clock and the simulated user
    only. spin_s: the clock's spin (0 = sleep only). Returns the clock's jitter_stats (p50_ms, p99_ms, max_ms, overruns, resyncs, ticks) plus
    "arm" and "seconds". Target: p99 < 1 ms (docs/development.md).
    """
    zero = np.zeros(3)
    n = int(round(seconds / period_s))
    if arm:
        rig = EmulatedRig("simulated", period_s=period_s, spin_s=spin_s)
        try:
            rig.begin_episode(1)
            master, slave, clock, geo = rig.master, rig.slave, rig.clock, rig.geometry
            for _ in range(n):
                m, s = master.read(), slave.read()
                master.command_force(zero)
                slave.command_velocity(k_m * (geo.slave_mm(m.position_mm) - s.position_mm))
                clock.tick()
            stats = clock.jitter_stats()
            rig.end_episode()
        finally:
            rig.close()
    else:
        demos = default_demos()
        user = RealTimeUser(SimulatedUser(SimConfig(dt_s=period_s)))
        d = demos.of_direction(1)[0]
        watchdog = WatchdogMaster(user)
        paced = UserPacedClock(RealTimeClock(period_s, spin_s=spin_s), user)
        try:
            user.begin(d.haptic_mm, d.haptic_mm[0], np.random.default_rng(0))
            paced.reset()
            for _ in range(n):
                watchdog.read()
                watchdog.command_force(zero)
                paced.tick()
            stats = paced.jitter_stats()
        finally:
            watchdog.close()
    out = {**stats, "arm": arm, "seconds": seconds, "spin_ms": spin_s * 1e3}
    if verbose:
        what = "emulated rig (simulated user + emulated Dobot)" if arm else "clock + simulated user only"
        print(
            f"loop jitter, {what}, spin {spin_s * 1e3:g} ms, {1 / period_s:.0f} Hz for {seconds:.0f} s: p50 {stats['p50_ms']:.3f} ms, "
            f"p99 {stats['p99_ms']:.3f} ms, max {stats['max_ms']:.3f} ms, overruns {stats['overruns']} "
            f"of {stats['ticks']} ticks"
        )
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.loop", description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--no-arm", action="store_true", help="the clock and the simulated user only")
    args = parser.parse_args(argv)
    print(json.dumps(bench_loop_jitter(args.seconds, arm=not args.no_arm, verbose=True)))


if __name__ == "__main__":
    main()
