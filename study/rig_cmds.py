"""`tahsc rig ...`: the real (or emulated) rig's device check, and a standalone Dobot emulator.
Wiring and printing only; the checks are `rig.real.check_rig`, the emulated devices
`rig.emulated.emulated_devices`, the emulator `rig.dobot.emulator.serve`."""

from __future__ import annotations

import argparse
import json


def _camera_arg(value: str) -> int | str:
    return int(value) if value.isdigit() else value


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def _print_report(kind: str, report: dict, seconds: float, rate_hz: float, notes: list[str]) -> None:
    print(f"tahsc rig check ({kind} rig)")
    for note in notes:
        print(f"  note: {note}")
    for c in report["devices"]:
        if c.name == "task":
            state = "FITS" if c.found else "NO FIT"
        else:
            state = "FOUND" if c.found else ("MISSING" if c.required else "not found")
        need = "required" if c.required else "optional"
        print(f"  {c.name:<7} {state:<9} ({need}) {c.message}")
        for key, value in c.details.items():
            print(f"            {key}: {_fmt(value)}")
    loop = report["loop"]
    devices = ", ".join(loop["loop_devices"]) or "no device"
    print(f"  loop    {seconds:g} s at {rate_hz:g} Hz ({devices}; zero force, zero velocity): "
          f"jitter p50 {loop['p50_ms']:.3f} ms, p99 {loop['p99_ms']:.3f} ms, max {loop['max_ms']:.3f} ms, "
          f"overruns {loop['overruns']} of {loop['ticks']} ticks")
    if loop["loop_error"]:
        print(f"  loop    ended early by a fault: {loop['loop_error']}")
    missing = [c.name for c in report["devices"] if c.required and not c.found]
    if report["ok"]:
        print("result: OK")
    else:
        task = [c for c in missing if c == "task"]
        missing = [c for c in missing if c != "task"]
        why = [f"missing required device(s): {', '.join(missing)}"] if missing else []
        if task:
            why.append("the task does not fit the arm")
        if loop["loop_error"]:
            why.append("the loop faulted")
        print(f"result: NOT READY ({'; '.join(why)})")


def _task(args: argparse.Namespace):
    from tahsc.rig.demos import DemoSet, default_demos
    from tahsc.rig.real import ARM_OFFSET_MM, ARM_XI, RigGeometry

    demos = DemoSet.load(args.demos) if args.demos else default_demos()
    arm_xi = ARM_XI if args.arm_xi is None else args.arm_xi
    arm_offset = ARM_OFFSET_MM if args.arm_offset is None else tuple(args.arm_offset)
    if not arm_xi > 0:
        raise ValueError(f"--arm-xi must be > 0, got {arm_xi}")
    return demos, RigGeometry.from_demos(demos, arm_xi=arm_xi, arm_offset_mm=arm_offset)


def _cmd_rig_check(args: argparse.Namespace) -> int:
    from tahsc.rig.real import check_rig

    seconds, rate_hz = args.seconds, args.rate_hz
    if not (seconds > 0 and rate_hz > 0):
        raise ValueError("--seconds and --rate-hz must be positive")
    camera = None if args.no_camera else args.camera
    if args.rig == "real" and camera is None and not args.no_camera:
        camera = 0
    common = dict(camera=None if camera is None else _camera_arg(str(camera)), seconds=seconds,
                  period_s=1.0 / rate_hz, require_camera=camera is not None, task=_task(args))
    notes: list[str] = []
    if args.rig == "emulated":
        from tahsc.rig.emulated import emulated_devices

        with emulated_devices(touch_stub=True) as env:
            notes.append(f"Dobot: the emulator on {env['port']}")
            notes.append(f"Touch: {env['touch_note']}")
            libhd = args.libhd or env["libhd"]
            report = check_rig(port=env["port"], libhd=libhd, check_touch=libhd is not None,
                               require_touch=libhd is not None, dobot_config=env["dobot_config"], **common)
    else:
        report = check_rig(port=args.port, libhd=args.libhd, **common)
    if args.json:
        out = dict(report, devices=[vars(c) for c in report["devices"]])
        print(json.dumps(out, indent=2, default=str))
    else:
        _print_report(args.rig, report, seconds, rate_hz, notes)
    return 0 if report["ok"] else 1


def _cmd_rig_emulate(args: argparse.Namespace) -> int:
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
    ck.add_argument("--rig", choices=["emulated", "real"], default="real",
                    help="real devices (default), or the emulated ones: a Dobot emulator on a pty and "
                         "the Touch stub libHD (built here if a C compiler exists)")
    ck.add_argument("--port", default="/dev/ttyUSB0", help="the Dobot's serial port (default /dev/ttyUSB0)")
    ck.add_argument("--libhd", default=None,
                    help="path of libHD.so (default: $TAHSC_LIBHD, else the system's)")
    ck.add_argument("--camera", default=None,
                    help="camera index, /dev/videoN or a video file (default: 0 on the real rig, "
                         "none on the emulated one)")
    ck.add_argument("--no-camera", action="store_true", help="do not check a camera")
    ck.add_argument("--seconds", type=float, default=2.0, help="length of the timing loop (default 2 s)")
    ck.add_argument("--rate-hz", type=float, default=100.0, help="loop rate (default 100 Hz)")
    ck.add_argument("--json", action="store_true", help="print the report as JSON")
    ck.add_argument("--demos", default=None,
                    help="the task's demonstrations (.npz) to check against the arm's reach "
                         "(default: the shipped demos)")
    ck.add_argument("--arm-xi", type=float, default=None,
                    help="the arm map's scale, haptic -> arm (default 1.0, docs/rig.md)")
    ck.add_argument("--arm-offset", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                    help="the arm map's offset, mm, arm base frame (default 250 0 -20)")
    ck.set_defaults(func=_cmd_rig_check)
    em = rs.add_parser(
        "emulate",
        help="an emulated Dobot Magician on a new pty, for any Dobot client",
        description="Start an emulated Dobot Magician (the real arm's joint limits and reach) on a "
                    "new pseudo-terminal. The first line printed is `dobot: <pty path>`; open that "
                    "path with any Dobot client at 115200 baud. Serves until Ctrl-C or SIGTERM.",
    )
    em.set_defaults(func=_cmd_rig_emulate)
