"""The replay buffer's feature table (camera task source): the features of an episode stored once,
sampling and training bit-identical to a buffer of full observations (the previous format, kept
here as the reference implementation), a bounded table, exact checkpoints."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch

from tahsc.controller.ddpg import DDPG, DDPGConfig
from tahsc.controller.replay import FEATURE_FORMAT, ReplayBuffer

F = 512
OBS = 6 + F


class FullObsReplay:
    """The previous ReplayBuffer (full observations per transition), verbatim: the reference."""

    def __init__(self, obs_dim: int, act_dim: int, capacity: int, seed: int = 0):
        self.capacity = capacity
        self._data = torch.zeros((capacity, 2 * obs_dim + act_dim + 2))
        o, a = obs_dim, act_dim
        self._split = (o, a, 1, o, 1)
        self.obs = self._data[:, :o]
        self.act = self._data[:, o : o + a]
        self.rew = self._data[:, o + a : o + a + 1]
        self.next_obs = self._data[:, o + a + 1 : 2 * o + a + 1]
        self.absorbing = self._data[:, 2 * o + a + 1 :]
        self.size = 0
        self.pos = 0
        self.gen = torch.Generator().manual_seed(seed)

    def add_batch(self, obs, act, rew, next_obs, absorbing) -> None:
        n = len(obs)
        idx = (self.pos + np.arange(n)) % self.capacity
        it = torch.from_numpy(idx)
        self.obs[it] = torch.as_tensor(np.asarray(obs), dtype=torch.float32)
        self.act[it] = torch.as_tensor(np.asarray(act), dtype=torch.float32)
        self.rew[it] = torch.as_tensor(np.asarray(rew), dtype=torch.float32).reshape(-1, 1)
        self.next_obs[it] = torch.as_tensor(np.asarray(next_obs), dtype=torch.float32)
        self.absorbing[it] = torch.as_tensor(np.asarray(absorbing), dtype=torch.float32).reshape(-1, 1)
        self.pos = int((self.pos + n) % self.capacity)
        self.size = min(self.capacity, self.size + n)

    def sample(self, batch_size: int):
        i = torch.randint(0, self.size, (batch_size,), generator=self.gen)
        return torch.split(self._data[i], self._split, dim=1)

    def state_dict(self) -> dict:
        n = self.size
        return {
            "obs": self.obs[:n].clone(),
            "act": self.act[:n].clone(),
            "rew": self.rew[:n].clone(),
            "next_obs": self.next_obs[:n].clone(),
            "absorbing": self.absorbing[:n].clone(),
            "pos": torch.tensor(self.pos),
            "gen": self.gen.get_state(),
        }


def episode(rng, steps, feats=None, differ=False):
    """A camera-shaped episode as run_episode makes it: positions change, the first frame's
    features are in every obs and next_obs, the last transition absorbing. differ: the last
    next_obs carries other features (not what the engine does; the buffer must still be exact)."""
    feats = rng.normal(size=F) if feats is None else feats
    pos = rng.normal(size=(steps + 1, 6))
    obs = np.concatenate([pos[:-1], np.tile(feats, (steps, 1))], 1)
    nobs = np.concatenate([pos[1:], np.tile(feats, (steps, 1))], 1)
    if differ:
        nobs[-1, 6:] = rng.normal(size=F)
    absorbing = np.zeros(steps)
    absorbing[-1] = 1.0
    return obs, rng.uniform(-1, 1, (steps, 3)), rng.normal(size=steps), nobs, absorbing


def episodes(seed=0, n=12, steps=(40, 90)):
    rng = np.random.default_rng(seed)
    out, feats = [], None
    for e in range(n):
        # episode 3 repeats episode 2's frame; episode 5 ends on other features; signed zeros
        f = feats if e == 3 else rng.normal(size=F)
        if e == 7:
            f = f.copy()
            f[:4] = [0.0, -0.0, 0.0, -0.0]
        feats = f
        out.append(episode(rng, int(rng.integers(*steps)), f, differ=(e == 5)))
    return out


def same_batches(a, b, n=30, batch=64):
    for _ in range(n):
        for x, y in zip(a.sample(batch), b.sample(batch)):
            assert x.shape == y.shape and x.dtype == y.dtype
            assert torch.equal(x.view(torch.int32), y.view(torch.int32))  # bits, not values
    assert torch.equal(a.gen.get_state(), b.gen.get_state())


def test_sampling_bit_identical_to_full_observations_through_wraparound():
    new, ref = ReplayBuffer(OBS, 3, 300, seed=5, feature_dim=F), FullObsReplay(OBS, 3, 300, seed=5)
    for ep in episodes():
        new.add_batch(*ep)
        ref.add_batch(*ep)
        assert (new.size, new.pos) == (ref.size, ref.pos)
        same_batches(new, ref, n=3)
    # more than the capacity in one batch: the last `capacity` transitions survive (the reference,
    # whose duplicate-index writes are undefined in torch, gets them as two batches)
    big = episode(np.random.default_rng(9), 700)
    new.add_batch(*big)
    ref.add_batch(*(x[:400] for x in big))
    ref.add_batch(*(x[400:] for x in big))
    assert (new.size, new.pos) == (ref.size, ref.pos)
    same_batches(new, ref)


def test_feature_table_bounded_by_episodes_in_the_buffer():
    buf = ReplayBuffer(OBS, 3, 250, feature_dim=F)  # holds 2-3 episodes of 100
    rng = np.random.default_rng(1)
    for _ in range(200):
        buf.add_batch(*episode(rng, 100))
        assert buf.feature_rows <= 4
    assert len(buf.features) == 16  # freed rows reused: the table never grew
    assert buf.feature_rows == int((buf._refs > 0).sum()) == 3
    # two transitions' worth of references per transition in the buffer
    assert int(buf._refs.sum()) == 2 * buf.size


def test_one_row_per_distinct_feature_vector():
    buf = ReplayBuffer(OBS, 3, 10_000, feature_dim=F)
    rng = np.random.default_rng(2)
    f = rng.normal(size=F)
    buf.add_batch(*episode(rng, 50, f))
    buf.add_batch(*episode(rng, 50, f))  # the same frame again
    assert buf.feature_rows == 1
    buf.add_batch(*episode(rng, 50, differ=True))  # a new frame, and other features at the end
    assert buf.feature_rows == 3
    i = buf.feature_index[:150]
    assert (i[:, 0] == i[:, 1]).sum() == 149


def test_zero_feature_dim_unchanged():
    buf = ReplayBuffer(7, 3, 100)
    assert buf._data.shape == (100, 2 * 7 + 3 + 2) and not hasattr(buf, "features")
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(30, 7))
    buf.add_batch(obs, rng.normal(size=(30, 3)), rng.normal(size=30), obs, np.zeros(30))
    assert set(buf.state_dict()) == {"obs", "act", "rew", "next_obs", "absorbing", "pos", "gen"}
    ref = FullObsReplay(7, 3, 100)
    for k in ("obs", "act", "rew", "next_obs", "absorbing"):
        getattr(ref, k)[:30] = buf.state_dict()[k]
    ref.size, ref.pos = 30, 30
    same_batches(buf, ref)


def roundtrip(sd: dict) -> dict:
    b = io.BytesIO()
    torch.save(sd, b)
    return torch.load(io.BytesIO(b.getvalue()), weights_only=True)


def test_checkpoint_roundtrip_exact():
    a = ReplayBuffer(OBS, 3, 300, seed=3, feature_dim=F)
    eps = episodes(seed=4)
    for ep in eps[:9]:
        a.add_batch(*ep)
    a.sample(64)
    sd = a.state_dict()
    assert sd["format"] == FEATURE_FORMAT and "obs" not in sd
    assert len(sd["features"]) == a.feature_rows < 10
    b = ReplayBuffer(OBS, 3, 300, seed=99, feature_dim=F)
    b.load_state_dict(roundtrip(sd))
    sd2 = b.state_dict()
    assert sd2.keys() == sd.keys()
    assert sd2["format"] == sd["format"]
    for k in sd.keys() - {"format"}:
        assert torch.equal(sd[k], sd2[k]), k
    # both continue alike: the same adds, the same batches
    for ep in eps[9:]:
        a.add_batch(*ep)
        b.add_batch(*ep)
    same_batches(a, b)


def test_previous_format_loads_and_samples_alike():
    ref = FullObsReplay(OBS, 3, 300, seed=7)
    for ep in episodes(seed=6):
        ref.add_batch(*ep)
    new = ReplayBuffer(OBS, 3, 300, feature_dim=F)
    new.load_state_dict(roundtrip(ref.state_dict()))
    assert (new.size, new.pos) == (ref.size, ref.pos)
    same_batches(new, ref)


def test_unknown_or_mismatched_state_refused():
    buf = ReplayBuffer(OBS, 3, 300, feature_dim=F)
    buf.add_batch(*episode(np.random.default_rng(0), 20))
    sd = buf.state_dict()
    with pytest.raises(ValueError, match="tahsc-replay-features/9"):
        ReplayBuffer(OBS, 3, 300, feature_dim=F).load_state_dict({**sd, "format": "tahsc-replay-features/9"})
    with pytest.raises(ValueError, match=FEATURE_FORMAT):
        ReplayBuffer(OBS, 3, 300).load_state_dict(sd)
    with pytest.raises(ValueError, match="feature_index"):
        ReplayBuffer(OBS, 3, 300, feature_dim=F).load_state_dict({**sd, "feature_index": sd["feature_index"] + 5})
    with pytest.raises(ValueError, match="features"):
        ReplayBuffer(OBS + 1, 3, 300, feature_dim=F + 1).load_state_dict(sd)


def train(buffer_cls, eps, updates=300):
    """A camera-shaped DDPG (small hidden layers, for speed) trained on these episodes:
    `updates` minibatch updates spread over them."""
    rng = np.random.default_rng(11)
    ag = DDPG(OBS, 3, DDPGConfig(buffer_size=300, hidden=(64, 48), batch_size=32), seed=2, feature_dim=F)
    if buffer_cls is not None:
        ag.buffer = buffer_cls(OBS, 3, 300, seed=2)
    ag.set_feature_statistics(rng.normal(size=F), rng.uniform(0.5, 2.0, F))
    per = updates // len(eps)
    for ep in eps:
        ag.buffer.add_batch(*ep)
        ag.add_task_example(ep[0][0, 6:], rng.normal(size=3))
        ag.train(per)
    return ag


def test_training_bit_identical_to_full_observation_buffer():
    eps = episodes(seed=8, n=10)
    ours, ref = train(None, eps), train(FullObsReplay, eps)
    assert isinstance(ours.buffer, ReplayBuffer) and ours.buffer.feature_dim == F
    assert ours.updates == ref.updates == 300
    for name in ("actor", "critic", "actor_target", "critic_target"):
        a, b = getattr(ours, name).state_dict(), getattr(ref, name).state_dict()
        for k in a:
            assert torch.equal(a[k], b[k]), f"{name}.{k}"


def test_ddpg_checkpoint_small_and_exact():
    ag = DDPG(OBS, 3, DDPGConfig(buffer_size=10_000, hidden=(64, 48)), seed=0, feature_dim=F)
    ref = FullObsReplay(OBS, 3, 10_000)
    rng = np.random.default_rng(3)
    for _ in range(5):
        ep = episode(rng, 300)
        ag.buffer.add_batch(*ep)
        ref.add_batch(*ep)
    ag.train(5)

    def size(sd):
        b = io.BytesIO()
        torch.save(sd, b)
        return len(b.getvalue())

    assert size(ag.buffer.state_dict()) * 20 < size(ref.state_dict())
    sd = roundtrip(ag.state_dict())
    back = DDPG(OBS, 3, DDPGConfig(buffer_size=10_000, hidden=(64, 48)), seed=1, feature_dim=F)
    back.load_state_dict(sd)
    same_batches(ag.buffer, back.buffer, n=5)


def test_ddpg_loads_a_checkpoint_of_the_previous_replay_format():
    cfg = DDPGConfig(buffer_size=1000, hidden=(64, 48))
    ag = DDPG(OBS, 3, cfg, seed=0, feature_dim=F)
    ref = FullObsReplay(OBS, 3, 1000, seed=0)
    for ep in episodes(seed=12, n=4):
        ag.buffer.add_batch(*ep)
        ref.add_batch(*ep)
    old = roundtrip({**ag.state_dict(), "buffer": ref.state_dict()})
    back = DDPG(OBS, 3, cfg, seed=1, feature_dim=F)
    back.load_state_dict(old)
    same_batches(back.buffer, ref, n=5)
