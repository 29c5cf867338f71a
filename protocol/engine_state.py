"""The study engine's state of one session, as the store keeps it (`Store.set_engine_state`,
committed with every episode): typed here, a JSON dict in the store (docs/protocol.md, "Engine
state").

`EngineState.to_dict` writes the dict the store holds (`state_version` 2); `EngineState.from_dict`
reads it back, and reads the dicts written before the state was versioned (version 1: the same
keys without `state_version`), so a session started by earlier code resumes. A key is written
only when it means something (`camera` in a camera study, `policy_zero_candidate` for a subject
who meets policy-zero, `calibration_attempts` once x is calibrated, `policy_zero_candidates` once
Subject 0 stored one), as version 1 wrote them.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

ENGINE_FORMAT = "tahsc-engine/1"
"""The `engine` key: which engine wrote the state (unchanged by the state's versions)."""
STATE_VERSION = 2
"""The `state_version` key: 2 adds the key itself to version 1's shape (which had none)."""


class EngineStateError(ValueError):
    """A stored engine state this code cannot read (another engine's, a newer version, a key
    missing or of the wrong kind)."""


@dataclass(frozen=True)
class DemosRef:
    """The subject's recorded demonstrations: the file under the data dir and its sha256."""

    path: str
    """Relative to the store's data dir (e.g. demos/S01/session-00001.npz)."""
    sha256: str
    n_per_direction: int

    def to_dict(self) -> dict[str, Any]:
        return {"path": self.path, "sha256": self.sha256, "n_per_direction": self.n_per_direction}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DemosRef:
        return cls(str(d["path"]), str(d["sha256"]), int(d["n_per_direction"]))


@dataclass(frozen=True)
class TaskExample:
    """An unassisted episode of a camera study: its stored task image and where the user went
    over it (the task head's auxiliary examples, the feature statistics' frames)."""

    image: str
    """The task image, relative to the data dir."""
    sha256: str
    source: str
    """`calibration` or `familiarization`."""
    displacement_mm: tuple[float, float, float]
    """The stylus's net displacement over the episode."""

    def to_dict(self) -> dict[str, Any]:
        return {
            "image": self.image,
            "sha256": self.sha256,
            "source": self.source,
            "displacement_mm": list(self.displacement_mm),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TaskExample:
        dx, dy, dz = (float(v) for v in d["displacement_mm"])
        return cls(str(d["image"]), str(d["sha256"]), str(d["source"]), (dx, dy, dz))


@dataclass(frozen=True)
class CameraRecord:
    """A camera study's session: the task detector it started with and its task examples."""

    detector: dict[str, Any]
    """`protocol.camera.detector_identity` of the detector (its weights, mode, kernels)."""
    conv_backend: str
    """The convolution backend, so a resumed session computes features with the same kernels."""
    calibration: tuple[TaskExample, ...] | None = None
    """The calibration episodes' examples (None until x is calibrated)."""
    examples: tuple[TaskExample, ...] = ()
    """The familiarization episodes' examples, in order."""

    def to_dict(self) -> dict[str, Any]:
        return {
            "detector": self.detector,
            "conv_backend": self.conv_backend,
            "calibration": None if self.calibration is None else [e.to_dict() for e in self.calibration],
            "examples": [e.to_dict() for e in self.examples],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CameraRecord:
        cal = d.get("calibration")
        return cls(
            dict(d["detector"]),
            str(d["conv_backend"]),
            None if cal is None else tuple(TaskExample.from_dict(e) for e in cal),
            tuple(TaskExample.from_dict(e) for e in d.get("examples") or ()),
        )

    @property
    def task_examples(self) -> list[TaskExample]:
        """The unassisted episodes before training: the calibration's, then familiarization's."""
        return list(self.calibration or ()) + list(self.examples)


@dataclass(frozen=True)
class EngineState:
    """Where one subject's session is, and what it recorded on the way."""

    protocol_sha256: str
    """The protocol the session started with (a session resumes only under the same one)."""
    study: str
    subject: str
    role: str
    """`protocol.plan.ROLE_POLICY_ZERO` (Subject 0, who trains policy-zero) or `ROLE_SUBJECT`."""
    index: int
    """The subject's index (S03 -> 3), which their seeds derive from."""
    controller_seed: int
    calibration_seed: int
    participant: dict[str, Any]
    """`Participant.describe()` when the session started (a simulated subject's traits)."""
    plan: list[dict[str, Any]]
    """The subject's plan (`protocol.plan.subject_plan`): stages of blocks."""
    total_slots: int
    counterbalance_rows: dict[str, int]
    cursor: int = 0
    """The next slot of the plan (slots done)."""
    next: dict[str, Any] | None = None
    """`Slot.describe()` of the next slot, for a reader of the store (None: the plan is done)."""
    repeats: int = 0
    """Consecutive failed episodes at the current slot."""
    episodes_done: int = 0
    commits: int = 0
    """Episodes committed (failed ones too): numbers the checkpoint and the task images."""
    x_mm_s: float | None = None
    """The reward's speed threshold x (None until calibrated)."""
    demos: DemosRef | None = None
    rig_rng: dict[str, Any] | None = None
    """The rig's RNG state after the last committed episode (the simulator's)."""
    pending_commit: int | None = None
    """Stored as `pending: {"commit": n}`: the checkpoint carries episode commit n, not yet
    committed (the session died between the two)."""
    policy_zero_id: str | None = None
    own_policy_id: str | None = None
    finished: bool = False
    policy_zero_candidate: int | None = None
    """The policy-zero candidate this subject meets (a subject, not Subject 0)."""
    camera: CameraRecord | None = None
    """A camera study's detector and task examples (None: the given task code)."""
    calibration_attempts: int | None = None
    """How many calibrations of x it took (a rig fault repeats one)."""
    policy_zero_candidates: dict[str, str] | None = None
    """Subject 0 with K > 1 candidates: candidate (as a string) -> stored policy id."""

    def to_dict(self) -> dict[str, Any]:
        """The dict the store holds (JSON-ready), in version 1's key order plus `state_version`."""
        out: dict[str, Any] = {
            "engine": ENGINE_FORMAT,
            "state_version": STATE_VERSION,
            "protocol_sha256": self.protocol_sha256,
            "study": self.study,
            "subject": self.subject,
            "role": self.role,
            "index": self.index,
            "controller_seed": self.controller_seed,
            "calibration_seed": self.calibration_seed,
            "participant": self.participant,
            "plan": self.plan,
            "total_slots": self.total_slots,
            "cursor": self.cursor,
            "next": self.next,
            "repeats": self.repeats,
            "episodes_done": self.episodes_done,
            "commits": self.commits,
            "x_mm_s": self.x_mm_s,
            "demos": None if self.demos is None else self.demos.to_dict(),
            "rig_rng": self.rig_rng,
            "pending": None if self.pending_commit is None else {"commit": self.pending_commit},
            "policy_zero_id": self.policy_zero_id,
            "own_policy_id": self.own_policy_id,
            "finished": self.finished,
            "counterbalance_rows": self.counterbalance_rows,
        }
        if self.policy_zero_candidate is not None:
            out["policy_zero_candidate"] = self.policy_zero_candidate
        if self.camera is not None:
            out["camera"] = self.camera.to_dict()
        if self.calibration_attempts is not None:
            out["calibration_attempts"] = self.calibration_attempts
        if self.policy_zero_candidates is not None:
            out["policy_zero_candidates"] = dict(self.policy_zero_candidates)
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "engine state") -> EngineState:
        """Read a stored state of version 1 (no `state_version`) or 2; anything else is refused,
        naming `where` and the problem."""
        if d.get("engine") != ENGINE_FORMAT:
            raise EngineStateError(f"{where} has no {ENGINE_FORMAT} engine state; it was not started by this engine")
        version = d.get("state_version", 1)
        if version not in (1, STATE_VERSION):
            raise EngineStateError(
                f"{where} is of engine state version {version}; this code reads versions 1 and "
                f"{STATE_VERSION}: resume the session with the code that started it"
            )
        try:
            pending = d.get("pending")
            demos, camera = d.get("demos"), d.get("camera")
            pzc, cands = d.get("policy_zero_candidate"), d.get("policy_zero_candidates")
            attempts, x = d.get("calibration_attempts"), d.get("x_mm_s")
            return cls(
                protocol_sha256=str(d["protocol_sha256"]),
                study=str(d["study"]),
                subject=str(d["subject"]),
                role=str(d["role"]),
                index=int(d["index"]),
                controller_seed=int(d["controller_seed"]),
                calibration_seed=int(d["calibration_seed"]),
                participant=dict(d["participant"]),
                plan=list(d["plan"]),
                total_slots=int(d["total_slots"]),
                counterbalance_rows={str(k): int(v) for k, v in d["counterbalance_rows"].items()},
                cursor=int(d["cursor"]),
                next=d.get("next"),
                repeats=int(d["repeats"]),
                episodes_done=int(d["episodes_done"]),
                commits=int(d["commits"]),
                x_mm_s=None if x is None else float(x),
                demos=None if demos is None else DemosRef.from_dict(demos),
                rig_rng=d.get("rig_rng"),
                pending_commit=None if not pending else int(pending["commit"]),
                policy_zero_id=d.get("policy_zero_id"),
                own_policy_id=d.get("own_policy_id"),
                finished=bool(d.get("finished", False)),
                policy_zero_candidate=None if pzc is None else int(pzc),
                camera=None if camera is None else CameraRecord.from_dict(camera),
                calibration_attempts=None if attempts is None else int(attempts),
                policy_zero_candidates=None if cands is None else {str(k): str(v) for k, v in cands.items()},
            )
        except (KeyError, TypeError, ValueError) as e:
            raise EngineStateError(
                f"{where}: the engine state is damaged ({type(e).__name__}: {e}); "
                "restore the store from a backup, or abort the session"
            ) from e

    @classmethod
    def read_stored(cls, d: dict[str, Any], where: str = "engine state") -> EngineState | None:
        """A session's stored state (`Store.get_engine_state`, a session row's `engine_state`)
        as `from_dict` reads it, or None for a session this engine did not start (no
        `engine: tahsc-engine/1` key, e.g. the empty state of a session opened through the store
        alone). A damaged or newer state of this engine's is refused (`from_dict`)."""
        if d.get("engine") != ENGINE_FORMAT:
            return None
        return cls.from_dict(d, where)

    def with_changes(self, **changes: Any) -> EngineState:
        """A copy with `changes` (dataclasses.replace)."""
        return replace(self, **changes)


__all__ = [
    "CameraRecord",
    "DemosRef",
    "ENGINE_FORMAT",
    "EngineState",
    "EngineStateError",
    "STATE_VERSION",
    "TaskExample",
]
