"""What the app's pages read of a subject's run (`study.runner.SubjectRun.view()`): one frozen
record per thing shown, published by the runner's worker thread and read by the pages
(docs/app.md, "The runner"). Nothing here calls the engine or Streamlit.

    view = run.view()
    view.phase                     # RunPhase.AWAITING_LABEL
    view.awaiting.token            # the episode waiting for the operator's outcome button
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from enum import StrEnum

import numpy as np

from tahsc.protocol.engine import SubjectEngine
from tahsc.protocol.plan import Slot
from tahsc.vocabulary import Outcome


class RunPhase(StrEnum):
    """Where a subject's run is in this process (a `str`: pages compare it with the names)."""

    IDLE = "idle"
    """Nothing ran yet in this process."""
    OPENING = "opening"
    """The worker opens the session (the familiarization recording, the calibration of x)."""
    RUNNING = "running"
    """An episode runs."""
    AWAITING_LABEL = "awaiting_label"
    """The last episode waits for the operator's outcome button."""
    STOPPING = "stopping"
    """A pause, an e-stop or an abort was asked for; the worker is ending the episode."""
    PAUSED = "paused"
    """Between blocks, or after a pause or an e-stop."""
    FINISHED = "finished"
    ABORTED = "aborted"
    ERROR = "error"


@dataclass(frozen=True)
class EngineSnapshot:
    """The engine's state as the runner last published it (`SubjectEngine`'s typed properties)."""

    status: str
    """The engine's status (`protocol.engine.EngineStatus`: idle, ready, awaiting_label, ...)."""
    session_id: int | None
    role: str
    """protocol.plan.ROLE_POLICY_ZERO (Subject 0) or ROLE_SUBJECT."""
    next: Slot | None
    """The slot the next episode fills (None when the plan is done)."""
    done: int
    """Episode slots done."""
    total: int
    """Episode slots in the plan."""
    x_mm_s: float | None
    """The subject's calibrated speed x (None until calibrated)."""

    @classmethod
    def of(cls, engine: SubjectEngine) -> EngineSnapshot:
        done, total = engine.progress
        return cls(
            status=engine.status,
            session_id=engine.session_id,
            role=engine.role,
            next=engine.position,
            done=done,
            total=total,
            x_mm_s=engine.x_mm_s,
        )


@dataclass(frozen=True)
class BlockInfo:
    """The block a run is in (or, when paused, the block it continues with)."""

    stage: str
    stage_index: int
    block: int
    """0-based within the stage."""
    n_blocks: int
    condition: str
    epochs: int
    train: bool


@dataclass(frozen=True)
class AwaitingLabel:
    """The episode that waits for the operator's outcome button, as the rig saw it."""

    token: str
    """Names this episode: a stale button from another render never labels the next one."""
    rig_outcome: Outcome
    """The rig's (or simulator's) verdict: successful (reached the goal), unsuccessful, failed."""
    timeout: bool
    """The episode hit the time limit."""
    duration_s: float
    steps: int
    reward: float
    mean_speed_mm_s: float
    mean_force_n: float
    slot: Slot | None


@dataclass(frozen=True)
class EpisodeSummary:
    """One committed episode of this process's run (the newest `runner.HISTORY` are kept)."""

    episode_id: int
    stage: str
    block: int
    """1-based within the stage."""
    condition: str
    epoch: int
    phase: str
    episode: int
    """1 (to the goal) or 2 (back)."""
    outcome: Outcome
    duration_s: float
    reward: float
    repeated: bool
    """The episode failed: its slot runs again."""


@dataclass(frozen=True)
class BlockBackup:
    """The automatic backup at the end of the last block."""

    path: str | None
    """The backup file (None when it failed)."""
    at: datetime
    """When it ended (UTC)."""
    error: str | None
    """Why it failed, in the operator's words (None: it worked)."""


@dataclass(frozen=True)
class RunView:
    """One consistent reading of a `SubjectRun` (taken under its lock)."""

    study: str
    subject: str
    rig: str
    """The app's rig option: simulated, emulated or real."""
    phase: RunPhase
    active: bool
    """The worker thread is alive."""
    message: str
    error: str | None
    snapshot: EngineSnapshot | None
    """The engine's state as last published (None before the run opened its engine)."""
    block: BlockInfo | None
    awaiting: AwaitingLabel | None
    history: tuple[EpisodeSummary, ...]
    live: np.ndarray | None
    """The episode in progress: its sample rows so far (None before the first)."""
    last_samples: np.ndarray | None
    """The samples of the last episode that waited for its label."""
    episode_wall_s: float | None
    """Wall seconds since the episode in progress started."""
    auto_label: bool
    pace: bool
    driver: str | None
    """The tab that drives the run."""
    driver_age_s: float
    """Seconds since the driving tab last polled."""
    torch_threads: int | None
    backup: BlockBackup | None


__all__ = [
    "AwaitingLabel",
    "BlockBackup",
    "BlockInfo",
    "EngineSnapshot",
    "EpisodeSummary",
    "RunPhase",
    "RunView",
]
