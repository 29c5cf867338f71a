"""Storing the policy a session trained: after the training stage, the subject's own policy
(policy-zero, for Subject 0), or, for Subject 0 with `[policy_zero] seeds` = K > 1, each
candidate's policy as its run ends, with its lineage (the parent it was fine-tuned from, the
episodes it learnt from). Each step is idempotent, so a resume redoes it safely
(docs/protocol.md)."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from tahsc.controller.algorithm1 import Phase
from tahsc.controller.policy_file import policy_bytes
from tahsc.protocol.camera import EngineCamera
from tahsc.protocol.context import EngineError, SessionContext
from tahsc.protocol.plan import ROLE_POLICY_ZERO, block_candidate, candidate_ends, training_end
from tahsc.protocol.policies import Policies
from tahsc.subjects.tables import episodes_table
from tahsc.vocabulary import Outcome, TaskSource


class PolicyStorer:
    """Stores the policies a session's training stage produced, when their run is over."""

    def __init__(self, ctx: SessionContext, camera: EngineCamera, policies: Policies) -> None:
        self.ctx = ctx
        self.camera = camera
        self.policies = policies

    def candidates(self) -> int:
        """How many policy-zero candidates this session's plan trains (1: the one policy-zero)."""
        return max(1, len(candidate_ends(self.ctx.s.plan)))

    def store_due(self) -> None:
        """Store what the cursor has passed: each candidate run's policy, then the own policy
        after the training stage."""
        ctx = self.ctx
        plan = ctx.s.plan
        end = training_end(plan)
        cursor = ctx.s.cursor
        stored = ctx.s.policy_zero_candidates or {}
        for c, last in sorted(candidate_ends(plan).items()):
            if cursor > last and str(c) not in stored:
                self.store_candidate(c)
                stored = ctx.s.policy_zero_candidates or {}
        if end is not None and cursor > end and ctx.s.own_policy_id is None:
            self.store_own_policy()

    def store_candidate(self, candidate: int) -> None:
        """Subject 0 with K > 1 candidates: store candidate `candidate`'s policy when its run
        ends (candidate 0 becomes the study's policy-zero), and free its controller."""
        ctx = self.ctx
        pid = self.store_policy(candidate)
        if candidate == 0 and ctx.store.policy_zero(ctx.study) != pid:
            ctx.store.mark_policy_zero(pid)
        stored = dict(ctx.s.policy_zero_candidates or {}, **{str(candidate): pid})
        ctx.state = replace(ctx.s, policy_zero_candidates=stored)
        ctx.store.set_engine_state(ctx.sid, ctx.s.to_dict())
        self.policies.drop_controller(candidate)

    def store_own_policy(self) -> None:
        ctx = self.ctx
        if self.candidates() > 1:  # Subject 0's candidates are stored; candidate 0 is policy-zero
            pid = (ctx.s.policy_zero_candidates or {})["0"]
        else:
            pid = self.store_policy(None)
        if ctx.role == ROLE_POLICY_ZERO and ctx.store.policy_zero(ctx.study) != pid:
            ctx.store.mark_policy_zero(pid)
        ctx.state = replace(ctx.s, own_policy_id=pid)
        ctx.store.set_engine_state(ctx.sid, ctx.s.to_dict())

    def store_policy(self, candidate: int | None) -> str:
        """Store the policy the training stage (or candidate run `candidate`) trained, with its
        lineage: the parent it was fine-tuned from, the episodes it learnt from. Idempotent: the
        policy this session already stored for it is returned (a resume redoes this safely)."""
        ctx = self.ctx
        store = ctx.store
        existing = [
            p
            for p in store.list_policies(ctx.subject, study=ctx.study)
            if (p.get("meta") or {}).get("session_id") == ctx.session_id
            and (p.get("meta") or {}).get("policy_zero_candidate") == candidate
        ]
        if existing:
            return existing[0]["id"]
        ctrl = self.policies.controller(candidate)
        block = self.policies.training_block(candidate)
        config = self.policies.train_config(block)
        session = store.get_session(ctx.sid)
        eps = episodes_table(store, ctx.study)
        eps = eps[
            (eps.subject == ctx.subject)
            & (eps.session == session["number"])
            & (eps.stage == "training")
            & (eps.phase == Phase.TRAIN.value)
            & (eps.outcome != Outcome.FAILED)
        ]
        if candidate is not None:
            stage = next(s for s in ctx.s.plan if s["stage"] == "training")
            blocks = [i for i, b in enumerate(stage["blocks"]) if block_candidate(b) == candidate]
            eps = eps[eps.block.isin(blocks)]
        trained_on = [int(i) for i in eps.episode_id]
        if trained_on and ctrl.agent.buffer.size == 0:
            raise EngineError(
                f"session {ctx.session_id} of {ctx.subject}: the checkpoint of the training run "
                f"{'' if candidate is None else f'of policy-zero candidate {candidate} '}is missing, "
                "so its policy cannot be stored; restore the checkpoints directory from a backup"
            )
        parent = ctx.s.policy_zero_id if block["init"] == "policy-zero" else None
        camera = self.camera.on
        assert ctx.s.x_mm_s is not None, "x is calibrated before training"
        meta: dict[str, Any] = {
            "omega_mm": config.episode.omega_mm,
            "f_max_n": config.episode.f_max_n,
            "x_mm_s": float(ctx.s.x_mm_s),
            "hyperparameters": config.to_dict(),
            "architecture": (
                {"task_source": TaskSource.CAMERA.value, "task_dim": config.task_dim}
                if camera
                else {"task_source": TaskSource.GIVEN.value, "task_dim": 1}
            ),
            **(self.camera.policy_metadata() if camera else {}),
            "seed": ctrl.seed,
            "trained_on": ctx.participant.rig_name,
            "study": ctx.study,
            "subject": ctx.subject,
            "session_id": ctx.session_id,
            "init": block["init"],
            "updates": ctrl.agent.updates,
            **(
                {}
                if candidate is None
                else {"policy_zero_candidate": candidate, "policy_zero_candidates": self.candidates()}
            ),
        }
        data = policy_bytes(ctrl.agent.actor, meta)
        return store.add_policy(
            ctx.subject, data, meta, parent_id=parent, trained_on_episode_ids=trained_on, study=ctx.study
        )


__all__ = ["PolicyStorer"]
