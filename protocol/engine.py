"""The study engine for one subject: a state machine over the plan's episode slots, persisted in
the store, that survives a crash at any point and resumes exactly where it stopped.

The labelling API (what the app drives; the simulator drives the same calls through `run`):

    engine = SubjectEngine(store, "pilot", "S01", participant)
    engine.start()                        # open the session, or resume it (a dead owner's too)
    while engine.status == "ready":
        result = engine.next_episode(should_stop=stop_pressed, on_step=draw)   # runs one episode
        if engine.status == "awaiting_label":     # the operator says how it went
            record = engine.submit_label("successful")   # or "unsuccessful" / "failed"
        # else the episode was stopped or faulted: already committed as failed, to be repeated
    engine.pause()    # between episodes; engine.start() later continues
    engine.abort("subject withdrew")

Crash safety. Each finished episode is committed in one transaction with its samples and the new
engine state (`Store.add_episode(..., engine_state=...)`). A training episode first saves the
checkpoint (RL-controller, AR-p noise, rig/numpy/python RNG states, and the episode itself) with
a `pending` marker in the engine state, then commits the episode; a session that dies between
the two commits the episode from the checkpoint on resume. The episode in flight when a session
dies is discarded and run again, as a failed one is. In simulation a failed or discarded episode
is replayed exactly (the rig and noise RNGs are restored to their state before it), so an
interrupted and resumed session produces the same episodes as an uninterrupted one.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from datetime import UTC, datetime
from enum import StrEnum
from typing import Any

import numpy as np

from tahsc.controller.episode import EpisodeResult, StopTest, run_episode
from tahsc.controller.training import TrainConfig
from tahsc.protocol.camera import EngineCamera
from tahsc.protocol.commits import Commits, EpisodeRecord, InFlight, RepeatLimitReached
from tahsc.protocol.context import EngineError, SessionContext
from tahsc.protocol.engine_state import ENGINE_FORMAT, EngineState, EngineStateError
from tahsc.protocol.familiarization import Familiarization
from tahsc.protocol.own_policy import PolicyStorer
from tahsc.protocol.participant import Participant
from tahsc.protocol.plan import (
    ROLE_POLICY_ZERO,
    ROLE_SUBJECT,
    Slot,
    condition_order,
    counterbalance_rows,
    plan_slots,
    policy_zero_candidate,
    practice_episodes,
    subject_index,
    subject_plan,
)
from tahsc.protocol.policies import Policies
from tahsc.protocol.schema import Protocol, parse_protocol, protocol_sha256
from tahsc.protocol.seeds import derive_seed
from tahsc.subjects import SessionConflictError, Store, validate_subject_code
from tahsc.subjects.owner import owner_state
from tahsc.vocabulary import OUTCOMES, Outcome, TaskSource

Labeller = Callable[[EpisodeResult], str]


class EngineStatus(StrEnum):
    """Where the engine's state machine is (a member equals its string: `engine.status == "ready"`)."""

    IDLE = "idle"
    """Before `start`."""
    READY = "ready"
    """The next episode can run."""
    AWAITING_LABEL = "awaiting_label"
    """An episode ran; `submit_label` commits it."""
    PAUSED = "paused"
    FINISHED = "finished"
    ABORTED = "aborted"


def simulator_label(result: EpisodeResult) -> str:
    """The simulator's verdict: reached the goal -> successful, time limit -> unsuccessful, a
    fault or a stop -> failed (controller.algorithm1.auto_label as an outcome)."""
    return result.outcome


class SubjectEngine:
    """Runs one subject's session through the study protocol stored with `study`: the session's
    state machine, composed of its parts (docs/protocol.md, "The engine's files"): familiarization
    and the calibration of x (`protocol.familiarization`), the camera task source
    (`protocol.camera`), the policies and the training controller (`protocol.policies`), commits
    and recovery (`protocol.commits`) and storing the trained policy (`protocol.own_policy`).

    status: `idle` (before `start`), `ready` (the next episode can run), `awaiting_label` (an
    episode ran; `submit_label` commits it), `paused`, `finished`, `aborted`.
    """

    def __init__(self, store: Store, study: str, subject: str, participant: Participant) -> None:
        validate_subject_code(subject)  # before anything touches the store
        row = store.get_study(study)
        protocol_text: str = row["protocol_toml"]
        protocol = parse_protocol(protocol_text, f"study {study!r} protocol")
        self.protocol: Protocol = protocol
        self.protocol_text = protocol_text
        self.ctx = SessionContext(
            store=store,
            study=study,
            subject=subject,
            participant=participant,
            protocol_text=protocol_text,
            protocol=protocol,
            study_seed=int(row["seed"]),
            index=subject_index(subject),
            role=ROLE_POLICY_ZERO if subject == protocol.policy_zero.subject else ROLE_SUBJECT,
            base_config=protocol.train_config(),
            task_source=TaskSource(protocol.task.source),
        )
        self.status: EngineStatus = EngineStatus.IDLE
        self.last_record: EpisodeRecord | None = None
        self._inflight: InFlight | None = None
        self._camera = EngineCamera(self.ctx)
        self._policies = Policies(self.ctx, self._camera)
        self._commits = Commits(self.ctx, self._camera, self._policies)
        self._familiarization = Familiarization(self.ctx, self._camera)
        self._storer = PolicyStorer(self.ctx, self._camera, self._policies)

    # ---- who and where -----------------------------------------------------------------------
    @property
    def store(self) -> Store:
        return self.ctx.store

    @property
    def study(self) -> str:
        return self.ctx.study

    @property
    def subject(self) -> str:
        return self.ctx.subject

    @property
    def participant(self) -> Participant:
        return self.ctx.participant

    @property
    def role(self) -> str:
        return self.ctx.role

    @property
    def index(self) -> int:
        return self.ctx.index

    @property
    def study_seed(self) -> int:
        return self.ctx.study_seed

    @property
    def base_config(self) -> TrainConfig:
        return self.ctx.base_config

    @property
    def task_source(self) -> TaskSource:
        return self.ctx.task_source

    @property
    def session_id(self) -> int | None:
        return self.ctx.session_id

    @property
    def state(self) -> EngineState | None:
        """The session's typed state (None before `start`)."""
        return self.ctx.state

    @property
    def slots(self) -> list[Slot]:
        return self.ctx.slots

    @property
    def position(self) -> Slot | None:
        """The slot the next episode fills (None when the plan is done)."""
        cursor = 0 if self.ctx.state is None else self.ctx.state.cursor
        slots = self.ctx.slots
        return slots[cursor] if cursor < len(slots) else None

    @property
    def progress(self) -> tuple[int, int]:
        """(episode slots done, slots in the plan)."""
        return (0 if self.ctx.state is None else self.ctx.state.cursor), len(self.ctx.slots)

    @property
    def x_mm_s(self) -> float | None:
        return None if self.ctx.state is None else self.ctx.state.x_mm_s

    def snapshot(self) -> dict[str, Any]:
        """What a page shows (JSON-ready): status, session, the next slot, progress, x, the
        outcome the rig saw for an episode awaiting its label, and the last committed episode."""
        done, total = self.progress
        pending = self._inflight
        return {
            "study": self.study,
            "subject": self.subject,
            "role": self.role,
            "status": self.status,
            "session_id": self.session_id,
            "next": None if self.position is None else self.position.describe(),
            "done": done,
            "total": total,
            "x_mm_s": self.x_mm_s,
            "awaiting": None
            if pending is None
            else {
                "slot": pending.slot.describe(),
                "rig_outcome": pending.result.outcome,
                "duration_s": pending.result.duration_s,
                "timeout": pending.result.timeout,
            },
            "last": None
            if self.last_record is None
            else {
                "episode_id": self.last_record.episode_id,
                "outcome": self.last_record.outcome,
                "repeated": self.last_record.repeated,
                "slot": self.last_record.slot.describe(),
            },
        }

    def _require(self, *allowed: EngineStatus) -> None:
        if self.status not in allowed:
            raise EngineError(
                f"subject {self.subject}: cannot do that while the engine is "
                f"{self.status.value!r} (needs {' or '.join(allowed)})"
            )

    # ---- lifecycle ---------------------------------------------------------------------------
    def start(self, *, takeover: bool = False) -> str:
        """Open the subject's session, or resume the running/paused one (a running one only if
        its owner process is dead). Returns the status (`ready` or `finished`).

        Refuses, before writing anything: a subject whose session is running in a live process
        (this one too, unless `takeover`: an engine of this process died with an exception), and
        policy-zero missing or failing its checksum when the plan needs it."""
        self._require(EngineStatus.IDLE, EngineStatus.PAUSED)
        ctx, store = self.ctx, self.ctx.store
        active = store.active_session(self.subject, study=self.study)
        if active is not None and active["status"] == "running" and not takeover:
            owner = owner_state(
                active["owner_host"],
                active["owner_pid"],
                active["owner_pid_start"],
                active["heartbeat_at"],
                datetime.now(UTC),
                float("inf"),
            )
            if owner == "self":
                raise SessionConflictError(
                    f"subject {self.subject} already has running session {active['id']} in this "
                    "process (another engine drives it); pause or finish it there first"
                )
        if active is None:
            finished = [
                (s["id"], state)
                for s in store.list_sessions(self.subject, study=self.study)
                if s["status"] == "finished"
                and (state := self._stored_state(s["id"], s["engine_state"])) is not None
                and state.finished
            ]
            if finished:
                ctx.session_id, ctx.state = finished[-1]
                ctx.slots = plan_slots(ctx.state.plan)
                self.status = EngineStatus.FINISHED
                return self.status
        if active is None:
            plan = subject_plan(self.protocol, self.role, self.index, self.study_seed)
            self._camera.open(None)
            self._policies.preflight(plan)
            state = self._initial_state(plan)
            sid = store.open_session(
                self.subject,
                rig=self.participant.rig_name,
                condition_order=condition_order(plan),
                engine_state=state.to_dict(),
                study=self.study,
            )
        else:
            sid = active["id"]
            state = self._load_state(sid, active["engine_state"])
            if state.protocol_sha256 != protocol_sha256(self.protocol_text):
                raise EngineError(
                    f"session {sid} of {self.subject} was started with another "
                    "protocol than the study's; it cannot be resumed by this engine"
                )
            self._check_same_participant(sid, state)
            self._camera.open(state.camera)
            self._policies.preflight(state.plan)
            store.resume_session(sid)
        ctx.session_id, ctx.state = sid, state
        ctx.slots = plan_slots(state.plan)
        self._policies.reset()
        self._inflight = None
        self._familiarization.setup()
        self._commits.recover()
        self.status = EngineStatus.READY
        self._advance_stage_actions()
        return self.status

    def _load_state(self, sid: int, stored: dict[str, Any]) -> EngineState:
        state = self._stored_state(sid, stored)
        if state is None:
            raise EngineError(
                f"session {sid} of {self.subject} has no {ENGINE_FORMAT} engine "
                "state; it was not started by this engine"
            )
        return state

    def _stored_state(self, sid: int, stored: dict[str, Any]) -> EngineState | None:
        """A session's stored state, None for a session this engine did not start."""
        try:
            return EngineState.read_stored(stored, f"session {sid} of {self.subject}")
        except EngineStateError as e:
            raise EngineError(str(e)) from e

    def _check_same_participant(self, sid: int, state: EngineState) -> None:
        """A simulated subject resumes as the simulated subject they started as (the same traits:
        the same population spread and centre), or not at all."""

        def traits(d: dict[str, Any] | None) -> Any:
            return json.loads(json.dumps((d or {}).get("traits")))

        before, now = traits(state.participant), traits(self.participant.describe())
        if before is not None and now is not None and before != now:
            changed = sorted(k for k in set(before) | set(now) if before.get(k) != now.get(k))
            raise EngineError(
                f"session {sid} of {self.subject} started with other simulated traits than this "
                f"simulated subject has (they differ in {', '.join(changed)}): resume it with the "
                "study's own population (its protocol's [simulation] spread and the fitted "
                "subjects its plan file names), or abort the session and start over"
            )

    def pause(self) -> None:
        """Pause between episodes (an episode awaiting its label is discarded, to be repeated)."""
        self._require(EngineStatus.READY, EngineStatus.AWAITING_LABEL)
        self._discard_inflight()
        self.store.pause_session(self.ctx.sid)
        self.status = EngineStatus.PAUSED

    def abort(self, reason: str | None = None) -> None:
        """End the session for good (it cannot be resumed; a new session starts the plan over)."""
        self._require(EngineStatus.READY, EngineStatus.AWAITING_LABEL, EngineStatus.PAUSED)
        self._discard_inflight()
        self.store.abort_session(self.ctx.sid, reason)
        self.status = EngineStatus.ABORTED

    # ---- one episode ---------------------------------------------------------------------------
    def next_episode(
        self,
        *,
        should_stop: StopTest | None = None,
        on_step: Callable[[int, np.ndarray], None] | None = None,
    ) -> EpisodeResult:
        """Run the next episode of the plan. Afterwards the status is `awaiting_label` (call
        `submit_label`), or `ready` if the episode was stopped (`should_stop`) or faulted: it was
        committed as failed and the same slot runs again."""
        self._require(EngineStatus.READY)
        ctx = self.ctx
        slot = self.position
        assert slot is not None
        policy, policy_id, noise = self._policies.for_slot(slot)
        rig_before = self.participant.rng_state(ctx.rig)
        ctrl = self._policies.ctrl
        noise_before = ctrl.noise.get_state() if noise is not None and ctrl is not None else None
        info = dict(self.participant.before_episode(ctx.rig, self._practice_count()))
        config = self._policies.episode_config()
        started = datetime.now(UTC)
        result = run_episode(
            ctx.rig,
            slot.direction,
            policy,
            config,
            noise=noise,
            task=self._camera.task(),
            should_stop=should_stop,
            on_step=on_step,
        )
        frame, feats = self._camera.take_frame()
        self._inflight = InFlight(slot, result, policy_id, started, info, rig_before, noise_before, frame, feats)
        self.status = EngineStatus.AWAITING_LABEL
        if result.outcome == Outcome.FAILED:
            self.submit_label(Outcome.FAILED)
        return result

    def submit_label(self, outcome: str) -> EpisodeRecord:
        """The operator's (or the simulator's) verdict on the episode just run, Algorithm 1:
        `successful` (+10, absorbing), `unsuccessful` (-10, absorbing), `failed` (discarded for
        learning, kept in the store flagged, and the slot repeated). Commits the episode."""
        self._require(EngineStatus.AWAITING_LABEL)
        if outcome not in OUTCOMES:
            raise ValueError(f"outcome must be one of {', '.join(OUTCOMES)}, got {outcome!r}")
        inflight = self._inflight
        assert inflight is not None
        inflight.result.label(str(outcome))
        if outcome == Outcome.FAILED:
            try:
                record = self._commits.commit_failed(inflight)
            except RepeatLimitReached:
                self.status = EngineStatus.PAUSED
                raise
        else:
            record = self._commits.commit(inflight)
        self._inflight = None
        self.last_record = record
        if self.status == EngineStatus.AWAITING_LABEL:
            self.status = EngineStatus.READY
        if not record.repeated:
            self._advance_stage_actions()
        return record

    def run(
        self,
        labeller: Labeller = simulator_label,
        *,
        should_stop: StopTest | None = None,
        on_episode: Callable[[EpisodeRecord], None] | None = None,
        on_step: Callable[[int, np.ndarray], None] | None = None,
    ) -> str:
        """Run to the end of the plan (starting or resuming the session if needed), labelling
        each episode with `labeller`. A stop request pauses the session after committing the
        stopped episode as failed. Returns the final status."""
        if self.status in (EngineStatus.IDLE, EngineStatus.PAUSED):
            self.start()
        try:
            while self.status == EngineStatus.READY:
                if should_stop is not None and should_stop():
                    self.pause()
                    break
                result = self.next_episode(should_stop=should_stop, on_step=on_step)
                after = self._current_status()
                if after == EngineStatus.AWAITING_LABEL:
                    self.submit_label(labeller(result))
                elif result.info.get("stopped") and after == EngineStatus.READY:
                    if on_episode is not None and self.last_record is not None:
                        on_episode(self.last_record)
                    self.pause()
                    break
                if on_episode is not None and self.last_record is not None:
                    on_episode(self.last_record)
        except KeyboardInterrupt:
            if self.status in (EngineStatus.READY, EngineStatus.AWAITING_LABEL):
                self.pause()
            raise
        return self.status

    def _current_status(self) -> EngineStatus:
        """`status` as it is now, for a check after a call that moved the state machine (a type
        checker keeps `self.status` narrowed by the loop's check across such a call)."""
        return self.status

    # ---- state -------------------------------------------------------------------------------
    def _initial_state(self, plan: list[dict[str, Any]]) -> EngineState:
        ctx = self.ctx
        return EngineState(
            protocol_sha256=protocol_sha256(self.protocol_text),
            study=self.study,
            subject=self.subject,
            role=self.role,
            index=self.index,
            controller_seed=derive_seed(self.study_seed, self.index, "controller"),
            calibration_seed=derive_seed(self.study_seed, self.index, "calibration"),
            participant=self.participant.describe(),
            plan=plan,
            total_slots=len(plan_slots(plan)),
            counterbalance_rows=counterbalance_rows(self.protocol, self.role, self.index, self.study_seed),
            policy_zero_candidate=(
                policy_zero_candidate(self.protocol, self.index, self.study_seed) if ctx.role == ROLE_SUBJECT else None
            ),
            camera=self._camera.record(),
        )

    def _practice_count(self) -> int:
        """Episodes practised before the next one, for the simulated practice effect: the
        episodes done, except that each of Subject 0's policy-zero candidate runs starts from the
        state before training (protocol.plan.practice_episodes)."""
        state = self.ctx.s
        if self._storer.candidates() == 1:
            return int(state.episodes_done)
        return practice_episodes(state.plan, int(state.cursor))

    def _discard_inflight(self) -> None:
        f = self._inflight
        if f is not None:
            self._commits.restore_rngs(f)
        self._inflight = None
        if self.status == EngineStatus.AWAITING_LABEL:
            self.status = EngineStatus.READY

    def _advance_stage_actions(self) -> None:
        """After the training stage: store the own policy (policy-zero for Subject 0). After
        the last slot: finish the session. Both are idempotent, so a resume redoes them safely."""
        self._storer.store_due()
        ctx = self.ctx
        if ctx.s.cursor >= len(ctx.slots) and self.status == EngineStatus.READY:
            ctx.save_state(ctx.s.with_changes(finished=True))
            self.store.finish_session(ctx.sid)
            self.status = EngineStatus.FINISHED


__all__ = ["EngineError", "EngineStatus", "EpisodeRecord", "SubjectEngine", "simulator_label"]
