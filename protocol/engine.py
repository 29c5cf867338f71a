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

import hashlib
import itertools
import json
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from tahsc.controller.episode import EpisodeConfig, EpisodeResult, run_episode
from tahsc.controller.policy_file import (
    PolicyFileError,
    code_version,
    load_policy,
    policy_bytes,
    to_numpy_policy,
)
from tahsc.controller.training import (
    CalibrationStopped,
    RLController,
    TrainConfig,
    calibrate_x,
)
from tahsc.controller.task_head import feature_statistics
from tahsc.protocol.checkpoint import (
    Checkpoint,
    CheckpointError,
    checkpoint_bytes,
    global_rng_states,
    load_checkpoint_bytes,
    set_global_rng_states,
)
from tahsc.protocol.participant import Participant, RecordingStopped
from tahsc.protocol.plan import (
    ROLE_POLICY_ZERO,
    ROLE_SUBJECT,
    Slot,
    block_candidate,
    candidate_ends,
    condition_order,
    counterbalance_rows,
    plan_slots,
    policy_zero_candidate,
    practice_episodes,
    subject_index,
    subject_plan,
    training_end,
)
from tahsc.protocol.schema import Protocol, parse_protocol, protocol_sha256
from tahsc.protocol.seeds import candidate_controller_seed, derive_seed
from tahsc.rig.demos import DemoSet
from tahsc.subjects import SessionConflictError, Store, validate_subject_code
from tahsc.subjects.owner import owner_state
from tahsc.subjects.tables import episodes_table


ENGINE_FORMAT = "tahsc-engine/1"
_TASK_KEYS = itertools.count(1)
OUTCOMES = ("successful", "unsuccessful", "failed")
Labeller = Callable[[EpisodeResult], str]


def simulator_label(result: EpisodeResult) -> str:
    """The simulator's verdict: reached the goal -> successful, time limit -> unsuccessful, a
    fault or a stop -> failed (controller.training.auto_label as an outcome)."""
    return result.outcome


class EngineError(RuntimeError):
    """The engine cannot go on (a bad call for its status, a corrupted state, a missing policy)."""


@dataclass(frozen=True)
class EpisodeRecord:
    """A committed episode."""

    episode_id: int
    slot: Slot
    outcome: str
    reward: float
    duration_s: float
    repeated: bool
    """The episode failed: the same slot runs again."""


@dataclass
class _InFlight:
    slot: Slot
    result: EpisodeResult
    policy_id: str | None
    started_at: datetime
    info: dict[str, Any]
    rig_rng_before: dict[str, Any] | None
    noise_before: dict[str, Any] | None
    frame: np.ndarray | None = None
    """The camera task source: the episode's task image (its first camera frame)."""
    features: np.ndarray | None = None


class SubjectEngine:
    """Runs one subject's session through the study protocol stored with `study`.

    status: `idle` (before `start`), `ready` (the next episode can run), `awaiting_label` (an
    episode ran; `submit_label` commits it), `paused`, `finished`, `aborted`.
    """

    def __init__(self, store: Store, study: str, subject: str, participant: Participant):
        validate_subject_code(subject)  # before anything touches the store
        self.store = store
        self.study = study
        self.subject = subject
        self.participant = participant
        row = store.get_study(study)
        self.protocol_text: str = row["protocol_toml"]
        self.protocol: Protocol = parse_protocol(self.protocol_text, f"study {study!r} protocol")
        self.study_seed = int(row["seed"])
        self.index = subject_index(subject)
        self.role = ROLE_POLICY_ZERO if subject == self.protocol.policy_zero.subject else ROLE_SUBJECT
        self.base_config: TrainConfig = self.protocol.train_config()
        self.status = "idle"
        self.session_id: int | None = None
        self.state: dict[str, Any] = {}
        self.slots: list[Slot] = []
        self.last_record: EpisodeRecord | None = None
        self._rig: Any = None
        self._ctrl: RLController | None = None
        self._ctrl_candidate: int | None = None
        self._policies: dict[str, Callable[[np.ndarray], np.ndarray]] = {}
        self._inflight: _InFlight | None = None
        self._code_version = code_version()
        self.task_source: str = self.protocol.task.source
        self._camera: Any = None  # protocol.camera.CameraSource of a camera study
        self._task_frame: tuple[np.ndarray, np.ndarray] | None = None
        self._calibration_episodes = 0  # numbers the calibration's task images

    # ---- where we are ------------------------------------------------------------------------
    @property
    def position(self) -> Slot | None:
        """The slot the next episode fills (None when the plan is done)."""
        cursor = self.state.get("cursor", 0)
        return self.slots[cursor] if cursor < len(self.slots) else None

    @property
    def progress(self) -> tuple[int, int]:
        """(episode slots done, slots in the plan)."""
        return int(self.state.get("cursor", 0)), len(self.slots)

    @property
    def x_mm_s(self) -> float | None:
        return self.state.get("x_mm_s")

    def snapshot(self) -> dict[str, Any]:
        """What a page shows (JSON-ready): status, session, the next slot, progress, x, the
        outcome the rig saw for an episode awaiting its label, and the last committed episode."""
        done, total = self.progress
        pending = self._inflight
        return {
            "study": self.study, "subject": self.subject, "role": self.role,
            "status": self.status, "session_id": self.session_id,
            "next": None if self.position is None else self.position.describe(),
            "done": done, "total": total, "x_mm_s": self.x_mm_s,
            "awaiting": None if pending is None else {
                "slot": pending.slot.describe(), "rig_outcome": pending.result.outcome,
                "duration_s": pending.result.duration_s, "timeout": pending.result.timeout},
            "last": None if self.last_record is None else {
                "episode_id": self.last_record.episode_id, "outcome": self.last_record.outcome,
                "repeated": self.last_record.repeated, "slot": self.last_record.slot.describe()},
        }

    def _require(self, *allowed: str) -> None:
        if self.status not in allowed:
            raise EngineError(f"subject {self.subject}: cannot do that while the engine is "
                              f"{self.status!r} (needs {' or '.join(allowed)})")

    # ---- lifecycle ---------------------------------------------------------------------------
    def start(self, *, takeover: bool = False) -> str:
        """Open the subject's session, or resume the running/paused one (a running one only if
        its owner process is dead). Returns the status (`ready` or `finished`).

        Refuses, before writing anything: a subject whose session is running in a live process
        (this one too, unless `takeover`: an engine of this process died with an exception), and
        policy-zero missing or failing its checksum when the plan needs it."""
        self._require("idle", "paused")
        active = self.store.active_session(self.subject, study=self.study)
        if active is not None and active["status"] == "running" and not takeover:
            state = owner_state(active["owner_host"], active["owner_pid"], active["owner_pid_start"],
                                active["heartbeat_at"], datetime.now(UTC), float("inf"))
            if state == "self":
                raise SessionConflictError(
                    f"subject {self.subject} already has running session {active['id']} in this "
                    "process (another engine drives it); pause or finish it there first")
        if active is None:
            finished = [s for s in self.store.list_sessions(self.subject, study=self.study)
                        if s["status"] == "finished" and s["engine_state"].get("finished")]
            if finished:
                self.session_id, self.state = finished[-1]["id"], dict(finished[-1]["engine_state"])
                self.slots = plan_slots(self.state["plan"])
                self.status = "finished"
                return self.status
        if active is None:
            plan = subject_plan(self.protocol, self.role, self.index, self.study_seed)
            self._open_camera(None)
            self._preflight(plan)
            state = self._initial_state(plan)
            sid = self.store.open_session(self.subject, rig=self.participant.rig_name,
                                          condition_order=condition_order(plan),
                                          engine_state=state, study=self.study)
        else:
            sid = active["id"]
            state = dict(active["engine_state"])
            if state.get("engine") != ENGINE_FORMAT:
                raise EngineError(f"session {sid} of {self.subject} has no {ENGINE_FORMAT} engine "
                                  "state; it was not started by this engine")
            if state.get("protocol_sha256") != protocol_sha256(self.protocol_text):
                raise EngineError(f"session {sid} of {self.subject} was started with another "
                                  "protocol than the study's; it cannot be resumed by this engine")
            self._check_same_participant(sid, state)
            self._open_camera(state.get("camera"))
            self._preflight(state["plan"])
            self.store.resume_session(sid)
        self.session_id, self.state = sid, state
        self.slots = plan_slots(state["plan"])
        self._ctrl, self._ctrl_candidate, self._policies, self._inflight = None, None, {}, None
        self._setup_familiarization()
        self._recover()
        self.status = "ready"
        self._advance_stage_actions()
        return self.status

    def _check_same_participant(self, sid: int, state: dict[str, Any]) -> None:
        """A simulated subject resumes as the simulated subject they started as (the same traits:
        the same population spread and centre), or not at all."""
        def traits(d: dict[str, Any] | None) -> Any:
            return json.loads(json.dumps((d or {}).get("traits")))

        before, now = traits(state.get("participant")), traits(self.participant.describe())
        if before is not None and now is not None and before != now:
            changed = sorted(k for k in set(before) | set(now) if before.get(k) != now.get(k))
            raise EngineError(
                f"session {sid} of {self.subject} started with other simulated traits than this "
                f"simulated subject has (they differ in {', '.join(changed)}): resume it with the "
                "study's own population (its protocol's [simulation] spread and the fitted "
                "subjects its plan file names), or abort the session and start over")

    def pause(self) -> None:
        """Pause between episodes (an episode awaiting its label is discarded, to be repeated)."""
        self._require("ready", "awaiting_label")
        self._discard_inflight()
        self.store.pause_session(self.session_id)
        self.status = "paused"

    def abort(self, reason: str | None = None) -> None:
        """End the session for good (it cannot be resumed; a new session starts the plan over)."""
        self._require("ready", "awaiting_label", "paused")
        self._discard_inflight()
        self.store.abort_session(self.session_id, reason)
        self.status = "aborted"

    # ---- one episode ---------------------------------------------------------------------------
    def next_episode(
        self,
        *,
        should_stop: Callable[[], bool] | None = None,
        on_step: Callable[[int, np.ndarray], None] | None = None,
    ) -> EpisodeResult:
        """Run the next episode of the plan. Afterwards the status is `awaiting_label` (call
        `submit_label`), or `ready` if the episode was stopped (`should_stop`) or faulted: it was
        committed as failed and the same slot runs again."""
        self._require("ready")
        slot = self.position
        assert slot is not None
        policy, policy_id, noise = self._policy_for(slot)
        rig_before = self.participant.rng_state(self._rig)
        noise_before = self._ctrl.noise.get_state() if noise is not None else None
        info = dict(self.participant.before_episode(self._rig, self._practice_count()))
        config = self._episode_config()
        started = datetime.now(UTC)
        result = run_episode(self._rig, slot.direction, policy, config, noise=noise,
                                          task=self._task(), should_stop=should_stop, on_step=on_step)
        frame, feats = self._task_frame or (None, None)
        self._inflight = _InFlight(slot, result, policy_id, started, info, rig_before, noise_before,
                                   frame, feats)
        self.status = "awaiting_label"
        if result.outcome == "failed":
            self.submit_label("failed")
        return result

    def submit_label(self, outcome: str) -> EpisodeRecord:
        """The operator's (or the simulator's) verdict on the episode just run, Algorithm 1:
        `successful` (+10, absorbing), `unsuccessful` (-10, absorbing), `failed` (discarded for
        learning, kept in the store flagged, and the slot repeated). Commits the episode."""
        self._require("awaiting_label")
        if outcome not in OUTCOMES:
            raise ValueError(f"outcome must be one of {', '.join(OUTCOMES)}, got {outcome!r}")
        inflight = self._inflight
        assert inflight is not None
        inflight.result.label(outcome)
        record = self._commit_failed(inflight) if outcome == "failed" else self._commit(inflight)
        self._inflight = None
        self.last_record = record
        if self.status == "awaiting_label":
            self.status = "ready"
        if not record.repeated:
            self._advance_stage_actions()
        return record

    def run(
        self,
        labeller: Labeller = simulator_label,
        *,
        should_stop: Callable[[], bool] | None = None,
        on_episode: Callable[[EpisodeRecord], None] | None = None,
        on_step: Callable[[int, np.ndarray], None] | None = None,
    ) -> str:
        """Run to the end of the plan (starting or resuming the session if needed), labelling
        each episode with `labeller`. A stop request pauses the session after committing the
        stopped episode as failed. Returns the final status."""
        if self.status in ("idle", "paused"):
            self.start()
        try:
            while self.status == "ready":
                if should_stop is not None and should_stop():
                    self.pause()
                    break
                result = self.next_episode(should_stop=should_stop, on_step=on_step)
                if self.status == "awaiting_label":
                    self.submit_label(labeller(result))
                elif result.info.get("stopped") and self.status == "ready":
                    if on_episode is not None and self.last_record is not None:
                        on_episode(self.last_record)
                    self.pause()
                    break
                if on_episode is not None and self.last_record is not None:
                    on_episode(self.last_record)
        except KeyboardInterrupt:
            if self.status in ("ready", "awaiting_label"):
                self.pause()
            raise
        return self.status

    # ---- state -------------------------------------------------------------------------------
    def _initial_state(self, plan: list[dict[str, Any]]) -> dict[str, Any]:
        return {
            "engine": ENGINE_FORMAT,
            "protocol_sha256": protocol_sha256(self.protocol_text),
            "study": self.study, "subject": self.subject, "role": self.role,
            "index": self.index,
            "controller_seed": derive_seed(self.study_seed, self.index, "controller"),
            "calibration_seed": derive_seed(self.study_seed, self.index, "calibration"),
            "participant": self.participant.describe(),
            "plan": plan, "total_slots": len(plan_slots(plan)),
            "cursor": 0, "next": None, "repeats": 0, "episodes_done": 0, "commits": 0,
            "x_mm_s": None, "demos": None, "rig_rng": None, "pending": None,
            "policy_zero_id": None, "own_policy_id": None, "finished": False,
            "counterbalance_rows": counterbalance_rows(self.protocol, self.role, self.index,
                                                       self.study_seed),
            **({"policy_zero_candidate": policy_zero_candidate(self.protocol, self.index,
                                                               self.study_seed)}
               if self.role == ROLE_SUBJECT else {}),
            **({"camera": {"detector": self._camera.identity,
                           "conv_backend": self._camera.conv_backend,
                           "calibration": None, "examples": []}}
               if self._camera is not None else {}),
        }

    def _practice_count(self) -> int:
        """Episodes practised before the next one, for the simulated practice effect: the
        episodes done, except that each of Subject 0's policy-zero candidate runs starts from the
        state before training (protocol.plan.practice_episodes)."""
        if self._candidates() == 1:
            return int(self.state["episodes_done"])
        return practice_episodes(self.state["plan"], int(self.state["cursor"]))

    def _candidates(self) -> int:
        """How many policy-zero candidates this session's plan trains (1: the one policy-zero)."""
        return max(1, len(candidate_ends(self.state["plan"])))

    def _with_next(self, state: dict[str, Any]) -> dict[str, Any]:
        cursor = state["cursor"]
        state["next"] = self.slots[cursor].describe() if cursor < len(self.slots) else None
        return state

    def _episode_config(self) -> EpisodeConfig:
        return replace(self.base_config.episode, x_mm_s=float(self.state["x_mm_s"]))

    # ---- familiarization: demonstrations and x -------------------------------------------------
    def _setup_familiarization(self) -> None:
        """Record the subject's demonstrations (saved under the data dir, referenced in the
        engine state with their sha256), build the rig on them, and calibrate x. The demos are
        committed before the calibration, so a calibration that a rig fault or an e-stop cut
        short is run again on resume without recording the demonstrations again."""
        demos_ref = self.state.get("demos")
        if demos_ref is not None:
            path = self.store.data_dir / demos_ref["path"]
            data = path.read_bytes() if path.exists() else b""
            if hashlib.sha256(data).hexdigest() != demos_ref["sha256"]:
                raise EngineError(f"demonstrations file {path} of {self.subject} is missing or "
                                  "does not match its recorded sha256; restore it from a backup")
            self._rig = self.participant.make_rig(DemoSet.load(path))
            self.participant.set_rng_state(self._rig, self.state["rig_rng"])
            if self.state.get("x_mm_s") is None:
                self._calibrate_x()
            return
        fam = self.protocol.familiarization
        demos = self.participant.record_demonstrations(fam.demos_per_direction)
        demos.meta.update({"subject": self.subject, "study": self.study,
                           "session_id": self.session_id})
        rel = f"demos/{self.subject}/session-{self.session_id:05d}.npz"
        digest = _save_demos(demos, self.store.data_dir / rel)
        self._rig = self.participant.make_rig(demos)
        self.state.update(demos={"path": rel, "sha256": digest,
                                 "n_per_direction": fam.demos_per_direction})
        self.store.set_engine_state(self.session_id, self._with_next(self.state))
        self._calibrate_x()

    def _calibrate_x(self) -> None:
        """x from random-force episodes (controller.training.calibrate_x). On a rig that keeps a
        fault log (`RealRig.faults`), a calibration during which the rig faulted is run again
        (x would come from cut episodes), at most `max_repeats` times in a row; one that the
        e-stop cut short is refused at once. Either refusal is an EngineError; nothing is stored.
        The participant's `should_stop` (the app's pause) stops it with RecordingStopped, nothing
        stored either."""
        self.participant.before_episode(self._rig, 0)
        faults = getattr(self._rig, "faults", None)
        limit = max(1, self.base_config.max_repeats)
        for attempt in range(1, limit + 1):
            seen = len(faults) if faults is not None else 0
            examples: list[dict[str, Any]] = []
            try:
                # the participant's hooks (the app's pause and live view), where it has them
                x = calibrate_x(self._rig, self.base_config, seed=self.state["calibration_seed"],
                                task=self._task(),
                                on_episode=(lambda r: self._calibration_example(r, attempt, examples))
                                if self._camera is not None else None,
                                should_stop=getattr(self.participant, "should_stop", None),
                                on_step=getattr(self.participant, "on_step", None))
            except CalibrationStopped as e:
                raise RecordingStopped(f"{e} for {self.subject}; nothing was stored: continue the "
                                       "session to calibrate again") from e
            except RuntimeError:  # no motion at all: every episode faulted, or a rig without motion
                if faults is None or len(faults) == seen:
                    raise
            new = list(faults[seen:]) if faults is not None else []
            if getattr(self._rig, "estopped", False):
                raise EngineError(f"the calibration of x for {self.subject} was cut short by the "
                                  "e-stop; nothing was stored: continue the session to calibrate "
                                  "again")
            if not new:
                break
        else:
            raise EngineError(f"{limit} calibrations of x in a row for {self.subject} were cut "
                              f"short by rig faults (last: {new[-1]}); nothing was stored: check "
                              "the rig, then continue the session to calibrate again")
        self.state.update(x_mm_s=float(x), rig_rng=self.participant.rng_state(self._rig),
                          calibration_attempts=attempt)
        if self._camera is not None:
            self.state["camera"] = dict(self.state["camera"], calibration=examples)
        self.store.set_engine_state(self.session_id, self._with_next(self.state))

    # ---- the camera task source ----------------------------------------------------------------
    def _open_camera(self, recorded: dict[str, Any] | None) -> None:
        """A camera study: the frozen task detector (the one the session started with, when
        resuming: same weights, same kernels), refused if it is not the detector the session
        recorded, or if the participant's rig has no camera. Nothing is written before."""
        if self.task_source != "camera":
            return
        if not getattr(self.participant, "has_camera", False):
            raise EngineError(
                f"the study {self.study!r} takes its task code from the camera ([task] source = "
                f"\"camera\") but {self.subject}'s {self.participant.rig_name} rig has no camera "
                "(the real rig: set $TAHSC_CAMERA to the scene camera)")
        from tahsc.protocol.camera import CameraSource, describe_identity, same_features

        if self._camera is None:
            backend = (recorded or {}).get("conv_backend")
            try:
                self._camera = CameraSource(self.protocol.task.detector_seed, backend)
            except (RuntimeError, ValueError):  # that kernel is not available on this computer
                self._camera = CameraSource(self.protocol.task.detector_seed)
        if recorded is not None and not same_features(recorded.get("detector"), self._camera.identity):
            raise EngineError(
                f"the running session of {self.subject} started with the task detector on {describe_identity(recorded.get('detector'))}; this computer's "
                f"detector runs on {describe_identity(self._camera.identity)}. Its policy and "
                "feature statistics fit the first only: set $TAHSC_VGG16_WEIGHTS as when the "
                "session started, or abort the session and start over")

    def _task(self) -> Callable[[dict], np.ndarray] | None:
        """The camera task source for `run_episode`: the episode's first frame (the real rig's
        `setup.info["first_frame"]`, else the rig camera's frame) through the detector, once;
        the frame and features are kept for the episode's record. None: the given task code."""
        if self._camera is None:
            return None
        self._task_frame = None

        def task(info: dict) -> np.ndarray:  # called once per episode, at its start
            frame = info.get("first_frame")
            if frame is None:
                frame = self._rig.camera.frame()
            # a new key every episode (the detector, and its cache, are shared by the process)
            feats = self._camera.episode_features(("engine-episode", next(_TASK_KEYS)), frame)
            self._task_frame = (np.asarray(frame), feats)
            return np.asarray(feats, dtype=np.float64)

        return task

    def _save_task_image(self, name: str, frame: np.ndarray | None,
                         features: np.ndarray | None) -> str | None:
        """Store a task image under the data dir (PNG, atomic); returns its path relative to
        the data dir, as the episodes table's `first_frame_path` holds it."""
        if frame is None:
            return None
        from tahsc.rig.camera import save_task_image

        rel = f"frames/{self.subject}/session-{self.session_id:05d}/{name}.png"
        save_task_image(frame, self.store.data_dir / rel)
        if features is not None:
            self._camera.remember(rel, features)
        return rel

    def _calibration_example(self, r: EpisodeResult, attempt: int,
                             examples: list[dict[str, Any]]) -> None:
        """A calibration episode of a camera study: its task image is stored, and (if it ran)
        it becomes an example for the feature statistics and the task head's auxiliary loss."""
        frame, feats = self._task_frame or (None, None)
        self._task_frame = None
        self._calibration_episodes += 1
        rel = self._save_task_image(f"calibration-{attempt:02d}-{self._calibration_episodes:03d}",
                                    frame, feats)
        if rel is not None and r.outcome != "failed" and r.steps > 1:
            examples.append(_task_example(self.store.data_dir, rel, r, "calibration"))

    def _task_examples(self) -> list[dict[str, Any]]:
        """The unassisted episodes before training that fix the feature statistics and are the
        auxiliary loss's first examples: the calibration of x, then familiarization."""
        cam = self.state.get("camera") or {}
        return list(cam.get("calibration") or []) + list(cam.get("examples") or [])

    def _example_features(self, examples: list[dict[str, Any]]) -> np.ndarray:
        rows = []
        for e in examples:
            path = self.store.data_dir / e["image"]
            data = path.read_bytes() if path.exists() else b""
            if hashlib.sha256(data).hexdigest() != e["sha256"]:
                raise EngineError(f"task image {path} of {self.subject} is missing or does not "
                                  "match its recorded sha256; restore it from a backup")
            rows.append(self._camera.image_features(self.store.data_dir, e["image"]))
        return np.array(rows, dtype=np.float64)

    def _prepare_camera_controller(self, ctrl: RLController, from_policy_zero: bool) -> None:
        """Before training (no checkpoint yet): fix the feature statistics from the unassisted
        episodes' first frames (a fine-tuned policy-zero keeps its own, which its actor was
        trained on), add those episodes as the task head's auxiliary examples, and prefit the
        head on them, as `controller.training.train_run` does with its calibration and baseline
        episodes."""
        examples = self._task_examples()
        feats = self._example_features(examples)
        agent, config = ctrl.agent, ctrl.config
        if from_policy_zero:
            ti = agent.actor.task_input
            agent.set_feature_statistics(ti.feat_mean.numpy(), ti.feat_std.numpy())
            for net in (agent.critic, agent.critic_target):
                net.task_input.head.load_state_dict(ti.head.state_dict())
        else:
            if len(feats) < 2:
                raise EngineError(f"{self.subject}: the camera task source needs the first frames "
                                  f"of at least 2 unassisted episodes before training, got {len(feats)}")
            agent.set_feature_statistics(*feature_statistics(feats, config.task_feature_norm))
        omega = config.episode.omega_mm
        for f, e in zip(feats, examples):
            agent.add_task_example(f, np.asarray(e["displacement_mm"], dtype=np.float64) / omega)
        agent.fit_task_head(config.task_head_prefit_steps)

    def _camera_metadata(self) -> dict[str, Any]:
        cam = self._camera
        return {
            "task_detector": cam.identity,
            "feature_statistics": {
                "tensors": ["task_input.feat_mean", "task_input.feat_std"],
                "mode": self.base_config.task_feature_norm,
                "frames": len(self._task_examples()),
                "from": "the first frames of the calibration and familiarization episodes",
            },
            "random_vgg_weights": cam.random_weights,
        }

    # ---- policies ----------------------------------------------------------------------------
    def _preflight(self, plan: list[dict[str, Any]]) -> None:
        """Policy-zero must be in the store and pass its checksums when the plan needs it."""
        if len(candidate_ends(plan)) > 1 and not self.participant.describe().get("simulated"):
            raise EngineError(
                f"the protocol trains {self.protocol.policy_zero.seeds} policy-zero candidates "
                "([policy_zero] seeds), parallel runs of one simulated Subject 0; a person at the "
                "rig trains one policy-zero: set seeds = 1 in the protocol")
        needs = any(b["condition"] == "policy-zero" or b.get("init") == "policy-zero"
                    for s in plan for b in s["blocks"])
        if not needs:
            return
        self._load_policy(self._policy_zero_id())

    def _policy_zero_id(self) -> str:
        """The policy-zero this subject meets: the study's policy-zero, or, with `[policy_zero]
        seeds = K > 1`, the candidate the subject was assigned (recorded in the engine state as
        `policy_zero_candidate`), one of the K that Subject 0's session stored with the marked
        policy-zero (candidate 0)."""
        pz = self.store.policy_zero(self.study)
        if pz is None:
            raise EngineError(
                f"study {self.study!r} has no policy-zero yet: run Subject "
                f"{self.protocol.policy_zero.subject} (who trains it) before {self.subject}")
        k = self.protocol.policy_zero.seeds
        if k == 1:
            return pz
        c = int(self.state.get("policy_zero_candidate",
                               policy_zero_candidate(self.protocol, self.index, self.study_seed)))
        row = self.store.get_policy(pz)
        meta = row.get("meta") or {}
        if meta.get("policy_zero_candidate") is None:
            raise EngineError(
                f"the protocol of study {self.study!r} has {k} policy-zero candidates ([policy_zero] "
                f"seeds), but its policy-zero ({row['subject']} v{row['version']}) is not one of a "
                "candidate run's policies; mark one of Subject 0's candidates as policy-zero, or "
                "run the study with seeds = 1")
        found = [p["id"] for p in self.store.list_policies(row["subject"], study=self.study)
                 if (p.get("meta") or {}).get("session_id") == meta.get("session_id")
                 and (p.get("meta") or {}).get("policy_zero_candidate") == c]
        if not found:
            raise EngineError(
                f"{self.subject} was assigned policy-zero candidate {c} of {k}, but Subject 0's "
                f"session did not store it; finish Subject {self.protocol.policy_zero.subject}'s "
                "session first")
        return found[-1]

    def _load_policy(self, policy_id: str) -> Callable[[np.ndarray], np.ndarray]:
        """The policy as a numpy callable, its file verified against the store's sha256 and its
        weights against their own checksum (a tampered file is refused)."""
        if policy_id in self._policies:
            return self._policies[policy_id]
        data = self.store.load_policy_bytes(policy_id)  # PolicyChecksumError if tampered
        try:
            loaded = load_policy(data)
        except PolicyFileError as e:
            raise PolicyFileError(f"policy {policy_id} of study {self.study!r}: {e}") from e
        self._check_policy_fits(policy_id, loaded.metadata)
        omega = loaded.metadata.get("omega_mm")
        if omega is not None and float(omega) != self.base_config.episode.omega_mm:
            raise EngineError(f"policy {policy_id} was trained with omega {omega} mm, this "
                              f"protocol uses {self.base_config.episode.omega_mm} mm")
        self._policies[policy_id] = to_numpy_policy(loaded)
        return self._policies[policy_id]

    def _check_policy_fits(self, policy_id: str, meta: dict[str, Any]) -> None:
        """A policy acts only through the task source it was trained with: the given task code,
        or the camera features of the same task detector (same VGG16 weights, same mode)."""
        arch = meta.get("architecture", {})
        feature_dim = int(arch.get("feature_dim", 0) or 0)
        source = arch.get("task_source") or ("camera" if feature_dim > 0 else "given")
        if source != self.task_source:
            raise EngineError(
                f"policy {policy_id} was trained with the {source} task source, but study "
                f"{self.study!r} uses the {self.task_source} one ([task] source in its protocol): "
                f"a policy that takes {'camera features' if source == 'camera' else 'the given direction'} "
                f"cannot act on {'camera features' if self.task_source == 'camera' else 'the given direction'}")
        if self.task_source == "given":
            if int(arch.get("obs_dim", -1)) != 7:
                raise EngineError(f"policy {policy_id} takes {arch.get('obs_dim')} observations; the "
                                  "engine gives 7 (positions + the given task code)")
            return
        from tahsc.protocol.camera import describe_identity, same_features

        want = 6 + self._camera.feature_dim
        if int(arch.get("obs_dim", -1)) != want or feature_dim != self._camera.feature_dim:
            raise EngineError(f"policy {policy_id} takes {arch.get('obs_dim')} observations "
                              f"({feature_dim} camera features); this study's detector gives {want}")
        if not same_features(meta.get("task_detector"), self._camera.identity):
            raise EngineError(
                f"policy {policy_id} was trained on the features of the task detector on "
                f"{describe_identity(meta.get('task_detector'))}; this study's detector runs on "
                f"{describe_identity(self._camera.identity)}. Its task head would read other "
                "features: set $TAHSC_VGG16_WEIGHTS to the weights it was trained with")

    def _policy_for(self, slot: Slot) -> tuple[Any, str | None, Any]:
        """(policy callable or None, stored policy id or None, AR-p noise or None)."""
        if slot.condition == "none":
            return None, None, None
        if slot.train_block:
            ctrl = self._controller(block_candidate(self._block(slot)))
            return ctrl.policy, None, (ctrl.noise if slot.phase == "train" else None)
        if slot.condition == "policy-zero":
            pid = self.state.get("policy_zero_id") or self._policy_zero_id()
            self.state["policy_zero_id"] = pid
            return self._load_policy(pid), pid, None
        pid = self.state.get("own_policy_id")
        if pid is None:
            raise EngineError(f"{self.subject} has no policy of their own yet (training not done)")
        return self._load_policy(pid), pid, None

    def _block(self, slot: Slot) -> dict[str, Any]:
        return self.state["plan"][slot.stage_index]["blocks"][slot.block]

    def _train_config(self, block: dict[str, Any]) -> TrainConfig:
        return replace(self.base_config, epochs=block["epochs"], test_every=block["test_every"],
                       episode=self._episode_config())

    def _controller(self, candidate: int | None = None) -> RLController:
        """The RL-controller of the training stage (of policy-zero candidate `candidate`, for
        Subject 0 with `[policy_zero] seeds` > 1): from the checkpoint, or new (seeded)."""
        if self._ctrl is not None and self._ctrl_candidate == candidate:
            return self._ctrl
        self._ctrl = None
        block = next(b for s in self.state["plan"] for b in s["blocks"]
                     if b["train"] and block_candidate(b) == candidate)
        config = self._train_config(block)
        seed = (self.state["controller_seed"] if candidate is None else
                candidate_controller_seed(self.study_seed, self.index, candidate))
        if self._camera is not None:
            fd = self._camera.feature_dim
            ctrl = RLController(config, seed=seed, obs_dim=6 + fd, feature_dim=fd)
        else:
            ctrl = RLController(config, seed=seed)
        data = self.store.load_checkpoint(self.session_id)
        ck = None if data is None else load_checkpoint_bytes(data, f"checkpoint of session {self.session_id}")
        if ck is not None and ck.candidate != candidate:
            ck = None  # the checkpoint of an earlier candidate's run: this one starts anew
        if ck is not None:
            try:
                ctrl.agent.load_state_dict(ck.agent)
            except (RuntimeError, KeyError, ValueError) as e:
                raise CheckpointError(
                    f"the checkpoint of session {self.session_id} ({self.subject}), written by tahsc "
                    f"{ck.code_version}, does not fit this code's RL-controller ({self._code_version}): "
                    f"{str(e).splitlines()[0]} The controller changed since the session started; "
                    "resume it with the code it was written with, or abort it and start over"
                ) from e
            ctrl.noise.set_state(ck.noise)
            set_global_rng_states(ck.numpy_rng, ck.python_rng)
        elif block["init"] == "policy-zero":
            pz = self._policy_zero_id()
            loaded = load_policy(self.store.load_policy_bytes(pz))
            self._check_policy_fits(pz, loaded.metadata)
            try:
                ctrl.agent.actor.load_state_dict(loaded.actor.state_dict())
                ctrl.agent.actor_target.load_state_dict(loaded.actor.state_dict())
            except RuntimeError as e:
                raise EngineError(f"cannot fine-tune policy-zero {pz}: its actor does not fit this "
                                  f"protocol's networks ({e})") from e
            ctrl.agent.refresh_snapshot()
            self.state["policy_zero_id"] = pz
            if self._camera is not None:
                self._prepare_camera_controller(ctrl, from_policy_zero=True)
        elif self._camera is not None:
            self._prepare_camera_controller(ctrl, from_policy_zero=False)
        self._ctrl, self._ctrl_candidate = ctrl, candidate
        return ctrl

    # ---- commits -----------------------------------------------------------------------------
    def _meta(self, f: _InFlight) -> dict[str, Any]:
        r, s = f.result, f.slot
        image = self._save_task_image(f"episode-{self.state['commits'] + 1:06d}", f.frame, f.features)
        return {
            "first_frame_path": image,
            "session_id": self.session_id, "stage": s.stage, "block": s.block,
            "condition": s.condition, "epoch": s.epoch, "phase": s.phase, "episode": s.episode,
            "direction": s.direction, "outcome": r.outcome, "timeout": bool(r.timeout),
            "duration_s": r.duration_s, "reward": r.episode_return,
            "mean_speed_mm_s": r.mean_speed_mm_s, "mean_force_n": r.mean_force_n,
            "x_mm_s": float(self.state["x_mm_s"]), "started_at": f.started_at.isoformat(),
            "policy_id": f.policy_id,
            "info": {**_jsonable_info(r.info), **f.info, "slot": s.index,
                     "repeat": self.state["repeats"],
                     "episodes_done": self.state["episodes_done"],
                     "policy_in_training": bool(s.train_block)},
        }

    def _commit_failed(self, f: _InFlight) -> EpisodeRecord:
        """Keep the failed episode (flagged) and repeat the slot; in simulation the rig and the
        noise go back to their state before it, so the repeat replays it exactly."""
        self.participant.set_rng_state(self._rig, f.rig_rng_before)
        if f.noise_before is not None and self._ctrl is not None:
            self._ctrl.noise.set_state(f.noise_before)
        meta = self._meta(f)
        state = dict(self.state, repeats=self.state["repeats"] + 1,
                     commits=self.state["commits"] + 1)
        eid = self.store.add_episode(meta, f.result.samples, engine_state=self._with_next(state))
        self.state = state
        limit = self.base_config.max_repeats
        if state["repeats"] >= limit:
            self.store.pause_session(self.session_id)
            self.status = "paused"
            raise EngineError(f"{limit} consecutive failed episodes at {f.slot.key} for "
                              f"{self.subject}: the session is paused; check the rig, then resume")
        return EpisodeRecord(eid, f.slot, "failed", f.result.episode_return, f.result.duration_s, True)

    def _commit(self, f: _InFlight) -> EpisodeRecord:
        meta = self._meta(f)
        new = dict(self.state, cursor=self.state["cursor"] + 1, repeats=0,
                   episodes_done=self.state["episodes_done"] + 1,
                   commits=self.state["commits"] + 1,
                   rig_rng=self.participant.rng_state(self._rig), pending=None)
        if (self._camera is not None and f.slot.stage == "familiarization"
                and meta["first_frame_path"] is not None and f.result.steps > 1):
            cam = new["camera"]
            new["camera"] = dict(cam, examples=list(cam["examples"]) + [
                _task_example(self.store.data_dir, meta["first_frame_path"], f.result, "familiarization")])
        new = self._with_next(new)
        if f.slot.phase == "train":
            candidate = block_candidate(self._block(f.slot))
            ctrl = self._controller(candidate)
            ctrl.learn(f.result)
            np_rng, py_rng = global_rng_states()
            ck = Checkpoint(agent=ctrl.agent.state_dict(), noise=ctrl.noise.get_state(),
                            code_version=self._code_version,
                            rig_rng=new["rig_rng"], numpy_rng=np_rng, python_rng=py_rng,
                            commit=new["commits"], pending={"meta": meta, "engine_state": new},
                            pending_samples=f.result.samples, candidate=candidate)
            marked = dict(self.state, pending={"commit": new["commits"]})
            self.store.save_checkpoint(self.session_id, checkpoint_bytes(ck), engine_state=marked)
        eid = self.store.add_episode(meta, f.result.samples, engine_state=new)
        self.state = new
        return EpisodeRecord(eid, f.slot, f.result.outcome, f.result.episode_return,
                             f.result.duration_s, False)

    def _recover(self) -> None:
        """A session that died between its checkpoint and the episode's commit: commit the
        episode the checkpoint carries."""
        pending = self.state.get("pending")
        if not pending:
            return
        data = self.store.load_checkpoint(self.session_id)
        ck = None if data is None else load_checkpoint_bytes(data, f"checkpoint of session {self.session_id}")
        if ck is None or ck.pending is None or ck.commit != pending["commit"]:
            raise CheckpointError(f"session {self.session_id}: the engine state waits for commit "
                                  f"{pending['commit']} but the checkpoint does not carry it")
        self.store.add_episode(ck.pending["meta"], ck.pending_samples,
                               engine_state=ck.pending["engine_state"])
        self.state = dict(ck.pending["engine_state"])
        self.participant.set_rng_state(self._rig, self.state["rig_rng"])

    def _discard_inflight(self) -> None:
        f = self._inflight
        if f is not None:
            self.participant.set_rng_state(self._rig, f.rig_rng_before)
            if f.noise_before is not None and self._ctrl is not None:
                self._ctrl.noise.set_state(f.noise_before)
        self._inflight = None
        if self.status == "awaiting_label":
            self.status = "ready"

    # ---- stage boundaries --------------------------------------------------------------------
    def _advance_stage_actions(self) -> None:
        """After the training stage: store the own policy (policy-zero for Subject 0). After
        the last slot: finish the session. Both are idempotent, so a resume redoes them safely."""
        end = training_end(self.state["plan"])
        cursor = self.state["cursor"]
        ends = candidate_ends(self.state["plan"])
        stored = self.state.get("policy_zero_candidates") or {}
        for c, last in sorted(ends.items()):
            if cursor > last and str(c) not in stored:
                self._store_candidate(c)
                stored = self.state["policy_zero_candidates"]
        if end is not None and cursor > end and self.state.get("own_policy_id") is None:
            self._store_own_policy()
        if cursor >= len(self.slots) and self.status == "ready":
            self.state = self._with_next(dict(self.state, finished=True))
            self.store.set_engine_state(self.session_id, self.state)
            self.store.finish_session(self.session_id)
            self.status = "finished"

    def _store_candidate(self, candidate: int) -> None:
        """Subject 0 with K > 1 candidates: store candidate `candidate`'s policy when its run
        ends (candidate 0 becomes the study's policy-zero), and free its controller."""
        pid = self._store_policy(candidate)
        if candidate == 0 and self.store.policy_zero(self.study) != pid:
            self.store.mark_policy_zero(pid)
        stored = dict(self.state.get("policy_zero_candidates") or {}, **{str(candidate): pid})
        self.state = dict(self.state, policy_zero_candidates=stored)
        self.store.set_engine_state(self.session_id, self.state)
        if self._ctrl_candidate == candidate:
            self._ctrl, self._ctrl_candidate = None, None

    def _store_own_policy(self) -> None:
        if self._candidates() > 1:  # Subject 0's candidates are stored; candidate 0 is policy-zero
            pid = self.state["policy_zero_candidates"]["0"]
        else:
            pid = self._store_policy(None)
        if self.role == ROLE_POLICY_ZERO and self.store.policy_zero(self.study) != pid:
            self.store.mark_policy_zero(pid)
        self.state = dict(self.state, own_policy_id=pid)
        self.store.set_engine_state(self.session_id, self.state)

    def _store_policy(self, candidate: int | None) -> str:
        """Store the policy the training stage (or candidate run `candidate`) trained, with its
        lineage: the parent it was fine-tuned from, the episodes it learnt from. Idempotent: the
        policy this session already stored for it is returned (a resume redoes this safely)."""
        existing = [p for p in self.store.list_policies(self.subject, study=self.study)
                    if (p.get("meta") or {}).get("session_id") == self.session_id
                    and (p.get("meta") or {}).get("policy_zero_candidate") == candidate]
        if existing:
            return existing[0]["id"]
        ctrl = self._controller(candidate)
        block = next(b for s in self.state["plan"] for b in s["blocks"]
                     if b["train"] and block_candidate(b) == candidate)
        config = self._train_config(block)
        session = self.store.get_session(self.session_id)
        eps = episodes_table(self.store, self.study)
        eps = eps[(eps.subject == self.subject) & (eps.session == session["number"])
                  & (eps.stage == "training") & (eps.phase == "train")
                  & (eps.outcome != "failed")]
        if candidate is not None:
            plan = self.state["plan"]
            stage = next(s for s in plan if s["stage"] == "training")
            blocks = [i for i, b in enumerate(stage["blocks"]) if block_candidate(b) == candidate]
            eps = eps[eps.block.isin(blocks)]
        trained_on = [int(i) for i in eps.episode_id]
        if trained_on and ctrl.agent.buffer.size == 0:
            raise EngineError(
                f"session {self.session_id} of {self.subject}: the checkpoint of the training run "
                f"{'' if candidate is None else f'of policy-zero candidate {candidate} '}is missing, "
                "so its policy cannot be stored; restore the checkpoints directory from a backup")
        parent = self.state.get("policy_zero_id") if block["init"] == "policy-zero" else None
        meta = {
            "omega_mm": config.episode.omega_mm, "f_max_n": config.episode.f_max_n,
            "x_mm_s": float(self.state["x_mm_s"]), "hyperparameters": config.to_dict(),
            "architecture": ({"task_source": "camera", "task_dim": config.task_dim}
                             if self._camera is not None else
                             {"task_source": "given", "task_dim": 1}),
            **(self._camera_metadata() if self._camera is not None else {}),
            "seed": ctrl.seed, "trained_on": self.participant.rig_name,
            "study": self.study, "subject": self.subject, "session_id": self.session_id,
            "init": block["init"], "updates": ctrl.agent.updates,
            **({} if candidate is None else {
                "policy_zero_candidate": candidate,
                "policy_zero_candidates": self._candidates()}),
        }
        data = policy_bytes(ctrl.agent.actor, meta)
        return self.store.add_policy(self.subject, data, meta, parent_id=parent,
                                     trained_on_episode_ids=trained_on, study=self.study)


def _task_example(data_dir: Path, image: str, r: EpisodeResult, source: str) -> dict[str, Any]:
    """An unassisted episode for the camera task source: its stored task image (relative path,
    sha256) and the user's net displacement over it (where the stylus went, mm)."""
    p_h = r.samples[:, 1:4]
    digest = hashlib.sha256((Path(data_dir) / image).read_bytes()).hexdigest()
    return {"image": image, "sha256": digest, "source": source,
            "displacement_mm": [float(v) for v in p_h[-1] - p_h[0]]}


def _jsonable_info(info: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in info.items():
        if isinstance(v, (np.generic,)):
            v = v.item()
        if isinstance(v, np.ndarray):
            v = v.tolist()
        if v is None or isinstance(v, (str, int, float, bool, list, dict)):
            out[str(k)] = v
        else:
            out[str(k)] = repr(v)
    return out


def _save_demos(demos: DemoSet, path: Path) -> str:
    """Save atomically (temp file + fsync + rename); returns the file's sha256."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".npz")
    os.close(fd)
    try:
        written = demos.save(tmp)
        with open(written, "rb") as fh:
            data = fh.read()
            os.fsync(fh.fileno())
        os.replace(written, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return hashlib.sha256(data).hexdigest()


__all__ = ["EngineError", "EpisodeRecord", "SubjectEngine", "simulator_label"]
