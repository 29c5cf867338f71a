"""The one interface the controller drives: the master side, the slave side, the camera, the clock.

The simulator (`rig.sim`) and the real devices (`rig.dobot`, `rig.touch`, `rig.camera`) both
implement it, so the TAHSC controller's episode loop (`controller.episode`) never knows which one it
is talking to. Positions are in millimetres in each device's own base frame, velocities in mm/s,
forces in newtons (the simulator's force unit is documented in `rig.sim`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np


class RigFault(RuntimeError):
    """A device stopped behaving: serial timeout, device error, camera loss, non-finite reading,
    e-stop. The episode loop zeroes the force, stops the arm and ends the episode as failed-repeat;
    the session survives."""


class RecordingStopped(RuntimeError):
    """The familiarization recording, or the calibration of x after it, was stopped (the app's
    pause or e-stop); nothing of it is kept and it starts over when the session continues."""


@dataclass(frozen=True)
class MasterReading:
    """One reading of the haptic device (master side)."""

    position_mm: np.ndarray
    """Stylus tip position, shape (3,), in the device's base frame."""
    velocity_mm_s: np.ndarray
    """Stylus tip velocity, shape (3,)."""
    time_s: float
    """Time of the reading on the rig's clock."""
    buttons: int = 0
    """Stylus button bit mask (bit 0 = the e-stop button on the real rig)."""
    force_n: np.ndarray | None = None
    """The force the device rendered at the time of the reading (after its own limits and
    ramps), shape (3,), N: what the user felt. None when the device does not report it (then it
    is the commanded force, limited)."""


@dataclass(frozen=True)
class SlaveReading:
    """One reading of the manipulator (slave side)."""

    position_mm: np.ndarray
    """End-effector tip position, shape (3,), in the arm's base frame."""
    time_s: float
    """Time of the reading on the rig's clock."""


@dataclass(frozen=True)
class ForceLimits:
    """What the master side can render. The lowest layer enforces the smaller of these and the
    configured limit, whatever the policy says."""

    max_force_n: float
    """Peak force magnitude."""
    max_continuous_force_n: float
    """Force magnitude that can be held indefinitely."""


@runtime_checkable
class MasterSide(Protocol):
    """Haptic device: position and velocity in, assistive force out."""

    @property
    def limits(self) -> ForceLimits:
        """What the device can render (a plain attribute or a property)."""
        ...

    def read(self) -> MasterReading: ...

    def command_force(self, force_n: np.ndarray) -> None:
        """Set the assistive force f_H. Implementations limit its magnitude and turn a non-finite
        value into zero force before it reaches the motors."""
        ...

    def zero_force(self) -> None: ...


@runtime_checkable
class SlaveSide(Protocol):
    """Manipulator: velocity command in, position out."""

    def read(self) -> SlaveReading: ...

    def command_velocity(self, velocity_mm_s: np.ndarray) -> None:
        """Set the tip velocity v_M. A real arm stops by itself when commands stop."""
        ...

    def stop(self) -> None: ...


@runtime_checkable
class Camera(Protocol):
    """Scene camera: the task image is the episode's first frame."""

    def frame(self) -> np.ndarray:
        """The latest frame, HxWx3 uint8 BGR."""
        ...


# What some devices offer beyond the interface above; a rig uses it where its device has it
# (`isinstance(device, Rearmable)`), instead of probing attribute names.
@runtime_checkable
class Closeable(Protocol):
    """A device that holds something to release (a port, a servo thread, a capture)."""

    def close(self) -> None: ...


@runtime_checkable
class Rearmable(Protocol):
    """A master side with a latch (watchdog trip, stylus e-stop) that `rearm` clears."""

    def rearm(self) -> None: ...


@runtime_checkable
class WarningCounter(Protocol):
    """A master side that counts the warnings it carried on through (the Touch's HD_WARM_MOTORS)."""

    def warnings(self) -> dict[str, int]: ...


class ServoGap(Protocol):
    """What a `ServoStatus.status()` reports at least (`rig.touch.TouchStatus`)."""

    @property
    def max_servo_gap_s(self) -> float:
        """Longest time between two servo ticks, s."""
        ...


@runtime_checkable
class ServoStatus(Protocol):
    """A master side with its own servo loop, whose largest gap it reports (the Touch)."""

    def status(self) -> ServoGap: ...


@runtime_checkable
class SceneCamera(Protocol):
    """A camera that renders the task's scene (`rig.synthetic_camera.SyntheticCamera`): told where
    the ball of the episode's direction is."""

    def frame(self) -> np.ndarray: ...

    def set_scene(self, direction: int, progress: float = 0.0, *, new_episode: bool = False) -> None: ...


@runtime_checkable
class SeededCamera(Protocol):
    """A camera with random state (`rig.synthetic_camera.SyntheticCamera`): its appearance and
    noise generators, saved and restored with the rig's so a repeated episode sees the same
    task image."""

    def frame(self) -> np.ndarray: ...

    def get_state(self) -> dict[str, Any]: ...

    def set_state(self, state: dict[str, Any]) -> None: ...


@runtime_checkable
class Clock(Protocol):
    """Paces the control loop. The simulator's clock advances the physics by one period; the
    real-time clock sleeps until the next deadline on perf_counter and counts overruns."""

    @property
    def period_s(self) -> float:
        """The control period, s (a plain attribute or a property)."""
        ...

    def tick(self) -> None:
        """Block until the next control period (and, in simulation, advance the physics)."""
        ...

    def now(self) -> float: ...


@dataclass
class EpisodeSetup:
    """What the rig tells the controller at the start of an episode."""

    direction: int
    """+1 for initial point -> goal, -1 for the way back."""
    start_master_mm: np.ndarray
    goal_master_mm: np.ndarray
    start_slave_mm: np.ndarray
    goal_slave_mm: np.ndarray
    goal_tolerance_mm: float
    """The episode succeeds when the manipulator tip is this close to goal_slave_mm."""
    info: dict[str, Any] = field(default_factory=dict)
    """Anything the rig wants stored with the episode (demo index, jitter figures, ...)."""


@runtime_checkable
class Rig(Protocol):
    """Both sides, the camera and the clock of one teleoperation set-up. Its members are read
    (plain attributes or properties), never replaced by the loop."""

    @property
    def master(self) -> MasterSide: ...

    @property
    def slave(self) -> SlaveSide: ...

    @property
    def clock(self) -> Clock: ...

    @property
    def camera(self) -> Camera | None:
        """The scene camera whose `frame()` is the task image (the camera task source,
        `controller.camera_task`), or None: the rig has no camera and only the given task source
        applies. None on the simulator built without one (`SimRig(camera=None)`), on the emulated rig
        without a synthetic camera seed and on the real rig without `RigConfig.camera`; else a
        `rig.synthetic_camera.SyntheticCamera` (simulator, emulated rig: also a `SceneCamera` and a
        `SeededCamera`) or the real rig's `rig.camera.WebcamCamera`. Fixed for the rig's life."""
        ...

    def begin_episode(self, direction: int) -> EpisodeSetup:
        """Bring both sides to the start of an episode in `direction` and return its geometry."""
        ...

    def end_episode(self) -> dict[str, Any]:
        """Zero the force, stop the arm; return per-episode diagnostics (e.g. loop jitter)."""
        ...

    def close(self) -> None: ...


@runtime_checkable
class FaultLog(Protocol):
    """A rig that keeps a log of the faults it saw and has an e-stop latch (`rig.real.RealRig`,
    the emulated rig); the simulator has neither. The engine asks `isinstance(rig, FaultLog)`."""

    faults: list[str]
    """Every fault, oldest first."""

    @property
    def estopped(self) -> bool: ...


@runtime_checkable
class SeededRig(Protocol):
    """A rig with random state: `rng`, the numpy Generator of its draws (the simulator, the
    emulated rig; a person at the real rig has none)."""

    @property
    def rng(self) -> np.random.Generator: ...

    @property
    def camera(self) -> Camera | None: ...


def _seeded(rig: object) -> SeededRig:
    if not isinstance(rig, SeededRig):
        raise TypeError(
            f"{type(rig).__name__} has no random state to save or restore (a seeded rig has `rng`, "
            "a numpy Generator, and `camera`: the simulator, the emulated rig)"
        )
    return rig


def rig_rng_state(rig: object) -> dict[str, Any]:
    """A seeded rig's random state (a `SeededRig`: the simulator, the emulated rig), JSON-ready;
    with a seeded camera, `{"rig": ..., "camera": ...}` (the camera's generators too). TypeError
    for a rig without random state."""
    seeded = _seeded(rig)
    state: dict[str, Any] = dict(seeded.rng.bit_generator.state)
    camera = seeded.camera
    return {"rig": state, "camera": camera.get_state()} if isinstance(camera, SeededCamera) else state


def set_rig_rng_state(rig: object, state: dict[str, Any] | None) -> None:
    """Restore what `rig_rng_state` gave (None: nothing to restore)."""
    if state is None:
        return
    seeded = _seeded(rig)
    if "camera" in state and "rig" in state:
        seeded.rng.bit_generator.state = state["rig"]
        camera = seeded.camera
        if isinstance(camera, SeededCamera):
            camera.set_state(state["camera"])
    else:
        seeded.rng.bit_generator.state = state


def xyz(point: object, what: str = "a point") -> tuple[float, float, float]:
    """A point (x, y, z), any sequence or array of three numbers, as three floats (the type of
    the geometry's fields). ValueError naming `what` if it does not hold three numbers."""
    values = tuple(float(v) for v in np.asarray(point, dtype=np.float64).reshape(-1))
    if len(values) != 3:
        raise ValueError(f"{what} must be three numbers (x, y, z), got {point!r}")
    return values[0], values[1], values[2]


def effective_force_limit(f_max_n: float, limits: ForceLimits) -> float:
    """The one force-limit rule: the largest assistive force magnitude of an episode is the
    protocol's f_max, capped by what the device can hold indefinitely,
    min(f_max_n, limits.max_continuous_force_n). The controller's action a (|a| <= 1) is mapped
    to a * this, and the reward's c is this (docs/rig.md). The simulator's limits equal the
    protocol's f_max, so there it is f_max itself."""
    cont = float(limits.max_continuous_force_n)
    if not (np.isfinite(cont) and cont > 0):
        return float(f_max_n)
    return float(min(float(f_max_n), cont))


def safe_force(force: np.ndarray, f_max: float) -> np.ndarray:
    """Limit a force by its magnitude (the ball of radius f_max); non-finite in, zero out.

    This is the lowest layer's limit: every master side calls it before a force reaches the motors.
    """
    f = np.asarray(force, dtype=np.float64).reshape(-1)
    if f.shape != (3,) or not np.all(np.isfinite(f)) or not np.isfinite(f_max) or f_max <= 0:
        return np.zeros(3)
    m = float(np.max(np.abs(f)))
    if m == 0.0:
        return f
    u = f / m  # scaled first, so |f| near the float limit does not overflow
    nu = float(np.sqrt(u @ u))
    if m * nu > f_max:
        f = u * (f_max / nu)
    return f
