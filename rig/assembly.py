"""Rig assembly: a subject at the real-time rig, as the study engine asks for one.

- `RigConfig`: how to build the rig (kind, master side, the Dobot's port, libHD, camera, the
  task's geometry demos); `RigConfig.real_from_env()` reads this computer's environment
  ($TAHSC_DOBOT_PORT, $TAHSC_LIBHD, $TAHSC_CAMERA, $TAHSC_RIG_DEMOS); `RigConfig.problems()`
  says what keeps it from running here (`rig.probe`).
- `RigParticipant`: the engine's participant at that rig, `rig.real.RealRig` (a person at the
  Touch + Dobot) or `rig.emulated.EmulatedRig` (the simulated user on the emulated devices). It
  implements the engine's `Participant` interface (`protocol.participant`) structurally: rig/
  imports nothing of protocol/.
- `participant(kind, ...)`: the one entry point protocol/ uses.

The device modules (`rig.touch`, `rig.dobot`, `rig.realtime`, `rig.real`, `rig.emulated`, the
webcam) are optional dependencies of a study (libHD, a serial port): they are imported only inside
`RigParticipant._build`, so importing this module (and protocol/) loads none of them
(tests/test_rig_layering.py). docs/rig.md, "Rig assembly".
"""

from __future__ import annotations

import os
import threading
import weakref
from collections.abc import Callable
from dataclasses import dataclass, replace
from enum import StrEnum
from typing import TYPE_CHECKING, Any

import numpy as np

from tahsc.controller.episode import EpisodeConfig, EpisodeResult, run_episode
from tahsc.rig.demos import Demo, DemoSet, default_demos
from tahsc.rig.interface import FaultLog, RecordingStopped, Rig, rig_rng_state, set_rig_rng_state, xyz
from tahsc.rig.probe import (
    CAMERA_ENV,
    DEFAULT_PORT,
    DEMOS_ENV,
    LIBHD_ENV,
    PORT_ENV,
    emulator_problems,
    parse_camera,
    real_rig_problems,
)
from tahsc.rig.simulated_subject import SimulatedSubject
from tahsc.rig.synthetic_camera import SyntheticCamera
from tahsc.vocabulary import Outcome, RigKind, Samples

if TYPE_CHECKING:  # the device modules, for the annotations only
    from tahsc.rig.emulated import RealTimeUser
    from tahsc.rig.real import RealRig


class MasterKind(StrEnum):
    """Who or what is at the master side of a real-time rig."""

    SIMULATED = "simulated"
    """The simulated user, in wall time (emulated rig)."""
    TOUCH_STUB = "touch-stub"
    """A `TouchDevice` on the stub libHD, its stylus on a fixed path (emulated rig)."""
    TOUCH = "touch"
    """The real Touch (real rig)."""


MASTERS: dict[RigKind, tuple[MasterKind, ...]] = {
    RigKind.EMULATED: (MasterKind.SIMULATED, MasterKind.TOUCH_STUB),
    RigKind.REAL: (MasterKind.TOUCH,),
}
"""The master sides each real-time rig kind takes (the first is the default)."""


@dataclass(frozen=True)
class RigConfig:
    """How to build the rig a `RigParticipant` drives. No field names a person.

    kind: `emulated` (`rig.emulated.EmulatedRig`: the Dobot emulator on a pty, the same `RealRig`
    code) or `real` (`rig.real.RealRig` on the Touch, the Dobot and, optionally, the webcam);
    a `RigKind` or its value.
    """

    kind: RigKind = RigKind.EMULATED
    master: MasterKind = MasterKind.SIMULATED
    """emulated: `simulated` (the simulated user in wall time) or `touch-stub` (a TouchDevice on
    the stub libHD, whose stylus follows a fixed path: it never reaches a goal); real: `touch`.
    A `MasterKind` or its value."""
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
        try:
            kind = RigKind.parse(self.kind)
        except ValueError:
            kind = None
        if kind not in MASTERS:
            raise ValueError(f"rig kind must be one of {', '.join(MASTERS)}, got {self.kind!r}")
        object.__setattr__(self, "kind", kind)
        masters = MASTERS[kind]
        if self.master not in masters:
            raise ValueError(f"the {kind} rig's master side is one of {', '.join(masters)}, got {str(self.master)!r}")
        object.__setattr__(self, "master", MasterKind(self.master))
        if not self.period_s > 0 or self.max_attempts < 1:
            raise ValueError("period_s must be > 0 and max_attempts >= 1")

    @classmethod
    def for_kind(cls, kind: RigKind | str) -> RigConfig:
        """The default configuration of a rig kind: the emulated rig with the simulated user,
        or the real rig as this computer's environment names it (`real_from_env`)."""
        parsed = RigKind.parse(kind)
        return cls.real_from_env() if parsed is RigKind.REAL else cls(kind=parsed)

    @classmethod
    def real_from_env(cls, **overrides: Any) -> RigConfig:
        """The real rig as this computer's environment names it: the Dobot port from
        $TAHSC_DOBOT_PORT (default /dev/ttyUSB0), libHD from $TAHSC_LIBHD (else the system's),
        the camera from $TAHSC_CAMERA (index or path; default none), the geometry demos from
        $TAHSC_RIG_DEMOS (default: the shipped demos)."""
        text = os.environ.get(CAMERA_ENV)
        camera = parse_camera(text) if text else None
        values: dict[str, Any] = {
            "kind": RigKind.REAL,
            "master": MasterKind.TOUCH,
            "port": os.environ.get(PORT_ENV) or DEFAULT_PORT,
            "libhd": os.environ.get(LIBHD_ENV) or None,
            "camera": camera,
            "geometry_demos": os.environ.get(DEMOS_ENV) or None,
        }
        values.update(overrides)
        return cls(**values)

    @property
    def dobot_port(self) -> str:
        return self.port or os.environ.get(PORT_ENV) or DEFAULT_PORT

    @property
    def simulated_master(self) -> bool:
        """The master side is the simulated user (it needs a `SimulatedSubject`)."""
        return self.master is MasterKind.SIMULATED

    def describe(self) -> dict[str, Any]:
        """The configuration as recorded with the session: device kinds, ports, emulated or
        not. File paths are reduced to their file name (a path may hold a user's name)."""

        def name_of(value: Any) -> Any:
            if value is None or isinstance(value, int) or str(value).startswith("/dev/"):
                return value
            return os.path.basename(str(value))

        emulated = self.kind is RigKind.EMULATED
        out: dict[str, Any] = {
            "rig": self.kind.value,
            "emulated": emulated,
            "master": self.master.value,
            "slave": "dobot-emulator" if emulated else "dobot-magician",
            "dobot_port": "emulator pty" if emulated else self.dobot_port,
            "libhd": (
                None
                if self.master is MasterKind.SIMULATED
                else name_of(self.libhd)
                or ("stub, built here" if self.master is MasterKind.TOUCH_STUB else "$TAHSC_LIBHD or the system's")
            ),
            "camera": name_of(self.camera),
            "period_s": self.period_s,
            "move_speed_mm_s": self.move_speed(),
            "start_tolerance_mm": self.start_tolerance(),
            "max_attempts": self.max_attempts,
        }
        if self.kind is RigKind.REAL:
            out.update(
                start_timeout_s=self.start_timeout_s,
                geometry_demos=name_of(self.geometry_demos) or "shipped default demos",
                workspace_mm=None if self.workspace_mm is None else [list(r) for r in self.workspace_mm],
            )
        return out

    def move_speed(self) -> float:
        if self.move_speed_mm_s is not None:
            return float(self.move_speed_mm_s)
        return 50.0 if self.kind is RigKind.REAL else 100.0

    def start_tolerance(self) -> float | None:
        if self.kind is RigKind.REAL:
            return 10.0 if self.start_tolerance_mm is None else float(self.start_tolerance_mm)
        return self.start_tolerance_mm

    def problems(self) -> list[str]:
        """What keeps this rig from running on this computer, one line each (empty: it can).
        Presence checks only (`rig.probe`), cheap enough for every page render; `tahsc rig
        check` opens the devices."""
        if self.kind is RigKind.EMULATED:
            return emulator_problems(touch_stub=self.master is MasterKind.TOUCH_STUB, libhd=self.libhd)
        return real_rig_problems(
            port=self.dobot_port, libhd=self.libhd, geometry_demos=self.geometry_demos, camera=self.camera
        )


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

    def __init__(
        self,
        config: RigConfig,
        *,
        episode: EpisodeConfig | None = None,
        subject: SimulatedSubject | None = None,
        rig_seed: int = 0,
        n_intended: int = 10,
        synthetic_camera_seed: int | None = None,
    ) -> None:
        """episode: the protocol's episode settings (time limit, teleoperation map) for the
        recording episodes; subject: the simulated user of the emulated rig (its traits and
        demonstrations); rig_seed: the emulated rig's RNG (demo draws, tremor); n_intended: how
        many of the subject's own demonstrations per direction the simulated user follows;
        synthetic_camera_seed: the emulated rig's scene camera, a `SyntheticCamera` with this seed
        (the camera task source); None: no camera. The real rig's camera is `config.camera`."""
        if config.kind is RigKind.REAL and subject is not None:
            raise ValueError("a simulated subject drives the emulated rig, not the real one")
        if config.kind is RigKind.EMULATED and config.simulated_master and subject is None:
            raise ValueError("the emulated rig's simulated master needs a SimulatedSubject")
        if config.kind is RigKind.REAL and synthetic_camera_seed is not None:
            raise ValueError("the real rig's camera is the webcam (RigConfig.camera), not a synthetic one")
        self.synthetic_camera_seed = None if synthetic_camera_seed is None else int(synthetic_camera_seed)
        self.config = config
        self.episode = episode or EpisodeConfig()
        self.subject = subject
        self.rig_seed = int(rig_seed)
        self.n_intended = int(n_intended)
        self.rig_name: str = config.kind.value
        self._rig: RealRig | None = None
        self._user: RealTimeUser | None = None
        self._finalizer: weakref.finalize[[Callable[[], object]], RigParticipant] | None = None
        self._lock = threading.Lock()
        self.should_stop: Callable[[], bool] | None = None
        self.on_step: Callable[[int, np.ndarray], None] | None = None
        self.recordings: list[dict[str, Any]] = []
        """One row per familiarization attempt: direction, outcome, duration, fault."""

    # ---- the rig -----------------------------------------------------------------------------
    @property
    def rig(self) -> RealRig | None:
        """The open rig, or None."""
        return self._rig

    @property
    def simulated(self) -> bool:
        return self.subject is not None

    @property
    def has_camera(self) -> bool:
        """The rig has a scene camera (the real rig's webcam, the emulated rig's synthetic one)."""
        return (
            self.config.camera is not None
            if self.config.kind is RigKind.REAL
            else self.synthetic_camera_seed is not None
        )

    def observe(
        self, *, should_stop: Callable[[], bool] | None = None, on_step: Callable[[int, np.ndarray], None] | None = None
    ) -> None:
        """Hooks for the familiarization recording (the engine gives none there): a stop test
        (the app's pause) and a live view."""
        self.should_stop, self.on_step = should_stop, on_step

    def open(self) -> RealRig:
        """The rig, built on the first call (RigFault if a device cannot be opened)."""
        with self._lock:
            if self._rig is None:
                rig = self._build()
                self._rig = rig
                self._finalizer = weakref.finalize(self, _close_quietly, rig.close)
            return self._rig

    def _build(self) -> RealRig:
        # The device modules are imported here, and only here: they are optional dependencies
        # (libHD, a serial port) that protocol/ must not load (docs/rig.md, "Rig assembly").
        c = self.config
        teleop = self.episode.teleop
        if c.kind is RigKind.EMULATED:
            from tahsc.rig.emulated import EmulatedRig

            demos = sim = None
            if self.subject is not None:
                demos = self.subject.demonstrations(self.n_intended)
                sim = replace(self.subject.sim, dt_s=c.period_s)
            scene = None if self.synthetic_camera_seed is None else SyntheticCamera(self.synthetic_camera_seed)
            rig = EmulatedRig(
                c.master.value,
                demos=demos,
                sim_config=sim,
                seed=self.rig_seed,
                period_s=c.period_s,
                xi=teleop.xi,
                offset_mm=xyz(teleop.offset_mm, "the teleoperation map's offset_mm"),
                libhd=c.libhd,
                move_speed_mm_s=c.move_speed(),
                camera=scene,
            )
            self._user = rig.user
            return rig
        from tahsc.rig.camera import WebcamCamera
        from tahsc.rig.dobot import DobotConfig, DobotSlave, WorkspaceBox
        from tahsc.rig.real import RealRig, RigGeometry, task_workspace
        from tahsc.rig.realtime import RealTimeClock
        from tahsc.rig.touch import TouchConfig, TouchDevice

        ref = DemoSet.load(c.geometry_demos) if c.geometry_demos else default_demos()
        geometry = RigGeometry.from_demos(
            ref, xi=teleop.xi, offset_mm=xyz(teleop.offset_mm, "the teleoperation map's offset_mm")
        )
        box = WorkspaceBox(*c.workspace_mm) if c.workspace_mm is not None else task_workspace(ref, geometry)
        touch: TouchDevice | None = None
        dobot: DobotSlave | None = None
        camera: WebcamCamera | None = None
        try:
            touch = TouchDevice(TouchConfig(), library=c.libhd)
            dobot = DobotSlave(DobotConfig(port=c.dobot_port, workspace=box))
            if c.camera is not None:
                camera = WebcamCamera(c.camera)
            return RealRig(
                touch,
                dobot,
                camera,
                RealTimeClock(c.period_s),
                geometry,
                move_speed_mm_s=c.move_speed(),
                start_tolerance_mm=c.start_tolerance(),
                start_timeout_s=c.start_timeout_s,
            )
        except BaseException:
            for dev in (camera, dobot, touch):
                if dev is not None:
                    _close_quietly(dev.close)
            raise

    def close(self) -> None:
        """Zero the force, force-stop and disconnect the arm, close the devices (idempotent)."""
        with self._lock:
            rig, self._rig = self._rig, None
            finalizer, self._finalizer = self._finalizer, None
            self._user = None
        if finalizer is not None:
            finalizer()  # closes `rig` (once)
        elif rig is not None:
            _close_quietly(rig.close)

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
                r = run_episode(rig, direction, None, config, should_stop=self.should_stop, on_step=self.on_step)
                self.recordings.append(
                    {
                        "direction": direction,
                        "attempt": attempt,
                        "outcome": r.outcome,
                        "duration_s": r.duration_s,
                        "steps": r.steps,
                        "fault": r.info.get("fault") or r.info.get("stopped"),
                    }
                )
                self._check_stop(rig)
                demo = _demo_of(r, dt) if r.outcome == Outcome.SUCCESSFUL else None
                if demo is not None:
                    demos.append(demo)
                    break
            else:
                last = self.recordings[-1]
                raise RuntimeError(
                    f"familiarization: {self.config.max_attempts} attempts in a row at a "
                    f"demonstration in direction {direction:+d} did not reach the goal (last: "
                    f"{last['outcome']}{', ' + last['fault'] if last['fault'] else ''}); check "
                    "the rig and the subject's set-up, then continue the session"
                )
        geo = rig.geometry
        meta = {
            "source": f"{self.config.kind.value}-rig-recording",
            "rig": self.config.describe(),
            "xi": float(geo.xi),
            "offset_mm": [float(v) for v in geo.offset_mm],
            "arm_xi": float(geo.arm_xi),
            "arm_offset_mm": [float(v) for v in geo.arm_offset_mm],
            "attempts": self.recordings,
        }
        if self.subject is not None:
            meta.update(traits=self.subject.traits.to_dict(), demo_seed=self.subject.seed)
        return DemoSet(demos=demos, dt_s=dt, meta=meta)

    def _check_stop(self, rig: RealRig) -> None:
        if rig.estopped:
            raise RecordingStopped("the familiarization recording was stopped by the e-stop")
        if self.should_stop is not None and self.should_stop():
            raise RecordingStopped("the familiarization recording was stopped by the operator")

    def make_rig(self, demos: DemoSet) -> RealRig:
        """The open rig (built if this is a resumed session). The rig keeps the task geometry
        it was built with; on the emulated rig the simulated user keeps following the
        subject's own demonstrations (`demos`, the recorded ones, are the session's data)."""
        return self.open()

    def before_episode(self, rig: Rig, episodes_done: int) -> dict[str, Any]:
        """The episode's participant info: the rig's fault count so far, the Dobot port (real
        rig), the simulated user's practised vigour `k_u` (emulated rig). `rig` is the one
        `make_rig` gave (the engine's `Participant` interface types it as any `Rig`)."""
        faults = rig.faults if isinstance(rig, FaultLog) else None
        if faults is None:
            raise TypeError(f"a rig participant runs episodes on its own rig (make_rig), not on a {type(rig).__name__}")
        info: dict[str, Any] = {"rig_faults_before": len(faults)}
        if self.config.kind is RigKind.REAL:
            info["dobot_port"] = self.config.dobot_port
        user = self._user if rig is self._rig else None
        if self.subject is not None and user is not None:
            k_u = self.subject.traits.k_u_after(episodes_done)  # the practice effect
            user.user.config = replace(user.user.config, k_u=float(k_u))
            info["k_u"] = float(k_u)
        return info

    def rng_state(self, rig: Rig | None) -> dict[str, Any] | None:
        if self.subject is None or rig is None:
            return None  # a person has no random state to restore
        return rig_rng_state(rig)

    def set_rng_state(self, rig: Rig | None, state: dict[str, Any] | None) -> None:
        if self.subject is not None and rig is not None:
            set_rig_rng_state(rig, state)

    def describe(self) -> dict[str, Any]:
        out: dict[str, Any] = {"simulated": self.subject is not None, **self.config.describe()}
        if self.subject is not None:
            out.update(
                traits=self.subject.traits.to_dict(),
                demo_seed=self.subject.seed,
                rig_seed=self.rig_seed,
                duration_scale=self.subject.duration_scale,
                intended_demos_per_direction=self.n_intended,
            )
        if self.synthetic_camera_seed is not None:
            out["camera"] = {"kind": "synthetic", "seed": self.synthetic_camera_seed}
        return out


def participant(
    kind: RigKind | str | RigConfig,
    *,
    episode: EpisodeConfig | None = None,
    subject: SimulatedSubject | None = None,
    rig_seed: int = 0,
    n_intended: int = 10,
    synthetic_camera_seed: int | None = None,
) -> RigParticipant:
    """A participant on the real-time rig of kind `kind` (or built from a `RigConfig`): the
    emulated rig's default is the simulated user (`subject`, its `rig_seed`, following
    `n_intended` of its demonstrations per direction, with a synthetic camera if
    `synthetic_camera_seed` is given); the real rig's is `RigConfig.real_from_env()`, the person
    at the Touch (`subject` and the synthetic camera do not apply there and are not used; nor is
    `subject` on the emulated rig's Touch stub master). `episode`: the protocol's episode
    settings for the recording episodes. Nothing is opened until the engine asks for the rig."""
    config = kind if isinstance(kind, RigConfig) else RigConfig.for_kind(kind)
    if config.kind is RigKind.REAL:
        return RigParticipant(config, episode=episode)
    if not config.simulated_master:
        return RigParticipant(config, episode=episode, synthetic_camera_seed=synthetic_camera_seed)
    return RigParticipant(
        config,
        episode=episode,
        subject=subject,
        rig_seed=rig_seed,
        n_intended=n_intended,
        synthetic_camera_seed=synthetic_camera_seed,
    )


def _demo_of(result: EpisodeResult, dt: float) -> Demo | None:
    """The episode's master and arm trajectories on a uniform `dt` grid (linear interpolation
    over the samples' measured times), or None if it is shorter than two grid points. The grid
    covers the last sample (its last point, less than `dt` after it, holds the last sample's
    values), so a demonstration that reached the goal ends where the rig said it did: a grid
    that stopped before the last sample would end up to `dt` of motion short of it (more after
    a late tick on a busy machine)."""
    s = result.samples
    if len(s) < 2:
        return None
    t = s[:, Samples.TIME] - s[0, Samples.TIME]
    n = int(np.ceil(t[-1] / dt - 1e-9)) + 1
    if n < 2:
        return None
    grid = np.arange(n) * dt

    def on_grid(cols: slice) -> np.ndarray:
        block = s[:, cols]
        return np.stack([np.interp(grid, t, block[:, i]) for i in range(3)], axis=1)

    return Demo(
        haptic_mm=on_grid(Samples.HAPTIC_POS), manip_mm=on_grid(Samples.MANIP_POS), direction=int(result.direction)
    )


def _close_quietly(close: Callable[[], object]) -> None:
    try:
        close()
    except Exception:  # noqa: BLE001 - closing must go on
        pass
