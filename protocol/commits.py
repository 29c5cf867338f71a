"""Committing a session's episodes, crash-safe: each finished episode is committed in one
transaction with its samples and the new engine state; a training episode first saves the
checkpoint (RL-controller, AR-p noise, rig/numpy/python RNG states, and the episode itself) with
a `pending` marker in the engine state, then commits the episode, and a session that died between
the two commits the episode from the checkpoint on resume (`recover`). A failed or discarded
episode puts the rig's and the noise's RNGs back, so in simulation its repeat replays it exactly
(docs/protocol.md, "Crash safety")."""

from __future__ import annotations

from dataclasses import dataclass, replace
from datetime import datetime
from typing import Any

import numpy as np

from tahsc.controller.algorithm1 import Phase
from tahsc.controller.episode import EpisodeResult
from tahsc.protocol.camera import EngineCamera, task_example
from tahsc.protocol.checkpoint import (
    Checkpoint,
    CheckpointError,
    PendingEpisode,
    checkpoint_bytes,
    global_rng_states,
    load_checkpoint_bytes,
)
from tahsc.protocol.context import EngineError, SessionContext
from tahsc.protocol.engine_state import EngineState
from tahsc.protocol.plan import Slot, block_candidate
from tahsc.protocol.policies import Policies
from tahsc.vocabulary import Outcome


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
class InFlight:
    """The episode that ran and waits for its label."""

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


class RepeatLimitReached(EngineError):
    """`max_repeats` failed episodes in a row at one slot: the session was paused."""


class Commits:
    """Commits the session's episodes and recovers the one a dead session left in its checkpoint."""

    def __init__(self, ctx: SessionContext, camera: EngineCamera, policies: Policies) -> None:
        self.ctx = ctx
        self.camera = camera
        self.policies = policies

    def meta(self, f: InFlight) -> dict[str, Any]:
        """The episode's row for `Store.add_episode` (its task image stored on the way)."""
        ctx, r, s = self.ctx, f.result, f.slot
        state = ctx.s
        image = self.camera.save_task_image(f"episode-{state.commits + 1:06d}", f.frame, f.features)
        assert state.x_mm_s is not None
        return {
            "first_frame_path": image,
            "session_id": ctx.session_id,
            "stage": s.stage,
            "block": s.block,
            "condition": s.condition,
            "epoch": s.epoch,
            "phase": s.phase,
            "episode": s.episode,
            "direction": s.direction,
            "outcome": r.outcome,
            "timeout": bool(r.timeout),
            "duration_s": r.duration_s,
            "reward": r.episode_return,
            "mean_speed_mm_s": r.mean_speed_mm_s,
            "mean_force_n": r.mean_force_n,
            "x_mm_s": float(state.x_mm_s),
            "started_at": f.started_at.isoformat(),
            "policy_id": f.policy_id,
            "info": {
                **_jsonable_info(r.info),
                **f.info,
                "slot": s.index,
                "repeat": state.repeats,
                "episodes_done": state.episodes_done,
                "policy_in_training": bool(s.train_block),
            },
        }

    def restore_rngs(self, f: InFlight) -> None:
        """The rig and the noise back to their state before episode `f`."""
        ctx = self.ctx
        ctx.participant.set_rng_state(ctx.rig, f.rig_rng_before)
        ctrl = self.policies.ctrl
        if f.noise_before is not None and ctrl is not None:
            ctrl.noise.set_state(f.noise_before)

    def commit_failed(self, f: InFlight) -> EpisodeRecord:
        """Keep the failed episode (flagged) and repeat the slot; in simulation the rig and the
        noise go back to their state before it, so the repeat replays it exactly. Raises
        RepeatLimitReached (the session paused) after `max_repeats` in a row."""
        ctx = self.ctx
        self.restore_rngs(f)
        meta = self.meta(f)
        state = ctx.with_next(replace(ctx.s, repeats=ctx.s.repeats + 1, commits=ctx.s.commits + 1))
        eid = ctx.store.add_episode(meta, f.result.samples, engine_state=state.to_dict())
        ctx.state = state
        limit = ctx.base_config.max_repeats
        if state.repeats >= limit:
            ctx.store.pause_session(ctx.sid)
            raise RepeatLimitReached(
                f"{limit} consecutive failed episodes at {f.slot.key} for "
                f"{ctx.subject}: the session is paused; check the rig, then resume"
            )
        return EpisodeRecord(eid, f.slot, Outcome.FAILED.value, f.result.episode_return, f.result.duration_s, True)

    def commit(self, f: InFlight) -> EpisodeRecord:
        """Commit a labelled episode (successful or unsuccessful) and move the cursor on; a
        training episode is learnt from and checkpointed first."""
        ctx = self.ctx
        meta = self.meta(f)
        old = ctx.s
        new = replace(
            old,
            cursor=old.cursor + 1,
            repeats=0,
            episodes_done=old.episodes_done + 1,
            commits=old.commits + 1,
            rig_rng=ctx.participant.rng_state(ctx.rig),
            pending_commit=None,
        )
        cam = new.camera
        if (
            cam is not None
            and f.slot.stage == "familiarization"
            and meta["first_frame_path"] is not None
            and f.result.steps > 1
        ):
            example = task_example(ctx.store.data_dir, meta["first_frame_path"], f.result, "familiarization")
            new = replace(new, camera=replace(cam, examples=(*cam.examples, example)))
        new = ctx.with_next(new)
        if f.slot.phase == Phase.TRAIN:  # Algorithm 1: learn from it, then checkpoint
            candidate = block_candidate(self.policies.block(f.slot))
            ctrl = self.policies.controller(candidate)
            ctrl.learn(f.result)
            np_rng, py_rng = global_rng_states()
            ck = Checkpoint(
                agent=ctrl.agent.state_dict(),
                noise=ctrl.noise.get_state(),
                code_version=ctx.code_version,
                rig_rng=new.rig_rng,
                numpy_rng=np_rng,
                python_rng=py_rng,
                commit=new.commits,
                pending=PendingEpisode(meta, new.to_dict()),
                pending_samples=f.result.samples,
                candidate=candidate,
            )
            marked = replace(ctx.s, pending_commit=new.commits)
            ctx.store.save_checkpoint(ctx.sid, checkpoint_bytes(ck), engine_state=marked.to_dict())
        eid = ctx.store.add_episode(meta, f.result.samples, engine_state=new.to_dict())
        ctx.state = new
        return EpisodeRecord(eid, f.slot, f.result.outcome, f.result.episode_return, f.result.duration_s, False)

    def recover(self) -> None:
        """A session that died between its checkpoint and the episode's commit: commit the
        episode the checkpoint carries."""
        ctx = self.ctx
        pending = ctx.s.pending_commit
        if pending is None:
            return
        data = ctx.store.load_checkpoint(ctx.sid)
        ck = None if data is None else load_checkpoint_bytes(data, f"checkpoint of session {ctx.sid}")
        if ck is None or ck.pending is None or ck.commit != pending:
            raise CheckpointError(
                f"session {ctx.sid}: the engine state waits for commit {pending} but the checkpoint does not carry it"
            )
        state = ck.pending.engine_state
        ctx.store.add_episode(ck.pending.meta, ck.pending_samples, engine_state=state)
        ctx.state = EngineState.from_dict(state, f"the checkpoint of session {ctx.sid}")
        ctx.participant.set_rng_state(ctx.rig, ctx.s.rig_rng)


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


__all__ = ["Commits", "EpisodeRecord", "InFlight", "RepeatLimitReached"]
