"""The emulated rig (`--rig emulated`): the real rig's code (`RealRig`: guards, e-stop, recovery,
real-time clock) driving emulated devices, so the whole real-time path runs without hardware.

- Slave side: a `DobotSlave` talking serial to a `DobotEmulator` on a pseudo-terminal.
- Master side, `master="simulated"`: the paper's simulated user (`rig.sim.SimulatedUser`) living in
  wall time: each tick of the clock advances it by the real elapsed time (`RealTimeUser`,
  `UserPacedClock`), behind the loop-level force watchdog (`rig.realtime.WatchdogMaster`).
  `master="touch-stub"`: a `TouchDevice` on the stub libHD (its stylus follows the stub's fixed
  path, so episodes do not reach the goal; it exercises the Touch driver, its servo safety layer
  and the stylus e-stop).

The emulated Magician keeps the real arm's reach and joint ranges (`MagicianGeometry`'s
defaults: rear arm 0..85 deg); the task fits it because the rig drives the arm through the arm
map (`rig.real.RigGeometry`: p_arm = 1.0 p_H + (250, 0, -20) mm by default, docs/rig.md), while
the controller keeps the protocol's (the simulator's) task frame. The arm's workspace box is
`task_workspace(...)` of the demos the simulated user follows.
"""

from __future__ import annotations

import math
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np

from tahsc.rig.demos import Demo, DemoSet, default_demos
from tahsc.rig.dobot import DobotConfig, DobotEmulator, DobotSlave, EmulatorConfig, WorkspaceBox
from tahsc.rig.dobot.kinematics import MagicianGeometry
from tahsc.rig.interface import Camera, Closeable, EpisodeSetup, ForceLimits, MasterReading, MasterSide, safe_force
from tahsc.rig.real import ARM_OFFSET_MM, ARM_XI, RealRig, RigGeometry, task_workspace
from tahsc.rig.realtime import RealTimeClock, TimedClock, WatchdogMaster
from tahsc.rig.sim import SimConfig, SimulatedUser
from tahsc.vocabulary import RigKind

if TYPE_CHECKING:  # the Touch driver and its stub are loaded only for master="touch-stub"
    from tahsc.rig.touch import TouchConfig
    from tahsc.rig.touch.stub import StubControl


def emulated_arm_config(**overrides: Any) -> EmulatorConfig:
    """The emulator settings of the emulated rig: the real Magician's reach and joint ranges
    (no widening); `overrides` are EmulatorConfig fields."""
    geometry = overrides.pop("geometry", MagicianGeometry())
    return EmulatorConfig(geometry=geometry, **overrides)


class RealTimeUser:
    """The simulated user as a master side in wall time: `sync(now)` integrates the paper's user
    model (eqs. 12-16) over the real time elapsed since the last sync, in Euler steps no longer
    than its `dt_s`, so a late tick or a stall moves the user as far as the time that passed.

    Readings are stamped with the time of the last sync (perf_counter, like the devices').
    """

    def __init__(self, user: SimulatedUser, *, time_fn: Callable[[], float] = time.perf_counter) -> None:
        self.user = user
        self._time = time_fn
        self._t = time_fn()
        self.max_step_s = user.config.dt_s
        self.force_n = np.zeros(3)
        """The force the simulated device renders now (after its limit), N."""

    @property
    def limits(self) -> ForceLimits:
        return self.user.limits

    def begin(self, demo_mm: np.ndarray, start_mm: np.ndarray, rng: np.random.Generator) -> None:
        """Start following a demonstration from `start_mm`, from now."""
        self.user.begin(demo_mm, start_mm, rng)
        self._t = self._time()

    def sync(self, now_s: float) -> None:
        """Advance the user to `now_s` (s on the clock's time base)."""
        elapsed = now_s - self._t
        if elapsed <= 0.0:
            return
        n = max(1, math.ceil(elapsed / self.max_step_s - 1e-9))
        for _ in range(n):
            self.user.advance(elapsed / n)
        self._t = now_s

    def read(self) -> MasterReading:
        r = self.user.read()
        return MasterReading(r.position_mm, r.velocity_mm_s, self._t, force_n=self.force_n.copy())

    def command_force(self, force_n: np.ndarray) -> None:
        self.force_n = safe_force(force_n, self.user.limits.max_force_n)
        self.user.command_force(self.force_n)

    def zero_force(self) -> None:
        self.force_n = np.zeros(3)
        self.user.zero_force()


class UserPacedClock:
    """A `RealTimeClock` whose every tick, once it wakes, also brings the simulated user up to
    the current time (the emulated rig's master side has no thread of its own)."""

    def __init__(self, clock: RealTimeClock, user: RealTimeUser) -> None:
        self.clock = clock
        self.user = user

    @property
    def period_s(self) -> float:
        return self.clock.period_s

    def tick(self) -> None:
        self.clock.tick()
        self.user.sync(self.clock.now())

    def now(self) -> float:
        return self.clock.now()

    def reset(self) -> None:
        self.clock.reset()

    def jitter_stats(self) -> dict[str, float]:
        return self.clock.jitter_stats()


class EmulatedRig(RealRig):
    """`RealRig` on an emulated Dobot and a simulated user (or the Touch stub). See the module
    docstring for the two settings that differ from the hardware defaults.

    Args:
        master: "simulated" (the paper's simulated user in wall time) or "touch-stub" (a
            TouchDevice on the stub libHD; needs a C compiler unless `libhd` is given).
        demos: the demonstrations the simulated user follows and start/goal come from.
        sim_config: the simulated user's parameters (`rig.sim.SimConfig`; its goal tolerance is
            the episode's).
        seed: seeds the demo draw, like `SimRig`.
        period_s: control period, s.
        spin_s: the clock's spin before each deadline, s (`RealTimeClock`; 0 = sleep only).
        xi, offset_mm: the teleoperation map of the task frame (keep equal to the controller's
            TeleopConfig).
        arm_xi, arm_offset_mm: the physical arm map (`rig.real.RigGeometry`).
        workspace: the arm's box; None = `task_workspace(demos, ...)`.
        emulator_config: the emulated arm; None = `emulated_arm_config()`.
        dobot_config: DobotSlave settings (its port and workspace are replaced by the emulator's
            and `workspace`); None =
            defaults with a 0.5 s reply timeout (the emulator shares the CPU with the loop).
        libhd: a built stub libHD.so for "touch-stub"; None = build one in a temporary directory.
        touch_config: the TouchDevice settings for "touch-stub".
        camera: optional scene camera (e.g. `SyntheticCamera(seed)`).
        watchdog_timeout_s: the loop watchdog of the simulated master, s.
        watchdog_latch: False (default): a loop stall zeroes the simulated user's force and the
            loop resumes when it does (trips are counted in the episode's `loop_watchdog_trips`),
            since a shared development machine stalls now and then; True: a trip fails the
            episode, as the real Touch's servo watchdog does.
        move_speed_mm_s: speed of the move to the start pose, mm/s.
    """

    kind = RigKind.EMULATED.value

    def __init__(
        self,
        master: str = "simulated",
        *,
        demos: DemoSet | None = None,
        sim_config: SimConfig | None = None,
        seed: int = 0,
        period_s: float = 0.01,
        spin_s: float = 0.001,
        xi: float = 1.5,
        offset_mm: tuple[float, float, float] = (230.0, 0.0, 10.0),
        arm_xi: float = ARM_XI,
        arm_offset_mm: tuple[float, float, float] = ARM_OFFSET_MM,
        workspace: WorkspaceBox | None = None,
        emulator_config: EmulatorConfig | None = None,
        dobot_config: DobotConfig | None = None,
        libhd: str | None = None,
        touch_config: TouchConfig | None = None,
        camera: Camera | None = None,
        watchdog_timeout_s: float = 0.05,
        watchdog_latch: bool = False,
        move_speed_mm_s: float = 100.0,
    ) -> None:
        if master not in ("simulated", "touch-stub"):
            raise ValueError(f"EmulatedRig master must be 'simulated' or 'touch-stub', not {master!r}")
        self.master_kind = master
        self.demos = demos or default_demos()
        self.sim_config = sim_config or SimConfig(dt_s=period_s)
        self.rng = np.random.default_rng(seed)
        geometry = RigGeometry.from_demos(
            self.demos,
            xi=xi,
            offset_mm=offset_mm,
            goal_tolerance_mm=self.sim_config.goal_tolerance_mm,
            arm_xi=arm_xi,
            arm_offset_mm=arm_offset_mm,
        )
        self.workspace = workspace or task_workspace(self.demos, geometry)
        self.emulator = DobotEmulator(emulator_config or emulated_arm_config())
        self._tmpdir: str | None = None
        self.stub: StubControl | None = None
        """The Touch stub's StubControl (touch-stub only): press buttons, stall the servo."""
        self.user: RealTimeUser | None = None
        self._demo: Demo | None = None
        self.last_demo_index: int | None = None
        dobot: DobotSlave | None = None
        touch: MasterSide | None = None
        clock: TimedClock
        try:
            port = self.emulator.start()
            cfg = dobot_config or DobotConfig(reply_timeout_s=0.5)
            dobot = DobotSlave(replace(cfg, port=port, workspace=self.workspace))
            rt_clock = RealTimeClock(period_s, spin_s=spin_s)
            if master == "simulated":
                self.user = RealTimeUser(SimulatedUser(self.sim_config))
                touch = WatchdogMaster(self.user, watchdog_timeout_s, latch=watchdog_latch)
                clock = UserPacedClock(rt_clock, self.user)
            else:
                from tahsc.rig.touch import TouchConfig, TouchDevice
                from tahsc.rig.touch.stub import StubControl, build_stub

                if libhd is None:
                    self._tmpdir = tempfile.mkdtemp(prefix="tahsc-libhd-")
                    libhd = str(build_stub(self._tmpdir))
                self.stub = StubControl(libhd)
                touch = TouchDevice(touch_config or TouchConfig(), library=libhd)
                clock = rt_clock
        except BaseException:
            for dev in (touch, dobot):
                if isinstance(dev, Closeable):
                    dev.close()
            self.emulator.stop()
            self._remove_tmpdir()
            raise
        assert touch is not None and dobot is not None  # both were opened, or the try raised
        super().__init__(touch, dobot, camera, clock, geometry, move_speed_mm_s=move_speed_mm_s)

    def begin_episode(self, direction: int, demo_index: int | None = None) -> EpisodeSetup:
        """As `RealRig.begin_episode`; with the simulated user, also draw its demonstration of
        `direction` (seeded; `demo_index` overrides the draw), as `SimRig` does."""
        if self.user is not None:
            ds = self.demos.of_direction(direction)
            k = int(self.rng.integers(len(ds))) if demo_index is None else int(demo_index)
            self._demo, self.last_demo_index = ds[k], k
        return super().begin_episode(direction)

    def _before_start(self, direction: int, start_master_mm: np.ndarray, info: dict[str, Any]) -> None:
        if self.user is not None and self._demo is not None:
            self.user.begin(self._demo.haptic_mm, start_master_mm, self.rng)
            info["demo_index"] = self.last_demo_index
        info["master"] = self.master_kind

    def close(self) -> None:
        """Close the devices, stop the emulator, remove the stub build."""
        watchdog = self.touch.watchdog if isinstance(self.touch, WatchdogMaster) else None
        super().close()
        if watchdog is not None:
            watchdog.close()
        self.emulator.stop()
        self._remove_tmpdir()

    def _remove_tmpdir(self) -> None:
        if self._tmpdir is not None:
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            self._tmpdir = None


@contextmanager
def emulated_devices(touch_stub: bool = True) -> Iterator[dict[str, Any]]:
    """The emulated devices `tahsc rig check --rig emulated` checks as if they were real: a Dobot
    emulator on a pty and (if a C compiler is found) the Touch stub libHD. Yields {"port",
    "libhd" (None without a compiler), "touch_note", "dobot_config", "emulator"}."""
    from tahsc.rig.touch.stub import build_stub, find_c_compiler

    emu = DobotEmulator(emulated_arm_config())
    tmp: str | None = None
    libhd: str | None
    try:
        port = emu.start()
        libhd, note = None, "no C compiler found (install gcc) to build the Touch stub"
        if touch_stub and find_c_compiler() is not None:
            tmp = tempfile.mkdtemp(prefix="tahsc-libhd-")
            libhd, note = str(build_stub(tmp)), "the Touch stub libHD.so, built here"
        elif not touch_stub:
            note = "the Touch stub was not asked for"
        demos = default_demos()
        workspace = task_workspace(demos, RigGeometry.from_demos(demos))
        yield {
            "port": port,
            "libhd": libhd,
            "touch_note": note,
            "emulator": emu,
            "dobot_config": DobotConfig(port=port, workspace=workspace, reply_timeout_s=0.5),
        }
    finally:
        emu.stop()
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
