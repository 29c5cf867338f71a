"""The camera task head's training: by the DDPG losses, and by the auxiliary task loss (the task
code of an episode's first frame predicts where the user went), with its checkpoint."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch

from tahsc.controller.ddpg import DDPG, DDPGConfig
from tahsc.controller.task_head import feature_statistics

N_POS, N_FEAT = 6, 16
SHIFT = np.where(np.arange(N_FEAT) % 2 == 0, 1.0, -1.0)


def make_agent(seed: int = 0, **config) -> DDPG:
    torch.set_num_threads(1)
    return DDPG(N_POS + N_FEAT, 3, DDPGConfig(batch_size=32, **config), seed=seed, feature_dim=N_FEAT)


def task_features(rng: np.random.Generator, direction: int) -> np.ndarray:
    """Features that all shift a little with the direction (0.6 of their unit noise), as the
    VGG16 features of the two scenes do: no single feature tells it, together they do."""
    return 5.0 + 0.6 * direction * SHIFT + rng.standard_normal(N_FEAT)


def fill_buffer(agent: DDPG, rng: np.random.Generator, episodes: int = 4, steps: int = 40) -> None:
    for e in range(episodes):
        d = 1 if e % 2 == 0 else -1
        feats = task_features(rng, d)
        obs = np.concatenate([rng.standard_normal((steps, N_POS)), np.tile(feats, (steps, 1))], axis=1)
        # the reward depends on pushing along the direction: the task code matters to the critic
        act = rng.uniform(-1, 1, (steps, 3))
        agent.buffer.add_batch(obs, act, d * act[:, 0], obs, np.zeros(steps))


def code_of(agent: DDPG, feats: np.ndarray) -> float:
    ti = agent.critic.task_input
    with torch.no_grad():
        z = (torch.as_tensor(feats, dtype=torch.float32) - ti.feat_mean) / ti.feat_std
        return float(ti.head(z)[0])


def test_the_ddpg_losses_alone_train_the_head_and_the_actor_uses_its_copy():
    rng = np.random.default_rng(0)
    agent = make_agent(task_aux_weight=100.0)  # aux on, but no episode examples yet: the TD loss alone
    fill_buffer(agent, rng)
    before = agent.critic.task_input.head.dense.weight.detach().clone()
    agent.train(50)
    after = agent.critic.task_input.head.dense.weight.detach()
    assert not torch.equal(before, after), "the critic's loss did not reach the task head"
    torch.testing.assert_close(agent.actor.task_input.head.dense.weight, after)
    # the numpy snapshot the rig acts with uses the same head
    obs = np.concatenate([rng.standard_normal(N_POS), task_features(rng, 1)])
    with torch.no_grad():
        expected = agent.actor(torch.as_tensor(obs[None], dtype=torch.float32))[0].numpy()
    np.testing.assert_allclose(agent.act(obs), expected, atol=1e-5)


def test_aux_loss_teaches_the_direction_from_where_the_user_went():
    rng = np.random.default_rng(1)
    agent = make_agent(task_aux_weight=100.0)
    seen = []
    for e in range(14):  # the unassisted episodes before training: 7 per direction
        d = 1 if e % 2 == 0 else -1
        f = task_features(rng, d)
        seen.append(f)
        # the user went along x (the path), with some sideways wobble; omega-scaled
        agent.add_task_example(f, np.array([0.4 * d, 0.05 * rng.standard_normal(), 0.03]))
    agent.set_feature_statistics(*feature_statistics(np.array(seen)))
    assert code_of(agent, task_features(rng, 1)) == pytest.approx(0.0, abs=1e-6)  # zero-initialised
    agent.fit_task_head(3000)  # the TrainConfig default
    fresh = [(d, code_of(agent, task_features(rng, d))) for d in (1, -1) * 20]
    # the episode that went towards +x gets the code +0.9 (sign: the axis's largest component > 0)
    assert np.mean([np.sign(c) == d for d, c in fresh]) >= 0.9, fresh  # chance would be 0.5
    for sign in (1, -1):  # about the +-0.9 target on average
        assert sign * np.mean([c for d, c in fresh if d == sign]) > 0.6
    # the actor, the targets and the snapshot follow the prefit head
    for net in (agent.actor, agent.critic_target, agent.actor_target):
        torch.testing.assert_close(net.task_input.head.dense.weight, agent.critic.task_input.head.dense.weight)


def test_aux_loss_is_off_with_weight_zero_and_prefit_does_nothing():
    rng = np.random.default_rng(2)
    agent = make_agent(task_aux_weight=0.0)
    assert not agent.task_aux
    agent.add_task_example(task_features(rng, 1), np.array([0.4, 0.0, 0.0]))
    agent.add_task_example(task_features(rng, -1), np.array([-0.4, 0.0, 0.0]))
    before = agent.critic.task_input.head.dense.weight.detach().clone()
    agent.fit_task_head(100)
    assert torch.equal(before, agent.critic.task_input.head.dense.weight)
    assert "task_aux_features" not in agent.state_dict()


def test_checkpoint_with_the_aux_loss_resumes_exactly():
    rng = np.random.default_rng(3)
    a = make_agent(seed=5, task_aux_weight=100.0)
    fill_buffer(a, rng)
    for e in range(6):
        d = 1 if e % 2 == 0 else -1
        a.add_task_example(task_features(rng, d), np.array([0.4 * d, 0.0, 0.0]))
    a.train(20)
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)  # as the engine's checkpoints are written
    buf.seek(0)
    b = make_agent(seed=99, task_aux_weight=100.0)  # different init: everything must come from the file
    b.load_state_dict(torch.load(buf, weights_only=True))
    assert torch.equal(b._aux_feats, a._aux_feats) and torch.equal(b._aux_targets, a._aux_targets)
    rng_state = torch.get_rng_state()
    a.train(10)
    torch.set_rng_state(rng_state)
    b.train(10)
    for (k, pa), pb in zip(a.critic.state_dict().items(), b.critic.state_dict().values()):
        assert torch.equal(pa, pb), f"critic {k} differs after resuming"
    assert torch.equal(a.actor.task_input.head.dense.weight, b.actor.task_input.head.dense.weight)


def test_feature_statistics_per_feature_floor_and_global():
    f = np.array([[1.0, 10.0, 5.0, 0.0], [3.0, 10.0, 7.0, 0.0], [2.0, 10.0, 6.0, 0.0]])
    mean, sd = feature_statistics(f)
    np.testing.assert_allclose(mean, [2.0, 10.0, 6.0, 0.0])
    s = np.std([1.0, 3.0, 2.0])
    # median of (s, 0, s, 0) is s/2: constant features get a tenth of it, not 0
    np.testing.assert_allclose(sd, [s, 0.05 * s + 1e-6, s, 0.05 * s + 1e-6])
    mean_g, sd_g = feature_statistics(f, "global")
    assert np.all(sd_g == sd_g[0]) and sd_g[0] == pytest.approx(np.sqrt(2 * np.mean([1.0, 1.0, 0.0])) + 1e-6, rel=1e-6)
    with pytest.raises(ValueError, match="task_feature_norm"):
        feature_statistics(f, "whitened")
    with pytest.raises(ValueError, match="at least 2 frames"):
        feature_statistics(f[:1])
