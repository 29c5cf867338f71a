"""A subject's plan: the protocol's stages with their blocks in the order this subject meets them
(counterbalanced by subject index), and the flat list of episode slots the engine walks through.

The plan is stored in the session's engine state, so a resumed session follows the plan it
started with, and the slots are recomputed from it (never from the protocol file).
"""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from tahsc.controller.algorithm1 import DIRECTIONS, schedule
from tahsc.protocol.schema import Protocol
from tahsc.protocol.seeds import derive_seed

ROLE_POLICY_ZERO = "policy-zero"
"""Subject 0: familiarization and the training stage; their policy becomes policy-zero."""
ROLE_SUBJECT = "subject"
"""Every other subject: all four stages."""
TEST_STAGES = ("pre", "post")
"""The stages whose blocks test (and whose blocks a NASA-TLX follows)."""


def role_of(protocol: Protocol, code: str) -> str:
    """The subject's role in a study of `protocol`: ROLE_POLICY_ZERO for Subject 0 (the
    protocol's `[policy_zero] subject`), ROLE_SUBJECT for everyone else. The one place the role
    is decided (the engine, the study set-up, the app and the command line ask here)."""
    return ROLE_POLICY_ZERO if code == protocol.policy_zero.subject else ROLE_SUBJECT


@dataclass(frozen=True)
class Slot:
    """One episode of the plan (what the episodes table calls stage/block/epoch/phase/episode)."""

    index: int
    """Position in the session's list of slots (0-based)."""
    stage_index: int
    stage: str
    block: int
    """Block index within the stage, in run order (0-based)."""
    condition: str
    epoch: int
    """1-based within the block."""
    phase: str
    """`train` (exploration + learning) or `test`."""
    episode: int
    """0 (direction +1, initial point -> goal) or 1 (direction -1, back)."""
    train_block: bool
    """The block trains (its `test` slots are the testing epochs of Algorithm 1)."""

    @property
    def direction(self) -> int:
        return 1 if self.episode == 0 else -1

    @property
    def key(self) -> tuple[str, int, int, str, int]:
        return (self.stage, self.block, self.epoch, self.phase, self.episode)

    def describe(self) -> dict[str, Any]:
        return {**asdict(self), "direction": self.direction}


def williams_rows(k: int) -> list[list[int]]:
    """A Williams design: rows of a Latin square balanced for first-order carry-over (each
    condition follows each other equally often). k rows for even k, 2k for odd k (k = 2: the
    alternation [0, 1], [1, 0])."""
    if k <= 1:
        return [[0] * k]
    first = [0]
    lo, hi = 1, k - 1
    while len(first) < k:
        first.append(lo)
        lo += 1
        if len(first) < k:
            first.append(hi)
            hi -= 1
    rows = [[(c + r) % k for c in first] for r in range(k)]
    if k % 2:
        rows += [row[::-1] for row in rows]
    return rows


def subject_index(code: str) -> int:
    """The number in a generated code (`S00` -> 0, `S07` -> 7); other codes hash to a stable
    positive number, so counterbalancing still rotates."""
    m = re.fullmatch(r"S(\d+)", code)
    if m:
        return int(m.group(1))
    return 1 + sum((i + 1) * ord(c) for i, c in enumerate(code)) % 997


def counterbalance_row_index(n_blocks: int, index: int, seed: int) -> int:
    """Which row of `williams_rows(n_blocks)` subject `index` (>= 1) takes: consecutive subjects
    take consecutive rows, starting at a row the study seed picks. For an even number of blocks
    the start is `seed mod rows`. For an odd number the design's 2k rows are two Latin squares
    (rows 0..k-1 and their reverses k..2k-1) and the seed picks which one S01 starts, so S01-S0k,
    S0(k+1)-S(2k), ... each run through a full Latin square (every condition once in every
    position) and every 2k subjects through the whole design."""
    k = n_blocks
    rows = len(williams_rows(k))
    start = seed % rows if k % 2 == 0 else (seed % 2) * k
    return (max(index, 1) - 1 + start) % rows


def counterbalance_row(n_blocks: int, index: int, seed: int) -> list[int]:
    """The block order of subject `index` (>= 1) in a counterbalanced stage: row
    `counterbalance_row_index(n_blocks, index, seed)` of `williams_rows(n_blocks)`."""
    return williams_rows(n_blocks)[counterbalance_row_index(n_blocks, index, seed)]


def counterbalance_rows(protocol: Protocol, role: str, index: int, seed: int) -> dict[str, int]:
    """The Williams row each counterbalanced test stage gives this subject, by stage name (what
    the plan file and the session's engine state record); empty for Subject 0."""
    if role != ROLE_SUBJECT:
        return {}
    return {
        s.name: counterbalance_row_index(len(s.blocks), index, seed)
        for s in protocol.stages
        if s.order == "counterbalanced"
    }


def policy_zero_candidate(protocol: Protocol, index: int, seed: int) -> int:
    """Which of Subject 0's `[policy_zero] seeds` candidates subject `index` (>= 1) meets as
    policy-zero: random and balanced. Subjects come in blocks of K (S01..S0K, then the next K,
    ...); each block meets every candidate once, in an order drawn from the study seed and the
    block (a random permutation). So no candidate serves more than ceil(N / K) of N subjects, and
    the candidates' run-to-run spread is spread over the subjects as evenly as it can be (0 when
    K = 1)."""
    k = protocol.policy_zero.seeds
    if k == 1:
        return 0
    i = max(int(index), 1) - 1
    rng = np.random.default_rng(derive_seed(seed, i // k, "policy-zero-candidate"))
    return int(rng.permutation(k)[i % k])


def subject_plan(protocol: Protocol, role: str, index: int, seed: int) -> list[dict[str, Any]]:
    """The stages (with blocks in run order) this subject goes through, as JSON-ready dicts."""
    fam = protocol.familiarization
    plan: list[dict[str, Any]] = [
        {
            "stage": "familiarization",
            "blocks": []
            if fam.epochs == 0
            else [
                {
                    "condition": "none",
                    "epochs": fam.epochs,
                    "train": False,
                    "test_every": 0,
                    "init": "scratch",
                    "protocol_block": 0,
                }
            ],
        }
    ]
    for stage in protocol.stages:
        if role == ROLE_POLICY_ZERO and stage.name != "training":
            continue
        order = list(range(len(stage.blocks)))
        if stage.order == "counterbalanced" and role == ROLE_SUBJECT:
            order = counterbalance_row(len(stage.blocks), index, seed)
        blocks = []
        for j in order:
            b = stage.blocks[j]
            if role == ROLE_POLICY_ZERO and not b.train:
                continue  # Subject 0's training stage: the training blocks only
            blocks.append(
                {
                    "condition": b.condition,
                    "epochs": b.epochs,
                    "train": b.train,
                    "test_every": b.test_every,
                    "init": "scratch" if role == ROLE_POLICY_ZERO else b.init,
                    "protocol_block": j,
                }
            )
        k = protocol.policy_zero.seeds
        if role == ROLE_POLICY_ZERO and k > 1:  # K runs of the training blocks, one per candidate
            blocks = [dict(b, candidate=c) for c in range(k) for b in blocks]
        plan.append({"stage": stage.name, "blocks": blocks})
    return plan


def plan_for(protocol: Protocol, code: str, seed: int) -> list[dict[str, Any]]:
    """The plan a new session of subject `code` follows in a study of `protocol` with study seed
    `seed`: `subject_plan` with the subject's role and index (what the engine opens a session
    with; a running session follows the plan stored in its state instead)."""
    return subject_plan(protocol, role_of(protocol, code), subject_index(code), seed)


@dataclass(frozen=True)
class BlockProgress:
    """One block of a subject's plan and how far the subject is through it."""

    stage_index: int
    stage: str
    block: int
    """Block index within the stage, in run order (0-based)."""
    condition: str
    epochs: int
    train: bool
    slots: int
    """Episode slots in the block."""
    done: int
    """Of them, done."""
    first_slot: int | None
    """The index of the block's first slot (None: a block without slots)."""

    @property
    def complete(self) -> bool:
        return self.slots > 0 and self.done == self.slots

    def state(self, cursor: int) -> str:
        """ "done", "current" (begun, or next when the cursor is at its first slot) or "to do"."""
        if self.done == self.slots:
            return "done"
        return "current" if (self.done or self.first_slot == cursor) else "to do"


def block_progress(plan: list[dict[str, Any]], cursor: int) -> list[BlockProgress]:
    """Every block of `plan`, in run order, with the slots done when the next slot to fill is
    `cursor` (the session's position)."""
    slots = plan_slots(plan)
    out = []
    for si, stage in enumerate(plan):
        for bi, b in enumerate(stage["blocks"]):
            idx = [s.index for s in slots if s.stage_index == si and s.block == bi]
            out.append(
                BlockProgress(
                    si,
                    stage["stage"],
                    bi,
                    b["condition"],
                    int(b["epochs"]),
                    bool(b["train"]),
                    len(idx),
                    sum(1 for i in idx if i < cursor),
                    idx[0] if idx else None,
                )
            )
    return out


def block_candidate(block: dict[str, Any]) -> int | None:
    """The policy-zero candidate a block of Subject 0's plan trains (None: not a candidate run,
    i.e. `[policy_zero] seeds = 1` or another subject's block)."""
    c = block.get("candidate")
    return None if c is None else int(c)


def candidate_ends(plan: list[dict[str, Any]]) -> dict[int, int]:
    """For Subject 0's plan with K > 1 candidates: the index of each candidate's last slot (its
    policy is stored after it)."""
    out: dict[int, int] = {}
    slots = plan_slots(plan)
    for s in slots:
        c = block_candidate(plan[s.stage_index]["blocks"][s.block])
        if c is not None:
            out[c] = s.index
    return out


def practice_episodes(plan: list[dict[str, Any]], slot_index: int) -> int:
    """How many episodes the subject has practised before slot `slot_index`, for the simulated
    practice effect: the slots before it, less those of other policy-zero candidates. Each of
    Subject 0's K candidate runs starts from the state after the blocks before training, as if
    it were the only one (they are parallel runs of the same person, not one after another); with
    K = 1 this is the slot index itself."""
    slots = plan_slots(plan)
    own = (
        block_candidate(plan[slots[slot_index].stage_index]["blocks"][slots[slot_index].block])
        if slot_index < len(slots)
        else None
    )
    n = 0
    for s in slots[:slot_index]:
        c = block_candidate(plan[s.stage_index]["blocks"][s.block])
        if c is None or c == own:
            n += 1
    return n


def condition_order(plan: list[dict[str, Any]]) -> list[str]:
    """The conditions of the test stages' blocks in the order the subject meets them (what the
    session records as its counterbalanced `condition_order`)."""
    return [b["condition"] for s in plan if s["stage"] in TEST_STAGES for b in s["blocks"]]


def plan_slots(plan: list[dict[str, Any]]) -> list[Slot]:
    """Every episode of the plan, in run order: each block's epochs as Algorithm 1 schedules them
    (`controller.algorithm1.schedule`: a training block's epoch e is a training epoch, then a
    testing epoch when `test_every` divides e), one episode per direction."""
    slots: list[Slot] = []
    for si, stage in enumerate(plan):
        for bi, b in enumerate(stage["blocks"]):
            for epoch, phase in schedule(b["epochs"], b["test_every"], train=bool(b["train"])):
                for episode in range(len(DIRECTIONS)):
                    slots.append(
                        Slot(
                            len(slots),
                            si,
                            stage["stage"],
                            bi,
                            b["condition"],
                            epoch,
                            phase.value,
                            episode,
                            bool(b["train"]),
                        )
                    )
    return slots


def training_end(plan: list[dict[str, Any]]) -> int | None:
    """Index of the last slot of the stage that trains (the own policy is stored after it)."""
    slots = plan_slots(plan)
    stages = {s.stage_index for s in slots if s.train_block}
    if not stages:
        return None
    last = max(stages)
    return max(s.index for s in slots if s.stage_index == last)
