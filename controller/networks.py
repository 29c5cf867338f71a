"""The DDPG networks (paper section "DDPG network architecture") and the force-limiting squash.

Actor: obs -> 400 ReLU -> 300 ReLU -> 3, squashed into the unit ball (radial, default) or the unit
cube (the paper's per-axis tanh). Critic: obs -> 400 ReLU; concat(hidden, action) -> 300 ReLU -> 1.
The action is the force divided by f_max, so |a| <= 1 <=> |f_H| <= f_max.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import nn

from tahsc.controller.task_head import TaskHead

Squash = Literal["radial", "tanh"]
"""The actor's output squash: 'radial' (into the unit ball, default) or 'tanh' (per axis, into the
unit cube: the paper's)."""


def radial_squash(u: torch.Tensor) -> torch.Tensor:
    """a = u tanh(|u|) / |u|: smooth, direction-preserving, |a| < 1 (docs/decisions.md, "Force limiting")."""
    n = torch.linalg.vector_norm(u, dim=-1, keepdim=True)
    # tanh(n)/n -> 1 as n -> 0; the clamp keeps the gradient finite at u = 0
    return torch.mul(u, torch.tanh(n) / n.clamp_min(1e-6))


def _final_init(layer: nn.Linear, bound: float = 3e-3) -> None:
    # Lillicrap et al.: the output layers start near zero so initial forces and Q-values are small
    nn.init.uniform_(layer.weight, -bound, bound)
    nn.init.uniform_(layer.bias, -bound, bound)


class TaskInput(nn.Module):
    """The camera task source: obs = [p_M / omega, p_H / omega, VGG16 features]; the features are
    standardised (fixed statistics set once from the first frames seen) and turned into the task
    code by the dense task head trained with the DDPG networks, so the state the MLP sees is
    [p_M / omega, p_H / omega, task] as in the paper."""

    feat_mean: torch.Tensor
    """The features' standardisation (buffers, saved with the network): set once by
    `controller.ddpg.DDPG.set_feature_statistics`."""
    feat_std: torch.Tensor

    def __init__(self, n_pos: int, feature_dim: int, task_dim: int = 1) -> None:
        super().__init__()
        self.n_pos = n_pos
        self.head = TaskHead(feature_dim, task_dim)
        # start from a code of zero: the standardised features vary mostly with lighting and
        # viewpoint, so a random projection would feed the networks per-episode noise; training
        # (the auxiliary task loss's prefit, then the critic's and that loss) grows the direction
        # out of zero instead
        nn.init.zeros_(self.head.dense.weight)
        self.register_buffer("feat_mean", torch.zeros(feature_dim))
        self.register_buffer("feat_std", torch.ones(feature_dim))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        pos, feats = obs[..., : self.n_pos], obs[..., self.n_pos :]
        return torch.cat([pos, self.head((feats - self.feat_mean) / self.feat_std)], dim=-1)


def _state_input(obs_dim: int, feature_dim: int, task_dim: int) -> tuple[TaskInput | None, int]:
    if feature_dim <= 0:
        return None, obs_dim
    n_pos = obs_dim - feature_dim
    return TaskInput(n_pos, feature_dim, task_dim), n_pos + task_dim


class Actor(nn.Module):
    """mu(s): obs -> 400 ReLU -> 300 ReLU -> act_dim, squashed (radial or tanh); with camera
    features (feature_dim > 0) the state first goes through its `TaskInput`."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int = 3,
        hidden: tuple[int, int] = (400, 300),
        squash: Squash = "radial",
        feature_dim: int = 0,
        task_dim: int = 1,
    ) -> None:
        super().__init__()
        if squash not in ("radial", "tanh"):
            raise ValueError(f"actor squash must be 'radial' or 'tanh', got {squash!r}")
        self.squash = squash
        self.obs_dim, self.feature_dim, self.task_dim = obs_dim, feature_dim, task_dim
        self.task_input, in_dim = _state_input(obs_dim, feature_dim, task_dim)
        self.l1 = nn.Linear(in_dim, hidden[0])
        self.l2 = nn.Linear(hidden[0], hidden[1])
        self.l3 = nn.Linear(hidden[1], act_dim)
        _final_init(self.l3)

    def preactivation(self, obs: torch.Tensor) -> torch.Tensor:
        """u, the output before the squash."""
        if self.task_input is not None:
            obs = self.task_input(obs)
        u: torch.Tensor = self.l3(torch.relu(self.l2(torch.relu(self.l1(obs)))))
        return u

    def squash_(self, u: torch.Tensor) -> torch.Tensor:
        """The squash of a pre-activation u into the unit ball (radial) or cube (tanh)."""
        return radial_squash(u) if self.squash == "radial" else torch.tanh(u)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.squash_(self.preactivation(obs))


def _uninitialised_linear(in_features: int, out_features: int, bias: bool = True) -> nn.Linear:
    """An nn.Linear whose parameters are left for the caller to fill, drawing no random numbers
    (as torch.nn.utils.skip_init, which goes through torch's Python reference kernels and imports
    sympy: seconds on a busy lab PC, the first time a study's training block starts)."""
    layer = nn.Linear(in_features, out_features, bias=bias, device="meta")
    layer.weight = nn.Parameter(torch.empty(out_features, in_features))
    if bias:
        layer.bias = nn.Parameter(torch.empty(out_features))
    return layer


class Critic(nn.Module):
    """Q(s, a): obs -> 400 ReLU; [hidden, a] -> 300 ReLU -> 1; with camera features the state
    first goes through its own `TaskInput`."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int = 3,
        hidden: tuple[int, int] = (400, 300),
        feature_dim: int = 0,
        task_dim: int = 1,
    ) -> None:
        super().__init__()
        self.task_input, in_dim = _state_input(obs_dim, feature_dim, task_dim)
        self.l1 = nn.Linear(in_dim, hidden[0])
        # The action enters at the second layer: W [h; a] + b, written as W_h h + W_a a + b so that
        # the actor's gradient through the critic needs only the small W_a (the same function; the
        # weights are initialised as one Linear(hidden0 + act_dim) would be).
        joint = nn.Linear(hidden[0] + act_dim, hidden[1])
        self.l2 = _uninitialised_linear(hidden[0], hidden[1])
        self.l2_action = _uninitialised_linear(act_dim, hidden[1], bias=False)
        with torch.no_grad():
            self.l2.weight.copy_(joint.weight[:, : hidden[0]])
            self.l2.bias.copy_(joint.bias)
            self.l2_action.weight.copy_(joint.weight[:, hidden[0] :])
        self.l3 = nn.Linear(hidden[1], 1)
        _final_init(self.l3)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        if self.task_input is not None:
            obs = self.task_input(obs)
        h = torch.relu(self.l1(obs))
        h = torch.relu(self.l2(h) + self.l2_action(act))  # = relu(W [h; a] + b)
        q: torch.Tensor = self.l3(h)
        return q
