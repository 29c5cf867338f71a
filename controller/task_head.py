"""The task detector's trainable part: the dense layer that turns the frozen VGG16 features into the
task code appended to the DDPG state (paper: "the second part, which consist in a dense layer that is
appended with the DDPG network", eq. `s = [p_M, p_H, task]`).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn

from tahsc.controller.vgg16 import FEATURE_DIM


class TaskHead(nn.Module):
    """Linear(feature_dim -> task_dim) with tanh: task features -> task code in [-1, 1].

    It is trained together with the DDPG networks (the VGG16 base is frozen, so only this layer
    learns from the images): by default the critic's loss plus the auxiliary task loss train the
    critic's head and the actor acts through a copy of it (`controller.ddpg.DDPGConfig`:
    task_head_owner, task_aux_weight). It is a submodule of each network, so its weights are saved
    with the actor's policy file.

    feature_dim: 512 (task detector mode "first") or 1024 ("first+current").
    task_dim: length of the task code; 1 is enough for the paper's two directions.

    Initialised as Keras' Dense default (Glorot uniform kernel, zero bias), as in the paper's Keras
    model. The VGG16 features are non-negative and not normalised (ImageNet weights give values of
    about 0..10); if the tanh saturates from the start, scale the features before the head.

    Example:
        >>> head = TaskHead(512)
        >>> head(torch.zeros(8, 512)).shape
        torch.Size([8, 1])
    """

    def __init__(self, feature_dim: int = FEATURE_DIM, task_dim: int = 1) -> None:
        super().__init__()
        if feature_dim < 1 or task_dim < 1:
            raise ValueError(f"feature_dim and task_dim must be >= 1, got {feature_dim}, {task_dim}")
        self.feature_dim = int(feature_dim)
        self.task_dim = int(task_dim)
        self.dense = nn.Linear(self.feature_dim, self.task_dim)
        nn.init.xavier_uniform_(self.dense.weight)
        nn.init.zeros_(self.dense.bias)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """(..., feature_dim) -> (..., task_dim) task code in [-1, 1]."""
        return torch.tanh(self.dense(features))


def feature_statistics(features: np.ndarray, mode: str = "per-feature") -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard deviation to standardise task features (rows = frames) with.
    'per-feature': each feature's own, the deviation floored at a tenth of the median deviation (so
    a ReLU feature that happened to be almost constant on these few frames is not blown up);
    'global': one scale for every feature, the RMS distance of a frame's features from the mean."""
    f = np.asarray(features, dtype=np.float64)
    if f.ndim != 2 or len(f) < 2:
        raise ValueError(f"need the features of at least 2 frames as rows, got shape {f.shape}")
    mean = f.mean(axis=0)
    if mode == "per-feature":
        sd = f.std(axis=0)
        return mean, np.maximum(sd, 0.1 * float(np.median(sd)) + 1e-6)
    if mode == "global":
        scale = float(np.sqrt(((f - mean) ** 2).sum(axis=1).mean())) + 1e-6
        return mean, np.full(f.shape[1], scale)
    raise ValueError(f"task_feature_norm must be 'per-feature' or 'global', not {mode!r}")
