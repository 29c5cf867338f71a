"""Per-subject seeds derived from the study seed, so every subject's simulator, demonstrations,
calibration and RL-controller are reproducible and independent of each other."""

from __future__ import annotations

import numpy as np

PURPOSES = ("controller", "rig", "demos", "calibration", "camera", "policy-zero-candidate")
"""Appended only: a purpose's position is part of its seeds."""


def derive_seed(study_seed: int, index: int, purpose: str) -> int:
    """A seed in [0, 2**31) for `purpose` of subject `index` in a study seeded `study_seed`."""
    if purpose not in PURPOSES:
        raise ValueError(f"seed purpose must be one of {PURPOSES}, got {purpose!r}")
    seq = np.random.SeedSequence([int(study_seed), int(index), PURPOSES.index(purpose)])
    return int(seq.generate_state(1, dtype=np.uint32)[0] >> 1)


def candidate_controller_seed(study_seed: int, index: int, candidate: int) -> int:
    """The RL-controller seed of policy-zero candidate `candidate` (0 .. K-1) of Subject 0 (subject
    index `index`): candidate 0 keeps Subject 0's controller seed (K = 1 is the single
    policy-zero of old), the others draw independent seeds from the study seed."""
    if candidate == 0:
        return derive_seed(study_seed, index, "controller")
    seq = np.random.SeedSequence([int(study_seed), int(index), PURPOSES.index("controller"), int(candidate)])
    return int(seq.generate_state(1, dtype=np.uint32)[0] >> 1)
