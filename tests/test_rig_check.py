"""`tahsc rig check`, run as a subprocess: the emulated rig passes and prints its loop jitter; a
real rig with nothing plugged in fails with a message per device."""

from __future__ import annotations

import json
import re
import subprocess
import sys

from tahsc.rig.touch.stub import find_c_compiler


def tahsc(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tahsc.study.cli", *args], capture_output=True, text=True, timeout=60)


def test_the_emulated_rig_checks_out():
    out = tahsc("rig", "check", "--rig", "emulated", "--seconds", "1")
    assert out.returncode == 0, out.stdout + out.stderr
    text = out.stdout
    assert re.search(r"jitter p50 [\d.]+ ms, p99 [\d.]+ ms, max [\d.]+ ms, overruns \d+ of 100 ticks", text), text
    assert re.search(r"dobot\s+FOUND", text) and "queue_left_space" in text and "workspace_mm" in text
    if find_c_compiler() is not None:
        assert re.search(r"touch\s+FOUND", text) and "enforced_force_limit_n: 0.88" in text
    assert re.search(r"task\s+FITS", text) and "p_arm = 1 p_H + (250.0, 0.0, -20.0) mm" in text
    assert "result: OK" in text


def test_a_task_that_does_not_fit_the_arm_fails_naming_the_first_unreachable_target():
    out = tahsc(
        "rig", "check", "--rig", "emulated", "--seconds", "0.2", "--arm-xi", "1.5", "--arm-offset", "230", "0", "10"
    )  # the paper's map
    assert out.returncode == 1, out.stdout + out.stderr
    text = out.stdout
    line = next(ln for ln in text.splitlines() if ln.lstrip().startswith("task"))
    assert "NO FIT" in line and "direction +1, demo 0 (of 10), sample 125 of 655" in line, line
    assert "PLAN_INV_LIMIT" in line and "rear arm (j2) at -0.1 deg, range 0..85" in line
    assert "NOT READY (the task does not fit the arm)" in text


def test_the_emulated_rig_as_json():
    out = tahsc("rig", "check", "--rig", "emulated", "--seconds", "0.5", "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["ok"] and report["loop"]["ticks"] == 50
    assert {d["name"] for d in report["devices"]} == {"task", "touch", "dobot", "camera"}


def test_missing_devices_are_named_and_fail(tmp_path):
    out = tahsc(
        "rig",
        "check",
        "--rig",
        "real",
        "--port",
        str(tmp_path / "ttyUSB9"),
        "--libhd",
        str(tmp_path / "libHD.so"),
        "--no-camera",
        "--seconds",
        "0.2",
    )
    assert out.returncode == 1
    text = out.stdout
    assert re.search(r"touch\s+MISSING", text) and "libHD" in text
    assert re.search(r"dobot\s+MISSING", text) and "ttyUSB9" in text and "dialout" in text
    assert "NOT READY" in text and "touch, dobot" in text
