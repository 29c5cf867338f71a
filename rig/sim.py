"""The paper's simulator (section "Simulator"): a simulated user on the master side and a simulated
arm on the slave side, behind the rig interface.

Units. Positions are stored in mm, but the paper's gains k_u and k_s act on *simulator length units*
of `length_unit_mm` (default 10 mm = 1 cm). With the paper's k_u = k_s = 5 and dt = 0.01 s, mm would
make the user force dwarf any assistance and m would make the assistance dwarf the user; in cm the
simulated user pushes with 1-3 force units along the path while the assistance is limited to
f_max = 1 force unit, so assistance can change the speed substantially without overpowering the user.
Forces are in these force units (the simulator's "newtons").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from tahsc.rig.demos import Demo, DemoSet, default_demos
from tahsc.rig.interface import (
    Camera,
    EpisodeSetup,
    ForceLimits,
    MasterReading,
    SceneCamera,
    SlaveReading,
    safe_force,
)


@dataclass(frozen=True)
class SimConfig:
    """Master- and slave-side simulator parameters; defaults are the paper's table."""

    step: int = 12
    """Look-ahead in demo samples of the simulated user's target (eq. 13)."""
    k_u: float = 5.0
    """User gain: force per simulator length unit of distance to the target (eq. 14)."""
    k_s: float = 5.0
    """Force gain: velocity in length units/s per force unit (eq. 15)."""
    dt_s: float = 0.01
    """Sampling time of the simulation (Euler step, eq. 16)."""
    length_unit_mm: float = 10.0
    """Millimetres per simulator length unit (see the module docstring)."""
    f_max_n: float = 1.0
    """Largest assistive force magnitude the simulated device renders."""
    goal_tolerance_mm: float = 6.0
    """The episode succeeds when the manipulator tip is this close to the mean goal."""
    tremor_mm_s: float = 0.0
    """Standard deviation of white velocity noise added by the user (0 = the paper's user)."""
    effort_gain: float = 2.0
    """Deviation from the paper (0 = the paper's user model): the user's force is multiplied by an
    effort that grows by this much per second while their progress along the demo stops, and relaxes
    back to 1 at the same rate while it advances, as a person pushes harder when held back. Without
    it an assistive force that opposes the user at a platform, where the user pushes least, holds the
    simulated user still for good (docs/decisions.md, "Simulator": stalls)."""
    stiffening: float = 0.0
    """Deviation from the paper (0 = the paper's user): how much the user stiffens against a force
    perpendicular to their intended motion (the direction to their target). Their admittance k_s
    is divided by 1 + stiffening * c, c the perpendicular assistive force (force units) low-passed
    over `stiffening_time_s`, as people co-contract against a push off their path, more the
    harder the push (docs/population.md). A force along their own motion costs nothing."""
    stiffening_time_s: float = 0.2
    """Time constant (s) over which the co-contraction builds up and relaxes."""


class SimulatedUser:
    """Master side: the paper's simulated user following one demonstration (eqs. 12-16)."""

    def __init__(self, config: SimConfig) -> None:
        self.config = config
        self.limits = ForceLimits(config.f_max_n, config.f_max_n)
        self._demo = np.zeros((2, 3))
        self._p = np.zeros(3)
        self._v = np.zeros(3)
        self._f = np.zeros(3)
        self._t = 0.0
        self._effort = 1.0
        self._best_index = 0
        self._cocontraction = 0.0
        self._rng = np.random.default_rng(0)

    def begin(self, demo_mm: np.ndarray, start_mm: np.ndarray, rng: np.random.Generator) -> None:
        self._demo = np.asarray(demo_mm, dtype=np.float64)
        self._p = np.array(start_mm, dtype=np.float64)
        self._v = np.zeros(3)
        self._f = np.zeros(3)
        self._t = 0.0
        self._effort = 1.0
        self._best_index = 0
        self._cocontraction = 0.0
        self._rng = rng

    def read(self) -> MasterReading:
        return MasterReading(self._p.copy(), self._v.copy(), self._t)

    def command_force(self, force_n: np.ndarray) -> None:
        self._f = safe_force(force_n, self.limits.max_force_n)

    def zero_force(self) -> None:
        self._f = np.zeros(3)

    def advance(self, dt: float) -> None:
        c, d = self.config, self._demo
        diff = d - self._p
        i = int(np.argmin(np.einsum("ij,ij->i", diff, diff)))  # eq. 12, nearest demo sample
        target = d[min(i + c.step, len(d) - 1)]  # eq. 13
        f_u = c.k_u * (target - self._p) / c.length_unit_mm  # eq. 14
        if c.effort_gain > 0.0:
            # effort grows while the nearest demo sample does not advance, and relaxes back to 1
            # at the same rate while it does
            if i > self._best_index:
                self._best_index = i
                self._effort = max(1.0, self._effort - c.effort_gain * dt)
            else:
                self._effort += c.effort_gain * dt
            f_u = f_u * self._effort
        if c.stiffening > 0.0:
            v = self._stiffened_admittance(target, dt) * (f_u + self._f) * c.length_unit_mm
        else:
            v = c.k_s * (f_u + self._f) * c.length_unit_mm  # eq. 15, mm/s
        if c.tremor_mm_s > 0.0:
            v = v + self._rng.normal(0.0, c.tremor_mm_s, 3)
        self._v = v
        self._p = self._p + v * dt  # eq. 16
        self._t += dt

    def _stiffened_admittance(self, target: np.ndarray, dt: float) -> float:
        """k_s lowered by the co-contraction against the force perpendicular to the intended
        motion (`SimConfig.stiffening`); advances the co-contraction by one step."""
        c = self.config
        aim = target - self._p
        norm = float(np.linalg.norm(aim))
        f = self._f
        perp = f - (f @ aim) / (norm * norm) * aim if norm > 1e-9 else f
        rate = min(1.0, dt / c.stiffening_time_s) if c.stiffening_time_s > 0 else 1.0
        self._cocontraction += rate * (float(np.linalg.norm(perp)) - self._cocontraction)
        return c.k_s / (1.0 + c.stiffening * self._cocontraction)


class SimulatedArm:
    """Slave side: integrates the commanded tip velocity (eq. 17)."""

    def __init__(self) -> None:
        self._p = np.zeros(3)
        self._v = np.zeros(3)
        self._t = 0.0

    def begin(self, start_mm: np.ndarray) -> None:
        self._p = np.array(start_mm, dtype=np.float64)
        self._v = np.zeros(3)
        self._t = 0.0

    def read(self) -> SlaveReading:
        return SlaveReading(self._p.copy(), self._t)

    def command_velocity(self, velocity_mm_s: np.ndarray) -> None:
        v = np.asarray(velocity_mm_s, dtype=np.float64)
        self._v = v if v.shape == (3,) and np.all(np.isfinite(v)) else np.zeros(3)

    def stop(self) -> None:
        self._v = np.zeros(3)

    def advance(self, dt: float) -> None:
        self._p = self._p + self._v * dt
        self._t += dt


class SimClock:
    """Advances both simulated sides by one period per tick: simulated time, not wall time."""

    def __init__(self, rig: SimRig, period_s: float) -> None:
        self._rig = rig
        self.period_s = period_s
        self._t = 0.0

    def tick(self) -> None:
        self._rig.user.advance(self.period_s)
        self._rig.arm.advance(self.period_s)
        self._t += self.period_s

    def now(self) -> float:
        return self._t

    def reset(self) -> None:
        self._t = 0.0


class SimRig:
    """The paper's simulator behind the rig interface. Each episode draws one demonstration of the
    requested direction (seeded); the start is the mean of the demos' first points, the goal the
    mean of their last points, on each side."""

    def __init__(
        self,
        demos: DemoSet | None = None,
        config: SimConfig | None = None,
        seed: int = 0,
        camera: Camera | None = None,
    ) -> None:
        self.config = config or SimConfig()
        self.demos = demos or default_demos()
        self.user = SimulatedUser(self.config)
        self.arm = SimulatedArm()
        self.master = self.user
        self.slave = self.arm
        self.clock = SimClock(self, self.config.dt_s)
        self.camera = camera
        self.rng = np.random.default_rng(seed)
        self._geometry = {d: self.demos.start_goal(d) for d in (1, -1)}
        self.last_demo_index: int | None = None

    def begin_episode(self, direction: int, demo_index: int | None = None) -> EpisodeSetup:
        """Start an episode; `demo_index` (into the direction's demos) overrides the seeded draw."""
        ds = self.demos.of_direction(direction)
        k = int(self.rng.integers(len(ds))) if demo_index is None else demo_index
        demo: Demo = ds[k]
        hs, hg, ms, mg = self._geometry[direction]
        self.user.begin(demo.haptic_mm, hs, self.rng)
        self.arm.begin(ms)
        self.clock.reset()
        if isinstance(self.camera, SceneCamera):
            self.camera.set_scene(direction, 0.0, new_episode=True)
        self.last_demo_index = k
        return EpisodeSetup(direction, hs, hg, ms, mg, self.config.goal_tolerance_mm, {"demo_index": k})

    def end_episode(self) -> dict[str, Any]:
        self.user.zero_force()
        self.arm.stop()
        return {}

    def close(self) -> None:
        self.end_episode()
