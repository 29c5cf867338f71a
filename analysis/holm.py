"""Holm's step-down adjustment (Holm 1979, Scand. J. Statist. 6, 65-70): for the m p-values of one
family sorted ascending, p_adj(i) = max over j <= i of min(1, (m - j + 1) p(j)), in the input's
order. It is what statsmodels' `multipletests(method="holm")` returns (tests/test_analysis_stats.py
checks it against that to 1e-12); it is written here because that function calls `gc.collect()`
on every call, a full collection of the process heap, and the app builds reports in the process
whose 100 Hz rig loop such a collection stalls (docs/analysis.md, "Multiplicity")."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt


def holm(p: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Holm-adjusted p-values of the finite p-values `p` (one family), in their order."""
    p = np.asarray(p, dtype=np.float64)
    if p.ndim != 1 or not np.all(np.isfinite(p)):
        raise ValueError("holm: expected a 1-D array of finite p-values")
    m = len(p)
    order = np.argsort(p, kind="stable")
    stepped = np.maximum.accumulate((m - np.arange(m)) * p[order])
    out = np.empty(m)
    out[order] = np.minimum(stepped, 1.0)
    return out
