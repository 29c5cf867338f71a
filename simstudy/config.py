"""A simulation-study run's settings: the controller's training settings plus what only the
harness uses (the unassisted baseline it measures with the same simulated user)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from tahsc.controller.training import TrainConfig


@dataclass(frozen=True)
class RunConfig:
    """One seed's run of the simulation study (docs/simulation.md)."""

    train: TrainConfig = field(default_factory=TrainConfig)
    """Algorithm 1's settings: the RL-controller, its exploration, epochs and testing epochs."""
    baseline_epochs: int = 5
    """Unassisted epochs measured with the same simulated user for the baseline."""

    def to_dict(self) -> dict[str, Any]:
        """The settings as one flat dict, the `config` of summary.json and the `hyperparameters`
        of a seed's policy file: the training settings with `baseline_epochs` after
        `calibration_episodes`, where the files have always had it."""
        out: dict[str, Any] = {}
        for key, value in self.train.to_dict().items():
            out[key] = value
            if key == "calibration_episodes":
                out["baseline_epochs"] = self.baseline_epochs
        return out


__all__ = ["RunConfig"]
