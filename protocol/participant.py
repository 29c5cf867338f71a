"""Who sits at the master side, as the engine sees them: where their demonstrations come from,
the rig they drive, and what changes between episodes.

- `SimulatedParticipant`: a `rig.simulated_subject.SimulatedSubject` driving the simulator.
- `RigParticipant`: a subject at the real-time rig, `rig.real.RealRig` (a person at the Touch +
  Dobot) or `rig.emulated.EmulatedRig` (the simulated user on the emulated devices), built from a
  `RigConfig`; `RigConfig.problems()` says what keeps a rig from running on this computer.
"""

from __future__ import annotations

import os
import threading
import time
import weakref
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, Protocol, runtime_checkable

import numpy as np

from tahsc.controller.episode import EpisodeConfig, EpisodeResult, run_episode
from tahsc.rig.demos import Demo, DemoSet
from tahsc.rig.interface import Rig, RigFault
from tahsc.rig.simulated_subject import PracticedSimRig, SimulatedSubject


@runtime_checkable
class Participant(Protocol):
    """The engine's view of a subject at a rig."""

    rig_name: str
    """Stored with the session: `sim`, `emulated` or `real`."""

    def record_demonstrations(self, n_per_direction: int) -> DemoSet:
        """Familiarization: the subject's demonstrations in the simulator's demo format."""
        ...

    def make_rig(self, demos: DemoSet) -> Rig:
        """The rig the session drives (a simulator follows `demos`)."""
        ...

    def before_episode(self, rig: Rig, episodes_done: int) -> dict[str, Any]:
        """Called before every episode with the number of non-failed episodes done in the
        session; returns what to record in the episode's info."""
        ...

    def rng_state(self, rig: Rig) -> dict[str, Any] | None:
        """The rig's random state (JSON-ready), or None for a rig without one."""
        ...

    def set_rng_state(self, rig: Rig, state: dict[str, Any] | None) -> None: ...

    def describe(self) -> dict[str, Any]:
        """What to record about the participant (a simulated subject's traits)."""
        ...


class SimulatedParticipant:
    """A simulated subject driving the simulator."""

    rig_name = "sim"

    def __init__(self, subject: SimulatedSubject, rig_seed: int, camera_seed: int | None = None):
        """camera_seed: the simulator gets a `SyntheticCamera(camera_seed)` (the camera task
        source); None: no camera."""
        self.subject = subject
        self.rig_seed = int(rig_seed)
        self.camera_seed = None if camera_seed is None else int(camera_seed)

    @property
    def has_camera(self) -> bool:
        return self.camera_seed is not None

    def record_demonstrations(self, n_per_direction: int) -> DemoSet:
        return self.subject.demonstrations(n_per_direction)

    def make_rig(self, demos: DemoSet) -> PracticedSimRig:
        camera = None
        if self.camera_seed is not None:
            from tahsc.rig.synthetic_camera import SyntheticCamera

            camera = SyntheticCamera(self.camera_seed)
        return self.subject.make_rig(demos, seed=self.rig_seed, camera=camera)

    def before_episode(self, rig: Rig, episodes_done: int) -> dict[str, Any]:
        return {"k_u": self.subject.practise(rig, episodes_done)}  # type: ignore[arg-type]

    def rng_state(self, rig: Rig) -> dict[str, Any] | None:
        return _rig_rng_state(rig)

    def set_rng_state(self, rig: Rig, state: dict[str, Any] | None) -> None:
        _set_rig_rng_state(rig, state)

    def describe(self) -> dict[str, Any]:
        out = {"simulated": True, "traits": self.subject.traits.to_dict(),
               "demo_seed": self.subject.seed, "rig_seed": self.rig_seed,
               "duration_scale": self.subject.duration_scale}
        if self.camera_seed is not None:
            out["camera"] = {"kind": "synthetic", "seed": self.camera_seed}
        return out


def _rig_rng_state(rig: Any) -> dict[str, Any]:
    """The rig's RNG state; with a synthetic camera, `{"rig": ..., "camera": ...}` (the camera's
    appearance and noise generators too, so a repeated episode sees the same task image)."""
    state = rig.rng.bit_generator.state
    get = getattr(getattr(rig, "camera", None), "get_state", None)
    return {"rig": state, "camera": get()} if callable(get) else state


def _set_rig_rng_state(rig: Any, state: dict[str, Any] | None) -> None:
    if state is None:
        return
    if "camera" in state and "rig" in state:
        rig.rng.bit_generator.state = state["rig"]
        set_camera = getattr(getattr(rig, "camera", None), "set_state", None)
        if callable(set_camera):
            set_camera(state["camera"])
    else:
        rig.rng.bit_generator.state = state


# ---- a subject at the real-time rig (real or emulated) ------------------------------------------
RIG_KINDS = ("emulated", "real")
PORT_ENV = "TAHSC_DOBOT_PORT"
CAMERA_ENV = "TAHSC_CAMERA"
DEMOS_ENV = "TAHSC_RIG_DEMOS"


class RecordingStopped(RuntimeError):
    """The familiarization recording, or the calibration of x after it, was stopped (the app's
    pause or e-stop); nothing of it is kept and it starts over when the session continues."""


@dataclass(frozen=True)
class RigConfig:
    """How to build the rig a `RigParticipant` drives. No field names a person.

    kind: `emulated` (`rig.emulated.EmulatedRig`: the Dobot emulator on a pty, the same `RealRig`
    code) or `real` (`rig.real.RealRig` on the Touch, the Dobot and, optionally, the webcam).
    """

    kind: str = "emulated"
    master: str = "simulated"
    """emulated: `simulated` (the simulated user in wall time) or `touch-stub` (a TouchDevice on
    the stub libHD, whose stylus follows a fixed path: it never reaches a goal); real: `touch`."""
    port: str | None = None
    """real: the Dobot's serial port (None = $TAHSC_DOBOT_PORT, else /dev/ttyUSB0)."""
    libhd: str | None = None
    """libHD.so (None = $TAHSC_LIBHD, else the system's); touch-stub: None = build the stub."""
    camera: int | str | None = None
    """real: the scene camera (index, /dev/videoN); None = no camera (the engine's task code is
    the given one, it needs no image)."""
    period_s: float = 0.01
    """Control period, s (100 Hz)."""
    move_speed_mm_s: float | None = None
    """Speed of the arm's move to each start pose; None = 50 mm/s real, 100 mm/s emulated."""
    start_tolerance_mm: float | None = None
    """real: each episode waits (zero force) until the stylus is this close to the start point,
    so the arm never jumps to wherever the stylus is; None = 10 mm on the real rig, no wait on
    the emulated one."""
    start_timeout_s: float = 60.0
    """real: how long that wait may take (then the episode is failed and repeated), s."""
    geometry_demos: str | None = None
    """real: demonstrations (`.npz`) whose mean first/last points are the start and goal of each
    direction, and whose extent sizes the arm's workspace box; None = the shipped default demos.
    Must be recorded with the protocol's teleoperation map."""
    workspace_mm: tuple[tuple[float, float], tuple[float, float], tuple[float, float]] | None = None
    """real: the arm's workspace box (x, y, z ranges, arm base frame); None =
    `rig.real.task_workspace` of the geometry demos. Measure the set-up and narrow it."""
    max_attempts: int = 5
    """Familiarization: consecutive attempts at one demonstration before giving up."""

    def __post_init__(self) -> None:
        if self.kind not in RIG_KINDS:
            raise ValueError(f"rig kind must be one of {', '.join(RIG_KINDS)}, got {self.kind!r}")
        masters = ("simulated", "touch-stub") if self.kind == "emulated" else ("touch",)
        if self.master not in masters:
            raise ValueError(f"the {self.kind} rig's master side is one of {', '.join(masters)}, "
                             f"got {self.master!r}")
        if not self.period_s > 0 or self.max_attempts < 1:
            raise ValueError("period_s must be > 0 and max_attempts >= 1")

    @classmethod
    def real_from_env(cls, **overrides: Any) -> RigConfig:
        """The real rig as this computer's environment names it: the Dobot port from
        $TAHSC_DOBOT_PORT (default /dev/ttyUSB0), libHD from $TAHSC_LIBHD (else the system's),
        the camera from $TAHSC_CAMERA (index or path; default none), the geometry demos from
        $TAHSC_RIG_DEMOS (default: the shipped demos)."""
        camera: int | str | None = os.environ.get(CAMERA_ENV) or None
        if isinstance(camera, str) and camera.isdigit():
            camera = int(camera)
        values: dict[str, Any] = {"kind": "real", "master": "touch",
                                  "port": os.environ.get(PORT_ENV) or "/dev/ttyUSB0",
                                  "libhd": os.environ.get("TAHSC_LIBHD") or None, "camera": camera,
                                  "geometry_demos": os.environ.get(DEMOS_ENV) or None}
        values.update(overrides)
        return cls(**values)

    @property
    def dobot_port(self) -> str:
        return self.port or os.environ.get(PORT_ENV) or "/dev/ttyUSB0"

    def describe(self) -> dict[str, Any]:
        """The configuration as recorded with the session: device kinds, ports, emulated or
        not. File paths are reduced to their file name (a path may hold a user's name)."""
        def name_of(value: Any) -> Any:
            if value is None or isinstance(value, int) or str(value).startswith("/dev/"):
                return value
            return os.path.basename(str(value))

        out: dict[str, Any] = {
            "rig": self.kind, "emulated": self.kind == "emulated", "master": self.master,
            "slave": "dobot-emulator" if self.kind == "emulated" else "dobot-magician",
            "dobot_port": "emulator pty" if self.kind == "emulated" else self.dobot_port,
            "libhd": (None if self.master == "simulated" else
                      name_of(self.libhd) or ("stub, built here" if self.master == "touch-stub"
                                              else "$TAHSC_LIBHD or the system's")),
            "camera": name_of(self.camera), "period_s": self.period_s,
            "move_speed_mm_s": self.move_speed(), "start_tolerance_mm": self.start_tolerance(),
            "max_attempts": self.max_attempts,
        }
        if self.kind == "real":
            out.update(start_timeout_s=self.start_timeout_s,
                       geometry_demos=name_of(self.geometry_demos) or "shipped default demos",
                       workspace_mm=None if self.workspace_mm is None else
                       [list(r) for r in self.workspace_mm])
        return out

    def move_speed(self) -> float:
        if self.move_speed_mm_s is not None:
            return float(self.move_speed_mm_s)
        return 50.0 if self.kind == "real" else 100.0

    def start_tolerance(self) -> float | None:
        if self.kind == "real":
            return 10.0 if self.start_tolerance_mm is None else float(self.start_tolerance_mm)
        return self.start_tolerance_mm

    # ---- can it run here? --------------------------------------------------------------------
    def problems(self) -> list[str]:
        """What keeps this rig from running on this computer, one line each (empty: it can).
        Presence checks only, cheap enough for every page render: the emulator needs a
        pseudo-terminal; the real rig the Dobot's port (readable, writable), libHD and the
        camera device if one is configured. `tahsc rig check` opens the devices."""
        if self.kind == "emulated":
            out = _emulator_problems()
            if self.master == "touch-stub" and self.libhd is None:
                from tahsc.rig.touch.stub import find_c_compiler

                if find_c_compiler() is None:
                    out.append("the Touch stub needs a C compiler (install gcc) or a built libhd")
            return out
        out = []
        port = self.dobot_port
        if not os.path.exists(port):
            out.append(f"no Dobot serial port at {port} (plug the arm in, see `dmesg | tail`; "
                       f"set ${PORT_ENV} to its port)")
        elif not os.access(port, os.R_OK | os.W_OK):
            out.append(f"no permission to open {port}: add your user to the dialout group "
                       "(sudo usermod -aG dialout $USER, then log in again)")
        libhd = _find_libhd(self.libhd, os.environ.get("TAHSC_LIBHD"))
        if libhd is None:
            out.append("libHD.so (OpenHaptics) not found: install OpenHaptics and the Touch "
                       "driver, or set $TAHSC_LIBHD")
        elif os.sep in libhd and not os.path.exists(libhd):
            out.append(f"libHD.so not found at {libhd} ($TAHSC_LIBHD)")
        if self.geometry_demos is not None and not os.path.exists(self.geometry_demos):
            out.append(f"no geometry demonstrations at {self.geometry_demos} (${DEMOS_ENV})")
        cam = self.camera
        if cam is not None:
            path = f"/dev/video{cam}" if isinstance(cam, int) else str(cam)
            if not os.path.exists(path):
                out.append(f"no camera at {path} (see `v4l2-ctl --list-devices`; set "
                           f"${CAMERA_ENV}, or leave it empty for no camera)")
        return out


_LIBHD_CACHE: dict[tuple[str | None, str | None], tuple[float, str | None]] = {}


def _find_libhd(path: str | None, env: str | None) -> str | None:
    """Where libHD is (cached for 30 s: the system lookup runs ldconfig)."""
    key = (path, env)
    hit = _LIBHD_CACHE.get(key)
    if hit is not None and time.monotonic() - hit[0] < 30.0:
        return hit[1]
    from tahsc.rig.touch.hd_api import find_hd_library

    try:
        found: str | None = find_hd_library(path)
    except RigFault:
        found = None
    _LIBHD_CACHE[key] = (time.monotonic(), found)
    return found


def _emulator_problems() -> list[str]:
    try:
        import serial  # noqa: F401  (the Dobot driver's pyserial)
    except ImportError:
        return ["pyserial is not installed (the Dobot driver needs it)"]
    try:
        master, slave = os.openpty()
    except (AttributeError, OSError) as e:
        return [f"this system gives no pseudo-terminal for the Dobot emulator ({e})"]
    os.close(master)
    os.close(slave)
    return []


class RigParticipant:
    """A subject at the real-time rig: a person at the Touch + Dobot (`RigConfig(kind="real")`),
    or the simulated user at the emulated rig (`kind="emulated"` with a `SimulatedSubject`).

    - Familiarization (`record_demonstrations`): unassisted teleoperated episodes on the rig; the
      master (and arm) trajectory of every episode whose arm reached the goal becomes a
      demonstration, resampled onto a uniform `period_s` grid from the samples' measured times,
      in the simulator's demo format. A failed or unsuccessful attempt is repeated (at most
      `max_attempts` in a row).
    - The rig is built once (on the first call that needs it), kept open between episodes and
      blocks, and closed by `close()` (force zeroed, arm force-stopped and disconnected; the
      emulator stopped); also when the participant is garbage-collected or the process exits.
    - `estop()` reaches the rig from any thread (`RealRig.estop`): force off, arm force-stopped
      now; latched until `clear_estop()`.
    - The emulated rig's simulated user follows the subject's own (seeded) demonstrations, as in
      the simulator, and practises (its vigour grows with the episodes done, recorded as `k_u`);
      the recorded demonstrations are the session's data. A person has no random state
      (`rng_state` is None).
    """

    def __init__(self, config: RigConfig, *, episode: EpisodeConfig | None = None,
                 subject: SimulatedSubject | None = None, rig_seed: int = 0,
                 n_intended: int = 10, synthetic_camera_seed: int | None = None):
        """episode: the protocol's episode settings (time limit, teleoperation map) for the
        recording episodes; subject: the simulated user of the emulated rig (its traits and
        demonstrations); rig_seed: the emulated rig's RNG (demo draws, tremor); n_intended: how
        many of the subject's own demonstrations per direction the simulated user follows;
        synthetic_camera_seed: the emulated rig's scene camera, a `SyntheticCamera` with this seed
        (the camera task source); None: no camera. The real rig's camera is `config.camera`."""
        if config.kind == "real" and subject is not None:
            raise ValueError("a simulated subject drives the emulated rig, not the real one")
        if config.kind == "emulated" and config.master == "simulated" and subject is None:
            raise ValueError("the emulated rig's simulated master needs a SimulatedSubject")
        if config.kind == "real" and synthetic_camera_seed is not None:
            raise ValueError("the real rig's camera is the webcam (RigConfig.camera), not a synthetic one")
        self.synthetic_camera_seed = None if synthetic_camera_seed is None else int(synthetic_camera_seed)
        self.config = config
        self.episode = episode or EpisodeConfig()
        self.subject = subject
        self.rig_seed = int(rig_seed)
        self.n_intended = int(n_intended)
        self.rig_name = config.kind
        self._rig: Any = None
        self._finalizer: weakref.finalize | None = None
        self._lock = threading.Lock()
        self.should_stop: Callable[[], bool] | None = None
        self.on_step: Callable[[int, np.ndarray], None] | None = None
        self.recordings: list[dict[str, Any]] = []
        """One row per familiarization attempt: direction, outcome, duration, fault."""

    # ---- the rig -----------------------------------------------------------------------------
    @property
    def rig(self) -> Any:
        """The open rig, or None."""
        return self._rig

    @property
    def simulated(self) -> bool:
        return self.subject is not None

    @property
    def has_camera(self) -> bool:
        """The rig has a scene camera (the real rig's webcam, the emulated rig's synthetic one)."""
        return (self.config.camera is not None if self.config.kind == "real"
                else self.synthetic_camera_seed is not None)

    def observe(self, *, should_stop: Callable[[], bool] | None = None,
                on_step: Callable[[int, np.ndarray], None] | None = None) -> None:
        """Hooks for the familiarization recording (the engine gives none there): a stop test
        (the app's pause) and a live view."""
        self.should_stop, self.on_step = should_stop, on_step

    def open(self) -> Any:
        """The rig, built on the first call (RigFault if a device cannot be opened)."""
        with self._lock:
            if self._rig is None:
                rig = self._build()
                self._rig = rig
                self._finalizer = weakref.finalize(self, _close_quietly, rig)
            return self._rig

    def _build(self) -> Any:
        c = self.config
        teleop = self.episode.teleop
        if c.kind == "emulated":
            from tahsc.rig.emulated import EmulatedRig

            demos = sim = None
            if self.subject is not None:
                demos = self.subject.demonstrations(self.n_intended)
                sim = replace(self.subject.sim, dt_s=c.period_s)
            camera = None
            if self.synthetic_camera_seed is not None:
                from tahsc.rig.synthetic_camera import SyntheticCamera

                camera = SyntheticCamera(self.synthetic_camera_seed)
            return EmulatedRig(c.master, demos=demos, sim_config=sim, seed=self.rig_seed,
                               period_s=c.period_s, xi=teleop.xi,
                               offset_mm=tuple(teleop.offset_mm), libhd=c.libhd,
                               move_speed_mm_s=c.move_speed(), camera=camera)
        from tahsc.rig.demos import default_demos
        from tahsc.rig.dobot import DobotConfig, DobotSlave, WorkspaceBox
        from tahsc.rig.real import RealRig, RigGeometry, task_workspace
        from tahsc.rig.realtime import RealTimeClock
        from tahsc.rig.touch import TouchConfig, TouchDevice

        ref = DemoSet.load(c.geometry_demos) if c.geometry_demos else default_demos()
        geometry = RigGeometry.from_demos(ref, xi=teleop.xi, offset_mm=tuple(teleop.offset_mm))
        box = (WorkspaceBox(*c.workspace_mm) if c.workspace_mm is not None
               else task_workspace(ref, geometry))
        touch = dobot = camera = None
        try:
            touch = TouchDevice(TouchConfig(), library=c.libhd)
            dobot = DobotSlave(DobotConfig(port=c.dobot_port, workspace=box))
            if c.camera is not None:
                from tahsc.rig.camera import WebcamCamera

                camera = WebcamCamera(c.camera)
            return RealRig(touch, dobot, camera, RealTimeClock(c.period_s), geometry,
                           move_speed_mm_s=c.move_speed(),
                           start_tolerance_mm=c.start_tolerance(),
                           start_timeout_s=c.start_timeout_s)
        except BaseException:
            for dev in (camera, dobot, touch):
                _close_quietly(dev)
            raise

    def close(self) -> None:
        """Zero the force, force-stop and disconnect the arm, close the devices (idempotent)."""
        with self._lock:
            rig, self._rig = self._rig, None
            finalizer, self._finalizer = self._finalizer, None
        if finalizer is not None:
            finalizer()  # closes `rig` (once)
        elif rig is not None:
            _close_quietly(rig)

    @property
    def closed(self) -> bool:
        return self._rig is None

    def estop(self, reason: str = "e-stop from the app") -> None:
        """Emergency stop of the open rig (any thread): force off, arm force-stopped; latched."""
        rig = self._rig
        if rig is not None:
            rig.estop(reason)

    def clear_estop(self) -> None:
        rig = self._rig
        if rig is not None:
            rig.clear_estop()

    # ---- Participant ----------------------------------------------------------------------------
    def record_demonstrations(self, n_per_direction: int) -> DemoSet:
        """Familiarization: `n_per_direction` unassisted episodes per direction that reached the
        goal, alternating directions, recorded from the rig. Raises RecordingStopped (the app's
        pause or e-stop) or RuntimeError (`max_attempts` attempts in a row did not reach the
        goal)."""
        if n_per_direction < 1:
            raise ValueError(f"n_per_direction must be >= 1, got {n_per_direction}")
        rig = self.open()
        config = replace(self.episode, sigma=0.0)
        dt = float(rig.clock.period_s)
        demos: list[Demo] = []
        self.recordings = []
        for k in range(2 * n_per_direction):
            direction = 1 if k % 2 == 0 else -1
            for attempt in range(1, self.config.max_attempts + 1):
                self._check_stop(rig)
                r = run_episode(rig, direction, None, config, should_stop=self.should_stop,
                                on_step=self.on_step)
                self.recordings.append({
                    "direction": direction, "attempt": attempt, "outcome": r.outcome,
                    "duration_s": r.duration_s, "steps": r.steps,
                    "fault": r.info.get("fault") or r.info.get("stopped")})
                self._check_stop(rig)
                demo = _demo_of(r, dt) if r.outcome == "successful" else None
                if demo is not None:
                    demos.append(demo)
                    break
            else:
                last = self.recordings[-1]
                raise RuntimeError(
                    f"familiarization: {self.config.max_attempts} attempts in a row at a "
                    f"demonstration in direction {direction:+d} did not reach the goal (last: "
                    f"{last['outcome']}{', ' + last['fault'] if last['fault'] else ''}); check "
                    "the rig and the subject's set-up, then continue the session")
        geo = rig.geometry
        meta = {"source": f"{self.config.kind}-rig-recording", "rig": self.config.describe(),
                "xi": float(geo.xi), "offset_mm": [float(v) for v in geo.offset_mm],
                "arm_xi": float(geo.arm_xi), "arm_offset_mm": [float(v) for v in geo.arm_offset_mm],
                "attempts": self.recordings}
        if self.subject is not None:
            meta.update(traits=self.subject.traits.to_dict(), demo_seed=self.subject.seed)
        return DemoSet(demos=demos, dt_s=dt, meta=meta)

    def _check_stop(self, rig: Any) -> None:
        if getattr(rig, "estopped", False):
            raise RecordingStopped("the familiarization recording was stopped by the e-stop")
        if self.should_stop is not None and self.should_stop():
            raise RecordingStopped("the familiarization recording was stopped by the operator")

    def make_rig(self, demos: DemoSet) -> Any:
        """The open rig (built if this is a resumed session). The rig keeps the task geometry
        it was built with; on the emulated rig the simulated user keeps following the
        subject's own demonstrations (`demos`, the recorded ones, are the session's data)."""
        return self.open()

    def before_episode(self, rig: Any, episodes_done: int) -> dict[str, Any]:
        info: dict[str, Any] = {"rig_faults_before": len(getattr(rig, "faults", ()))}
        if self.config.kind == "real":
            info["dobot_port"] = self.config.dobot_port
        user = getattr(rig, "user", None)
        if self.subject is not None and user is not None:
            k_u = self.subject.traits.k_u_after(episodes_done)  # the practice effect
            user.user.config = replace(user.user.config, k_u=float(k_u))
            info["k_u"] = float(k_u)
        return info

    def rng_state(self, rig: Any) -> dict[str, Any] | None:
        if self.subject is None or rig is None:
            return None  # a person has no random state to restore
        return _rig_rng_state(rig)

    def set_rng_state(self, rig: Any, state: dict[str, Any] | None) -> None:
        if self.subject is not None and rig is not None:
            _set_rig_rng_state(rig, state)

    def describe(self) -> dict[str, Any]:
        out: dict[str, Any] = {"simulated": self.subject is not None, **self.config.describe()}
        if self.subject is not None:
            out.update(traits=self.subject.traits.to_dict(), demo_seed=self.subject.seed,
                       rig_seed=self.rig_seed, duration_scale=self.subject.duration_scale,
                       intended_demos_per_direction=self.n_intended)
        if self.synthetic_camera_seed is not None:
            out["camera"] = {"kind": "synthetic", "seed": self.synthetic_camera_seed}
        return out


def _demo_of(result: EpisodeResult, dt: float) -> Demo | None:
    """The episode's master and arm trajectories on a uniform `dt` grid (linear interpolation
    over the samples' measured times), or None if it is shorter than two grid points."""
    s = result.samples
    if len(s) < 2:
        return None
    t = s[:, 0] - s[0, 0]
    n = int(np.floor(t[-1] / dt + 1e-9)) + 1
    if n < 2:
        return None
    grid = np.arange(n) * dt
    def on_grid(cols: slice) -> np.ndarray:
        block = s[:, cols]
        return np.stack([np.interp(grid, t, block[:, i]) for i in range(3)], axis=1)

    return Demo(haptic_mm=on_grid(slice(1, 4)), manip_mm=on_grid(slice(10, 13)),
                direction=int(result.direction))


def _close_quietly(device: Any) -> None:
    close = getattr(device, "close", None)
    if callable(close):
        try:
            close()
        except Exception:  # noqa: BLE001 - closing must go on
            pass
