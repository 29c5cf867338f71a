"""DDPG, the networks, the policy file: the parts that must be exactly right."""

import io
import os

import numpy as np
import pytest
import torch

from tahsc.controller.ddpg import DDPG, DDPGConfig
from tahsc.controller.networks import Actor, Critic, radial_squash
from tahsc.controller.policy_file import PolicyFileError, load_policy, policy_bytes

torch.set_num_threads(1)
SMALL = DDPGConfig(hidden=(32, 32), buffer_size=5000, batch_size=32)


def test_radial_squash_stays_in_the_unit_ball_and_keeps_direction():
    u = torch.randn(1000, 3) * torch.logspace(-4, 4, 1000)[:, None]
    a = radial_squash(u)
    assert torch.all(torch.linalg.vector_norm(a, dim=1) < 1.0 + 1e-6)
    cos = torch.nn.functional.cosine_similarity(a, u, dim=1)
    assert torch.all(cos > 0.9999)
    # near zero it is the identity, so small outputs are not distorted
    small = torch.tensor([[1e-3, -2e-3, 5e-4]])
    torch.testing.assert_close(radial_squash(small), small, rtol=1e-5, atol=1e-9)


def test_architecture_matches_the_paper():
    a, c = Actor(7), Critic(7)
    assert [a.l1.in_features, a.l1.out_features, a.l2.out_features, a.l3.out_features] == [7, 400, 300, 3]
    # the action enters the critic at the second hidden layer
    assert c.l1.in_features == 7 and c.l2.in_features == 400 and c.l2_action.in_features == 3
    assert c.l2.out_features == c.l2_action.out_features == 300 and c.l3.out_features == 1
    # W_h h + W_a a + b is exactly the paper's Linear over concat(h, a)
    h, a = torch.randn(5, 400), torch.randn(5, 3)
    w = torch.cat([c.l2.weight, c.l2_action.weight], dim=1)
    torch.testing.assert_close(c.l2(h) + c.l2_action(a), torch.cat([h, a], 1) @ w.T + c.l2.bias)


def test_tanh_option_is_per_axis():
    a = Actor(7, squash="tanh")
    with torch.no_grad():
        a.l3.bias.fill_(5.0)
    out = a(torch.zeros(1, 7))
    assert torch.all(out > 0.99) and torch.linalg.vector_norm(out) > 1.5  # the cube's corner, outside the ball


def test_snapshot_matches_torch_forward():
    ag = DDPG(7, config=DDPGConfig(), seed=3)
    with torch.no_grad():
        for p in ag.actor.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    ag.refresh_snapshot()
    obs = np.random.default_rng(0).normal(size=(20, 7))
    with torch.no_grad():
        ref = ag.actor(torch.tensor(obs, dtype=torch.float32)).numpy()
    got = np.array([ag.act(o) for o in obs])
    np.testing.assert_allclose(got, ref, atol=1e-5)


def _critic_fit(absorbing: float, gamma: float) -> float:
    ag = DDPG(1, 1, DDPGConfig(hidden=(16, 16), batch_size=8, gamma=gamma, critic_lr=1e-2, tau=0.2), seed=0)
    s = np.zeros((8, 1))
    ag.buffer.add_batch(s, np.zeros((8, 1)), np.full(8, 3.0), s, np.full(8, absorbing))
    for _ in range(1500):
        ag.update()
    with torch.no_grad():
        return float(ag.critic(torch.zeros(1, 1), torch.zeros(1, 1)))


def test_absorbing_flag_stops_the_bootstrap():
    # absorbing: y = r = 3. Not absorbing, s' = s: Q = r + gamma Q -> r / (1 - gamma) = 6
    assert _critic_fit(1.0, 0.5) == pytest.approx(3.0, abs=0.15)
    assert _critic_fit(0.0, 0.5) == pytest.approx(6.0, abs=0.4)


def test_ddpg_really_learns_a_task_conditioned_push():
    """A one-step problem shaped like the real one: the task code says which way to push; the
    reward is the push along that direction minus a cost of force. DDPG must learn to push along
    +x for task +1 and along -x for task -1, at full strength."""
    rng = np.random.default_rng(0)
    ag = DDPG(1, 3, DDPGConfig(hidden=(64, 64), batch_size=32, buffer_size=10000), seed=0)
    for _episode in range(40):
        task = rng.choice([-1.0, 1.0], size=(50, 1))
        act = np.array([ag.act(t) for t in task]) + 0.5 * rng.normal(size=(50, 3))
        act /= np.maximum(1.0, np.linalg.norm(act, axis=1, keepdims=True))
        rew = act[:, 0] * task[:, 0] - 0.5 * np.abs(act[:, 1:]).sum(axis=1) - 1.0
        ag.buffer.add_batch(task, act, rew, task, np.ones(50))
        ag.train(50)
    plus, minus = ag.act(np.array([1.0])), ag.act(np.array([-1.0]))
    assert plus[0] > 0.7 and minus[0] < -0.7, (plus, minus)
    assert abs(plus[1]) < 0.3 and abs(minus[2]) < 0.3


def test_policy_file_round_trip(tmp_path):
    ag = DDPG(7, seed=1)
    data = policy_bytes(ag.actor, {"omega_mm": 320.0, "f_max_n": 1.0, "hyperparameters": ag.hyperparameters()})
    p = tmp_path / "p.pt"
    p.write_bytes(data)
    loaded = load_policy(p)
    assert loaded.metadata["architecture"]["obs_dim"] == 7 and loaded.metadata["omega_mm"] == 320.0
    assert "code_version" in loaded.metadata and len(loaded.metadata["weights_sha256"]) == 64
    obs = torch.randn(5, 7)
    with torch.no_grad():
        torch.testing.assert_close(loaded.actor(obs), ag.actor(obs))


def test_tampered_policy_weights_are_refused():
    ag = DDPG(7, seed=1)
    payload = torch.load(io.BytesIO(policy_bytes(ag.actor, {})), weights_only=True)
    payload["actor"]["l3.bias"][0] += 1.0  # altered weights, metadata left as it was
    buf = io.BytesIO()
    torch.save(payload, buf)
    with pytest.raises(PolicyFileError, match="checksum mismatch"):
        load_policy(buf.getvalue())


class _Evil:
    def __reduce__(self):
        return (os.system, ("touch /tmp/tahsc-pwned",))


def test_a_pickle_payload_is_not_executed(tmp_path):
    if os.path.exists("/tmp/tahsc-pwned"):
        os.remove("/tmp/tahsc-pwned")
    buf = io.BytesIO()
    torch.save({"format": "tahsc-policy/1", "metadata": "{}", "actor": _Evil()}, buf)
    with pytest.raises(PolicyFileError, match="not a loadable policy file"):
        load_policy(buf.getvalue())
    assert not os.path.exists("/tmp/tahsc-pwned")
    with pytest.raises(PolicyFileError):
        load_policy(b"garbage" * 10)
    with pytest.raises(PolicyFileError, match="not a tahsc-policy/1"):
        b = io.BytesIO()
        torch.save({"format": "other"}, b)
        load_policy(b.getvalue())


def test_checkpoint_resumes_exactly():
    def make():
        ag = DDPG(7, config=SMALL, seed=4)
        rng = np.random.default_rng(1)
        ag.buffer.add_batch(
            rng.normal(size=(300, 7)),
            rng.uniform(-1, 1, (300, 3)),
            rng.normal(size=300),
            rng.normal(size=(300, 7)),
            np.zeros(300),
        )
        ag.train(20)
        return ag

    a = make()
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    losses_a = [tuple(map(float, a.update())) for _ in range(10)]
    b = DDPG(7, config=SMALL, seed=99)
    b.load_state_dict(torch.load(io.BytesIO(buf.getvalue()), weights_only=True))
    losses_b = [tuple(map(float, b.update())) for _ in range(10)]
    assert losses_a == losses_b
    for pa, pb in zip(a.actor.parameters(), b.actor.parameters()):
        torch.testing.assert_close(pa, pb, rtol=0, atol=0)
