"""The policies a session's episodes act with: stored ones (policy-zero, the subject's own),
loaded from the store, verified and checked against the study's task source; and the training
stage's RL-controller, built new (seeded), restored from the session's checkpoint, or fine-tuned
from policy-zero (docs/protocol.md)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from tahsc.controller.algorithm1 import Phase
from tahsc.controller.episode import EpisodeConfig
from tahsc.controller.noise import ARProcess
from tahsc.controller.policy_file import PolicyFileError, load_policy, policy_task_source, to_numpy_policy
from tahsc.controller.training import RLController, TrainConfig
from tahsc.protocol.camera import EngineCamera, describe_identity, same_features
from tahsc.protocol.checkpoint import CheckpointError, load_checkpoint_bytes, set_global_rng_states
from tahsc.protocol.context import EngineError, SessionContext
from tahsc.protocol.plan import Slot, block_candidate, candidate_ends, policy_zero_candidate
from tahsc.protocol.seeds import candidate_controller_seed
from tahsc.vocabulary import TaskSource

NumpyPolicy = Callable[[np.ndarray], np.ndarray]


class Policies:
    """The session's policies: the stored ones it loaded (cached) and its training controller."""

    def __init__(self, ctx: SessionContext, camera: EngineCamera) -> None:
        self.ctx = ctx
        self.camera = camera
        self.ctrl: RLController | None = None
        self.ctrl_candidate: int | None = None
        self._loaded: dict[str, NumpyPolicy] = {}

    def reset(self) -> None:
        """Forget the controller and the loaded policies (a session starts or resumes)."""
        self.ctrl, self.ctrl_candidate, self._loaded = None, None, {}

    def drop_controller(self, candidate: int | None) -> None:
        """Free candidate `candidate`'s controller (its run ended and its policy is stored)."""
        if self.ctrl_candidate == candidate:
            self.ctrl, self.ctrl_candidate = None, None

    # ---- stored policies ---------------------------------------------------------------------
    def preflight(self, plan: list[dict[str, Any]]) -> None:
        """Policy-zero must be in the store and pass its checksums when the plan needs it."""
        ctx = self.ctx
        if len(candidate_ends(plan)) > 1 and not ctx.participant.describe().get("simulated"):
            raise EngineError(
                f"the protocol trains {ctx.protocol.policy_zero.seeds} policy-zero candidates "
                "([policy_zero] seeds), parallel runs of one simulated Subject 0; a person at the "
                "rig trains one policy-zero: set seeds = 1 in the protocol"
            )
        needs = any(
            b["condition"] == "policy-zero" or b.get("init") == "policy-zero" for s in plan for b in s["blocks"]
        )
        if not needs:
            return
        self.load(self.policy_zero_id())

    def policy_zero_id(self) -> str:
        """The policy-zero this subject meets: the study's policy-zero, or, with `[policy_zero]
        seeds = K > 1`, the candidate the subject was assigned (recorded in the engine state as
        `policy_zero_candidate`), one of the K that Subject 0's session stored with the marked
        policy-zero (candidate 0)."""
        ctx = self.ctx
        store = ctx.store
        pz = store.policy_zero(ctx.study)
        if pz is None:
            raise EngineError(
                f"study {ctx.study!r} has no policy-zero yet: run Subject "
                f"{ctx.protocol.policy_zero.subject} (who trains it) before {ctx.subject}"
            )
        k = ctx.protocol.policy_zero.seeds
        if k == 1:
            return pz
        recorded = None if ctx.state is None else ctx.state.policy_zero_candidate
        c = int(recorded if recorded is not None else policy_zero_candidate(ctx.protocol, ctx.index, ctx.study_seed))
        row = store.get_policy(pz)
        meta = row.get("meta") or {}
        if meta.get("policy_zero_candidate") is None:
            raise EngineError(
                f"the protocol of study {ctx.study!r} has {k} policy-zero candidates ([policy_zero] "
                f"seeds), but its policy-zero ({row['subject']} v{row['version']}) is not one of a "
                "candidate run's policies; mark one of Subject 0's candidates as policy-zero, or "
                "run the study with seeds = 1"
            )
        found = [
            p["id"]
            for p in store.list_policies(row["subject"], study=ctx.study)
            if (p.get("meta") or {}).get("session_id") == meta.get("session_id")
            and (p.get("meta") or {}).get("policy_zero_candidate") == c
        ]
        if not found:
            raise EngineError(
                f"{ctx.subject} was assigned policy-zero candidate {c} of {k}, but Subject 0's "
                f"session did not store it; finish Subject {ctx.protocol.policy_zero.subject}'s "
                "session first"
            )
        return found[-1]

    def load(self, policy_id: str) -> NumpyPolicy:
        """The policy as a numpy callable, its file verified against the store's sha256 and its
        weights against their own checksum (a tampered file is refused)."""
        if policy_id in self._loaded:
            return self._loaded[policy_id]
        ctx = self.ctx
        data = ctx.store.load_policy_bytes(policy_id)  # PolicyChecksumError if tampered
        try:
            loaded = load_policy(data)
        except PolicyFileError as e:
            raise PolicyFileError(f"policy {policy_id} of study {ctx.study!r}: {e}") from e
        self.check_fits(policy_id, loaded.metadata)
        omega = loaded.metadata.get("omega_mm")
        if omega is not None and float(omega) != ctx.base_config.episode.omega_mm:
            raise EngineError(
                f"policy {policy_id} was trained with omega {omega} mm, this "
                f"protocol uses {ctx.base_config.episode.omega_mm} mm"
            )
        self._loaded[policy_id] = to_numpy_policy(loaded)
        return self._loaded[policy_id]

    def check_fits(self, policy_id: str, meta: dict[str, Any]) -> None:
        """A policy acts only through the task source it was trained with: the given task code,
        or the camera features of the same task detector (same VGG16 weights, same mode)."""
        ctx = self.ctx
        arch = meta.get("architecture", {})
        feature_dim = int(arch.get("feature_dim", 0) or 0)
        source = policy_task_source(meta)
        if source != ctx.task_source:
            raise EngineError(
                f"policy {policy_id} was trained with the {source} task source, but study "
                f"{ctx.study!r} uses the {ctx.task_source} one ([task] source in its protocol): "
                f"a policy that takes {'camera features' if source == TaskSource.CAMERA else 'the given direction'} "
                f"cannot act on {'camera features' if ctx.task_source == TaskSource.CAMERA else 'the given direction'}"
            )
        if ctx.task_source == TaskSource.GIVEN:
            if int(arch.get("obs_dim", -1)) != 7:
                raise EngineError(
                    f"policy {policy_id} takes {arch.get('obs_dim')} observations; the "
                    "engine gives 7 (positions + the given task code)"
                )
            return
        cam = self.camera.source
        assert cam is not None
        want = 6 + cam.feature_dim
        if int(arch.get("obs_dim", -1)) != want or feature_dim != cam.feature_dim:
            raise EngineError(
                f"policy {policy_id} takes {arch.get('obs_dim')} observations "
                f"({feature_dim} camera features); this study's detector gives {want}"
            )
        if not same_features(meta.get("task_detector"), cam.identity):
            raise EngineError(
                f"policy {policy_id} was trained on the features of the task detector on "
                f"{describe_identity(meta.get('task_detector'))}; this study's detector runs on "
                f"{describe_identity(cam.identity)}. Its task head would read other "
                "features: set $TAHSC_VGG16_WEIGHTS to the weights it was trained with"
            )

    def for_slot(self, slot: Slot) -> tuple[NumpyPolicy | None, str | None, ARProcess | None]:
        """(policy callable or None, stored policy id or None, AR-p noise or None)."""
        ctx = self.ctx
        if slot.condition == "none":
            return None, None, None
        if slot.train_block:
            ctrl = self.controller(block_candidate(self.block(slot)))
            return ctrl.policy, None, (ctrl.noise if slot.phase == Phase.TRAIN else None)
        if slot.condition == "policy-zero":
            pid = ctx.s.policy_zero_id or self.policy_zero_id()
            ctx.update(policy_zero_id=pid)
            return self.load(pid), pid, None
        own = ctx.s.own_policy_id
        if own is None:
            raise EngineError(f"{ctx.subject} has no policy of their own yet (training not done)")
        return self.load(own), own, None

    # ---- the training controller -------------------------------------------------------------
    def block(self, slot: Slot) -> dict[str, Any]:
        return self.ctx.s.plan[slot.stage_index]["blocks"][slot.block]

    def training_block(self, candidate: int | None) -> dict[str, Any]:
        """The plan's training block of candidate run `candidate` (None: the one training run)."""
        return next(b for s in self.ctx.s.plan for b in s["blocks"] if b["train"] and block_candidate(b) == candidate)

    def episode_config(self) -> EpisodeConfig:
        x = self.ctx.s.x_mm_s
        assert x is not None, "x is calibrated before any episode"
        return replace(self.ctx.base_config.episode, x_mm_s=float(x))

    def train_config(self, block: dict[str, Any]) -> TrainConfig:
        return replace(
            self.ctx.base_config, epochs=block["epochs"], test_every=block["test_every"], episode=self.episode_config()
        )

    def controller(self, candidate: int | None = None) -> RLController:
        """The RL-controller of the training stage (of policy-zero candidate `candidate`, for
        Subject 0 with `[policy_zero] seeds` > 1): from the checkpoint, or new (seeded)."""
        if self.ctrl is not None and self.ctrl_candidate == candidate:
            return self.ctrl
        self.ctrl = None
        ctx = self.ctx
        block = self.training_block(candidate)
        config = self.train_config(block)
        seed = (
            ctx.s.controller_seed
            if candidate is None
            else candidate_controller_seed(ctx.study_seed, ctx.index, candidate)
        )
        cam = self.camera.source
        if cam is not None:
            fd = cam.feature_dim
            ctrl = RLController(config, seed=seed, obs_dim=6 + fd, feature_dim=fd)
        else:
            ctrl = RLController(config, seed=seed)
        data = ctx.store.load_checkpoint(ctx.sid)
        ck = None if data is None else load_checkpoint_bytes(data, f"checkpoint of session {ctx.sid}")
        if ck is not None and ck.candidate != candidate:
            ck = None  # the checkpoint of an earlier candidate's run: this one starts anew
        if ck is not None:
            try:
                ctrl.agent.load_state_dict(ck.agent)
            except (RuntimeError, KeyError, ValueError) as e:
                raise CheckpointError(
                    f"the checkpoint of session {ctx.sid} ({ctx.subject}), written by tahsc "
                    f"{ck.code_version}, does not fit this code's RL-controller ({ctx.code_version}): "
                    f"{str(e).splitlines()[0]} The controller changed since the session started; "
                    "resume it with the code it was written with, or abort it and start over"
                ) from e
            ctrl.noise.set_state(ck.noise)
            set_global_rng_states(ck.numpy_rng, ck.python_rng)
        elif block["init"] == "policy-zero":
            pz = self.policy_zero_id()
            loaded = load_policy(ctx.store.load_policy_bytes(pz))
            self.check_fits(pz, loaded.metadata)
            try:
                ctrl.agent.actor.load_state_dict(loaded.actor.state_dict())
                ctrl.agent.actor_target.load_state_dict(loaded.actor.state_dict())
            except RuntimeError as e:
                raise EngineError(
                    f"cannot fine-tune policy-zero {pz}: its actor does not fit this protocol's networks ({e})"
                ) from e
            ctrl.agent.refresh_snapshot()
            ctx.update(policy_zero_id=pz)
            if cam is not None:
                self.camera.prepare_controller(ctrl, from_policy_zero=True)
        elif cam is not None:
            self.camera.prepare_controller(ctrl, from_policy_zero=False)
        self.ctrl, self.ctrl_candidate = ctrl, candidate
        return ctrl


__all__ = ["NumpyPolicy", "Policies"]
