"""Approximate Dobot Magician geometry for the emulator: joint angles of a tip position, and
whether the arm can reach it (which alarm the firmware would raise if not).

The arm is modelled as a base rotation j1 and a planar two-link arm (rear arm of length L1 at
angle j2 from the vertical, forearm of length L2 at angle j3 below the horizontal), with the
tip a fixed radial offset from the wrist (the parallelogram keeps the end effector level). The
numbers are the Magician's published link lengths and joint ranges; the offsets are chosen so
that the homing pose (about 259, 0, -8.6 mm) sits near j2 = j3 = 45 degrees, as on the real arm.
Good enough to refuse the targets a Magician would refuse; not a calibrated model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tahsc.rig.dobot.alarms import Alarm


@dataclass(frozen=True)
class MagicianGeometry:
    """Link lengths, offsets and joint ranges of the emulated arm."""

    rear_arm_mm: float = 135.0
    """L1: shoulder to elbow."""
    forearm_mm: float = 147.0
    """L2: elbow to wrist."""
    tip_radial_offset_mm: float = 60.0
    """Horizontal distance from the wrist to the tool tip plus the base offset of the shoulder."""
    tip_z_offset_mm: float = 0.0
    """Height of the shoulder axis in the arm's frame minus the tool's drop below the wrist."""
    j1_range_deg: tuple[float, float] = (-90.0, 90.0)
    """Base."""
    j2_range_deg: tuple[float, float] = (0.0, 85.0)
    """Rear arm, from the vertical, forward positive."""
    j3_range_deg: tuple[float, float] = (-10.0, 95.0)
    """Forearm, below the horizontal positive."""


def inverse_kinematics(
    position_mm: np.ndarray, geometry: MagicianGeometry = MagicianGeometry()
) -> tuple[float, float, float] | None:
    """(j1, j2, j3) in degrees for a tip position, or None when no arm pose reaches it.

    Joint ranges are not checked here (see `reach_alarm`)."""
    x, y, z = (float(v) for v in position_mm)
    if not all(math.isfinite(v) for v in (x, y, z)):
        return None
    g = geometry
    rho = math.hypot(x, y) - g.tip_radial_offset_mm
    h = z - g.tip_z_offset_mm
    d = math.hypot(rho, h)
    l1, l2 = g.rear_arm_mm, g.forearm_mm
    if d > l1 + l2 or d < abs(l1 - l2) or d == 0.0:
        return None
    alpha = math.acos(max(-1.0, min(1.0, (l1 * l1 + d * d - l2 * l2) / (2 * l1 * d))))
    phi = math.atan2(rho, h)  # direction of the wrist from the vertical
    j2 = phi - alpha  # elbow up and forward, as on the Magician
    ex, ez = l1 * math.sin(j2), l1 * math.cos(j2)
    j3 = math.atan2(-(h - ez), rho - ex)
    j1 = math.atan2(y, x)
    return math.degrees(j1), math.degrees(j2), math.degrees(j3)


def reach_alarm(
    position_mm: np.ndarray,
    geometry: MagicianGeometry = MagicianGeometry(),
    *,
    planning: bool = True,
) -> Alarm | None:
    """The alarm the firmware would raise for this target, or None if the arm reaches it.

    Args:
        planning: True for a target being queued (PLAN_* alarms), False for a point on the path
            during motion (MOVE_* alarms).
    """
    joints = inverse_kinematics(position_mm, geometry)
    if joints is None:
        return Alarm.PLAN_INV_CALC if planning else Alarm.MOVE_INV_CALC
    ranges = (geometry.j1_range_deg, geometry.j2_range_deg, geometry.j3_range_deg)
    if any(not lo <= j <= hi for j, (lo, hi) in zip(joints, ranges)):
        return Alarm.PLAN_INV_LIMIT if planning else Alarm.MOVE_INV_LIMIT
    return None


def forward_kinematics(
    joints_deg: tuple[float, float, float], geometry: MagicianGeometry = MagicianGeometry()
) -> np.ndarray:
    """The tip position (mm) of joint angles (j1, j2, j3) in degrees: the inverse of
    `inverse_kinematics` (elbow up, as on the Magician). Joint ranges are not checked here."""
    g = geometry
    j1, j2, j3 = (math.radians(float(j)) for j in joints_deg)
    ex, ez = g.rear_arm_mm * math.sin(j2), g.rear_arm_mm * math.cos(j2)
    rho = ex + g.forearm_mm * math.cos(j3)
    h = ez - g.forearm_mm * math.sin(j3)
    r = rho + g.tip_radial_offset_mm
    return np.array([r * math.cos(j1), r * math.sin(j1), h + g.tip_z_offset_mm])


def joints_alarm(
    joints_deg: tuple[float, float, float], geometry: MagicianGeometry = MagicianGeometry()
) -> Alarm | None:
    """PLAN_INV_LIMIT when a joint target is outside its range, else None."""
    ranges = (geometry.j1_range_deg, geometry.j2_range_deg, geometry.j3_range_deg)
    if not all(math.isfinite(float(j)) for j in joints_deg):
        return Alarm.PLAN_INV_CALC
    if any(not lo <= float(j) <= hi for j, (lo, hi) in zip(joints_deg, ranges)):
        return Alarm.PLAN_INV_LIMIT
    return None
