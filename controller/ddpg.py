"""DDPG (Lillicrap et al.) as the TAHSC paper uses it: separate actor and critic learning rates,
the absorbing flag in the target, soft target updates, one minibatch update per call."""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F

from tahsc.controller.networks import Actor, Critic, Squash, TaskInput
from tahsc.controller.replay import ReplayBuffer

ActorUpdate = Literal["simultaneous", "sequential"]
"""`DDPGConfig.actor_update`: when the actor's loss is taken (see there)."""

TaskHeadOwner = Literal["critic", "separate"]
"""`DDPGConfig.task_head_owner`: which loss trains the task head (see there)."""


@dataclass(frozen=True)
class DDPGConfig:
    """DDPG hyperparameters; defaults are the paper's best simulation values."""

    batch_size: int = 64
    """Minibatch size N."""
    gamma: float = 0.99
    """Discount rate."""
    tau: float = 0.01
    """Soft target update rate."""
    actor_lr: float = 1e-4
    """Adam learning rate of the actor. Deviation: the paper's table gives 1e-3 for the actor and
    1e-4 for the critic; with those our runs stall in testing (README, "Learning rates"). We use
    Lillicrap et al.'s 1e-4 / 1e-3, inside the range the paper searched."""
    critic_lr: float = 1e-3
    """Adam learning rate of the critic (see actor_lr)."""
    hidden: tuple[int, int] = (400, 300)
    """Hidden layer sizes of both networks."""
    squash: Squash = "radial"
    """Actor output: 'radial' (unit ball, default) or 'tanh' (the paper's per-axis tanh)."""
    buffer_size: int = 200_000
    """Replay buffer capacity in transitions."""
    preactivation_limit: float = 2.0
    """Deviation from the paper (0 penalty = off): the actor's output before the squash is kept
    inside this norm (per axis for 'tanh') by a penalty, so the squash never saturates. A saturated
    squash has a vanishing gradient in every direction and the actor stops learning (docs/decisions.md, "Further decisions": pre-activation penalty)."""
    preactivation_penalty: float = 1.0
    """Weight of that penalty in the actor loss."""
    actor_update: ActorUpdate = "simultaneous"
    """'sequential': the actor follows the critic after its step (the paper's Train-minibatch
    order); 'simultaneous': both losses are taken from the same critic, before its step (as in
    OpenAI baselines' DDPG), which lets the actor loss reuse the critic's state pathway and saves
    one of the nine large matrix products of an update."""
    task_head_lr: float | None = None
    """Camera task source only: learning rate of the critic's task head (None = critic_lr)."""
    task_head_weight_decay: float = 0.0
    """Camera task source only: decoupled (AdamW) weight decay of the task head's weights."""
    task_aux_weight: float = 100.0
    """Camera task source only: weight of an auxiliary loss on the critic's task head, added to the
    critic's loss: the task code of an episode's first frame should predict where the user went in
    that episode (the net displacement of p_H along its principal axis over the episodes so far,
    scaled to +-0.9). No label: the user's own motion. 0 = off (the DDPG losses alone, as in the
    paper). Deviation, see README "Camera and task detector"."""
    task_aux_batch: int = 16
    """Episodes per minibatch of that auxiliary loss."""
    task_head_owner: TaskHeadOwner = "critic"
    """Camera task source only. 'critic': the dense task head is trained by the critic's loss and
    the actor uses a copy of it (as encoders are shared in pixel-based actor-critic methods);
    'separate': actor and critic each train their own head with their own loss."""


def task_input_of(net: Actor | Critic) -> TaskInput:
    """A network's camera task input (its features' standardisation and task head); a clear error
    for a network without camera features (feature_dim 0, the given task source)."""
    if net.task_input is None:
        raise ValueError(
            "this DDPG learner has no camera features (feature_dim 0, the given task source): "
            "it has no task head or feature statistics; build it with feature_dim > 0 for the camera task source"
        )
    return net.task_input


SnapshotTask = tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]
"""An `ActorSnapshot`'s task input: (positions' length, feature mean, feature std, the task head's
weight transposed, its bias)."""


class ActorSnapshot:
    """The actor's weights copied into numpy for single-observation inference: a 400-300 MLP on one
    observation is faster in plain numpy than through torch's dispatcher. Refreshed whenever the
    actor changes (after each episode's updates)."""

    def __init__(self, actor: Actor) -> None:
        sd = {k: v.detach().cpu().numpy().astype(np.float64) for k, v in actor.state_dict().items()}
        self.task: SnapshotTask | None = None
        if actor.task_input is not None:
            ti = actor.task_input
            self.task = (
                ti.n_pos,
                sd["task_input.feat_mean"],
                sd["task_input.feat_std"],
                sd["task_input.head.dense.weight"].T.copy(),
                sd["task_input.head.dense.bias"],
            )
        self.w1, self.b1 = sd["l1.weight"].T.copy(), sd["l1.bias"]
        self.w2, self.b2 = sd["l2.weight"].T.copy(), sd["l2.bias"]
        self.w3, self.b3 = sd["l3.weight"].T.copy(), sd["l3.bias"]
        self.squash = actor.squash

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        if self.task is not None:
            n, mean, std, w, b = self.task
            obs = np.concatenate([obs[:n], np.tanh(((obs[n:] - mean) / std) @ w + b)])
        h = np.maximum(obs @ self.w1 + self.b1, 0.0)
        h = np.maximum(h @ self.w2 + self.b2, 0.0)
        u = h @ self.w3 + self.b3
        if self.squash == "tanh":
            return np.tanh(u)
        norm = float(np.sqrt(u @ u))
        return u * (np.tanh(norm) / max(norm, 1e-6))


class DDPG:
    """Actor, critic, their targets and optimizers, and the replay buffer."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int = 3,
        config: DDPGConfig | None = None,
        seed: int = 0,
        feature_dim: int = 0,
        task_dim: int = 1,
    ) -> None:
        """feature_dim > 0: the last feature_dim entries of the observation are camera features,
        turned into the task code by a dense task head in each network (trained by its loss)."""
        self.config = c = config or DDPGConfig()
        self.obs_dim, self.act_dim = obs_dim, act_dim
        torch.manual_seed(seed)
        self.task_dim = task_dim
        self.actor = Actor(obs_dim, act_dim, c.hidden, c.squash, feature_dim, task_dim)
        self.critic = Critic(obs_dim, act_dim, c.hidden, feature_dim, task_dim)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        # (the actor's task head, the critic's): the actor's copy follows the critic's head
        self._shared_head: tuple[list[torch.Tensor], list[torch.Tensor]] | None = None
        actor_train: list[torch.Tensor] = list(self.actor.parameters())
        if feature_dim > 0 and c.task_head_owner == "critic":
            head_a: list[torch.Tensor] = list(task_input_of(self.actor).head.parameters())
            self._shared_head = (head_a, list(task_input_of(self.critic).head.parameters()))
            ids = {id(p) for p in head_a}
            actor_train = [p for p in actor_train if id(p) not in ids]
            with torch.no_grad():
                torch._foreach_copy_(*self._shared_head)
        elif feature_dim > 0 and c.task_head_owner != "separate":
            raise ValueError(f"task_head_owner must be 'critic' or 'separate', not {c.task_head_owner!r}")
        self.actor_opt = torch.optim.Adam(actor_train, lr=c.actor_lr, fused=True)
        self.head_opt: torch.optim.AdamW | None = None
        if feature_dim > 0:
            # the critic's task head has an optimizer of its own (its own kind and learning rate)
            head = list(task_input_of(self.critic).head.parameters())
            head_ids = {id(p) for p in head}
            self.critic_opt = torch.optim.Adam(
                [p for p in self.critic.parameters() if id(p) not in head_ids], lr=c.critic_lr, fused=True
            )
            lr = c.critic_lr if c.task_head_lr is None else c.task_head_lr
            self.head_opt = torch.optim.AdamW(head, lr=lr, weight_decay=c.task_head_weight_decay, fused=True)
        else:
            self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=c.critic_lr, fused=True)
        self._critic_opts: list[torch.optim.Optimizer] = [self.critic_opt]
        if self.head_opt is not None:
            self._critic_opts.append(self.head_opt)
        self.buffer = ReplayBuffer(obs_dim, act_dim, c.buffer_size, seed=seed, feature_dim=feature_dim)
        self._actor_params = actor_train
        self._critic_params: list[torch.Tensor] = list(self.critic.parameters())
        self.task_aux = feature_dim > 0 and c.task_aux_weight > 0
        if self.task_aux:
            self._aux_feats = torch.zeros(0, feature_dim)
            self._aux_targets = torch.zeros(0, 3)
            self._aux_codes = torch.zeros(0, task_dim)
            self._aux_gen = torch.Generator().manual_seed(seed + 30_000)
        # (target parameters, online parameters), for the soft update
        self._pairs: tuple[list[torch.Tensor], list[torch.Tensor]] = (
            [*self.actor_target.parameters(), *self.critic_target.parameters()],
            [*self.actor.parameters(), *self._critic_params],
        )
        self.updates = 0
        self.snapshot = ActorSnapshot(self.actor)

    def set_feature_statistics(self, mean: np.ndarray, std: np.ndarray) -> None:
        """Fix the standardisation of the camera features (all four networks), once, before training."""
        m = torch.as_tensor(mean, dtype=torch.float32)
        s = torch.as_tensor(np.maximum(std, 1e-6), dtype=torch.float32)
        for net in (self.actor, self.critic, self.actor_target, self.critic_target):
            ti = task_input_of(net)
            ti.feat_mean.copy_(m)
            ti.feat_std.copy_(s)
        self.refresh_snapshot()

    def add_task_example(self, features: np.ndarray, displacement: np.ndarray) -> None:
        """One episode for the auxiliary task loss: its first frame's features and the user's net
        displacement over it (/ omega)."""
        if not self.task_aux:
            return
        f = torch.as_tensor(np.asarray(features, np.float32))[None]
        d = torch.as_tensor(np.asarray(displacement, np.float32))[None]
        self._aux_feats = torch.cat([self._aux_feats, f])
        self._aux_targets = torch.cat([self._aux_targets, d])
        self._aux_codes = self._code_targets(self._aux_targets)

    def _code_targets(self, d: torch.Tensor) -> torch.Tensor:
        """The auxiliary loss's target codes of the episodes so far: each displacement along the
        displacements' principal axes (uncentred; signs fixed so that the largest component is
        positive), scaled to +-0.9 at one RMS. Changes only when an episode is added."""
        axes = torch.linalg.svd(d, full_matrices=False).Vh[: self.task_dim]  # (k, 3)
        sign = torch.sign(axes.gather(1, axes.abs().argmax(1, keepdim=True)))
        proj = d @ (axes * sign).T
        return 0.9 * torch.clamp(proj / proj.square().mean(0).sqrt().clamp_min(1e-6), -1.0, 1.0)

    def fit_task_head(self, steps: int) -> None:
        """Steps of the auxiliary task loss alone on the critic's task head (before training, on
        the unassisted episodes seen so far); the actor's copy follows."""
        if not self.task_aux or len(self._aux_feats) < 2:
            return
        head_opt = self.head_opt
        assert head_opt is not None  # task_aux implies camera features, which have the head's optimizer
        for _ in range(steps):
            loss = self._aux_minibatch_loss()
            head_opt.zero_grad(set_to_none=True)
            loss.backward(inputs=list(task_input_of(self.critic).head.parameters()))
            head_opt.step()
        if self._shared_head is not None:
            with torch.no_grad():
                torch._foreach_copy_(*self._shared_head)
        heads: list[tuple[Actor | Critic, Actor | Critic]] = [
            (self.actor_target, self.actor),
            (self.critic_target, self.critic),
        ]
        with torch.no_grad():
            for target, online in heads:
                task_input_of(target).head.load_state_dict(task_input_of(online).head.state_dict())
        self.refresh_snapshot()

    def _aux_loss(self) -> torch.Tensor | float:
        """The auxiliary task loss: the task code of an episode's first frame should be its target
        code (`_code_targets`: where the user went in that episode)."""
        if not self.task_aux or len(self._aux_feats) < 2:
            return 0.0
        return self._aux_minibatch_loss()

    def _aux_minibatch_loss(self) -> torch.Tensor:
        """`_aux_loss` on one minibatch of the episodes so far (task_aux, and at least 2 of them)."""
        target = self._aux_codes
        n = len(self._aux_feats)
        idx = torch.randint(n, (min(self.config.task_aux_batch, n),), generator=self._aux_gen)
        ti = task_input_of(self.critic)
        code = ti.head((self._aux_feats[idx] - ti.feat_mean) / ti.feat_std)
        return self.config.task_aux_weight * F.mse_loss(code, target[idx])

    def act(self, obs: np.ndarray) -> np.ndarray:
        """mu(s) for one observation (numpy, no noise)."""
        return self.snapshot(obs)

    def refresh_snapshot(self) -> None:
        """Copy the actor's current weights into the numpy snapshot `act` uses."""
        self.snapshot = ActorSnapshot(self.actor)

    def update(self) -> tuple[torch.Tensor, torch.Tensor]:
        """One minibatch update (Algorithm 1, Train-minibatch). Returns (critic loss, actor loss) as
        0-d tensors (converting them to floats every update costs time nobody needs)."""
        c = self.config
        s, a, r, s2, absorbing = self.buffer.sample(c.batch_size)
        with torch.no_grad():
            q_next = self.critic_target(s2, self.actor_target(s2))
            y = r + c.gamma * (1.0 - absorbing) * q_next  # y = r if absorbing else r + gamma Q'(s', mu'(s'))
        if c.actor_update == "simultaneous":
            critic_loss, actor_loss = self._losses_simultaneous(s, a, y)
            critic_loss = critic_loss + self._aux_loss()
            for opt in (*self._critic_opts, self.actor_opt):
                opt.zero_grad(set_to_none=True)
            critic_loss.backward(inputs=self._critic_params, retain_graph=True)
            actor_loss.backward(inputs=self._actor_params)
            for opt in (*self._critic_opts, self.actor_opt):
                opt.step()
            if self._shared_head is not None:
                with torch.no_grad():
                    torch._foreach_copy_(*self._shared_head)
        else:
            critic_loss = F.mse_loss(self.critic(s, a), y) + self._aux_loss()
            for opt in self._critic_opts:
                opt.zero_grad(set_to_none=True)
            critic_loss.backward(inputs=self._critic_params)
            for opt in self._critic_opts:
                opt.step()
            if self._shared_head is not None:
                with torch.no_grad():
                    torch._foreach_copy_(*self._shared_head)  # the actor's task head follows the critic's
            u = self.actor.preactivation(s)
            actor_loss = -self.critic(s, self.actor.squash_(u)).mean()  # sampled deterministic policy gradient
            actor_loss = actor_loss + self._preactivation_penalty(u)
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward(inputs=self._actor_params)
            self.actor_opt.step()
        with torch.no_grad():
            torch._foreach_lerp_(self._pairs[0], self._pairs[1], c.tau)  # theta' <- theta' + tau (theta - theta')
        self.updates += 1
        return critic_loss.detach(), actor_loss.detach()

    def _preactivation_penalty(self, u: torch.Tensor) -> torch.Tensor | float:
        c = self.config
        if c.preactivation_penalty <= 0.0:
            return 0.0
        excess = (torch.linalg.vector_norm(u, dim=-1) if c.squash == "radial" else u.abs()) - c.preactivation_limit
        return c.preactivation_penalty * torch.relu(excess).square().mean()

    def _losses_simultaneous(
        self, s: torch.Tensor, a: torch.Tensor, y: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Critic and actor losses from one pass of the critic's state pathway (pre-step critic)."""
        cr = self.critic
        obs = cr.task_input(s) if cr.task_input is not None else s
        z = cr.l2(torch.relu(cr.l1(obs)))  # shared: W_h h + b
        q = cr.l3(torch.relu(z + cr.l2_action(a)))
        critic_loss = F.mse_loss(q, y)
        u = self.actor.preactivation(s)
        # the actor's gradient reaches it through the action path only; the state pathway is fixed
        q_pi = cr.l3(torch.relu(z.detach() + cr.l2_action(self.actor.squash_(u))))
        actor_loss = -q_pi.mean() + self._preactivation_penalty(u)
        return critic_loss, actor_loss

    def train(self, n_updates: int) -> None:
        """|T| minibatch updates, once the buffer holds a minibatch; refreshes the action snapshot."""
        if self.buffer.size >= self.config.batch_size:
            for _ in range(n_updates):
                self.update()
        self.refresh_snapshot()

    # --- checkpoints: everything needed to continue exactly where training stopped
    def state_dict(self) -> dict[str, Any]:
        """The checkpoint: networks, targets, optimizers, replay buffer, counters, RNG states."""
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "buffer": self.buffer.state_dict(),
            "updates": torch.tensor(self.updates),
            "torch_rng": torch.get_rng_state(),
            **({"task_head_opt": self.head_opt.state_dict()} if self.head_opt is not None else {}),
            **(
                {
                    "task_aux_features": self._aux_feats,
                    "task_aux_displacements": self._aux_targets,
                    "task_aux_rng": self._aux_gen.get_state(),
                }
                if self.task_aux
                else {}
            ),
        }

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        """Continue exactly where the checkpoint `state_dict` gave stopped."""
        self.actor.load_state_dict(sd["actor"])
        self.critic.load_state_dict(sd["critic"])
        self.actor_target.load_state_dict(sd["actor_target"])
        self.critic_target.load_state_dict(sd["critic_target"])
        self.actor_opt.load_state_dict(sd["actor_opt"])
        self.critic_opt.load_state_dict(sd["critic_opt"])
        if self.head_opt is not None:
            self.head_opt.load_state_dict(sd["task_head_opt"])
        if self.task_aux:
            self._aux_feats = sd["task_aux_features"].clone()
            self._aux_targets = sd["task_aux_displacements"].clone()
            self._aux_codes = self._code_targets(self._aux_targets)
            self._aux_gen.set_state(sd["task_aux_rng"])
        self.buffer.load_state_dict(sd["buffer"])
        self.updates = int(sd["updates"])
        torch.set_rng_state(sd["torch_rng"])
        self.refresh_snapshot()

    def hyperparameters(self) -> dict[str, Any]:
        """The `DDPGConfig` as a dict (stored with a policy)."""
        return asdict(self.config)
