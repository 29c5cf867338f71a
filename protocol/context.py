"""What every part of the study engine shares for one subject's session: who and what (the
store, the study, its protocol, the subject and their participant), the session's typed state
(`protocol.engine_state.EngineState`), its plan's slots and its rig. `SubjectEngine` owns one and
hands it to its parts (docs/protocol.md, "The engine's files")."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

from tahsc.controller.training import TrainConfig
from tahsc.files import code_version
from tahsc.protocol.engine_state import EngineState
from tahsc.protocol.participant import Participant
from tahsc.protocol.plan import Slot
from tahsc.protocol.schema import Protocol
from tahsc.rig.interface import Rig
from tahsc.subjects import Store
from tahsc.vocabulary import TaskSource


class EngineError(RuntimeError):
    """The engine cannot go on (a bad call for its status, a corrupted state, a missing policy)."""


@dataclass
class SessionContext:
    """One subject's session, as the engine's parts see it."""

    store: Store
    study: str
    subject: str
    participant: Participant
    protocol_text: str
    protocol: Protocol
    study_seed: int
    index: int
    """The subject's index (S03 -> 3)."""
    role: str
    base_config: TrainConfig
    """The protocol's training settings (`Protocol.train_config`)."""
    task_source: TaskSource
    session_id: int | None = None
    state: EngineState | None = None
    """None until the session is opened or resumed."""
    slots: list[Slot] = field(default_factory=list)
    built_rig: Rig | None = None
    """The participant's rig (`Participant.make_rig`), built on the subject's demonstrations
    (None until familiarization builds it); read it as `rig`."""
    code_version: str = field(default_factory=code_version)

    @property
    def rig(self) -> Rig:
        """The session's rig (familiarization has built it)."""
        if self.built_rig is None:
            raise EngineError(f"subject {self.subject}: the rig is not built yet (call start first)")
        return self.built_rig

    @rig.setter
    def rig(self, rig: Rig) -> None:
        self.built_rig = rig

    @property
    def s(self) -> EngineState:
        """The session's state (the session is open)."""
        if self.state is None:
            raise EngineError(f"subject {self.subject}: the session is not open (call start first)")
        return self.state

    @property
    def sid(self) -> int:
        """The session's id (the session is open)."""
        if self.session_id is None:
            raise EngineError(f"subject {self.subject}: the session is not open (call start first)")
        return self.session_id

    def with_next(self, state: EngineState) -> EngineState:
        """`state` with `next` describing the slot at its cursor (None past the end)."""
        cursor = state.cursor
        return replace(state, next=self.slots[cursor].describe() if cursor < len(self.slots) else None)

    def save_state(self, state: EngineState) -> None:
        """Make `state` the session's state, in memory and in the store (`next` refreshed)."""
        self.state = self.with_next(state)
        self.store.set_engine_state(self.sid, self.state.to_dict())

    def update(self, **changes: Any) -> None:
        """Change the in-memory state (not stored until the next commit or `save_state`)."""
        self.state = replace(self.s, **changes)


__all__ = ["EngineError", "SessionContext"]
