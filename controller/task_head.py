"""The task detector's trainable part: the dense layer that turns the frozen VGG16 features into the
task code appended to the DDPG state (paper: "the second part, which consist in a dense layer that is
appended with the DDPG network", eq. `s = [p_M, p_H, task]`).
"""

from __future__ import annotations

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
