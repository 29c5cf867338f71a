"""The real rig: the Touch (master side), the Dobot Magician (slave side), the webcam, paced by the
real-time clock, behind `rig.interface.Rig` (the device checks behind `tahsc rig check` are
`rig.check`; the rig is assembled from a configuration in `rig.assembly`).

Faults. Every call the control loop makes on `RealRig.master` / `RealRig.slave` goes through a
guard: a `RigFault` from a device (Touch HD error, servo stall, watchdog trip, stylus e-stop;
Dobot alarm, serial timeout, malformed answer; camera loss), a non-finite reading, or an e-stop
from the app (`RealRig.estop()`) zeroes the force, force-stops the arm (queue cleared) and raises
`RigFault`, so `controller.episode.run_episode` ends the episode as failed-repeat. The session
survives: the next `begin_episode` clears the arm's fault and rearms the Touch (an app e-stop
stays latched until `clear_estop()`).

Two frames for the arm. The controller (and every record: samples, demonstrations, the episode's
start and goal) works in the *task frame*: the arm positions the simulator's teleoperation map
puts under the stylus, p = xi p_H + offset (the protocol's `TeleopConfig`, the paper's xi = 1.5,
offset (230, 0, 10) mm), so a study on the rig sees the same states as one in the simulator. The
physical arm is driven through the *arm map* p_arm = arm_xi p_H + arm_offset (`RigGeometry`,
default `ARM_XI` = 1.0, `ARM_OFFSET_MM` = (250, 0, -20) mm), chosen so that the task fits a real
Magician: every point of the shipped demos and of simulated subjects' paths (spread 1 and 2)
inside the real joint limits with >= 10 deg to spare (docs/rig.md). The paper's map itself does
not fit: near the base the path over the obstacle needs the rear arm behind the vertical. The
rig converts at its boundary (`RigGeometry.to_arm` / `to_task`; velocities scale by
`arm_xi / xi`), so the arm-side goal tolerance is `goal_tolerance_mm * arm_xi / xi` physically.
`first_unreachable` names the first target of a task that the arm cannot reach
(`tahsc rig check` fails on it).

The first frame. `begin_episode` grabs the camera's first frame after the arm has reached the start
(the task image) into `EpisodeSetup.info["first_frame"]` (HxWx3 uint8 BGR ndarray) for the task
detector (`run_episode(task=callable)` gets the setup info). run_episode leaves ndarray values out
of the episode's info, so it is never written into the JSON episode record; save it with
`rig.camera.save_task_image` if it must be kept.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np

from tahsc.rig.camera import WebcamCamera
from tahsc.rig.demos import DemoSet
from tahsc.rig.dobot import DobotSlave, WorkspaceBox
from tahsc.rig.dobot.alarms import alarm_meaning, alarm_name
from tahsc.rig.dobot.kinematics import MagicianGeometry, inverse_kinematics, reach_alarm
from tahsc.rig.interface import (
    Camera,
    Closeable,
    EpisodeSetup,
    ForceLimits,
    MasterReading,
    MasterSide,
    Rearmable,
    RigFault,
    SceneCamera,
    ServoStatus,
    SlaveReading,
    WarningCounter,
    xyz,
)
from tahsc.rig.realtime import (
    RIG_SWITCH_INTERVAL_S,
    TimedClock,
    WatchdogMaster,
    episode_timing_info,
    hold_realtime_process,
    release_realtime_process,
)
from tahsc.vocabulary import RigKind


class EmergencyStop(RigFault):
    """The app's e-stop (`RealRig.estop()`): force zeroed, arm force-stopped; latched until
    `RealRig.clear_estop()`."""


# ---- geometry ------------------------------------------------------------------------------------

ARM_XI = 1.0
"""The physical arm map's scale, haptic -> arm (docs/rig.md: how it was chosen)."""
ARM_OFFSET_MM = (250.0, 0.0, -20.0)
"""The physical arm map's offset, arm base frame, mm."""


@dataclass(frozen=True)
class RigGeometry:
    """Where the episodes of each direction start and end, master side (Touch base frame, mm), the
    teleoperation map to the arm's frame, and the goal tolerance.

    The arm-side start and goal are the images of the master-side ones under the teleoperation
    map p_M = xi p_H + offset (eq. 2), so an episode starts with zero tracking error. Keep `xi` and
    `offset_mm` equal to the controller's `TeleopConfig` (rig/ cannot import it).
    """

    forward_start_mm: tuple[float, float, float]
    """Initial point of direction +1 (the mean first point of its demos)."""
    forward_goal_mm: tuple[float, float, float]
    backward_start_mm: tuple[float, float, float]
    """Initial point of direction -1 (the way back)."""
    backward_goal_mm: tuple[float, float, float]
    xi: float = 1.5
    """Workspace scale, haptic -> arm (eq. 2)."""
    offset_mm: tuple[float, float, float] = (230.0, 0.0, 10.0)
    """Workspace offset, arm base frame (eq. 2)."""
    goal_tolerance_mm: float = 6.0
    """The episode succeeds when the arm tip is this close to the arm-side goal (task frame)."""
    arm_xi: float = ARM_XI
    """The physical arm map's scale: the arm tip goes to arm_xi p_H + arm_offset_mm."""
    arm_offset_mm: tuple[float, float, float] = ARM_OFFSET_MM
    """The physical arm map's offset, arm base frame, mm."""

    def __post_init__(self) -> None:
        if not (np.isfinite(self.xi) and self.xi > 0 and np.isfinite(self.arm_xi) and self.arm_xi > 0):
            raise ValueError(f"the teleoperation maps' scales must be > 0, got xi={self.xi}, arm_xi={self.arm_xi}")

    def slave_mm(self, master_mm: np.ndarray) -> np.ndarray:
        """The arm position (task frame) the teleoperation map puts under a stylus position
        (eq. 2)."""
        return self.xi * np.asarray(master_mm, dtype=np.float64) + np.asarray(self.offset_mm, dtype=np.float64)

    @property
    def arm_scale(self) -> float:
        """Physical arm displacement per task-frame displacement (arm_xi / xi)."""
        return self.arm_xi / self.xi

    def arm_mm(self, master_mm: np.ndarray) -> np.ndarray:
        """The physical arm position under a stylus position (the arm map)."""
        return self.arm_xi * np.asarray(master_mm, dtype=np.float64) + np.asarray(self.arm_offset_mm, dtype=np.float64)

    def to_arm(self, task_mm: np.ndarray) -> np.ndarray:
        """Task frame -> physical arm frame (positions)."""
        p = np.asarray(task_mm, dtype=np.float64)
        return self.arm_scale * (p - np.asarray(self.offset_mm)) + np.asarray(self.arm_offset_mm)

    def to_task(self, arm_mm: np.ndarray) -> np.ndarray:
        """Physical arm frame -> task frame (positions)."""
        p = np.asarray(arm_mm, dtype=np.float64)
        return (p - np.asarray(self.arm_offset_mm)) / self.arm_scale + np.asarray(self.offset_mm)

    def start_goal(self, direction: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(master start, master goal, arm start, arm goal) of an episode in `direction`."""
        if direction == 1:
            hs, hg = self.forward_start_mm, self.forward_goal_mm
        elif direction == -1:
            hs, hg = self.backward_start_mm, self.backward_goal_mm
        else:
            raise ValueError(f"direction must be +1 or -1, got {direction!r}")
        start, goal = np.array(hs, dtype=np.float64), np.array(hg, dtype=np.float64)
        return start, goal, self.slave_mm(start), self.slave_mm(goal)

    @classmethod
    def from_demos(
        cls,
        demos: DemoSet,
        *,
        xi: float = 1.5,
        offset_mm: tuple[float, float, float] = (230.0, 0.0, 10.0),
        goal_tolerance_mm: float = 6.0,
        map_tolerance_mm: float = 3.0,
        arm_xi: float = ARM_XI,
        arm_offset_mm: tuple[float, float, float] = ARM_OFFSET_MM,
    ) -> RigGeometry:
        """Start and goal per direction as the paper's simulator defines them (mean first and last
        haptic points of the direction's demos), checked against the demos' own arm side.

        Raises:
            ValueError: the demos' mean arm start/goal are more than `map_tolerance_mm` from the
                map's image of their haptic ones: they were recorded with another xi / offset.
        """
        pts: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for d in (1, -1):
            hs, hg, ms, mg = demos.start_goal(d)
            for name, h, m in (("start", hs, ms), ("goal", hg, mg)):
                err = float(np.linalg.norm(xi * h + np.asarray(offset_mm) - m))
                if err > map_tolerance_mm:
                    raise ValueError(
                        f"the demos' mean arm {name} of direction {d:+d} is {err:.1f} mm from "
                        f"xi * p_H + offset with xi={xi}, offset={tuple(offset_mm)}: the demos were "
                        "recorded with another teleoperation map; pass the map they were recorded "
                        f"with (their meta says xi={demos.meta.get('xi')}, offset_mm="
                        f"{demos.meta.get('offset_mm')})"
                    )
            pts[d] = (hs, hg)
        return cls(
            xyz(pts[1][0]),
            xyz(pts[1][1]),
            xyz(pts[-1][0]),
            xyz(pts[-1][1]),
            float(xi),
            xyz(offset_mm, "offset_mm"),
            float(goal_tolerance_mm),
            float(arm_xi),
            xyz(arm_offset_mm, "arm_offset_mm"),
        )


def task_workspace(
    demos: DemoSet,
    geometry: RigGeometry,
    margin_mm: float = 10.0,
    base: WorkspaceBox | None = None,
) -> WorkspaceBox:
    """The arm's workspace box (physical arm frame) for a task: `base` (the Dobot defaults)
    widened, axis by axis, to cover every demo's path under the arm map plus `margin_mm`.

    With the default demos (haptic x -56..56 mm, z -21..25 mm) and the default arm map (xi 1.0,
    offset (250, 0, -20) mm) the arm needs x 194..306 mm and z -41..5 mm: this gives x 150..316 mm
    (y and z stay the defaults' -150..150 and -51.x..120). Measure the real set-up before using
    it: the box is the last line against the arm hitting the table or the scene.
    """
    base = base or WorkspaceBox()
    pts = np.concatenate([geometry.arm_mm(d.haptic_mm) for d in demos.demos])
    lo = np.minimum(base.lower_mm, pts.min(axis=0) - margin_mm)
    hi = np.maximum(base.upper_mm, pts.max(axis=0) + margin_mm)
    lo, hi = np.floor(lo * 10) / 10, np.ceil(hi * 10) / 10  # outwards, to 0.1 mm
    return WorkspaceBox(*((float(lo[i]), float(hi[i])) for i in range(3)))


def first_unreachable(
    demos: DemoSet,
    geometry: RigGeometry,
    arm: MagicianGeometry | None = None,
    workspace: WorkspaceBox | None = None,
) -> str | None:
    """The first point of the task (every demo's path, in order: direction, demo, sample) that the
    arm cannot reach under the arm map, as one sentence naming it and why; None if all fit.

    arm: the Magician's reach and joint ranges (the real arm's by default); workspace: also
    require every point inside this box (None: no box)."""
    arm = arm or MagicianGeometry()
    names = ("base (j1)", "rear arm (j2)", "forearm (j3)")
    ranges = (arm.j1_range_deg, arm.j2_range_deg, arm.j3_range_deg)
    for direction in (1, -1):
        for k, demo in enumerate(demos.of_direction(direction)):
            pts = geometry.arm_mm(demo.haptic_mm)
            for i, p in enumerate(pts):
                where = (
                    f"direction {direction:+d}, demo {k} (of {len(demos.of_direction(direction))}), "
                    f"sample {i} of {len(pts)}: the arm target ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) mm "
                    f"(arm map xi {geometry.arm_xi:g}, offset {tuple(geometry.arm_offset_mm)} mm)"
                )
                alarm = reach_alarm(p, arm, planning=True)
                if alarm is not None:
                    why = f"{alarm_name(alarm)}: {alarm_meaning(alarm)}"
                    joints = inverse_kinematics(p, arm)
                    if joints is not None:
                        bad = [
                            f"{n} at {j:.1f} deg, range {lo:g}..{hi:g}"
                            for n, j, (lo, hi) in zip(names, joints, ranges)
                            if not lo <= j <= hi
                        ]
                        why += f" ({'; '.join(bad)})"
                    return f"{where} is out of the Magician's reach, {why}"
                if workspace is not None and not workspace.contains(p):
                    return (
                        f"{where} is outside the arm's workspace box x {workspace.x_mm}, "
                        f"y {workspace.y_mm}, z {workspace.z_mm} mm"
                    )
    return None


# ---- the rig -------------------------------------------------------------------------------------


class _GuardedMaster:
    """The master side as the control loop sees it: every fault goes through the rig's guard."""

    def __init__(self, rig: RealRig, inner: MasterSide) -> None:
        self._rig = rig
        self.inner = inner

    @property
    def limits(self) -> ForceLimits:
        return self.inner.limits

    def read(self) -> MasterReading:
        with self._rig._guard():
            r = self.inner.read()
            if not (np.all(np.isfinite(r.position_mm)) and np.all(np.isfinite(r.velocity_mm_s))):
                raise RigFault(
                    f"the master side returned a non-finite reading ({r.position_mm} mm, {r.velocity_mm_s} mm/s)"
                )
            self._rig._check_camera()
            return r

    def command_force(self, force_n: np.ndarray) -> None:
        with self._rig._guard():
            self.inner.command_force(force_n)

    def zero_force(self) -> None:
        self.inner.zero_force()  # never raises (MasterSide contract), never refused


class _GuardedSlave:
    """The slave side as the control loop sees it: every fault goes through the rig's guard."""

    def __init__(self, rig: RealRig, inner: DobotSlave) -> None:
        self._rig = rig
        self.inner = inner

    def read(self) -> SlaveReading:
        """The arm's tip in the task frame (`RigGeometry.to_task`)."""
        with self._rig._guard():
            r = self.inner.read()
            if not np.all(np.isfinite(r.position_mm)):
                raise RigFault(f"the arm returned a non-finite position {r.position_mm} mm")
            return SlaveReading(self._rig.geometry.to_task(r.position_mm), r.time_s)

    def command_velocity(self, velocity_mm_s: np.ndarray) -> None:
        """A task-frame velocity, sent to the arm scaled by `RigGeometry.arm_scale`."""
        with self._rig._guard():
            v = np.asarray(velocity_mm_s, dtype=np.float64) * self._rig.geometry.arm_scale
            self.inner.command_velocity(v)
            self._rig._streaming = True

    def stop(self) -> None:
        self._rig._stop_arm()  # never raises


class RealRig:
    """`rig.interface.Rig` on the real devices. The rig owns them from here on: `close()` closes
    all of them.

    Args:
        touch: the master side, a `rig.touch.TouchDevice` (or any MasterSide; its `rearm()` and
            `close()` are used when it has them).
        dobot: the slave side, a `rig.dobot.DobotSlave`.
        camera: the scene camera (a `WebcamCamera`, or any `Camera`), or None for no task image.
        clock: the loop's `RealTimeClock` (or any `rig.realtime.TimedClock`: its `reset` and
            `jitter_stats`).
        geometry: start, goal, tolerance and teleoperation map (`RigGeometry.from_demos`).
        move_speed_mm_s: speed of the arm's move to the start pose, mm/s.
        first_frame_timeout_s: how long to wait for a fresh camera frame at the start, s.
        start_tolerance_mm: if set, `begin_episode` waits (zero force) until the stylus is this
            close to the master-side start, so the arm does not jump to wherever the stylus is;
            None = do not wait.
        start_timeout_s: how long that wait may take before it is a RigFault, s.
        switch_interval_s: the process's GIL switch interval while the rig is open, which also
            freezes the objects the garbage collector would walk (`rig.realtime.
            hold_realtime_process`, undone by `close()`): 0.2 ms by default, so the loop's thread
            gets the GIL back quickly from the app's page renders; None leaves the process alone.
    """

    kind: str = RigKind.REAL.value

    def __init__(
        self,
        touch: MasterSide,
        dobot: DobotSlave,
        camera: Camera | None,
        clock: TimedClock,
        geometry: RigGeometry,
        *,
        move_speed_mm_s: float = 50.0,
        first_frame_timeout_s: float = 2.0,
        start_tolerance_mm: float | None = None,
        start_timeout_s: float = 30.0,
        switch_interval_s: float | None = RIG_SWITCH_INTERVAL_S,
    ) -> None:
        self.touch = touch
        self.dobot = dobot
        self.camera = camera
        self.clock = clock
        self.geometry = geometry
        self.move_speed_mm_s = float(move_speed_mm_s)
        self.first_frame_timeout_s = float(first_frame_timeout_s)
        self.start_tolerance_mm = start_tolerance_mm
        self.start_timeout_s = float(start_timeout_s)
        self._streaming = False  # velocity commands went to the arm since it was last stopped
        self.master = _GuardedMaster(self, touch)
        self.slave = _GuardedSlave(self, dobot)
        self._lock = threading.RLock()  # a guarded call and the e-stop's arm stop never interleave
        self._estop = threading.Event()
        self._estop_reason = ""
        self._closed = False
        self._holds_process = hold_realtime_process(switch_interval_s)
        self.faults: list[str] = []
        """Every fault the guard saw, oldest first (for the session log)."""
        self._warnings_at_start: dict[str, int] = {}

    # -- e-stop ------------------------------------------------------------------------------------

    def estop(self, reason: str = "e-stop from the app") -> None:
        """Emergency stop, callable from any thread (the app's button): the force goes to zero and
        the arm is force-stopped now; the loop's next device call raises `EmergencyStop`, and
        `begin_episode` refuses until `clear_estop()`."""
        self._estop_reason = reason
        self._estop.set()
        self._safe_stop()

    def clear_estop(self) -> None:
        """Release the app's e-stop latch (the stylus e-stop is released by `begin_episode`'s
        rearm, once the button is up)."""
        self._estop.clear()

    @property
    def estopped(self) -> bool:
        return self._estop.is_set()

    def _raise_if_estopped(self) -> None:
        if self._estop.is_set():
            raise EmergencyStop(f"{self._estop_reason}: force is off and the arm stopped; clear_estop() to continue")

    # -- the guard -----------------------------------------------------------------------------------

    @contextmanager
    def _guard(self) -> Iterator[None]:
        try:
            self._raise_if_estopped()
            with self._lock:
                yield
            self._raise_if_estopped()  # an e-stop that came in during the call
        except RigFault as exc:
            self.faults.append(str(exc))
            self._safe_stop()
            raise

    def _safe_stop(self) -> None:
        """Zero the force and force-stop the arm (it stays where it stopped: the loop's stop
        that follows leaves it alone); never raises."""
        self._streaming = False
        try:
            self.touch.zero_force()
        except Exception:  # noqa: BLE001 - stopping must go on to the arm
            pass
        with self._lock:
            try:
                self.dobot.abort()
            except Exception:  # noqa: BLE001
                pass

    def _stop_arm(self) -> None:
        """Stop the arm at the end of the loop (what `slave.stop()` does); never raises.

        `DobotSlave.stop()` stops the arm where it is (force stop when motion is queued: within
        a few mm at the capped speed, see the driver). An arm that a fault or an e-stop
        force-stopped is left where it stopped and not sent anything, and one that was not
        streaming is left alone.
        """
        if not self._streaming or self._estop.is_set() or self.dobot.fault is not None:
            return
        self._streaming = False
        with self._lock:
            self.dobot.stop()
        if self.dobot.fault is not None:
            self.faults.append(f"stopping the arm: {self.dobot.fault}")

    def _check_camera(self) -> None:
        if isinstance(self.camera, WebcamCamera) and not self.camera.connected:
            raise RigFault(f"the camera {self.camera.device!r} was lost during the episode")

    # -- Rig -------------------------------------------------------------------------------------

    def recover(self) -> None:
        """Clear what a fault left behind: the arm's fault (re-connect, alarms cleared; raises if
        one persists) and the master's watchdog / e-stop latch (`rearm`; raises while the stylus
        e-stop button is held)."""
        if self.dobot.fault is not None:
            self.dobot.clear_fault()
        if isinstance(self.touch, Rearmable):
            self.touch.rearm()

    def begin_episode(self, direction: int) -> EpisodeSetup:
        """Recover from the last fault, move the arm to the start pose (and wait), grab the task
        image, restart the clock. Raises RigFault (force zeroed, arm stopped) if any of it fails."""
        hs, hg, ms, mg = self.geometry.start_goal(direction)
        self._raise_if_estopped()
        try:
            self.touch.zero_force()
            self.recover()
            self.dobot.move_to(self.geometry.to_arm(ms), self.move_speed_mm_s)
            self._raise_if_estopped()
            info: dict[str, Any] = {
                "rig": self.kind,
                "arm_xi": self.geometry.arm_xi,
                "arm_offset_mm": list(self.geometry.arm_offset_mm),
            }
            self._prepare_scene(direction)
            if self.camera is not None:
                info["first_frame"] = self._first_frame()
            if self.start_tolerance_mm is not None:
                self._wait_for_stylus(hs, self.start_tolerance_mm)
            self._before_start(direction, hs, info)
            self._warnings_at_start = self._master_warnings()
            self.clock.reset()
        except RigFault as exc:
            self.faults.append(str(exc))
            self._safe_stop()
            raise
        return EpisodeSetup(direction, hs, hg, ms, mg, self.geometry.goal_tolerance_mm, info)

    def end_episode(self) -> dict[str, Any]:
        """Zero the force, stop the arm; return the loop timing (and device diagnostics) for the
        episode record. Never raises."""
        try:
            self.touch.zero_force()
        except Exception:  # noqa: BLE001
            pass
        self._stop_arm()
        info = episode_timing_info(self.clock.jitter_stats())
        if isinstance(self.touch, ServoStatus):
            info["touch_max_servo_gap_ms"] = 1e3 * float(self.touch.status().max_servo_gap_s)
        if isinstance(self.touch, WatchdogMaster):
            info["loop_watchdog_trips"] = self.touch.watchdog.trips
        before = self._warnings_at_start
        new = {k: n - before.get(k, 0) for k, n in self._master_warnings().items() if n > before.get(k, 0)}
        if new:  # the device warned and carried on (e.g. HD_WARM_MOTORS), docs/rig.md
            info["touch_warnings"] = new
        info["dobot_nonfinite_commands"] = self.dobot.nonfinite_commands
        return info

    def close(self) -> None:
        """Zero the force, stop and close the arm, close the Touch and the camera. Idempotent."""
        if self._closed:
            return
        self._closed = True
        if self._holds_process:
            release_realtime_process()
        steps: list[Callable[[], None]] = [self.touch.zero_force, self.dobot.close]
        for dev in (self.touch, self.camera):
            if isinstance(dev, Closeable):
                steps.append(dev.close)
        for step in steps:
            try:
                step()
            except Exception:  # noqa: BLE001 - close everything that can be closed
                pass

    def __enter__(self) -> RealRig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _master_warnings(self) -> dict[str, int]:
        """The master device's warnings so far (`TouchDevice.warnings`), {} if it has none."""
        if not isinstance(self.touch, WarningCounter):
            return {}
        try:
            return dict(self.touch.warnings())
        except Exception:  # noqa: BLE001 - diagnostics never fail an episode
            return {}

    # -- hooks for subclasses (the emulated rig) ---------------------------------------------------

    def _prepare_scene(self, direction: int) -> None:
        """Called before the first frame is grabbed (a synthetic camera places its ball here)."""
        if isinstance(self.camera, SceneCamera):
            self.camera.set_scene(direction, 0.0, new_episode=True)

    def _before_start(self, direction: int, start_master_mm: np.ndarray, info: dict[str, Any]) -> None:
        """Called last, just before the clock restarts."""

    # -- internals ------------------------------------------------------------------------------

    def _first_frame(self) -> np.ndarray:
        cam = self.camera
        assert cam is not None  # begin_episode asks for a first frame only from a rig with a camera
        if isinstance(cam, WebcamCamera):
            img = cam.read(fresh=True, timeout_s=self.first_frame_timeout_s).image
        else:
            img = cam.frame()
        img = np.asarray(img)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise RigFault(
                f"the camera's first frame is not an HxWx3 uint8 image (shape {img.shape}, dtype {img.dtype})"
            )
        return img

    def _wait_for_stylus(self, start_mm: np.ndarray, tolerance_mm: float) -> None:
        deadline = time.perf_counter() + self.start_timeout_s
        while True:
            p = self.touch.read().position_mm
            d = float(np.linalg.norm(p - start_mm))
            if d <= tolerance_mm:
                return
            if time.perf_counter() > deadline:
                raise RigFault(
                    f"the stylus stayed {d:.0f} mm from the start point {np.round(start_mm, 1)} "
                    f"for {self.start_timeout_s:.0f} s: bring it to the start platform"
                )
            time.sleep(0.01)
