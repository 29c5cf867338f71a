"""`tahsc rig ...`: the real (or emulated) rig's device check, and a standalone Dobot emulator.
Argument parsing and printing only; the checks are `rig.check` (`check_rig`,
`check_emulated_rig`), the emulator `rig.dobot.emulator.serve`."""

from __future__ import annotations

import argparse
import json
from typing import TYPE_CHECKING

from tahsc.vocabulary import RigKind

if TYPE_CHECKING:
    from tahsc.rig.check import RigCheck


def _fmt(value: object) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def _print_report(kind: str, report: RigCheck, seconds: float, rate_hz: float) -> None:
    print(f"tahsc rig check ({kind} rig)")
    for note in report.notes:
        print(f"  note: {note}")
    for c in report.devices:
        if c.name == "task":
            state = "FITS" if c.found else "NO FIT"
        else:
            state = "FOUND" if c.found else ("MISSING" if c.required else "not found")
        need = "required" if c.required else "optional"
        print(f"  {c.name:<7} {state:<9} ({need}) {c.message}")
        for key, value in c.details.items():
            print(f"            {key}: {_fmt(value)}")
    loop = report.loop
    devices = ", ".join(loop["loop_devices"]) or "no device"
    print(
        f"  loop    {seconds:g} s at {rate_hz:g} Hz ({devices}; zero force, zero velocity): "
        f"jitter p50 {loop['p50_ms']:.3f} ms, p99 {loop['p99_ms']:.3f} ms, max {loop['max_ms']:.3f} ms, "
        f"overruns {loop['overruns']} of {loop['ticks']} ticks"
    )
    if loop["loop_error"]:
        print(f"  loop    ended early by a fault: {loop['loop_error']}")
    if report.ok:
        print("result: OK")
    else:
        missing = report.missing()
        devices_missing = [c for c in missing if c != "task"]
        why = [f"missing required device(s): {', '.join(devices_missing)}"] if devices_missing else []
        if "task" in missing:
            why.append("the task does not fit the arm")
        if loop["loop_error"]:
            why.append("the loop faulted")
        print(f"result: NOT READY ({'; '.join(why)})")


def _cmd_rig_check(args: argparse.Namespace) -> int:
    # rig.check opens devices (the webcam's OpenCV, pyserial, libHD) and rig.probe needs numpy:
    # loaded when the command runs, so `tahsc --help` and every other command start without them.
    from tahsc.rig.check import check_emulated_rig, check_rig, task_of
    from tahsc.rig.probe import parse_camera

    seconds, rate_hz = args.seconds, args.rate_hz
    if not (seconds > 0 and rate_hz > 0):
        raise ValueError("--seconds and --rate-hz must be positive")
    camera = None if args.no_camera else args.camera
    kind = RigKind(args.rig)
    if kind is RigKind.REAL and camera is None and not args.no_camera:
        camera = 0
    task = task_of(args.demos, args.arm_xi, None if args.arm_offset is None else tuple(args.arm_offset))
    common = dict(
        camera=None if camera is None else parse_camera(str(camera)),
        seconds=seconds,
        period_s=1.0 / rate_hz,
        require_camera=camera is not None,
        task=task,
    )
    if kind is RigKind.EMULATED:
        report = check_emulated_rig(libhd=args.libhd, **common)
    else:
        report = check_rig(port=args.port, libhd=args.libhd, **common)
    if args.json:
        print(json.dumps(report.to_json(), indent=2, default=str))
    else:
        _print_report(args.rig, report, seconds, rate_hz)
    return 0 if report.ok else 1


def _cmd_rig_emulate(args: argparse.Namespace) -> int:
    # the emulator (a device module): loaded when the command runs
    from tahsc.rig.dobot.emulator import serve

    return serve()


def register(sub: argparse._SubParsersAction) -> None:
    """Add `tahsc rig check` and `tahsc rig emulate` to the `tahsc` command line."""
    rig = sub.add_parser("rig", help="the real (or emulated) rig: device checks")
    rs = rig.add_subparsers(dest="rig_command", required=True)
    ck = rs.add_parser(
        "check",
        help="find each device, report its limits, time a short loop (moves nothing)",
        description="Find the Touch, the Dobot and the webcam; report their limits and state; run a "
        "short loop (zero force, zero velocity) and report its jitter. Exit code 0 when "
        "every required device is there and the loop ran, 1 otherwise.",
    )
    ck.add_argument(
        "--rig",
        choices=[RigKind.EMULATED.value, RigKind.REAL.value],
        default=RigKind.REAL.value,
        help="real devices (default), or the emulated ones: a Dobot emulator on a pty and "
        "the Touch stub libHD (built here if a C compiler exists)",
    )
    ck.add_argument("--port", default="/dev/ttyUSB0", help="the Dobot's serial port (default /dev/ttyUSB0)")
    ck.add_argument("--libhd", default=None, help="path of libHD.so (default: $TAHSC_LIBHD, else the system's)")
    ck.add_argument(
        "--camera",
        default=None,
        help="camera index, /dev/videoN or a video file (default: 0 on the real rig, none on the emulated one)",
    )
    ck.add_argument("--no-camera", action="store_true", help="do not check a camera")
    ck.add_argument("--seconds", type=float, default=2.0, help="length of the timing loop (default 2 s)")
    ck.add_argument("--rate-hz", type=float, default=100.0, help="loop rate (default 100 Hz)")
    ck.add_argument("--json", action="store_true", help="print the report as JSON")
    ck.add_argument(
        "--demos",
        default=None,
        help="the task's demonstrations (.npz) to check against the arm's reach (default: the shipped demos)",
    )
    ck.add_argument(
        "--arm-xi", type=float, default=None, help="the arm map's scale, haptic -> arm (default 1.0, docs/rig.md)"
    )
    ck.add_argument(
        "--arm-offset",
        type=float,
        nargs=3,
        default=None,
        metavar=("X", "Y", "Z"),
        help="the arm map's offset, mm, arm base frame (default 250 0 -20)",
    )
    ck.set_defaults(func=_cmd_rig_check)
    em = rs.add_parser(
        "emulate",
        help="an emulated Dobot Magician on a new pty, for any Dobot client",
        description="Start an emulated Dobot Magician (the real arm's joint limits and reach) on a "
        "new pseudo-terminal. The first line printed is `dobot: <pty path>`; open that "
        "path with any Dobot client at 115200 baud. Serves until Ctrl-C or SIGTERM.",
    )
    em.set_defaults(func=_cmd_rig_emulate)
