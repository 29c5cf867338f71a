"""The engine: the labelling API, crash-safe resume that reproduces an uninterrupted run exactly,
and what it refuses (a tampered policy, a second running session, a bad subject code)."""

from __future__ import annotations

import io
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from protocol_kit import KEY, crash, tiny_protocol

from tahsc.controller.policy_file import load_policy
from tahsc.protocol.engine import EngineError, SubjectEngine
from tahsc.protocol.plan import plan_slots
from tahsc.protocol.schema import parse_protocol
from tahsc.protocol.study import create_simulated_study, make_participant, run_simulated_study
from tahsc.subjects import PolicyChecksumError, SessionConflictError, Store
from tahsc.subjects.tables import episodes_table, samples_table

ROOT = Path(__file__).resolve().parents[1]
torch.set_num_threads(1)

TINY = tiny_protocol(3)


def new_study(tmp: Path, name: str, text: str = TINY, n_subjects: int = 1) -> Path:
    tmp.mkdir(parents=True, exist_ok=True)
    proto = tmp / f"{name}.toml"
    proto.write_text(text.replace('name = "tiny"', f'name = "{name}"', 1))
    data = tmp / name
    create_simulated_study(data, proto, n_subjects)
    return data


def engine_for(store: Store, study: str, code: str) -> SubjectEngine:
    row = store.get_study(study)
    return SubjectEngine(store, study, code, make_participant(parse_protocol(row["protocol_toml"]), row["seed"], code))


def completed(data: Path) -> dict[tuple, tuple[float, float]]:
    with Store.open(data) as store:
        e = episodes_table(store)
    e = e[e.outcome != "failed"]
    assert not e.duplicated(KEY).any()
    return {tuple(r[k] for k in KEY): (r.reward, r.duration_s, r.outcome) for _, r in e.iterrows()}


def test_interrupted_and_resumed_study_gives_the_same_episodes_as_an_uninterrupted_one(tmp_path: Path) -> None:
    ref = new_study(tmp_path, "tiny")
    run_simulated_study(ref)
    expected = completed(ref)

    data = new_study(tmp_path / "interrupted", "tiny")
    crash(data, "step", 500)  # S00, inside a training episode (checkpoints exist by then)
    with Store.open(data) as store:
        (s0,) = store.list_sessions("S00")
        assert s0["status"] == "running" and s0["engine_state"]["cursor"] > 2
    crash(data, "commit", 2)  # 1 more training episode, then dies before committing the next
    with Store.open(data) as store:
        pending = [s["engine_state"]["pending"] for s in store.list_sessions() if s["status"] == "running"]
        assert pending and pending[-1] is not None  # the checkpoint carries an uncommitted episode
    crash(data, "step", 1500)  # somewhere in S01's stages
    summary = run_simulated_study(data)
    assert summary[0].complete

    got = completed(data)
    assert got.keys() == expected.keys()
    for key in expected:  # exact equality: same returns, same durations
        assert got[key] == expected[key], key
    with Store.open(data) as store:
        assert len(store.list_policies()) == 2  # S00's (policy-zero) and S01's, no duplicate
        assert all(s["status"] == "finished" for s in store.list_sessions())


def test_labelling_api_failed_repeats_unsuccessful_labels_and_pause_resume(tmp_path: Path) -> None:
    text = (
        TINY.split("[[stages]]")[0] + '[[stages]]\nname = "training"\n  [[stages.blocks]]\n'
        '  condition = "own"\n  train = true\n  epochs = 1\n'
    )
    data = new_study(tmp_path, "label", text, n_subjects=0)
    store = Store.open(data)
    engine = engine_for(store, "label", "S00")
    with pytest.raises(EngineError, match="idle"):
        engine.next_episode()
    assert engine.start() == "ready"
    first = engine.position
    assert (first.stage, first.epoch, first.phase, first.episode) == ("familiarization", 1, "test", 0)

    r1 = engine.next_episode()
    assert engine.status == "awaiting_label" and engine.position == first
    shown = engine.snapshot()
    assert shown["awaiting"]["rig_outcome"] == r1.outcome and shown["done"] == 0 and shown["total"] == 4
    with pytest.raises(EngineError, match="awaiting_label"):
        engine.next_episode()
    with pytest.raises(ValueError, match="outcome must be one of"):
        engine.submit_label("great")
    rec = engine.submit_label("failed")
    assert rec.repeated and engine.position == first and engine.status == "ready"

    r2 = engine.next_episode()  # the repeat replays the simulated episode exactly
    assert (r2.episode_return, r2.steps) == (r1.episode_return, r1.steps)
    last_step_reward = float(r2.rew[-1])
    rec = engine.submit_label("unsuccessful")  # the operator overrides the simulator's verdict
    assert engine.position.index == 1
    stored = store.get_episode(rec.episode_id)
    assert stored["outcome"] == "unsuccessful"
    samples = samples_table(store, [rec.episode_id])
    assert samples.reward.iloc[-1] == pytest.approx(last_step_reward - 10.0)
    assert stored["reward"] == pytest.approx(float(samples.reward.sum()))

    r3 = engine.next_episode(should_stop=lambda: True)  # stop pressed: failed, committed, repeated
    assert engine.status == "ready" and r3.info.get("stopped") == "operator"
    assert engine.last_record.repeated and engine.position.index == 1
    engine.pause()
    assert store.get_session(engine.session_id)["status"] == "paused"

    again = engine_for(store, "label", "S00")
    assert again.start() == "ready" and again.position.index == 1
    assert again.run() == "finished"
    e = episodes_table(store)
    assert list(e.outcome) == ["failed", "unsuccessful", "failed", "successful", "successful", "successful"]
    pz = store.policy_zero("label")
    assert pz is not None and store.get_policy(pz)["subject"] == "S00"
    # trained on the training stage's (non-failed) train episodes
    assert sorted(store.get_policy(pz)["trained_on_episode_ids"]) == sorted(e.episode_id[e.stage == "training"])
    store.close()


@pytest.fixture(scope="module")
def after_subject_zero(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny study in which S00 has trained policy-zero and S01 has not started."""
    tmp = tmp_path_factory.mktemp("pz")
    data = new_study(tmp, "tiny")
    with Store.open(data) as store:
        assert engine_for(store, "tiny", "S00").run() == "finished"
    return data


def copy_of(data: Path, tmp: Path) -> Path:
    out = tmp / "copy"
    shutil.copytree(data, out)
    return out


def test_a_tampered_policy_is_refused_and_nothing_is_written(after_subject_zero: Path, tmp_path: Path) -> None:
    data = copy_of(after_subject_zero, tmp_path)
    with Store.open(data) as store:
        pz = store.policy_zero("tiny")
        path = data / store.get_policy(pz)["path"]
        original = path.read_bytes()
        tampered = bytearray(original)
        tampered[len(tampered) // 2] ^= 0xFF
        path.write_bytes(bytes(tampered))
        n_episodes = len(episodes_table(store))
        engine = engine_for(store, "tiny", "S01")
        with pytest.raises(PolicyChecksumError, match="does not match its record"):
            engine.start()
        assert store.list_sessions("S01") == [] and len(episodes_table(store)) == n_episodes
        path.write_bytes(original)  # restored: the same call now goes ahead
        assert engine_for(store, "tiny", "S01").start() == "ready"


def test_checkpoint_loads_with_weights_only_and_holds_the_stored_policy(after_subject_zero: Path) -> None:
    with Store.open(after_subject_zero) as store:
        (session,) = store.list_sessions("S00")
        payload = torch.load(io.BytesIO(store.load_checkpoint(session["id"])), weights_only=True)
        policy = load_policy(store.load_policy_bytes(store.policy_zero("tiny")))
    assert payload["format"] == "tahsc-engine-checkpoint/1"
    for k, v in policy.actor.state_dict().items():
        assert torch.equal(payload["agent"]["actor"][k], v)
    assert payload["agent"]["buffer"]["obs"].shape[0] > 0


def test_a_second_session_for_a_running_subject_is_refused(after_subject_zero: Path, tmp_path: Path) -> None:
    data = copy_of(after_subject_zero, tmp_path)
    store = Store.open(data)
    first = engine_for(store, "tiny", "S01")
    first.start()
    with pytest.raises(SessionConflictError, match="already has running session"):
        engine_for(store, "tiny", "S01").start()
    assert len(store.list_sessions("S01")) == 1
    first.pause()

    # a live process owns the session: refused; once that process is dead, it is reclaimed
    script = textwrap.dedent("""
        import sys, torch
        from tahsc.subjects import Store
        from tahsc.protocol.schema import parse_protocol
        from tahsc.protocol.study import make_participant
        from tahsc.protocol.engine import SubjectEngine
        store = Store.open(sys.argv[1]); row = store.get_study("tiny")
        e = SubjectEngine(store, "tiny", "S01", make_participant(parse_protocol(row["protocol_toml"]), row["seed"], "S01"))
        e.start(); print("started", flush=True); sys.stdin.readline()
    """)
    child = subprocess.Popen(
        [sys.executable, "-c", script, str(data)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    try:
        assert child.stdout.readline().strip() == "started"
        with pytest.raises(SessionConflictError, match="alive"):
            engine_for(store, "tiny", "S01").start()
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(30)
    again = engine_for(store, "tiny", "S01")
    assert again.start() == "ready" and again.session_id == first.session_id
    store.close()


@pytest.mark.parametrize("code", ["S 01", "../S01", "S01/x", "", "Jane Doe"])
def test_a_subject_code_with_path_characters_or_spaces_is_refused(after_subject_zero: Path, code: str) -> None:
    with Store.open(after_subject_zero) as store:
        before = (store.list_subjects(), len(store.list_sessions()))
        participant = make_participant(parse_protocol(TINY), 3, "S01")
        with pytest.raises(ValueError, match="no spaces, dots, slashes"):
            SubjectEngine(store, "tiny", code, participant)
        assert (store.list_subjects(), len(store.list_sessions())) == before


def test_plan_and_condition_order_are_recorded_in_the_session(after_subject_zero: Path, tmp_path: Path) -> None:
    data = copy_of(after_subject_zero, tmp_path)
    with Store.open(data) as store:
        e = engine_for(store, "tiny", "S01")
        e.start()
        s = store.get_session(e.session_id)
        state = s["engine_state"]
        assert s["condition_order"] == [
            b["condition"] for st in state["plan"] if st["stage"] in ("pre", "post") for b in st["blocks"]
        ]
        assert state["total_slots"] == len(plan_slots(state["plan"])) == 2 * (1 + 2 + 2 + 1 + 2)
        assert state["x_mm_s"] > 0 and (data / state["demos"]["path"]).exists()
        assert np.isfinite(state["x_mm_s"])
        e.abort("test over")


def test_fine_tuning_policy_zero_records_its_lineage(tmp_path: Path) -> None:
    text = TINY.split("[[stages]]")[0] + textwrap.dedent("""
        [[stages]]
        name = "training"
          [[stages.blocks]]
          condition = "own"
          train = true
          epochs = 1
          init = "policy-zero"
    """)
    data = new_study(tmp_path, "tune", text, n_subjects=1)
    run_simulated_study(data)
    with Store.open(data) as store:
        pz = store.policy_zero("tune")
        policies = {p["subject"]: p for p in store.list_policies()}
        assert policies["S00"]["parent_id"] is None  # Subject 0 always trains from scratch
        assert policies["S01"]["parent_id"] == pz and policies["S01"]["meta"]["init"] == "policy-zero"
        assert [p["id"] for p in store.policy_lineage(policies["S01"]["id"])] == [policies["S01"]["id"], pz]
