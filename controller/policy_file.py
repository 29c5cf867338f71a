"""The policy file: everything needed to rebuild the actor, loadable without arbitrary unpickling.

A policy file is `torch.save` of a dict holding only tensors and strings:

    {"format": "tahsc-policy/1", "metadata": <JSON str>, "actor": <state_dict>}

read back with `torch.load(..., weights_only=True)` (a policy file is untrusted input). The JSON
metadata carries the architecture (obs_dim, act_dim, hidden, squash, task source), the state scale
omega, f_max, the hyperparameters, the code version and `weights_sha256`, a hash over the tensors
(names, shapes, bytes) that loading verifies.
"""

from __future__ import annotations

import hashlib
import io
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from tahsc.controller.ddpg import ActorSnapshot
from tahsc.controller.networks import Actor
from tahsc.files import code_version
from tahsc.vocabulary import TaskSource

FORMAT = "tahsc-policy/1"


class PolicyFileError(ValueError):
    """A policy file that is malformed, of another format, or whose weights fail their checksum."""


def weights_sha256(sd: dict) -> str:
    """A hash over the tensors' names, shapes, dtypes and bytes."""
    h = hashlib.sha256()
    for k in sorted(sd):
        t = sd[k].detach().cpu().contiguous()
        h.update(k.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(str(t.dtype).encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()


@dataclass
class LoadedPolicy:
    """A rebuilt actor (with its camera task head, if it has one) and its metadata."""

    actor: Actor
    metadata: dict

    def snapshot(self) -> ActorSnapshot:
        return ActorSnapshot(self.actor)


def policy_bytes(actor: Actor, metadata: dict) -> bytes:
    """Serialise an actor (its camera task head is part of it) with its metadata; adds format,
    architecture, code version and weights_sha256 to the metadata."""
    sd = {k: v.detach().cpu().clone() for k, v in actor.state_dict().items()}
    meta = dict(metadata)
    meta.setdefault("code_version", code_version())
    meta["format"] = FORMAT
    meta["architecture"] = {
        "obs_dim": actor.obs_dim,  # the observation it takes (positions + features), not its first layer
        "act_dim": actor.l3.out_features,
        "hidden": [actor.l1.out_features, actor.l2.out_features],
        "squash": actor.squash,
        "feature_dim": actor.feature_dim,
        "task_dim": actor.task_dim,
        **meta.get("architecture", {}),
    }
    meta["weights_sha256"] = weights_sha256(sd)
    payload = {"format": FORMAT, "metadata": json.dumps(meta, sort_keys=True), "actor": sd}
    buf = io.BytesIO()
    torch.save(payload, buf)
    return buf.getvalue()


def load_policy(data: bytes | str | Path) -> LoadedPolicy:
    """Rebuild the actor from policy bytes or a file path; refuses a bad format or checksum."""
    where = "policy bytes"
    if isinstance(data, (str, Path)):
        where = str(data)
        data = Path(data).read_bytes()
    try:
        payload = torch.load(io.BytesIO(data), weights_only=True, map_location="cpu")
    except Exception as e:
        raise PolicyFileError(f"{where}: not a loadable policy file ({type(e).__name__}: {e})") from e
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise PolicyFileError(f"{where}: not a {FORMAT} file")
    try:
        meta = json.loads(payload["metadata"])
        arch = meta["architecture"]
        sd = payload["actor"]
    except (KeyError, TypeError, json.JSONDecodeError) as e:
        raise PolicyFileError(f"{where}: metadata or weights missing ({e})") from e
    actual = weights_sha256(sd)
    if actual != meta.get("weights_sha256"):
        raise PolicyFileError(
            f"{where}: weights checksum mismatch (metadata says {meta.get('weights_sha256')}, "
            f"weights hash to {actual}); the file is corrupt or was altered"
        )
    actor = Actor(
        int(arch["obs_dim"]),
        int(arch["act_dim"]),
        tuple(arch["hidden"]),
        arch["squash"],
        int(arch.get("feature_dim", 0)),
        int(arch.get("task_dim", 1)),
    )
    try:
        actor.load_state_dict(sd)
    except RuntimeError as e:
        raise PolicyFileError(f"{where}: weights do not fit the declared architecture: {e}") from e
    actor.eval()
    return LoadedPolicy(actor=actor, metadata=meta)


def policy_task_source(metadata: dict) -> TaskSource:
    """The task source a policy was trained with, from its metadata: the architecture's
    `task_source`, or, in a file written before that was recorded, camera when the actor takes
    camera features (`feature_dim` > 0) and given otherwise."""
    arch = metadata.get("architecture") or {}
    recorded = arch.get("task_source")
    if recorded:
        try:
            return TaskSource(recorded)
        except ValueError:
            raise PolicyFileError(
                f"policy metadata: architecture.task_source must be one of {', '.join(TaskSource)}, got {recorded!r}"
            ) from None
    return TaskSource.CAMERA if int(arch.get("feature_dim", 0) or 0) > 0 else TaskSource.GIVEN


def to_numpy_policy(loaded: LoadedPolicy) -> Callable[[np.ndarray], np.ndarray]:
    """A fast single-observation callable for the episode loop."""
    snap = loaded.snapshot()
    return lambda obs: snap(np.asarray(obs, dtype=np.float64))
