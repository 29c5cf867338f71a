"""The engine's checkpoint: everything a training session needs to continue exactly where it
stopped, as bytes for `Store.save_checkpoint`, readable with `torch.load(weights_only=True)`.

    {"format": "tahsc-engine-checkpoint/1",
     "agent": DDPG.state_dict()      (networks, targets, optimizers, replay buffer, torch RNG),
     "state_json": JSON str          (AR-p noise state, rig / numpy / python RNG states, the commit
                                      number, the episode waiting to be committed, if any, the
                                      code version that wrote it, and the policy-zero candidate
                                      whose run it holds, for Subject 0 with K > 1 candidates),
     "pending_samples": float64 tensor (n, len(SAMPLE_VALUE_COLUMNS)) of that episode (0 rows if none)}

Non-tensor state travels as one JSON string, so nothing but tensors, dicts and strings is
unpickled.
"""

from __future__ import annotations

import io
import json
import random
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from tahsc.vocabulary import SAMPLE_VALUE_COLUMNS

FORMAT = "tahsc-engine-checkpoint/1"


class CheckpointError(ValueError):
    """A checkpoint that is not an engine checkpoint or does not fit the session."""


@dataclass(frozen=True)
class PendingEpisode:
    """The training episode a checkpoint carries until it is committed (the session may die
    between saving the checkpoint and committing the episode)."""

    meta: dict[str, Any]
    """The episode's meta, as `Store.add_episode` takes it."""
    engine_state: dict[str, Any]
    """The engine state after the episode (`EngineState.to_dict()`), committed with it."""

    def to_dict(self) -> dict[str, Any]:
        return {"meta": self.meta, "engine_state": self.engine_state}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PendingEpisode:
        return cls(dict(d["meta"]), dict(d["engine_state"]))


@dataclass
class Checkpoint:
    agent: dict[str, Any]
    """`controller.ddpg.DDPG.state_dict()`."""
    noise: dict[str, Any]
    """`controller.noise.ARProcess.get_state()`."""
    rig_rng: dict[str, Any] | None
    numpy_rng: list[Any]
    python_rng: list[Any]
    commit: int
    """The session's commit number this checkpoint belongs to (that of `pending`)."""
    pending: PendingEpisode | None = None
    """The episode to commit if the session died between saving this checkpoint and committing
    that episode (stored as `{"meta": ..., "engine_state": ...}`)."""
    pending_samples: np.ndarray | None = None
    code_version: str = "unknown"
    """The tahsc version that wrote it (named when a changed controller cannot load it)."""
    candidate: int | None = None
    """Subject 0 with `[policy_zero] seeds` > 1: the policy-zero candidate whose training run
    this checkpoint holds (None: the session's one training run)."""


def global_rng_states() -> tuple[list[Any], list[Any]]:
    """numpy's and python's global RNG states as JSON-ready lists (numpy's global generator must
    be its legacy MT19937: another one has no legacy state tuple to record)."""
    generator = np.random.get_bit_generator()  # type: ignore[attr-defined]  # numpy's stub imports it, leaves it out of __all__
    if not isinstance(generator, np.random.MT19937):
        raise CheckpointError(
            f"numpy's global random generator is {type(generator).__name__}, not the legacy "
            "MT19937 whose state the engine's checkpoint records (np.random.set_bit_generator "
            "replaced it): leave numpy's global generator as numpy starts it"
        )
    numpy_state = np.random.get_state()
    assert isinstance(numpy_state, tuple)  # MT19937's legacy state (a dict is another generator's)
    kind, keys, pos, has_gauss, cached = numpy_state
    version, internal, gauss = random.getstate()
    return [kind, keys.tolist(), int(pos), int(has_gauss), float(cached)], [version, list(internal), gauss]


def set_global_rng_states(numpy_rng: list[Any], python_rng: list[Any]) -> None:
    kind, keys, pos, has_gauss, cached = numpy_rng
    np.random.set_state((kind, np.array(keys, dtype=np.uint32), pos, has_gauss, cached))
    version, internal, gauss = python_rng
    random.setstate((version, tuple(internal), gauss))


def checkpoint_bytes(ck: Checkpoint) -> bytes:
    state = {
        "noise": ck.noise,
        "rig_rng": ck.rig_rng,
        "numpy_rng": ck.numpy_rng,
        "python_rng": ck.python_rng,
        "commit": ck.commit,
        "pending": None if ck.pending is None else ck.pending.to_dict(),
        "code_version": ck.code_version,
        **({} if ck.candidate is None else {"candidate": int(ck.candidate)}),
    }
    samples = np.zeros((0, len(SAMPLE_VALUE_COLUMNS))) if ck.pending_samples is None else ck.pending_samples
    payload = {
        "format": FORMAT,
        "agent": ck.agent,
        "state_json": json.dumps(state, allow_nan=False),
        "pending_samples": torch.from_numpy(np.ascontiguousarray(samples, dtype=np.float64)),
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    return buf.getvalue()


def load_checkpoint_bytes(data: bytes, where: str = "checkpoint") -> Checkpoint:
    try:
        payload = torch.load(io.BytesIO(data), weights_only=True, map_location="cpu")
    except Exception as e:  # a torn or foreign file: say so, do not guess
        raise CheckpointError(f"{where}: not a loadable engine checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{where}: not a {FORMAT} checkpoint")
    state = json.loads(payload["state_json"])
    samples = payload["pending_samples"].numpy()
    return Checkpoint(
        agent=payload["agent"],
        noise=state["noise"],
        rig_rng=state["rig_rng"],
        numpy_rng=state["numpy_rng"],
        python_rng=state["python_rng"],
        commit=int(state["commit"]),
        pending=None if state["pending"] is None else PendingEpisode.from_dict(state["pending"]),
        pending_samples=samples if state["pending"] is not None else None,
        code_version=str(state.get("code_version", "unknown")),
        candidate=None if state.get("candidate") is None else int(state["candidate"]),
    )
