"""The teleoperation controller: tip-level position control of the manipulator (eqs. 1-3)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike


@dataclass(frozen=True)
class TeleopConfig:
    """Teleoperation controller parameters."""

    xi: float = 1.5
    """Workspace scale factor from the haptic frame to the manipulator frame (eq. 2)."""
    offset_mm: tuple[float, float, float] = (230.0, 0.0, 10.0)
    """Workspace offset, manipulator base frame (eq. 2)."""
    k_m: float = 10.0
    """Proportional gain from tracking error to manipulator velocity, 1/s (eq. 3)."""


def manipulator_velocity(p_h: ArrayLike, p_m: ArrayLike, *, xi: float, offset: ArrayLike, k_m: float) -> np.ndarray:
    """v_M = k_M (xi p_H + p_offset - p_M), mm/s from mm (eqs. 1-3)."""
    p_md = xi * np.asarray(p_h, dtype=np.float64) + np.asarray(offset, dtype=np.float64)  # eq. 2
    e = p_md - np.asarray(p_m, dtype=np.float64)  # eq. 1
    return k_m * e  # eq. 3
