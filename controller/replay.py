"""A preallocated replay buffer of (s, a, r, s', A) tuples, A = absorbing flag.

With the camera task source (feature_dim > 0) the last feature_dim entries of an observation are
the VGG16 features of the episode's first frame, the same in every observation of an episode. The
buffer then keeps per transition only the positions of s and s' (and a, r, A) and two indices
into a table of distinct feature vectors, one row per distinct vector (in practice one per
episode), shared by reference count: a row whose transitions were all overwritten (ring buffer) is
reused, so the table stays proportional to the episodes in the buffer, and so does a checkpoint
(~4 kB less per transition). `sample` rebuilds the full observations: the same values, the same
order and the same RNG draws as a buffer of full observations."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

FEATURE_FORMAT = "tahsc-replay-features/1"
"""`ReplayBuffer.state_dict()["format"]` of a buffer with a feature table (feature_dim > 0). A
buffer without one (feature_dim == 0) writes the original keys and no format."""


Batch = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]
"""A minibatch (s, a, r, s', A), one row per transition."""


class ReplayBuffer:
    """`capacity` transitions in a ring; `sample` draws a minibatch uniformly, on its own seeded
    generator."""

    def __init__(self, obs_dim: int, act_dim: int, capacity: int, seed: int = 0, feature_dim: int = 0) -> None:
        if not 0 <= feature_dim <= obs_dim:
            raise ValueError(f"feature_dim must be in [0, obs_dim={obs_dim}], not {feature_dim}")
        self.capacity = capacity
        self.obs_dim, self.act_dim, self.feature_dim = obs_dim, act_dim, feature_dim
        # one row per transition, [s | a | r | s' | A] (feature_dim > 0: s and s' without their
        # features), so a minibatch is one gather
        o, a = obs_dim - feature_dim, act_dim
        self._data = torch.zeros((capacity, 2 * o + act_dim + 2))
        self._split = [o, a, 1, o, 1]
        self.obs = self._data[:, :o]
        self.act = self._data[:, o : o + a]
        self.rew = self._data[:, o + a : o + a + 1]
        self.next_obs = self._data[:, o + a + 1 : 2 * o + a + 1]
        self.absorbing = self._data[:, 2 * o + a + 1 :]
        self.size = 0
        self.pos = 0
        self.gen = torch.Generator().manual_seed(seed)
        if feature_dim > 0:
            # feature_index[i] = (row of s's features, row of s''s features) in the table
            self.feature_index = torch.zeros((capacity, 2), dtype=torch.int64)
            self._clear_features()

    # --- the feature table (feature_dim > 0)
    def _clear_features(self) -> None:
        self.features = torch.zeros((0, self.feature_dim))
        self._refs = np.zeros(0, dtype=np.int64)  # transitions' references to each row (2 per transition)
        self._rows: dict[bytes, int] = {}  # a row's bits -> its row (live rows only)
        self._free: list[int] = []

    @property
    def feature_rows(self) -> int:
        """Feature rows referenced by transitions in the buffer."""
        return len(self._rows)

    def _row_of(self, bits: np.ndarray) -> int:
        """The table row holding this feature vector (uint32 view of float32: equal bits, not equal
        values, so -0.0 and 0.0 or two NaNs stay what they were), added if absent."""
        key = bits.tobytes()
        row = self._rows.get(key)
        if row is not None:
            return row
        if self._free:
            row = self._free.pop()
        else:
            row = len(self.features)
            grow = max(16, len(self.features))
            self.features = torch.cat([self.features, torch.zeros((grow, self.feature_dim))])
            self._refs = np.concatenate([self._refs, np.zeros(grow, dtype=np.int64)])
            self._free = list(range(row + grow - 1, row, -1))  # row + 1 .. row + grow - 1, lowest first out
        self.features[row] = torch.from_numpy(bits.view(np.float32))
        self._rows[key] = row
        return row

    def _release(self, rows: np.ndarray) -> None:
        counts = np.bincount(rows, minlength=len(self._refs))
        self._refs -= counts
        for row in np.flatnonzero((self._refs == 0) & (counts > 0)):
            key = self.features[row].numpy().view(np.uint32).tobytes()
            del self._rows[key]
            self._free.append(int(row))

    def _feature_rows(self, feats: np.ndarray) -> np.ndarray:
        """Table rows (int64, one per row of feats: float32 (n, feature_dim)) of these features."""
        bits = np.ascontiguousarray(feats).view(np.uint32)
        if len(bits) and (bits == bits[0]).all():  # one episode: one vector
            return np.full(len(bits), self._row_of(bits[0]), dtype=np.int64)
        uniq, inverse = np.unique(bits, axis=0, return_inverse=True)
        rows = np.array([self._row_of(u) for u in uniq], dtype=np.int64)
        return rows[inverse.reshape(-1)]

    def add_batch(
        self, obs: np.ndarray, act: np.ndarray, rew: np.ndarray, next_obs: np.ndarray, absorbing: np.ndarray
    ) -> None:
        """Append a whole episode's transitions (numpy arrays, first axis = time)."""
        if self.feature_dim == 0:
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
            return
        obs = np.asarray(obs, dtype=np.float32)
        next_obs = np.asarray(next_obs, dtype=np.float32)
        act = np.asarray(act, dtype=np.float32)
        rew = np.asarray(rew, dtype=np.float32).reshape(-1, 1)
        absorbing = np.asarray(absorbing, dtype=np.float32).reshape(-1, 1)
        n = len(obs)
        for name, x, w in (
            ("obs", obs, self.obs_dim),
            ("next_obs", next_obs, self.obs_dim),
            ("act", act, self.act_dim),
            ("rew", rew, 1),
            ("absorbing", absorbing, 1),
        ):
            if x.shape != (n, w):
                raise ValueError(f"add_batch: {name} has shape {x.shape}, expected {(n, w)}")
        pos0 = self.pos
        if n > self.capacity:  # only the last `capacity` transitions survive (as the last write wins)
            keep = n - self.capacity
            obs, next_obs, act, rew, absorbing = obs[keep:], next_obs[keep:], act[keep:], rew[keep:], absorbing[keep:]
            pos0 = (self.pos + keep) % self.capacity
        m = len(obs)
        idx = (pos0 + np.arange(m)) % self.capacity
        it = torch.from_numpy(idx)
        p = self.obs_dim - self.feature_dim
        # rows of the transitions about to be overwritten first, so their feature rows can be reused
        occupied = idx[idx < self.size]
        if len(occupied):
            self._release(self.feature_index[torch.from_numpy(occupied)].reshape(-1).numpy())
        rows = self._feature_rows(np.concatenate([obs[:, p:], next_obs[:, p:]]))
        np.add.at(self._refs, rows, 1)
        self.feature_index[it] = torch.from_numpy(np.stack([rows[:m], rows[m:]], axis=1))
        self.obs[it] = torch.from_numpy(np.ascontiguousarray(obs[:, :p]))
        self.act[it] = torch.from_numpy(act)
        self.rew[it] = torch.from_numpy(rew)
        self.next_obs[it] = torch.from_numpy(np.ascontiguousarray(next_obs[:, :p]))
        self.absorbing[it] = torch.from_numpy(absorbing)
        self.pos = int((self.pos + n) % self.capacity)
        self.size = min(self.capacity, self.size + n)

    def sample(self, batch_size: int) -> Batch:
        """`batch_size` transitions drawn uniformly (with replacement) from those in the buffer."""
        i = torch.randint(0, self.size, (batch_size,), generator=self.gen)
        s, a, r, s2, absorbing = torch.split(self._data[i], self._split, dim=1)
        if self.feature_dim == 0:
            return s, a, r, s2, absorbing
        f = self.features.index_select(0, self.feature_index.index_select(0, i).view(-1)).view(batch_size, 2, -1)
        return torch.cat([s, f[:, 0]], dim=1), a, r, torch.cat([s2, f[:, 1]], dim=1), absorbing

    # --- checkpoints
    def state_dict(self) -> dict[str, Any]:
        """The transitions in the buffer, its position and its generator's state (a checkpoint's part)."""
        n = self.size
        if self.feature_dim == 0:
            return {
                "obs": self.obs[:n].clone(),
                "act": self.act[:n].clone(),
                "rew": self.rew[:n].clone(),
                "next_obs": self.next_obs[:n].clone(),
                "absorbing": self.absorbing[:n].clone(),
                "pos": torch.tensor(self.pos),
                "gen": self.gen.get_state(),
            }
        # only the rows in use, in table order (so a loaded buffer writes the same state back)
        live = np.flatnonzero(self._refs > 0)
        remap = np.full(len(self._refs), -1, dtype=np.int64)
        remap[live] = np.arange(len(live))
        index = torch.from_numpy(remap)[self.feature_index[:n]]
        return {
            "format": FEATURE_FORMAT,
            "obs_positions": self.obs[:n].clone(),
            "act": self.act[:n].clone(),
            "rew": self.rew[:n].clone(),
            "next_obs_positions": self.next_obs[:n].clone(),
            "absorbing": self.absorbing[:n].clone(),
            "feature_index": index,
            "features": self.features[torch.from_numpy(live)].clone(),
            "pos": torch.tensor(self.pos),
            "gen": self.gen.get_state(),
        }

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        """Also loads the previous format of a buffer with features (full observations per
        transition, no "format" key): it is converted, with the same sampled values."""
        fmt = sd.get("format")
        if self.feature_dim == 0:
            if fmt is not None:
                raise ValueError(
                    f"replay buffer state in format {fmt!r} (with a feature table) does not fit "
                    "a buffer without camera features"
                )
            n = len(sd["obs"])
            for k in ("obs", "act", "rew", "next_obs", "absorbing"):
                getattr(self, k)[:n] = sd[k]
            self.size = n
            self.pos = int(sd["pos"])
            self.gen.set_state(sd["gen"])
            return
        if fmt is None and "obs" in sd:  # the previous format: full observations per transition
            self._load_full(sd)
        elif fmt == FEATURE_FORMAT:
            self._load_table(sd)
        else:
            raise ValueError(
                f"replay buffer state in format {fmt!r}: this code reads {FEATURE_FORMAT!r} "
                "and the earlier full-observation format"
            )
        self.pos = int(sd["pos"])
        self.gen.set_state(sd["gen"])

    def _check_rows(self, n: int, what: str) -> None:
        if n > self.capacity:
            raise ValueError(
                f"replay buffer state holds {n} transitions ({what}), more than the capacity {self.capacity}"
            )

    def _load_full(self, sd: dict[str, Any]) -> None:
        n = len(sd["obs"])
        self._check_rows(n, "full-observation format")
        for k, w in (("obs", self.obs_dim), ("next_obs", self.obs_dim)):
            if tuple(sd[k].shape) != (n, w):
                raise ValueError(f"replay buffer state: {k} has shape {tuple(sd[k].shape)}, expected {(n, w)}")
        self.size, self.pos = 0, 0
        self._clear_features()
        self.add_batch(
            sd["obs"].numpy(), sd["act"].numpy(), sd["rew"].numpy(), sd["next_obs"].numpy(), sd["absorbing"].numpy()
        )

    def _load_table(self, sd: dict[str, Any]) -> None:
        n = len(sd["obs_positions"])
        self._check_rows(n, FEATURE_FORMAT)
        feats, index = sd["features"], sd["feature_index"]
        p = self.obs_dim - self.feature_dim
        shapes = {
            "obs_positions": (n, p),
            "next_obs_positions": (n, p),
            "act": (n, self.act_dim),
            "rew": (n, 1),
            "absorbing": (n, 1),
            "feature_index": (n, 2),
            "features": (len(feats), self.feature_dim),
        }
        for k, shape in shapes.items():
            if tuple(sd[k].shape) != shape:
                raise ValueError(f"replay buffer state: {k} has shape {tuple(sd[k].shape)}, expected {shape}")
        if index.dtype != torch.int64 or (n and (int(index.min()) < 0 or int(index.max()) >= len(feats))):
            raise ValueError("replay buffer state: feature_index does not index its feature table")
        self._clear_features()
        n_feats = len(feats)
        self.features = torch.zeros((max(16, n_feats), self.feature_dim))
        self.features[:n_feats] = feats
        self._refs = np.bincount(index.reshape(-1).numpy(), minlength=len(self.features)).astype(np.int64)
        bits = self.features[:n_feats].numpy().view(np.uint32)
        for row in range(n_feats):
            key = bits[row].tobytes()
            if key in self._rows or self._refs[row] == 0:
                raise ValueError("replay buffer state: its feature table has a repeated or unused row")
            self._rows[key] = row
        self._free = list(range(len(self.features) - 1, n_feats - 1, -1))
        for name, k_ in (
            ("obs", "obs_positions"),
            ("act", "act"),
            ("rew", "rew"),
            ("next_obs", "next_obs_positions"),
            ("absorbing", "absorbing"),
        ):
            getattr(self, name)[:n] = sd[k_]
        self.feature_index[:n] = index
        self.size = n
