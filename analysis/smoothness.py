"""Movement smoothness of one episode: SPARC and the log dimensionless jerk.

Both follow Balasubramanian, Melendez-Calderon, Roby-Brami & Burdet, "On the analysis of movement
smoothness", J. NeuroEng. Rehabil. 12:112 (2015). Larger (less negative) values are smoother for
both. They return NaN, never raise, when the movement is too short or does not move.
"""

from __future__ import annotations

import numpy as np


def sparc(
    speed: np.ndarray, fs_hz: float, *, pad_level: int = 4, cutoff_hz: float = 10.0, amplitude_threshold: float = 0.05
) -> float:
    """Spectral arc length of a speed profile.

    speed: the tip speed |v| at a fixed rate, shape (n,), any unit (it is normalised).
    fs_hz: sampling rate.
    pad_level: zero padding to ``2**(ceil(log2 n) + pad_level)`` points.
    cutoff_hz: highest frequency considered (Balasubramanian et al. use 10 Hz).
    amplitude_threshold: the spectrum is cut where it falls below this share of its peak.

    >>> t = np.linspace(0, 1, 101); round(sparc(np.sin(np.pi * t) ** 2, 100.0), 2)
    -1.4
    """
    speed = np.asarray(speed, dtype=float)
    if speed.size < 4 or not np.all(np.isfinite(speed)) or not np.any(speed > 0) or fs_hz <= 0:
        return float("nan")
    n_fft = int(2 ** (np.ceil(np.log2(speed.size)) + pad_level))
    freqs = np.arange(n_fft) * (fs_hz / n_fft)
    magnitude = np.abs(np.fft.fft(speed, n_fft))
    magnitude = magnitude / magnitude.max()
    keep = freqs <= cutoff_hz
    freqs, magnitude = freqs[keep], magnitude[keep]
    above = np.flatnonzero(magnitude >= amplitude_threshold)
    freqs = freqs[above[0] : above[-1] + 1]
    magnitude = magnitude[above[0] : above[-1] + 1]
    if freqs.size < 2:
        return float("nan")
    d_freq = np.diff(freqs) / (freqs[-1] - freqs[0])
    return float(-np.sum(np.hypot(d_freq, np.diff(magnitude))))


def log_dimensionless_jerk(velocity: np.ndarray, fs_hz: float) -> float:
    """Log dimensionless jerk from the velocity vector.

    ``LDLJ = -ln( T**3 / v_peak**2 * integral |d2v/dt2|**2 dt )``, T the duration, v_peak the peak
    speed; the jerk is the second derivative of the velocity (finite differences).

    velocity: shape (n, 3) (or (n,)), any length unit per second.
    fs_hz: sampling rate.
    """
    velocity = np.asarray(velocity, dtype=float)
    if velocity.ndim == 1:
        velocity = velocity[:, None]
    n = velocity.shape[0]
    if n < 5 or not np.all(np.isfinite(velocity)) or fs_hz <= 0:
        return float("nan")
    dt = 1.0 / fs_hz
    speed = np.linalg.norm(velocity, axis=1)
    v_peak = speed.max()
    if v_peak <= 0:
        return float("nan")
    jerk = np.gradient(np.gradient(velocity, dt, axis=0), dt, axis=0)
    integral = np.trapezoid(np.sum(jerk**2, axis=1), dx=dt)
    duration = (n - 1) * dt
    dimensionless = duration**3 / v_peak**2 * integral
    if not dimensionless > 0:
        return float("nan")
    return float(-np.log(dimensionless))
