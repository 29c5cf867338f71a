"""AR-p exploration noise (Korenkevych et al., IJCAI 2019), as docs/decisions.md ("Exploration") states it.

X_t = sum_i phi_i X_{t-i} + Z_t, Z_t ~ N(0, sigma_Z^2); the characteristic polynomial has a single
root of multiplicity p, (1 - alpha B)^p, so phi_i = (-1)^(i+1) C(p, i) alpha^i; sigma_Z makes the
stationary variance 1; each episode starts from the stationary distribution.
"""

from __future__ import annotations

from math import comb
from typing import Any

import numpy as np
import scipy.linalg


def ar_coefficients(order: int, alpha: float) -> np.ndarray:
    """phi_1..phi_p of (1 - alpha B)^p."""
    return np.array([(-1) ** (i + 1) * comb(order, i) * alpha**i for i in range(1, order + 1)])


def stationary_autocovariance(phi: np.ndarray, sigma_z: float, lags: int) -> np.ndarray:
    """gamma(0..lags) of the AR(p) process, from the Yule-Walker equations."""
    p = len(phi)
    # Solve for gamma(0..p) from gamma(k) = sum_i phi_i gamma(|k-i|) + sigma_z^2 [k == 0]
    a = np.eye(p + 1)
    for k in range(p + 1):
        for i in range(1, p + 1):
            a[k, abs(k - i)] -= phi[i - 1]
    b = np.zeros(p + 1)
    b[0] = sigma_z**2
    g = list(np.linalg.solve(a, b))
    for k in range(p + 1, lags + 1):
        g.append(sum(phi[i - 1] * g[k - i] for i in range(1, p + 1)))
    return np.array(g[: lags + 1])


class ARProcess:
    """Vector AR-p noise, independent per dimension, unit stationary variance."""

    def __init__(self, order: int, alpha: float, dim: int, seed: int | None = None) -> None:
        if order < 1:
            raise ValueError(f"AR-p order must be >= 1, got {order}")
        if not 0.0 <= alpha < 1.0:
            raise ValueError(f"AR-p alpha must be in [0, 1) for a stationary process, got {alpha}")
        self.order, self.alpha, self.dim = order, alpha, dim
        self.phi = ar_coefficients(order, alpha)
        # the stationary variance with sigma_Z = 1 is gamma0; scale so it becomes 1
        gamma0 = stationary_autocovariance(self.phi, 1.0, 0)[0]
        self.sigma_z = float(1.0 / np.sqrt(gamma0))
        gam = stationary_autocovariance(self.phi, self.sigma_z, order)
        # covariance of (X_{t-1}, ..., X_{t-p}) under stationarity: Toeplitz in gamma
        self._cov = scipy.linalg.toeplitz(gam[:order])
        self._chol = np.linalg.cholesky(self._cov + 1e-12 * np.eye(order))
        self.rng = np.random.default_rng(seed)
        self._hist = np.zeros((order, dim))  # row 0 = X_{t-1}
        self.reset()

    def reset(self) -> None:
        """Draw the last p values from the stationary distribution (not zeros)."""
        self._hist = self._chol @ self.rng.standard_normal((self.order, self.dim))

    def sample(self) -> np.ndarray:
        x: np.ndarray = self.phi @ self._hist + self.sigma_z * self.rng.standard_normal(self.dim)
        self._hist[1:] = self._hist[:-1].copy()
        self._hist[0] = x
        return x

    def get_state(self) -> dict[str, Any]:
        """The history and the generator's state, JSON-ready (a checkpoint's part)."""
        return {"hist": self._hist.tolist(), "rng": self.rng.bit_generator.state}

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore what `get_state` gave."""
        self._hist = np.array(state["hist"], dtype=np.float64)
        self.rng.bit_generator.state = state["rng"]
