"""The service layer's plan positions (docs/study.md, "One service layer"): the role is decided
in one place (`protocol.plan.role_of`), a subject's position comes from the store alone, and
the blocks' progress (`protocol.plan.block_progress`) drives the app's plan table and the
NASA-TLX the subject owes."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from protocol_kit import tiny_protocol

from tahsc.protocol.plan import ROLE_POLICY_ZERO, ROLE_SUBJECT, block_progress, plan_for, plan_slots, role_of
from tahsc.protocol.schema import parse_protocol
from tahsc.study.app_data import plan_table
from tahsc.study.services import Position, done_test_blocks, subject_position, tlx_due
from tahsc.subjects import Store

TINY = tiny_protocol(5)


def test_role_is_subject_zero_or_subject() -> None:
    protocol = parse_protocol(TINY)
    assert role_of(protocol, protocol.policy_zero.subject) == ROLE_POLICY_ZERO
    assert role_of(protocol, "S01") == role_of(protocol, "P7") == ROLE_SUBJECT
    zero = plan_for(protocol, "S00", 5)
    assert [s["stage"] for s in zero] == ["familiarization", "training"]  # Subject 0 only trains
    assert [s["stage"] for s in plan_for(protocol, "S01", 5)] == ["familiarization", "pre", "training", "post"]


def test_a_subject_without_a_session_is_at_the_start_of_the_engines_plan(tmp_path: Path) -> None:
    with Store.open(tmp_path) as store:
        store.add_study("tiny", TINY, 5)
        store.add_subject("tiny", "S01")
        pos = subject_position(store, "tiny", "S01")
        plan = plan_for(parse_protocol(TINY), "S01", 5)
        assert pos.plan == plan and pos.slots == plan_slots(plan)
        assert (pos.status, pos.done, pos.total, pos.session, pos.x_mm_s) == (
            "not started",
            0,
            len(plan_slots(plan)),
            None,
            None,
        )
        assert pos.next == pos.slots[0] and pos.role == ROLE_SUBJECT
        assert tlx_due(store, "tiny", "S01") == []
        table = plan_table(pos)
        assert table["state"].tolist() == ["current"] + ["to do"] * (len(table) - 1)


def test_block_progress_and_the_completed_test_blocks(tmp_path: Path) -> None:
    with Store.open(tmp_path) as store:
        store.add_study("tiny", TINY, 5)
        store.add_subject("tiny", "S01")
        start = subject_position(store, "tiny", "S01")
    plan = start.plan
    slots = plan_slots(plan)
    pre = [s for s in slots if s.stage == "pre"]
    first_pre_block = [s for s in pre if s.block == 0]
    cursor = first_pre_block[-1].index + 1  # the first pre block just done
    blocks = block_progress(plan, cursor)
    assert sum(b.slots for b in blocks) == len(slots)
    states = [(b.stage, b.block, b.state(cursor)) for b in blocks]
    assert states[:3] == [("familiarization", 0, "done"), ("pre", 0, "done"), ("pre", 1, "current")]
    assert all(state == "to do" for _, _, state in states[3:])
    done = [b for b in blocks if b.complete]
    assert [(b.stage, b.condition) for b in done][1:] == [("pre", first_pre_block[0].condition)]
    mid = first_pre_block[0].index + 1  # half-way through the block: not complete, current
    assert [b.state(mid) for b in block_progress(plan, mid)][1] == "current"

    def at(done: int) -> Position:
        return replace(start, done=done)

    assert done_test_blocks(at(cursor)) == [("pre", first_pre_block[0].condition)]
    assert done_test_blocks(at(mid)) == []
    assert done_test_blocks(at(len(slots))) == [
        (s, c) for s, c in dict.fromkeys((sl.stage, sl.condition) for sl in slots if sl.stage in ("pre", "post"))
    ]
