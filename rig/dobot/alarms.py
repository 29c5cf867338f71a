"""Dobot Magician alarm codes (the bit index in the GetAlarmsState block) and what they mean.

Codes follow the firmware's ``alarms.h`` (groups of 16: common, plan, move, overspeed, limit,
lost step, other, motor).
"""

from __future__ import annotations

from collections.abc import Iterable
from enum import IntEnum


class Alarm(IntEnum):
    """Alarm bit indices."""

    COMMON_RESETTED = 0x00
    COMMON_UNDEFINED_INSTRUCTION = 0x01
    COMMON_FILE_SYSTEM = 0x02
    COMMON_MCU_FPGA_COMM = 0x03
    COMMON_ANGLE_SENSOR = 0x04

    PLAN_INV_SINGULARITY = 0x10
    PLAN_INV_CALC = 0x11
    PLAN_INV_LIMIT = 0x12
    PLAN_PUSH_DATA_REPEAT = 0x13
    PLAN_ARC_INPUT_PARAM = 0x14
    PLAN_JUMP_PARAM = 0x15
    PLAN_LINE_HAND = 0x16
    PLAN_LINE_OUT_SPACE = 0x17
    PLAN_ARC_OUT_SPACE = 0x18
    PLAN_MOTIONTYPE = 0x19
    PLAN_SPEED_INPUT_PARAM = 0x1A
    PLAN_CP_CALC = 0x1B

    MOVE_INV_SINGULARITY = 0x20
    MOVE_INV_CALC = 0x21
    MOVE_INV_LIMIT = 0x22

    OVERSPEED_AXIS1 = 0x30
    OVERSPEED_AXIS2 = 0x31
    OVERSPEED_AXIS3 = 0x32
    OVERSPEED_AXIS4 = 0x33

    LIMIT_AXIS1_POS = 0x40
    LIMIT_AXIS1_NEG = 0x41
    LIMIT_AXIS2_POS = 0x42
    LIMIT_AXIS2_NEG = 0x43
    LIMIT_AXIS3_POS = 0x44
    LIMIT_AXIS3_NEG = 0x45
    LIMIT_AXIS4_POS = 0x46
    LIMIT_AXIS4_NEG = 0x47
    LIMIT_AXIS23_POS = 0x48
    LIMIT_AXIS23_NEG = 0x49

    LOSE_STEP_AXIS1 = 0x50
    LOSE_STEP_AXIS2 = 0x51
    LOSE_STEP_AXIS3 = 0x52
    LOSE_STEP_AXIS4 = 0x53

    OTHER_AXIS1_DRV_ALARM = 0x60
    OTHER_AXIS1_OVERFLOW = 0x61
    OTHER_AXIS1_FOLLOW = 0x62
    OTHER_AXIS2_DRV_ALARM = 0x63
    OTHER_AXIS2_OVERFLOW = 0x64
    OTHER_AXIS2_FOLLOW = 0x65
    OTHER_AXIS3_DRV_ALARM = 0x66
    OTHER_AXIS3_OVERFLOW = 0x67
    OTHER_AXIS3_FOLLOW = 0x68
    OTHER_AXIS4_DRV_ALARM = 0x69
    OTHER_AXIS4_OVERFLOW = 0x6A
    OTHER_AXIS4_FOLLOW = 0x6B

    MOTOR_REAR_ENCODER = 0x70
    MOTOR_REAR_TEMPERATURE_HIGH = 0x71
    MOTOR_REAR_TEMPERATURE_LOW = 0x72
    MOTOR_REAR_LOCK_CURRENT = 0x73
    MOTOR_REAR_BUSV_HIGH = 0x74
    MOTOR_REAR_BUSV_LOW = 0x75
    MOTOR_REAR_OVERHEAT = 0x76
    MOTOR_REAR_RUNAWAY = 0x77


_GROUP_MEANING = {
    0x0: "controller",
    0x1: "motion planning refused a target",
    0x2: "the arm could not follow the planned motion",
    0x3: "joint over speed",
    0x4: "joint limit reached",
    0x5: "lost steps (collision or stall)",
    0x6: "servo driver fault",
    0x7: "rear motor fault",
}

_MEANING = {
    Alarm.COMMON_RESETTED: "the controller was reset (power cycle or reboot)",
    Alarm.COMMON_UNDEFINED_INSTRUCTION: "the arm received a command it does not know",
    Alarm.COMMON_ANGLE_SENSOR: "angle sensor error (re-home the arm)",
    Alarm.PLAN_INV_SINGULARITY: "target near a singularity",
    Alarm.PLAN_INV_CALC: "target has no inverse-kinematics solution (outside the arm's reach)",
    Alarm.PLAN_INV_LIMIT: "target outside the reachable workspace (joint limits)",
    Alarm.PLAN_LINE_OUT_SPACE: "straight-line path leaves the workspace",
    Alarm.PLAN_SPEED_INPUT_PARAM: "invalid speed parameter",
    Alarm.PLAN_CP_CALC: "continuous-path planning failed",
    Alarm.MOVE_INV_SINGULARITY: "path passes a singularity",
    Alarm.MOVE_INV_CALC: "path point has no inverse-kinematics solution",
    Alarm.MOVE_INV_LIMIT: "path leaves the reachable workspace (joint limit during motion)",
}


def alarm_name(code: int) -> str:
    """The alarm's name (``PLAN_INV_LIMIT``), or ``ALARM_0xNN`` for a code we have no name for."""
    try:
        return Alarm(code).name
    except ValueError:
        return f"ALARM_0x{code:02X}"


def alarm_meaning(code: int) -> str:
    """A short plain-language meaning of the alarm."""
    try:
        return _MEANING[Alarm(code)]
    except (ValueError, KeyError):
        return _GROUP_MEANING.get(code >> 4, "unknown alarm")


def describe_alarms(codes: Iterable[int]) -> str:
    """``PLAN_INV_LIMIT (0x12: target outside the reachable workspace ...), ...``, sorted."""
    return ", ".join(f"{alarm_name(c)} (0x{c:02X}: {alarm_meaning(c)})" for c in sorted(set(codes)))
