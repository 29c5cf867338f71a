"""The fuzzy reward (docs/decisions.md, "Reward": the paper's text and figure disagree; this is the resolution)."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

SUCCESS_REWARD = 10.0
UNSUCCESS_REWARD = -10.0


def assistive_reward(force: ArrayLike, velocity: ArrayLike, *, x: float, f_max: float) -> float:
    """The non-absorbing step reward r_F = phi r1 + (1 - phi) r0, with c = f_max.

    force: the assistive force f_H (as rendered); velocity: the haptic tip velocity v_H;
    x: the largest user speed under random forces (same unit as velocity); f_max: the largest force
    magnitude the controller can output. r_F <= 0 for every input.
    """
    f = np.asarray(force, dtype=np.float64)
    v = np.asarray(velocity, dtype=np.float64)
    fn = math.sqrt(float(f @ f))
    vn = math.sqrt(float(v @ v))
    if not (math.isfinite(fn) and math.isfinite(vn)):
        raise ValueError("assistive_reward: force and velocity must be finite")
    if fn > 0.0 and vn > 0.0:
        cos_b = max(-1.0, min(1.0, float(f @ v) / (fn * vn)))  # eq. 8, beta = arccos(cos_b)
        f_par = fn * cos_b  # the figure: f_par = |f| cos(beta)
        f_perp = fn * math.sqrt(max(0.0, 1.0 - cos_b * cos_b))  # f_perp = |f| sin(beta)
    else:
        f_par = f_perp = 0.0  # beta undefined
    r0 = -fn
    r1 = -f_perp + f_par - f_max  # the text's sign: always <= 0 when |f| <= f_max
    if vn == 0.0:
        phi = 0.0
    elif vn > x:
        phi = 1.0
    else:
        phi = vn / x
    return phi * r1 + (1.0 - phi) * r0


def terminal_reward(successful: bool) -> float:
    """Added to the last transition's reward, which becomes absorbing (Algorithm 1)."""
    return SUCCESS_REWARD if successful else UNSUCCESS_REWARD
