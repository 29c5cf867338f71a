"""The app's runner: the long work (a subject's episodes, reports, exports, device checks) on
threads of their own, outside the Streamlit script, which only reads the state published here.
Nothing in this module calls Streamlit; `study.app_state` holds the one `AppContext` per server
process in `st.cache_resource`.

A subject's session is driven by a `SubjectRun`: its worker thread calls the same engine loop
the command line does (`SubjectEngine.run`), with a labeller that waits for the operator's
outcome button (or the simulator's verdict, with auto-label) and a stop test that ends the run
at the end of the block, on pause, abort or emergency stop. Every engine call happens on the
worker thread; pages call the small methods below, which set flags and return at once.

    ctx = AppContext("data")
    run = ctx.runner().ensure_run("quick", "S01", "simulated")
    run.claim(tab_id)
    run.start_block(tab_id)           # worker: engine.start() (or resume), then the block
    run.view().phase                  # RunPhase.RUNNING, then RunPhase.AWAITING_LABEL
    run.label(tab_id, "successful", run.view().awaiting.token)

What the pages read is `run.view()`, a frozen `study.run_view.RunView`.
"""

from __future__ import annotations

import logging
import os
import threading
import time
import traceback
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from enum import StrEnum
from pathlib import Path
from typing import Generic, TypeVar

import numpy as np
import torch

from tahsc.controller.episode import EpisodeResult
from tahsc.protocol.commits import EpisodeRecord
from tahsc.protocol.engine import EngineError, EngineStatus, SubjectEngine, simulator_label
from tahsc.protocol.participant import Participant
from tahsc.protocol.plan import Slot
from tahsc.protocol.schema import ProtocolError, parse_protocol
from tahsc.protocol.study import make_participant, make_rig_participant
from tahsc.rig.assembly import RigConfig
from tahsc.rig.interface import RecordingStopped
from tahsc.study.pin import PinError
from tahsc.study.run_view import (
    AwaitingLabel,
    BlockBackup,
    BlockInfo,
    EngineSnapshot,
    EpisodeSummary,
    RunPhase,
    RunView,
)
from tahsc.study.services import block_refusal
from tahsc.subjects import Store, StoreError, database_url, open_store
from tahsc.subjects.backup import BackupInfo, backup_store
from tahsc.subjects.check import medium_read_only
from tahsc.subjects.errors import StoreDamagedError
from tahsc.vocabulary import OUTCOMES, Outcome, RigKind

log = logging.getLogger("tahsc.app")

LEASE_S = 10.0
"""A tab drives a subject's session while it polls; after this long without a poll another tab
may take over without asking (the first was closed or refreshed)."""
MAX_LIVE_ROWS = 5000
HISTORY = 50


class RunnerError(RuntimeError):
    """An action the runner refuses (names what is wrong and what to do)."""


class NotDriverError(RunnerError):
    """Another tab drives this subject's session."""


STOP_REASONS = {"pause": "pause", "estop": "e-stop", "abort": "abort"}
"""The operator's stop -> what the stopped episode records as `info["stopped"]` (pause and
e-stop are different events in the data)."""


def operator_message(e: BaseException) -> str:
    """An error in the operator's words: the message of one the app expects (they say what is
    wrong and what to do), a damaged store without command-line advice, anything else as an
    unexpected problem. Never a class name; the traceback goes to the app's log."""
    if isinstance(e, StoreDamagedError):
        return (
            f"The study store {e.path} is damaged: {e.problem}. Nothing more was written to "
            "it. Stop the session here; whoever looks after the study's data restores the "
            "latest backup (docs/store.md), then the session continues from it."
        )
    if isinstance(e, (RunnerError, StoreError, EngineError, ProtocolError, PinError, ValueError, FileNotFoundError)):
        return str(e)
    return f"An unexpected problem: {e}" if str(e) else "An unexpected problem"


# ---- rigs ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RigOption:
    name: str
    label: str
    available: bool
    note: str


def rig_options() -> list[RigOption]:
    """The rigs a session can run on, with whether each can run on this computer now.

    simulated: always. emulated: the real rig's code (`RealRig`) on the Dobot emulator (a pty)
    with the simulated subject as the user, in wall time: whenever the emulator can run here.
    real: a person at the Touch + Dobot, configured from the environment
    (`RigConfig.real_from_env`: $TAHSC_DOBOT_PORT, $TAHSC_LIBHD, $TAHSC_CAMERA); available only
    when the presence probes find the devices, else listed with what is missing."""

    emulated = RigConfig(kind=RigKind.EMULATED).problems()
    real_config = RigConfig.real_from_env()
    real = real_config.problems()
    return [
        RigOption(
            "simulated",
            "Simulated subject (simulator)",
            True,
            "a simulated subject with their own traits drives the simulator",
        ),
        RigOption(
            "emulated",
            "Emulated rig (Dobot emulator + simulated user, real time)",
            not emulated,
            "the real rig's code on the Dobot emulator, the simulated subject at the master "
            "side, at 100 Hz in wall time"
            if not emulated
            else "not available here: " + "; ".join(emulated),
        ),
        RigOption(
            "real",
            "Real rig (Touch + Dobot + webcam)",
            not real,
            f"the Touch, the Dobot on {real_config.dobot_port}"
            + (f", camera {real_config.camera}" if real_config.camera is not None else ", no camera")
            if not real
            else "not available yet on this computer: " + "; ".join(real),
        ),
    ]


def make_participant_for(rig: str, store: Store, study: str, subject: str) -> Participant:
    """The engine's participant for `subject` at `rig`: the simulated subject on the simulator
    (`protocol.study.make_participant`, as the CLI builds it), or a `RigParticipant` on the
    emulated rig (the same simulated subject) or the real rig (the person at the Touch)."""
    option = {o.name: o for o in rig_options()}.get(rig)
    if option is None:
        raise RunnerError(f"unknown rig {rig!r}; one of {', '.join(o.name for o in rig_options())}")
    if not option.available:
        raise RunnerError(f"the {rig} rig is {option.note}")

    row = store.get_study(study)
    protocol = parse_protocol(row["protocol_toml"], f"study {study!r} protocol")
    kind = RigKind.parse(rig)
    if kind == RigKind.SIMULATOR:
        return make_participant(protocol, int(row["seed"]), subject)
    config = RigConfig(kind=kind) if kind == RigKind.EMULATED else RigConfig.real_from_env()
    return make_rig_participant(protocol, int(row["seed"]), subject, config)


STORE_RIGS: Mapping[str, str] = {RigKind.SIMULATOR: "simulated", RigKind.EMULATED: "emulated", RigKind.REAL: "real"}
"""The rig kind a session is stored with (`RigKind`: "sim", ...) -> the app's rig option that
drives it (the app says "simulated"; `RigKind.parse` takes either)."""


def _close_rig(engine: SubjectEngine | None) -> None:
    """Close the rig of the engine's participant (force off, arm force-stopped and
    disconnected); a simulated participant has nothing to close. Never raises."""
    if engine is None:
        return
    try:
        engine.participant.close()
    except Exception:
        log.exception("closing the rig failed")


# ---- background jobs ---------------------------------------------------------------------------
T = TypeVar("T")
T_co = TypeVar("T_co", covariant=True)


class JobStatus(StrEnum):
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"


class Job(Generic[T_co]):
    """One background call (a report, an export, a device check): its status and result
    (`fn`'s return; None until it is done). Read-only outside its thread, so a `Job[ReportFiles]`
    is a `Job[object]` (the runner keeps jobs of every kind by name)."""

    def __init__(self, name: str, fn: Callable[[], T_co]):
        self.name = name
        self.status = JobStatus.RUNNING
        self._result: T_co | None = None
        self.error: str | None = None
        self.started_at = datetime.now(UTC)
        self.finished_at: datetime | None = None

        def main() -> None:
            try:
                self._result = fn()
                self.status = JobStatus.DONE
            except Exception as e:  # shown on the page; the traceback goes to the log
                log.exception("job %s failed", self.name)
                self.error = operator_message(e)
                self.status = JobStatus.FAILED
            self.finished_at = datetime.now(UTC)

        self._thread = threading.Thread(target=main, name=f"job-{name}", daemon=True)
        self._thread.start()

    @property
    def result(self) -> T_co | None:
        """What `fn` returned (None while it runs, or when it failed)."""
        return self._result

    @property
    def running(self) -> bool:
        return self.status == JobStatus.RUNNING

    def wait(self, timeout: float | None = None) -> Job[T_co]:
        self._thread.join(timeout)
        return self


# ---- one subject's session -------------------------------------------------------------------
def _block_key(slot: Slot | None) -> tuple[int, int] | None:
    return None if slot is None else (slot.stage_index, slot.block)


class SubjectRun:
    """The session of one subject, driven by one worker thread at a time.

    phase: `idle` (nothing ran yet in this process), `opening`, `running` (an episode),
    `awaiting_label` (the operator's outcome button), `stopping`, `paused` (between blocks,
    or after pause / e-stop), `finished`, `aborted`, `error`.
    """

    def __init__(self, store: Store, study: str, subject: str, rig: str):
        """rig: the app's rig option (`rig_options`: simulated, emulated, real)."""
        self.store, self.study, self.subject, self.rig = store, study, subject, rig
        self.kind = RigKind.parse(rig)
        self._lock = threading.RLock()
        self._cv = threading.Condition(self._lock)
        self._thread: threading.Thread | None = None
        self.torch_threads: int | None = None
        """torch's intra-op threads in the session's worker (set to one when it starts)."""
        self._engine: SubjectEngine | None = None
        self._stop = threading.Event()
        self._stop_reason: str | None = None
        self._abort_reason: str | None = None
        self._label: str | None = None
        self._block: tuple[int, int] | None = None
        self.phase = RunPhase.IDLE
        self.message = ""
        self.error: str | None = None
        self.snapshot: EngineSnapshot | None = None
        self.block: BlockInfo | None = None
        self.awaiting: AwaitingLabel | None = None
        self.history: list[EpisodeSummary] = []
        self.live: list[np.ndarray] = []
        self.last_samples: np.ndarray | None = None
        self.episode_started: float | None = None
        self.auto_label = False
        self.pace = True
        self.driver: str | None = None
        self._driver_seen = 0.0
        self.backup: BlockBackup | None = None
        """The last automatic backup at a block's end."""
        self._backup_thread: threading.Thread | None = None
        self.updated = time.monotonic()

    # ---- who drives ------------------------------------------------------------------------
    def claim(self, tab: str, *, force: bool = False) -> bool:
        """Make `tab` the driver if nobody drives, the driver's lease ran out, or `force`."""
        with self._lock:
            now = time.monotonic()
            if force or self.driver in (None, tab) or now - self._driver_seen > LEASE_S:
                self.driver, self._driver_seen = tab, now
                return True
            return False

    def touch(self, tab: str) -> None:
        with self._lock:
            if self.driver == tab:
                self._driver_seen = time.monotonic()

    def is_driver(self, tab: str) -> bool:
        with self._lock:
            return self.driver == tab

    def _require_driver(self, tab: str) -> None:
        if not self.claim(tab):
            raise NotDriverError(
                f"{self.subject}'s session is driven from another tab (seen "
                f"{time.monotonic() - self._driver_seen:.0f} s ago); take over there or here first"
            )

    # ---- what pages read -------------------------------------------------------------------
    @property
    def active(self) -> bool:
        t = self._thread
        return t is not None and t.is_alive()

    def view(self) -> RunView:
        """What the pages show, read at once under the run's lock."""
        with self._lock:
            live = np.array(self.live) if self.live else None
            return RunView(
                study=self.study,
                subject=self.subject,
                rig=self.rig,
                phase=self.phase,
                active=self.active,
                message=self.message,
                error=self.error,
                snapshot=self.snapshot,
                block=self.block,
                awaiting=self.awaiting,
                history=tuple(self.history),
                live=live,
                last_samples=self.last_samples,
                episode_wall_s=(None if self.episode_started is None else time.monotonic() - self.episode_started),
                auto_label=self.auto_label,
                pace=self.pace,
                driver=self.driver,
                driver_age_s=time.monotonic() - self._driver_seen,
                torch_threads=self.torch_threads,
                backup=self.backup,
            )

    # ---- operator actions --------------------------------------------------------------------
    def set_options(self, *, auto_label: bool | None = None, pace: bool | None = None) -> None:
        with self._cv:
            if auto_label is not None:
                self.auto_label = bool(auto_label)
            if pace is not None:
                self.pace = bool(pace)
            self._cv.notify_all()

    def start_block(self, tab: str, *, estopped: bool = False) -> None:
        """Start (or continue) the block the subject is at, on the worker thread."""
        self._require_driver(tab)
        if estopped:
            raise RunnerError("the emergency stop is latched: release it (sidebar) before starting a block")
        self._check_ready_for_a_block()
        with self._lock:
            if self.active:
                raise RunnerError(f"{self.subject}'s session is already {self.phase}")
            if self.phase in (RunPhase.FINISHED, RunPhase.ABORTED):
                raise RunnerError(f"{self.subject}'s session is {self.phase}")
            self._stop.clear()
            self._stop_reason = self._abort_reason = None
            self._label = None
            self.error, self.message = None, ""
            self.phase = RunPhase.OPENING
            self._thread = threading.Thread(target=self._work, name=f"run-{self.subject}", daemon=True)
            self._thread.start()

    def _check_ready_for_a_block(self) -> None:
        """The services' refusal of a block (`study.services.block_refusal`: a NASA-TLX still
        owed, no consent recorded at the real rig), as the runner's error."""
        refusal = block_refusal(self.store, self.study, self.subject, self.kind)
        if refusal is not None:
            raise RunnerError(refusal)

    def label(self, tab: str, outcome: str, token: str) -> None:
        """The operator's verdict on the episode waiting for it (`token` names that episode, so
        a stale button from another render never labels the next one)."""
        self._require_driver(tab)
        if outcome not in OUTCOMES:
            raise RunnerError(f"outcome must be one of {', '.join(OUTCOMES)}, got {outcome!r}")
        with self._cv:
            if self.awaiting is None or self.awaiting.token != token:
                raise RunnerError(
                    "that episode is no longer waiting for its outcome (it was labelled already, or stopped)"
                )
            self._label = outcome
            self._cv.notify_all()

    def pause(self, tab: str) -> None:
        """Stop now: the episode in progress ends as failed (kept, flagged) and is repeated when
        the session continues; the session is paused in the store."""
        self._require_driver(tab)
        with self._cv:
            if not self.active:
                raise RunnerError("nothing is running")
            if self.awaiting is not None:
                raise RunnerError("the last episode waits for its outcome: label it first")
            self._request_stop("pause")

    def emergency_stop(self) -> None:
        """From any tab, any page: stop the episode now (failed, repeated later), pause. An open
        rig is e-stopped first (`RealRig.estop`: force off, arm force-stopped at once, latched
        until `release_estop`), whatever the worker is doing (an episode, the move to a start
        pose, the familiarization recording or the calibration of x)."""
        if self._engine is not None:
            try:
                self._engine.participant.estop("e-stop from the app")
            except Exception:
                log.exception("the rig's e-stop failed for %s", self.subject)
        with self._cv:
            if self.active:
                self._request_stop("estop")

    def release_estop(self) -> None:
        """Release the rig's e-stop latch (the app's latch is released by the caller)."""
        if self._engine is not None:
            self._engine.participant.clear_estop()

    def close_rig(self) -> None:
        """Close this run's rig (not while a worker runs: stop it first)."""
        if not self.active:
            _close_rig(self._engine)

    def abort(self, tab: str, reason: str) -> None:
        """End the session for good (the engine's abort); a running block is stopped first."""
        self._require_driver(tab)
        with self._cv:
            self._abort_reason = reason or "aborted from the app"
            if self.active:
                self._request_stop("abort")
                return
        self._abort_now()

    def _request_stop(self, reason: str) -> None:
        self._stop_reason = self._stop_reason or reason
        self._stop.set()
        if self.phase in (RunPhase.RUNNING, RunPhase.AWAITING_LABEL, RunPhase.OPENING):
            self.phase = RunPhase.STOPPING
        self._cv.notify_all()

    def join(self, timeout: float | None = None) -> None:
        """Wait for the worker (and the automatic backup it started)."""
        if self._thread is not None:
            self._thread.join(timeout)
        if self._backup_thread is not None:  # started by the worker as it ended the block
            self._backup_thread.join(timeout)

    # ---- the worker ---------------------------------------------------------------------------
    def _engine_for_run(self) -> SubjectEngine:
        engine = self._engine
        if engine is None or engine.status == EngineStatus.ABORTED:
            participant = make_participant_for(self.rig, self.store, self.study, self.subject)
            # the familiarization recording: the live view, pause, e-stop (a no-op on the simulator)
            participant.observe(should_stop=self._stop.is_set, on_step=self._on_step)
            engine = SubjectEngine(self.store, self.study, self.subject, participant)
            self._engine = engine
        if engine.status in (EngineStatus.IDLE, EngineStatus.PAUSED):
            active = self.store.active_session(self.subject, study=self.study)
            if active is not None and active["rig"] != engine.participant.rig_name:
                raise RunnerError(
                    f"session {active['number']} of {self.subject} was started on the "
                    f"{active['rig']!r} rig; continue it there, or abort it to start over here"
                )
            # The runner keeps one engine per subject, so a fresh engine here means no engine of
            # this process drives the subject's session: if the store says this process runs
            # it, an engine of ours died, and this one takes it over (the engine decides who
            # owns it: `SubjectEngine.start`; another live owner is refused there).
            engine.start(takeover=engine.status == EngineStatus.IDLE)
        return engine

    def _publish(self, engine: SubjectEngine) -> None:
        with self._lock:
            self.snapshot = EngineSnapshot.of(engine)
            self.updated = time.monotonic()

    def _block_info(self, engine: SubjectEngine) -> BlockInfo | None:
        slot = engine.position
        if slot is None:
            return None
        assert engine.state is not None  # a slot to run: the engine has started its session
        blocks = engine.state.plan[slot.stage_index]["blocks"]
        block, n_blocks = blocks[slot.block], len(blocks)
        return BlockInfo(
            stage=slot.stage,
            stage_index=slot.stage_index,
            block=slot.block,
            n_blocks=n_blocks,
            condition=slot.condition,
            epochs=block["epochs"],
            train=bool(block["train"]),
        )

    def _should_stop(self) -> bool | str:
        if self._stop.is_set():  # the episode in flight records why: "pause", "e-stop", "abort"
            return STOP_REASONS.get(self._stop_reason or "", "operator")
        engine = self._engine
        assert engine is not None  # the engine's own stop test: called only while it runs
        key = _block_key(engine.position)
        if self._block is None:
            self._block = key
        return key != self._block  # the block is done: run() pauses the session here

    def _on_step(self, step: int, row: np.ndarray) -> None:
        with self._lock:
            if step == 0:
                self.live = []
                self.episode_started = time.monotonic()
                if self.phase != RunPhase.STOPPING:
                    self.phase = RunPhase.RUNNING
            if len(self.live) < MAX_LIVE_ROWS:
                self.live.append(row)
            pace, started = self.pace, self.episode_started
        # the simulator at the speed of a person (a real-time rig keeps its own pace: never wait)
        if pace and started is not None and self.kind == RigKind.SIMULATOR:
            delay = started + float(row[0]) - time.monotonic()
            if delay > 0:
                self._stop.wait(min(delay, 0.1))

    def _labeller(self, result: EpisodeResult) -> str:
        engine = self._engine
        assert engine is not None  # the engine's labeller: called only while it runs
        token = uuid.uuid4().hex[:12]
        with self._cv:
            self.last_samples = result.samples.copy()
            self.awaiting = AwaitingLabel(
                token=token,
                rig_outcome=Outcome(result.outcome),
                timeout=bool(result.timeout),
                duration_s=float(result.duration_s),
                steps=int(result.steps),
                reward=float(result.episode_return),
                mean_speed_mm_s=float(result.mean_speed_mm_s),
                mean_force_n=float(result.mean_force_n),
                slot=engine.position,
            )
            self.episode_started = None
            if self.phase != RunPhase.STOPPING:
                self.phase = RunPhase.AWAITING_LABEL
            self.snapshot = EngineSnapshot.of(engine)
            self._label = None
            beat = time.monotonic()
            try:
                while True:
                    if self._stop.is_set():
                        return "failed"  # stopped before the verdict: kept as failed, repeated
                    if self._label is not None:
                        return self._label
                    if self.auto_label:
                        return simulator_label(result)
                    self._cv.wait(0.2)
                    if time.monotonic() - beat > 30.0:  # a long wait is not a dead owner
                        assert engine.session_id is not None  # an episode ran: the session is open
                        self.store.heartbeat(engine.session_id)
                        beat = time.monotonic()
            finally:
                self.awaiting = None
                # the labelled episode's trace is `last_samples`; the live view starts empty for
                # the next episode (the arm's move to its start takes seconds on the real rig)
                self.live = []
                if self.phase == RunPhase.AWAITING_LABEL:
                    self.phase = RunPhase.RUNNING

    def _on_episode(self, record: EpisodeRecord) -> None:
        with self._lock:
            s = record.slot
            self.history.append(
                EpisodeSummary(
                    episode_id=record.episode_id,
                    stage=s.stage,
                    block=s.block + 1,
                    condition=s.condition,
                    epoch=s.epoch,
                    phase=s.phase,
                    episode=s.episode + 1,
                    outcome=Outcome(record.outcome),
                    duration_s=round(record.duration_s, 3),
                    reward=round(record.reward, 2),
                    repeated=record.repeated,
                )
            )
            del self.history[:-HISTORY]
        assert self._engine is not None  # the engine's episode hook: called only while it runs
        self._publish(self._engine)

    def _work(self) -> None:
        engine: SubjectEngine | None = None
        try:
            # one torch thread, as the CLI: DDPG updates and the camera's VGG16 on two threads
            # stall at random on 2-core lab PCs, and the control loop's latency must not depend on
            # another thread (torch's setting is per process; the app does no other torch work)
            torch.set_num_threads(1)  # per thread under OpenMP: this worker's
            self.torch_threads = torch.get_num_threads()
            engine = self._engine_for_run()
            self._publish(engine)
            with self._lock:
                self.block = self._block_info(engine)
                self._block = None
            if engine.status == EngineStatus.READY and not self._stop.is_set():
                with self._lock:
                    if self.phase == RunPhase.OPENING:
                        self.phase = RunPhase.RUNNING
                # the stop test returns why it stops ("pause", "e-stop", ...): the stopped
                # episode records it (controller.episode.StopTest)
                engine.run(
                    self._labeller, should_stop=self._should_stop, on_episode=self._on_episode, on_step=self._on_step
                )
            self._after_run(engine)
        except Exception as e:
            stopped = isinstance(e, RecordingStopped)
            if not stopped:
                log.error("run of %s failed:\n%s", self.subject, traceback.format_exc())
            engine = engine or self._engine
            _close_rig(engine)  # the worker is going down: the rig is closed, arm stopped
            with self._lock:
                if not stopped:
                    self.error = operator_message(e)
                self.phase = RunPhase.ERROR
            if engine is not None and engine.status in (EngineStatus.READY, EngineStatus.AWAITING_LABEL):
                try:
                    engine.pause()
                except Exception:
                    log.exception("could not pause %s after the error", self.subject)
            elif engine is not None and engine.status == EngineStatus.IDLE and engine.session_id is not None:
                self._pause_unstarted(engine)
            if engine is not None:
                self._publish(engine)
            with self._lock:
                paused = engine is not None and (
                    engine.status == EngineStatus.PAUSED or self._session_status(engine) == "paused"
                )
                if stopped and paused:
                    self.phase = RunPhase.PAUSED
                    self.message = f"{e}: nothing of it was kept; it starts over when the session continues"
                elif paused and self.phase == RunPhase.ERROR:
                    self.message = "the session is paused; fix the problem, then continue it"
        finally:
            with self._lock:
                self.live, self.episode_started = [], None
                self.awaiting = None

    def _pause_unstarted(self, engine: SubjectEngine) -> None:
        """`engine.start()` opened the session, then failed (the familiarization recording was
        stopped, a device did not open, x could not be calibrated): mark it paused, so it
        continues from the store, not as a session of a dead engine."""
        try:
            if engine.session_id is not None and self._session_status(engine) == "running":
                self.store.pause_session(engine.session_id)
        except Exception:
            log.exception("could not pause the session of %s", self.subject)

    def _session_status(self, engine: SubjectEngine) -> str | None:
        """The status the store holds for the engine's session (None: no session, or the store
        cannot say)."""
        if engine.session_id is None:
            return None
        try:
            status: str = self.store.get_session(engine.session_id)["status"]
            return status
        except Exception:
            return None

    def _after_run(self, engine: SubjectEngine) -> None:
        reason = self._stop_reason
        if engine.status in (EngineStatus.READY, EngineStatus.AWAITING_LABEL):
            engine.pause()
        if reason == "abort":
            engine.abort(self._abort_reason)
        if engine.status in (EngineStatus.FINISHED, EngineStatus.ABORTED):
            _close_rig(engine)  # the session is over: the rig is closed, arm stopped
        self._publish(engine)
        now = datetime.now().strftime("%H:%M:%S")
        with self._lock:
            self.phase = {EngineStatus.FINISHED: RunPhase.FINISHED, EngineStatus.ABORTED: RunPhase.ABORTED}.get(
                engine.status, RunPhase.PAUSED
            )
            if reason == "estop":
                self.message = (
                    f"Emergency stop at {now}: the episode in progress was stopped and "
                    "recorded as failed; it is repeated when the session continues"
                )
            elif reason == "pause":
                self.message = (
                    f"Paused at {now}: the episode in progress was recorded as failed "
                    "and is repeated when the session continues"
                )
            elif reason == "abort":
                self.message = f"Session aborted at {now}: {self._abort_reason}"
            elif engine.status == EngineStatus.FINISHED:
                self.message = "The subject has finished the protocol"
            else:
                done = self.block
                self.message = "Block done" if done is None else f"Block done: {done.stage} · {done.condition}"
            self.block = self._block_info(engine) if engine.status == EngineStatus.PAUSED else None
        if reason is None:  # the block (or the protocol) ended: the store is backed up
            self._backup_thread = back_up_in_background(self.store, self._backed_up)

    def _backed_up(self, info: BackupInfo | None, error: str | None) -> None:
        with self._lock:
            self.backup = BlockBackup(path=None if info is None else str(info.path), at=datetime.now(UTC), error=error)

    def _abort_now(self) -> None:
        """Abort without a worker: the engine if this process has one, else the store's
        paused (or dead-owner) session."""
        engine = self._engine
        reason = self._abort_reason
        if engine is not None and engine.status in (
            EngineStatus.READY,
            EngineStatus.AWAITING_LABEL,
            EngineStatus.PAUSED,
        ):
            engine.abort(reason)
            _close_rig(engine)
            self._publish(engine)
        else:
            _close_rig(engine)
            active = self.store.active_session(self.subject, study=self.study)
            if active is None:
                raise RunnerError(f"{self.subject} has no running or paused session to abort")
            self.store.abort_session(active["id"], reason)
        with self._lock:
            self.phase = RunPhase.ABORTED
            self.message = f"Session aborted: {reason}"
            self._engine = None


# ---- automatic backups --------------------------------------------------------------------------
_BACKUP_LOCK = threading.Lock()


def back_up_in_background(store: Store, done: Callable[[BackupInfo | None, str | None], None]) -> threading.Thread:
    """An automatic backup of `store` (`subjects.backup.backup_store(automatic=True)`: rotated,
    read through the store's own connection) on a thread of its own, so the next block is not
    held up; one at a time per process. `done(info, error)` is called when it ends (error: the
    operator's words)."""
    data_dir = store.data_dir

    def work() -> None:

        with _BACKUP_LOCK:
            try:
                info = backup_store(data_dir, automatic=True, store=store)
            except Exception as e:
                log.exception("the automatic backup of %s failed", data_dir)
                done(None, operator_message(e))
            else:
                log.info("backed up %s to %s in %.1f s", data_dir, info.path, info.seconds)
                done(info, None)

    thread = threading.Thread(target=work, name="store-backup", daemon=True)
    thread.start()
    return thread


# ---- the runner of one data directory ----------------------------------------------------------
_WARMED = threading.Event()


def _warm_up_torch() -> None:
    """Import, in the background and once per process, what the first training block needs: a
    torch optimizer's first construction imports torch._dynamo and sympy, seconds of Python that,
    fought for by the app's reruns, held a subject 25 s at "Waiting for the first samples" on a
    busy 2-core PC. Done while the experimenter is still choosing the subject."""
    if _WARMED.is_set():
        return
    _WARMED.set()

    def warm() -> None:
        try:
            torch.optim.Adam([torch.zeros(1, requires_grad=True)])
        except Exception:  # only a head start: the engine imports for real when it needs to
            log.debug("torch warm-up failed", exc_info=True)

    threading.Thread(target=warm, name="torch-warm-up", daemon=True).start()


class Runner:
    """Every subject run and background job of one data directory, and the e-stop latch."""

    def __init__(self, data_dir: str | os.PathLike[str], db_url: str | None = None):
        """db_url: the database of the study's rows (None: the SQLite file in `data_dir`)."""
        self.data_dir = Path(data_dir)
        # an archived study on a read-only medium opens read-only: its Analysis page works
        self.store = open_store(self.data_dir, db_url, read_only=db_url is None and medium_read_only(self.data_dir))
        self._lock = threading.Lock()
        self._runs: dict[tuple[str, str], SubjectRun] = {}
        self._jobs: dict[str, Job[object]] = {}
        self.estop_at: datetime | None = None
        _warm_up_torch()

    def get_run(self, study: str, subject: str) -> SubjectRun | None:
        with self._lock:
            return self._runs.get((study, subject))

    def runs(self) -> list[SubjectRun]:
        with self._lock:
            return list(self._runs.values())

    def ensure_run(self, study: str, subject: str, rig: str, *, check_rig: bool = True) -> SubjectRun:
        """The subject's run (made if this process has none, or the last one was aborted).
        check_rig=False: do not refuse a rig that cannot run now (to abort a stored session)."""
        with self._lock:
            run = self._runs.get((study, subject))
            if run is not None and run.rig != rig:
                if run.active:
                    raise RunnerError(f"{subject}'s session is running on the {run.rig} rig")
                run.close_rig()
                run = None
            if run is None or (run.phase == RunPhase.ABORTED and not run.active):
                self.store.get_subject(subject, study=study)  # NotFoundError names it
                if check_rig:
                    make_participant_for(rig, self.store, study, subject)  # refuse early
                run = SubjectRun(self.store, study, subject, rig)
                self._runs[(study, subject)] = run
            return run

    # ---- e-stop --------------------------------------------------------------------------------
    def emergency_stop(self) -> int:
        """Stop every running session now and e-stop every open rig; latch until
        `release_estop`. Returns how many sessions were running."""
        self.estop_at = datetime.now(UTC)
        stopped = 0
        for run in self.runs():
            stopped += int(run.active)
            run.emergency_stop()
        log.warning("EMERGENCY STOP from the app: %d run(s) stopped", stopped)
        return stopped

    def release_estop(self) -> None:
        self.estop_at = None
        for run in self.runs():
            try:
                run.release_estop()
            except Exception:
                log.exception("releasing the rig's e-stop of %s failed", run.subject)

    # ---- jobs ----------------------------------------------------------------------------------
    def submit(self, name: str, fn: Callable[[], T]) -> Job[T]:
        with self._lock:
            job = self._jobs.get(name)
            if job is not None and job.running:
                raise RunnerError(f"{name} is already running (since {job.started_at:%H:%M:%S} UTC)")
            job = Job(name, fn)
            self._jobs[name] = job
            return job

    def job(self, name: str) -> Job[object] | None:
        """The last job of that name (its result is what that name's `fn` returns: a page that
        reads it checks its type)."""
        with self._lock:
            return self._jobs.get(name)

    def close(self, timeout: float = 5.0) -> None:
        """Stop every run (as an e-stop would) and wait for the workers."""
        for run in self.runs():
            run.emergency_stop()
        for run in self.runs():
            run.join(timeout)
        for run in self.runs():
            if run.active:
                log.error("the worker of %s did not stop within %.0f s; closing its rig anyway", run.subject, timeout)
            _close_rig(run._engine)
        self.store.close()


class AppContext:
    """The app's process-wide state: the data directory, the database of its rows, the current
    study, and one `Runner` per data directory (so every tab of one server sees the same
    sessions)."""

    def __init__(self, data_dir: str | os.PathLike[str], db_url: str | None = None):
        """db_url: the study database (None: $TAHSC_DB_URL, else the SQLite file in the data
        directory; `subjects.database_url`)."""
        self.data_dir = Path(data_dir).expanduser().resolve()
        self.db_url = database_url(db_url)
        self.study: str | None = None
        self._runners: dict[Path, Runner] = {}
        self._lock = threading.Lock()

    def set_data_dir(self, path: str | os.PathLike[str]) -> None:
        self.data_dir = Path(path).expanduser().resolve()
        self.study = None

    def runner(self) -> Runner:
        """The current data directory's runner (the directory must exist)."""
        path = self.data_dir.resolve()
        if not path.is_dir():
            raise FileNotFoundError(f"the data directory {self.data_dir} does not exist")
        with self._lock:
            if path not in self._runners:
                self._runners[path] = Runner(path, self.db_url)
            return self._runners[path]

    def all_runners(self) -> list[Runner]:
        with self._lock:
            return list(self._runners.values())

    def emergency_stop(self) -> int:
        return sum(r.emergency_stop() for r in self.all_runners())

    def release_estop(self) -> None:
        for r in self.all_runners():
            r.release_estop()

    def estop_at(self) -> datetime | None:
        times = [r.estop_at for r in self.all_runners() if r.estop_at is not None]
        return min(times) if times else None


__all__ = [
    "STOP_REASONS",
    "STORE_RIGS",
    "AppContext",
    "Job",
    "JobStatus",
    "NotDriverError",
    "RigOption",
    "Runner",
    "RunnerError",
    "SubjectRun",
    "back_up_in_background",
    "make_participant_for",
    "operator_message",
    "rig_options",
]
