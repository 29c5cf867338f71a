"""`tahsc rig check`: find each device, report its limits and state, time a short loop (zero force,
zero velocity: nothing moves), and check that the task fits the arm (`rig.real.first_unreachable`).
The emulated rig's check runs the same probes on the emulated devices (`rig.emulated.emulated_devices`:
the Dobot emulator on a pty, the Touch stub libHD). docs/rig.md, "Connecting the devices".

This module opens devices: it is the command's, not the study engine's (which asks
`rig.assembly` for a participant, and `rig.probe` whether a rig can run here).
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from tahsc.rig.camera import WebcamCamera
from tahsc.rig.demos import DemoSet, default_demos
from tahsc.rig.dobot import DobotConfig, DobotLink, DobotSlave, describe_alarms
from tahsc.rig.emulated import emulated_devices
from tahsc.rig.interface import RigFault, xyz
from tahsc.rig.real import ARM_OFFSET_MM, ARM_XI, RigGeometry, first_unreachable
from tahsc.rig.realtime import RealTimeClock, hold_loop
from tahsc.rig.touch import LIBHD_ENV, TouchConfig, TouchDevice


@dataclass
class DeviceCheck:
    """What `check_rig` found about one device."""

    name: str
    """'touch', 'dobot' or 'camera'."""
    found: bool
    required: bool
    message: str
    """One line: what was found, or what is wrong and what to do about it."""
    details: dict[str, Any] = field(default_factory=dict)
    """Limits and state: force limits, workspace, pose, alarms, queue, image size."""


def probe_touch(library: str | None, config: TouchConfig | None = None) -> tuple[DeviceCheck, TouchDevice | None]:
    """Open the Touch (libHD at `library`, else $TAHSC_LIBHD, else the system's); report its force
    limits, workspace and servo rate. Returns the open device, or None."""
    try:
        dev = TouchDevice(config or TouchConfig(), library=library)
    except RigFault as exc:
        return DeviceCheck("touch", False, True, f"not found: {exc}"), None
    time.sleep(0.1)  # let the servo run, for its rate
    st = dev.status()
    uw = dev.usable_workspace
    details = {
        "library": library or os.environ.get(LIBHD_ENV) or "the system's (find_library('HD'))",
        "nominal_peak_force_n": dev.limits.max_force_n,
        "nominal_continuous_force_n": dev.limits.max_continuous_force_n,
        "enforced_force_limit_n": dev.force_limit_n,
        "force_rate_limit_n_s": dev.config.max_force_rate_n_s,
        "watchdog_timeout_ms": 1e3 * dev.config.watchdog_timeout_s,
        "usable_workspace_mm": [uw.min_mm.round(1).tolist(), uw.max_mm.round(1).tolist()],
        "servo_rate_hz": round(st.servo_rate_hz, 1),
        "position_mm": dev.read().position_mm.round(1).tolist(),
    }
    msg = (
        f"found: force limit {dev.force_limit_n:.2f} N enforced (nominal {dev.limits.max_force_n:.2f} N peak, "
        f"{dev.limits.max_continuous_force_n:.2f} N continuous), servo {st.servo_rate_hz:.0f} Hz"
    )
    return DeviceCheck("touch", True, True, msg, details), dev


def probe_dobot(port: str, config: DobotConfig | None = None) -> tuple[DeviceCheck, DobotSlave | None]:
    """Query the Dobot on `port` (pose, alarms, queue) with a bare link, then connect a
    `DobotSlave` (which force-stops, clears the queue and the alarms). Moves nothing."""
    cfg = config or DobotConfig(port=port)
    try:
        link = DobotLink(port, reply_timeout_s=cfg.reply_timeout_s)
    except RigFault as exc:
        return DeviceCheck("dobot", False, True, f"not found: {exc}"), None
    try:
        pose = link.get_pose()
        alarms = link.get_alarms()
        left = link.left_space()
        index = link.current_index()
    except RigFault as exc:
        link.close()
        return DeviceCheck("dobot", False, True, f"not answering on {port!r}: {exc}"), None
    link.close()
    box = cfg.workspace
    details = {
        "port": port,
        "pose_mm": np.round(pose.position_mm, 1).tolist(),
        "joints_deg": [round(float(j), 1) for j in pose.joints_deg],
        "alarms": describe_alarms(alarms) if alarms else "none",
        "queue_left_space": left,
        "queue_current_index": index,
        "workspace_mm": asdict(box),
        "inside_workspace": box.contains(pose.position_mm),
        "max_speed_mm_s": cfg.max_speed_mm_s,
        "command_timeout_ms": 1e3 * cfg.command_timeout_s,
    }
    try:
        slave = DobotSlave(cfg)
    except RigFault as exc:
        return DeviceCheck("dobot", False, True, f"answers on {port!r} but cannot be driven: {exc}", details), None
    msg = (
        f"found on {port}: tip at {np.round(pose.position_mm, 1).tolist()} mm, alarms "
        f"{'none' if not alarms else describe_alarms(alarms) + ' (cleared)'}, queue {left} free"
    )
    return DeviceCheck("dobot", True, True, msg, details), slave


def probe_camera(device: int | str, required: bool = True) -> tuple[DeviceCheck, WebcamCamera | None]:
    """Open the webcam (index, /dev/videoN or a video file) and read a frame."""
    try:
        cam = WebcamCamera(device)
        img = cam.read(fresh=True).image
    except RigFault as exc:
        return DeviceCheck("camera", False, required, f"not found: {exc}"), None
    info = cam.info()
    details = {k: info[k] for k in ("device", "backend", "actual_size", "actual_fourcc", "source_fps")}
    msg = f"found: {img.shape[1]}x{img.shape[0]} {info['actual_fourcc'] or '?'} at {info['source_fps']:.0f} fps"
    return DeviceCheck("camera", True, required, msg, details), cam


def check_rig(
    *,
    port: str | None,
    libhd: str | None,
    camera: int | str | None,
    check_touch: bool = True,
    seconds: float = 2.0,
    period_s: float = 0.01,
    require_touch: bool = True,
    require_dobot: bool = True,
    require_camera: bool = True,
    dobot_config: DobotConfig | None = None,
    task: tuple[DemoSet, RigGeometry] | None = None,
) -> RigCheck:
    """Find and report each device, then run `seconds` of the loop's device traffic at 1/period_s
    (zero force, zero velocity: nothing moves) and report its jitter. Everything is closed after.

    Returns a `RigCheck`. A `port` / `camera` of
    None, or check_touch=False, skips that device (reported as not found, required or not per
    `require_*`). task: (demos, geometry) checked point by point against the real arm's reach
    and joint ranges (`first_unreachable`), reported as the required "task" check.
    """
    checks: list[DeviceCheck] = []
    if task is not None:
        demos, geo = task
        problem = first_unreachable(demos, geo)
        n = sum(len(d.haptic_mm) for d in demos.demos)
        details = {
            "arm_map": f"p_arm = {geo.arm_xi:g} p_H + {tuple(geo.arm_offset_mm)} mm",
            "task_map": f"p = {geo.xi:g} p_H + {tuple(geo.offset_mm)} mm",
            "points": n,
        }
        checks.append(
            DeviceCheck(
                "task",
                problem is None,
                True,
                f"every one of the {n} points of the {len(demos.demos)} demos is within the Magician's "
                "reach and joint ranges"
                if problem is None
                else f"does not fit: {problem}",
                details,
            )
        )
    touch: TouchDevice | None = None
    slave: DobotSlave | None = None
    cam: WebcamCamera | None = None
    try:
        if check_touch:
            chk, touch = probe_touch(libhd)
            chk.required = require_touch
        else:
            chk = DeviceCheck("touch", False, require_touch, "skipped")
        checks.append(chk)
        if port is None:
            checks.append(DeviceCheck("dobot", False, require_dobot, "skipped (no port given)"))
        else:
            chk, slave = probe_dobot(port, dobot_config)
            chk.required = require_dobot
            checks.append(chk)
        if camera is None:
            checks.append(DeviceCheck("camera", False, require_camera, "skipped (no camera given)"))
        else:
            chk, cam = probe_camera(camera, require_camera)
            checks.append(chk)
        clock = RealTimeClock(period_s)
        loop = hold_loop(clock, seconds, master=touch, slave=slave)
        loop["loop_devices"] = [n for n, d in (("touch", touch), ("dobot", slave)) if d is not None]
    finally:
        for dev in (touch, slave, cam):
            if dev is not None:
                try:
                    dev.close()
                except Exception:  # noqa: BLE001
                    pass
    ok = all(c.found for c in checks if c.required) and loop["loop_error"] is None
    return RigCheck(devices=checks, loop=loop, ok=ok)


@dataclass
class RigCheck:
    """What `check_rig` found: each device's check, the loop's timing, and whether the rig is
    ready (every required check passed and the loop ran without a fault)."""

    devices: list[DeviceCheck]
    loop: dict[str, Any]
    """The clock's jitter stats (p50_ms, p99_ms, max_ms, overruns, ticks, ...) plus loop_error
    (None, or the fault that ended the loop) and loop_devices (the devices it drove)."""
    ok: bool
    notes: list[str] = field(default_factory=list)
    """What the check ran against (the emulated devices: the emulator's pty, the Touch stub)."""

    def missing(self) -> list[str]:
        """The required checks that failed, by name."""
        return [c.name for c in self.devices if c.required and not c.found]

    def to_json(self) -> dict[str, Any]:
        """The report as `tahsc rig check --json` prints it (the notes are not part of it)."""
        return {"devices": [vars(c) for c in self.devices], "loop": self.loop, "ok": self.ok}


def task_of(
    demos_path: str | None = None, arm_xi: float | None = None, arm_offset_mm: tuple[float, float, float] | None = None
) -> tuple[DemoSet, RigGeometry]:
    """The task `check_rig` checks against the arm: the demonstrations at `demos_path` (None: the
    shipped demos) under the arm map (None: `ARM_XI`, `ARM_OFFSET_MM`)."""
    demos = DemoSet.load(demos_path) if demos_path else default_demos()
    xi = ARM_XI if arm_xi is None else float(arm_xi)
    offset = ARM_OFFSET_MM if arm_offset_mm is None else xyz(arm_offset_mm, "--arm-offset")
    if not xi > 0:
        raise ValueError(f"--arm-xi must be > 0, got {xi}")
    return demos, RigGeometry.from_demos(demos, arm_xi=xi, arm_offset_mm=offset)


def check_emulated_rig(
    *,
    libhd: str | None = None,
    camera: int | str | None = None,
    seconds: float = 2.0,
    period_s: float = 0.01,
    require_camera: bool = False,
    task: tuple[DemoSet, RigGeometry] | None = None,
) -> RigCheck:
    """`check_rig` on the emulated devices: the Dobot emulator on a fresh pty, and the Touch on
    `libhd` (None: the stub libHD, built here when a C compiler is found; without one the Touch
    is skipped and not required)."""
    with emulated_devices(touch_stub=True) as env:
        notes = [f"Dobot: the emulator on {env['port']}", f"Touch: {env['touch_note']}"]
        lib = libhd or env["libhd"]
        report = check_rig(
            port=env["port"],
            libhd=lib,
            camera=camera,
            check_touch=lib is not None,
            seconds=seconds,
            period_s=period_s,
            require_touch=lib is not None,
            require_camera=require_camera,
            dobot_config=env["dobot_config"],
            task=task,
        )
    report.notes[:0] = notes
    return report
