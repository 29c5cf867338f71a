"""The engine's typed, versioned state: the dicts the engine wrote before it was typed (version 1,
tests/fixtures/engine_state_v1.json, from a real run of the tiny study) load into `EngineState`
and write back the same dict plus `state_version`; a session whose stored state is a version-1
dict resumes and ends with the episodes of an uninterrupted run; what cannot be read is refused
in words."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from protocol_kit import KEY, rig_micro_protocol

from tahsc.protocol.engine import EngineError, SubjectEngine
from tahsc.protocol.engine_state import (
    ENGINE_FORMAT,
    STATE_VERSION,
    CameraRecord,
    DemosRef,
    EngineState,
    EngineStateError,
    TaskExample,
)
from tahsc.protocol.schema import parse_protocol
from tahsc.protocol.study import create_simulated_study, make_participant
from tahsc.subjects import Store
from tahsc.subjects.tables import episodes_table

torch.set_num_threads(1)
FIXTURE = Path(__file__).parent / "fixtures" / "engine_state_v1.json"
V1 = {k: v for k, v in json.loads(FIXTURE.read_text()).items() if not k.startswith("_")}


@pytest.mark.parametrize("name", sorted(V1))
def test_a_version_1_state_loads_and_writes_back_the_same_dict(name: str) -> None:
    v1 = V1[name]
    assert "state_version" not in v1 and v1["engine"] == ENGINE_FORMAT
    state = EngineState.from_dict(v1)
    written = state.to_dict()
    assert written["state_version"] == STATE_VERSION == 2
    assert {k: v for k, v in written.items() if k != "state_version"} == v1
    assert EngineState.from_dict(json.loads(json.dumps(written))) == state  # through the store's JSON


def test_the_fixture_covers_every_kind_of_field() -> None:
    states = {name: EngineState.from_dict(d) for name, d in V1.items()}
    pending = states["given_policy_zero_pending"]
    assert pending.pending_commit == 3 and V1["given_policy_zero_pending"]["pending"] == {"commit": 3}
    assert isinstance(pending.demos, DemosRef) and pending.demos.n_per_direction == 3
    opened = states["given_policy_zero_opened"]
    assert opened.x_mm_s is None and opened.demos is None and opened.calibration_attempts is None
    assert opened.policy_zero_candidate is None and "policy_zero_candidate" not in opened.to_dict()
    done = states["given_subject_finished"]
    assert done.finished and done.cursor == done.total_slots == 16 and done.policy_zero_candidate == 0
    assert done.next is None and isinstance(done.x_mm_s, float)
    cam = states["camera_subject_finished"].camera
    assert isinstance(cam, CameraRecord) and cam.calibration is not None
    assert all(isinstance(e, TaskExample) and len(e.displacement_mm) == 3 for e in cam.task_examples)
    assert [e.source for e in cam.task_examples] == (
        ["calibration"] * len(cam.calibration) + ["familiarization"] * len(cam.examples)
    )
    assert states["given_subject_finished"].camera is None
    assert "camera" not in states["given_subject_finished"].to_dict()


def test_what_cannot_be_read_is_refused_in_words() -> None:
    v1 = V1["given_subject_finished"]
    with pytest.raises(
        EngineStateError,
        match=r"session 7 of S02 is of engine state version 3; this "
        r"code reads versions 1 and 2",
    ):
        EngineState.from_dict({**v1, "state_version": 3}, "session 7 of S02")
    with pytest.raises(EngineStateError, match="has no tahsc-engine/1 engine state"):
        EngineState.from_dict({**v1, "engine": "other/1"})
    broken = dict(v1)
    del broken["cursor"]
    with pytest.raises(EngineStateError, match=r"session 7: the engine state is damaged \(KeyError: 'cursor'\)"):
        EngineState.from_dict(broken, "session 7")
    with pytest.raises(EngineStateError, match="damaged"):
        EngineState.from_dict({**v1, "demos": {"path": "x.npz"}})


def test_a_stored_state_is_read_as_the_engine_wrote_it_or_none_for_another_session() -> None:
    """`read_stored`, what protocol/ reads a session row's state with: this engine's state (either
    version), None for a session it did not start (the store's empty state), a damaged one refused."""
    v1 = V1["given_subject_finished"]
    assert EngineState.read_stored(v1) == EngineState.from_dict(v1)
    assert EngineState.read_stored(EngineState.from_dict(v1).to_dict()) == EngineState.from_dict(v1)
    assert EngineState.read_stored({}) is None and EngineState.read_stored({"cursor": 4}) is None
    with pytest.raises(EngineStateError, match=r"session 3 of S01: the engine state is damaged"):
        EngineState.read_stored({**v1, "cursor": "x"}, "session 3 of S01")


def test_changes_make_new_states() -> None:
    s = EngineState.from_dict(V1["given_policy_zero_pending"])
    t = s.with_changes(cursor=s.cursor + 1, pending_commit=None)
    assert (s.cursor, s.pending_commit) == (2, 3) and (t.cursor, t.pending_commit) == (3, None)
    assert t.to_dict()["pending"] is None and t == replace(s, cursor=3, pending_commit=None)


def _study(tmp: Path, name: str) -> Path:
    tmp.mkdir(parents=True, exist_ok=True)
    proto = tmp / f"{name}.toml"
    proto.write_text(rig_micro_protocol(name, seed=5))
    data = tmp / name
    create_simulated_study(data, proto, 0)
    return data


def _engine(store: Store, study: str) -> SubjectEngine:
    row = store.get_study(study)
    return SubjectEngine(
        store, study, "S00", make_participant(parse_protocol(row["protocol_toml"]), row["seed"], "S00")
    )


def _episodes(store: Store) -> dict[tuple, tuple]:
    e = episodes_table(store)
    e = e[e.outcome != "failed"]
    return {tuple(r[k] for k in KEY): (r.reward, r.duration_s, r.outcome) for _, r in e.iterrows()}


def test_a_session_stored_in_version_1_resumes_exactly(tmp_path: Path) -> None:
    ref = _study(tmp_path / "ref", "micro")
    with Store.open(ref) as store:
        engine = _engine(store, "micro")
        assert engine.run() == "finished"
        assert isinstance(engine.state, EngineState) and engine.state.finished
        expected = _episodes(store)

    data = _study(tmp_path / "v1", "micro")
    with Store.open(data) as store:
        engine = _engine(store, "micro")
        engine.start()
        while engine.progress[0] < 3:  # familiarization's two episodes, the first training one
            engine.next_episode()
            if engine.status == "awaiting_label":
                engine.submit_label(engine.snapshot()["awaiting"]["rig_outcome"])
        (session,) = store.list_sessions("S00")
        stored = session["engine_state"]
        assert stored["state_version"] == 2 and stored["cursor"] == 3
        v1 = {k: v for k, v in stored.items() if k != "state_version"}  # as the old engine wrote it
        store.set_engine_state(session["id"], v1)
        engine.pause()
        again = _engine(store, "micro")
        assert again.start() == "ready" and again.state.cursor == 3
        assert again.run() == "finished"
        assert store.get_engine_state(session["id"])["state_version"] == 2
        assert _episodes(store) == expected


def test_a_newer_state_is_not_resumed(tmp_path: Path) -> None:
    data = _study(tmp_path, "newer")
    with Store.open(data) as store:
        engine = _engine(store, "newer")
        engine.start()
        (session,) = store.list_sessions("S00")
        store.set_engine_state(session["id"], {**session["engine_state"], "state_version": 9})
        engine.pause()
        with pytest.raises(
            EngineError,
            match=rf"session {session['id']} of S00 is of engine state "
            r"version 9; this code reads versions 1 and 2",
        ):
            _engine(store, "newer").start()
