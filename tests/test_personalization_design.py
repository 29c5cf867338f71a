"""The personalization design (docs/protocol.md): the post-test's Latin square over none /
policy-zero / own, recorded per subject; K policy-zero candidates trained by Subject 0 as
parallel runs, assigned per subject, recorded and loaded; the primary contrast's validation; the
population spread; and crash-resume staying exact with K > 1."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import pandas as pd
import pytest
import torch
from protocol_kit import KEY, PERSONALIZATION_STAGES, crash, protocol_toml

from tahsc.controller.policy_file import load_policy
from tahsc.protocol.engine import EngineError, SubjectEngine
from tahsc.protocol.plan import (
    ROLE_POLICY_ZERO,
    ROLE_SUBJECT,
    candidate_ends,
    condition_order,
    counterbalance_row_index,
    plan_slots,
    policy_zero_candidate,
    practice_episodes,
    subject_plan,
    williams_rows,
)
from tahsc.protocol.schema import ProtocolError, load_protocol, parse_protocol, shipped_protocol
from tahsc.protocol.study import (
    create_simulated_study,
    make_participant,
    plan_file,
    run_simulated_study,
    with_spread,
)
from tahsc.subjects import Store
from tahsc.subjects.tables import episodes_table, samples_table

torch.set_num_threads(1)


def tinyp(seed: int = 2, k: int = 3, spread: float | None = None) -> str:
    """The personalization design in miniature: no pre-test, one training epoch, a post-test of
    all three conditions (counterbalanced), K = `k` candidates, small networks, short demos."""
    return protocol_toml(
        "tinyp",
        seed,
        stages=PERSONALIZATION_STAGES,
        demos_per_direction=2,
        calibration_episodes=1,
        policy_zero_seeds=k,
        spread=spread,
        primary="post:own vs post:policy-zero",
        small_networks=True,
    )


def make_study(tmp: Path, text: str, n_subjects: int, **kwargs) -> Path:
    tmp.mkdir(parents=True, exist_ok=True)
    proto = tmp / "tinyp.toml"
    proto.write_text(text)
    data = tmp / "data"
    create_simulated_study(data, proto, n_subjects, **kwargs)
    return data


def completed(data: Path) -> dict[tuple, tuple]:
    with Store.open(data) as store:
        e = episodes_table(store)
    e = e[e.outcome != "failed"]
    assert not e.duplicated(KEY).any()
    return {tuple(r[k] for k in KEY): (r.reward, r.duration_s, r.outcome, r.policy_id != "") for _, r in e.iterrows()}


# ---- the Latin square -------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_three_conditions_get_a_full_latin_square_every_three_subjects(seed: int) -> None:
    p = load_protocol(shipped_protocol("personalization"))
    (post,) = [s for s in p.stages if s.name == "post"]
    assert sorted(b.condition for b in post.blocks) == ["none", "own", "policy-zero"]
    orders = [condition_order(subject_plan(p, ROLE_SUBJECT, i, seed)) for i in range(1, 13)]
    for start in range(0, 12, 3):  # S01-S03, S04-S06, ...: each condition once in each position
        square = orders[start : start + 3]
        for position in range(3):
            assert sorted(o[position] for o in square) == ["none", "own", "policy-zero"], (seed, start)
    six = orders[:6]  # S01-S06: the whole Williams design, every ordered pair equally often
    pairs = [(o[i], o[i + 1]) for o in six for i in range(2)]
    assert {pairs.count(pq) for pq in itertools.permutations(["none", "own", "policy-zero"], 2)} == {2}
    assert orders[6:12] == six  # then it repeats
    rows = [counterbalance_row_index(3, i, seed) for i in range(1, 7)]
    assert sorted(rows) == list(range(6))
    assert all(list(o) == [post.blocks[j].condition for j in williams_rows(3)[r]] for o, r in zip(six, rows))


def test_two_blocks_keep_their_old_rotation() -> None:
    # even numbers of blocks: the seed still shifts the start row by one (paper.toml, quick.toml)
    assert [counterbalance_row_index(2, i, 0) for i in (1, 2, 3)] == [0, 1, 0]
    assert [counterbalance_row_index(2, i, 1) for i in (1, 2, 3)] == [1, 0, 1]
    assert [counterbalance_row_index(4, i, 1) for i in (1, 2, 3, 4)] == [1, 2, 3, 0]


# ---- the protocol's fields ----------------------------------------------------------------------
def test_the_shipped_personalization_protocols_design() -> None:
    for name in ("personalization", "personalization-quick"):
        p = load_protocol(shipped_protocol(name))
        assert [s.name for s in p.stages] == ["training", "post"]  # no pre-test: see docs
        assert p.analysis.primary == "post:own vs post:policy-zero"
        assert p.policy_zero.seeds > 1
        zero = subject_plan(p, ROLE_POLICY_ZERO, 0, p.seed)
        one = subject_plan(p, ROLE_SUBJECT, 1, p.seed)
        train = lambda plan: [b for s in plan for b in s["blocks"] if b["train"]]  # noqa: E731
        # every candidate run has the subject's own training budget
        assert all({k: v for k, v in b.items() if k != "candidate"} == train(one)[0] for b in train(zero))
        assert len(train(zero)) == p.policy_zero.seeds
    paper = load_protocol(shipped_protocol("paper"))
    assert paper.policy_zero.seeds == 1 and paper.analysis.primary is None


def test_the_primary_contrast_must_be_a_planned_one_naming_the_valid_ones() -> None:
    bad = tinyp().replace('"post:own vs post:policy-zero"', '"post:own vs post:policy zero"')
    with pytest.raises(ProtocolError) as e:
        parse_protocol(bad, "mine.toml")
    msg = str(e.value)
    assert msg.startswith(
        "mine.toml: analysis.primary: 'post:own vs post:policy zero' is not a planned contrast; use one of: "
    )
    assert "'post:own vs post:policy-zero'" in msg and "'post:own vs post:none'" in msg
    with pytest.raises(ProtocolError, match="analysis.primary: must be a valid string"):
        parse_protocol(tinyp().replace('"post:own vs post:policy-zero"', "3"), "mine.toml")
    assert parse_protocol(tinyp()).analysis.primary == "post:own vs post:policy-zero"
    paper = shipped_protocol("paper").read_text()
    assert parse_protocol(paper + '\n[analysis]\nprimary = "post:own vs pre:policy-zero"\n')
    with pytest.raises(ProtocolError) as e:  # a planned contrast, but not in this design
        parse_protocol(paper + '\n[analysis]\nprimary = "post:own vs post:policy-zero"\n', "p.toml")
    assert str(e.value) == (
        "p.toml: analysis.primary: this protocol's test stages never run "
        "post:policy-zero, so 'post:own vs post:policy-zero' cannot be tested; "
        "add that block or name another contrast"
    )


@pytest.mark.parametrize(
    "field,value,expected",
    [
        ("seeds", "0", "policy_zero.seeds: must be >= 1, got 0"),
        ("seeds", "2.5", "policy_zero.seeds: must be a valid integer, got float 2.5"),
        ("spread", "-0.5", "simulation.spread: must be >= 0.0, got -0.5"),
        ("spread", '"wide"', "simulation.spread: must be a valid number, got str 'wide'"),
    ],
)
def test_bad_seeds_and_spread_are_refused_naming_the_field(field: str, value: str, expected: str) -> None:
    text = tinyp(spread=1.0).replace(f"{field} = {3 if field == 'seeds' else 1.0}", f"{field} = {value}")
    with pytest.raises(ProtocolError) as e:
        parse_protocol(text, "mine.toml")
    assert str(e.value) == f"mine.toml: {expected}"


def test_with_spread_writes_the_spread_into_the_stored_protocol() -> None:
    for text in (tinyp(), tinyp(spread=2.0), tinyp().replace("[simulation]\nduration_scale = 0.5\n", "")):
        out = with_spread(text, 0.0, "t.toml")
        assert parse_protocol(out).simulation.spread == 0.0
        assert parse_protocol(out).model_dump(exclude={"simulation"}) == parse_protocol(text).model_dump(
            exclude={"simulation"}
        )
    with pytest.raises(ValueError, match="--spread must be a number >= 0"):
        with_spread(tinyp(), -1.0)


def test_candidate_assignment_is_random_balanced_and_one_candidate_for_k_1() -> None:
    p3, p1 = parse_protocol(tinyp(k=3)), parse_protocol(tinyp(k=1))
    got = [policy_zero_candidate(p3, i, 0) for i in range(1, 301)]
    assert got == [policy_zero_candidate(p3, i, 0) for i in range(1, 301)]  # seeded
    blocks = [tuple(got[j : j + 3]) for j in range(0, 300, 3)]
    assert all(sorted(b) == [0, 1, 2] for b in blocks)  # every 3 subjects meet every candidate
    # in a random order per block: all six orders occur, none more than chance allows (100 blocks)
    counts = {b: blocks.count(b) for b in set(blocks)}
    assert len(counts) == 6 and max(counts.values()) <= 30
    assert got != [policy_zero_candidate(p3, i, 1) for i in range(1, 301)]  # the study seed
    assert {policy_zero_candidate(p1, i, 0) for i in range(1, 50)} == {0}


def test_each_candidate_run_starts_from_the_practice_state_before_training() -> None:
    p = parse_protocol(tinyp(k=3))
    zero, one = subject_plan(p, ROLE_POLICY_ZERO, 0, 2), subject_plan(p, ROLE_SUBJECT, 1, 2)
    zslots = plan_slots(zero)
    firsts = [
        min(
            s.index
            for s in zslots
            if s.stage == "training" and zero[s.stage_index]["blocks"][s.block]["candidate"] == c
        )
        for c in range(3)
    ]
    first_own = min(s.index for s in plan_slots(one) if s.stage == "training")
    assert [practice_episodes(zero, i) for i in firsts] == [first_own] * 3 == [2] * 3
    assert list(candidate_ends(zero)) == [0, 1, 2]
    paper = load_protocol(shipped_protocol("paper"))  # K = 1: practice = episodes done
    plan = subject_plan(paper, ROLE_POLICY_ZERO, 0, 0)
    assert "candidate" not in json.dumps(plan)
    assert [practice_episodes(plan, i) for i in range(len(plan_slots(plan)))] == list(range(len(plan_slots(plan))))


# ---- a whole study with K candidates ----------------------------------------------------------
@pytest.fixture(scope="module")
def k3_study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    data = make_study(tmp_path_factory.mktemp("k3"), tinyp(seed=2, k=3, spread=0.0), 4)
    summary = run_simulated_study(data)
    assert summary[0].complete
    return data


def test_subject_zero_trains_k_candidates_each_stored_with_its_lineage(k3_study: Path) -> None:
    with Store.open(k3_study) as store:
        pols = store.list_policies("S00", study="tinyp")
        eps = episodes_table(store, "tinyp")
        (s0,) = store.list_sessions("S00", study="tinyp")
        pz = store.policy_zero("tinyp")
        first_k_u = {}
        for p in pols:
            meta = p["meta"]
            c = meta["policy_zero_candidate"]
            assert meta["policy_zero_candidates"] == 3 and meta["session_id"] == s0["id"]
            trained = eps[eps.episode_id.isin(p["trained_on_episode_ids"])]
            # each candidate learnt from its own run's training episodes only, all of them
            assert set(trained.block) == {c} and set(trained.phase) == {"train"}
            mine = eps[
                (eps.subject == "S00")
                & (eps.stage == "training")
                & (eps.block == c)
                & (eps.phase == "train")
                & (eps.outcome != "failed")
            ]
            assert sorted(p["trained_on_episode_ids"]) == sorted(mine.episode_id)
            assert store.policy_lineage(p["id"])[-1]["id"] == p["id"]  # from scratch: no parent
            first = int(mine.episode_id.min())
            first_k_u[c] = store.get_episode(first)["info"]["k_u"]
        assert sorted(p["meta"]["policy_zero_candidate"] for p in pols) == [0, 1, 2]
        assert len({p["sha256"] for p in pols}) == 3  # three different runs
        assert len({p["meta"]["seed"] for p in pols}) == 3  # three controller seeds
        assert pz == next(p["id"] for p in pols if p["meta"]["policy_zero_candidate"] == 0)
        assert s0["engine_state"]["own_policy_id"] == pz
        # every candidate run starts at the same practice state, and so does S01's own training
        # (spread 0: S01 is Subject 0's twin, same vigour)
        s1_first = int(eps[(eps.subject == "S01") & (eps.stage == "training")].episode_id.min())
        assert len(set(first_k_u.values())) == 1
        assert store.get_episode(s1_first)["info"]["k_u"] == first_k_u[0]


def test_each_subject_meets_the_candidate_assigned_to_them_recorded_everywhere(k3_study: Path) -> None:
    plan = json.loads(plan_file(k3_study, "tinyp").read_text())
    assert plan["policy_zero_seeds"] == 3 and plan["spread"] == 0.0
    protocol = parse_protocol(tinyp(seed=2, k=3, spread=0.0))
    with Store.open(k3_study) as store:
        by_candidate = {p["meta"]["policy_zero_candidate"]: p["id"] for p in store.list_policies("S00", study="tinyp")}
        eps = episodes_table(store, "tinyp")
        seen = set()
        for code, index in (("S01", 1), ("S02", 2), ("S03", 3), ("S04", 4)):
            c = policy_zero_candidate(protocol, index, 2)
            seen.add(c)
            assigned = plan["assignments"][code]
            assert assigned["policy_zero_candidate"] == c
            (session,) = store.list_sessions(code, study="tinyp")
            state = session["engine_state"]
            assert state["policy_zero_candidate"] == c and state["policy_zero_id"] == by_candidate[c]
            # the exported episodes name the candidate: policy_id of the policy-zero block
            mine = eps[(eps.subject == code) & (eps.condition == "policy-zero")]
            assert set(mine.policy_id) == {by_candidate[c]}
            # the Latin-square row: recorded in the plan file, the engine state and the session,
            # and visible in the export as the post-test's block order
            row = counterbalance_row_index(3, index, 2)
            assert assigned["counterbalance_rows"] == {"post": row} == state["counterbalance_rows"]
            order = [["none", "policy-zero", "own"][j] for j in williams_rows(3)[row]]
            assert session["condition_order"] == order == assigned["post_order"]
            post = eps[(eps.subject == code) & (eps.stage == "post")]
            assert [post[post.block == b].condition.iloc[0] for b in range(3)] == order
        assert seen == {0, 1, 2}  # S01-S03 meet the three candidates


def test_spread_zero_makes_every_subject_subject_zeros_twin(k3_study: Path) -> None:
    with Store.open(k3_study) as store:
        traits = {s["subject"]: s["engine_state"]["participant"]["traits"] for s in store.list_sessions(study="tinyp")}
    strip = lambda t: {k: v for k, v in t.items() if k != "index"}  # noqa: E731
    assert all(strip(t) == strip(traits["S00"]) for t in traits.values())


def test_a_study_keeps_its_spread_and_a_resume_with_other_traits_is_refused(k3_study: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="created with spread 0, not 1; a study keeps its population"):
        run_simulated_study(k3_study, spread=1.0)
    data = make_study(tmp_path, tinyp(seed=2, k=1, spread=0.0), 1)
    with Store.open(data) as store:
        protocol = parse_protocol(store.get_study("tinyp")["protocol_toml"])
        engine = SubjectEngine(store, "tinyp", "S01", make_participant(protocol, 2, "S01"))
        row = store.get_study("tinyp")
        SubjectEngine(store, "tinyp", "S00", make_participant(protocol, 2, "S00")).run()
        engine.start()
        engine.next_episode()
        engine.submit_label("successful")
        engine.pause()
        wider = parse_protocol(with_spread(row["protocol_toml"], 1.0))
        other = SubjectEngine(store, "tinyp", "S01", make_participant(wider, 2, "S01"))
        other.protocol_text = row["protocol_toml"]
        with pytest.raises(EngineError, match="started with other simulated traits"):
            other.start()
        assert store.list_sessions("S01", study="tinyp")[0]["status"] == "paused"


def test_k_greater_than_one_is_refused_for_a_person_at_the_rig(tmp_path: Path) -> None:
    data = make_study(tmp_path, tinyp(k=2), 0)

    class Person:
        rig_name = "real"

        def describe(self) -> dict:
            return {"simulated": False, "kind": "real"}

    with Store.open(data) as store:
        engine = SubjectEngine(store, "tinyp", "S00", Person())  # type: ignore[arg-type]
        with pytest.raises(EngineError, match="parallel runs of one simulated Subject 0"):
            engine.start()
        assert store.list_sessions("S00", study="tinyp") == []  # nothing written


def test_population_from_without_fitted_subjects_is_refused_and_writes_nothing(tmp_path: Path) -> None:
    proto = tmp_path / "tinyp.toml"
    proto.write_text(tinyp())
    with pytest.raises((ValueError, FileNotFoundError, RuntimeError)) as e:
        create_simulated_study(tmp_path / "data", proto, 1, population_from=tmp_path / "nowhere")
    assert "nowhere" in str(e.value) or "subject fit" in str(e.value)
    assert not plan_file(tmp_path / "data", "tinyp").exists()


# ---- crash safety with K candidates -------------------------------------------------------------
def test_a_killed_study_with_three_candidates_resumes_to_the_same_episodes(k3_study: Path, tmp_path: Path) -> None:
    expected = completed(k3_study)
    with Store.open(k3_study) as store:
        eps = episodes_table(store, "tinyp")
        steps = samples_table(store).groupby("episode_id").size()
    s0 = eps[eps.subject == "S00"].sort_values("episode_id").reset_index(drop=True)
    n = s0.episode_id.map(steps)
    before = dict(zip(s0.episode_id, n.cumsum() - n))  # control steps before each of S00's episodes

    def run(c, phase):
        return list(
            s0[
                (s0.stage == "training")
                & (s0.block == c)  # noqa: E731
                & (s0.phase == phase)
            ].episode_id
        )

    data = make_study(tmp_path, tinyp(seed=2, k=3, spread=0.0), 4)
    # 1. inside candidate 0's testing epoch, after its run's checkpoints
    crash(data, "step", before[run(0, "test")[0]] + 5)
    # 2. after candidate 1's first training checkpoint, before that episode's commit
    crash(data, "commit", 1)
    with Store.open(data) as store:
        (s0s,) = store.list_sessions("S00")
        assert s0s["engine_state"]["pending"] is not None
    # 3. inside candidate 2's first training episode, before its first checkpoint: the stored
    #    checkpoint is candidate 1's, which candidate 2 must not continue from (the process
    #    starts at candidate 1's second training episode: the first was recovered)
    crash(data, "step", before[run(2, "train")[0]] - before[run(1, "train")[1]] + 5)
    with Store.open(data) as store:
        (s0s,) = store.list_sessions("S00")
        assert sorted(s0s["engine_state"]["policy_zero_candidates"]) == ["0", "1"]
    # 4. on into the subjects' training
    crash(data, "commit", 4)
    summary = run_simulated_study(data)
    assert summary[0].complete
    got = completed(data)
    assert got.keys() == expected.keys()
    for key in expected:  # exact: same returns and durations
        assert got[key] == expected[key], key
    with Store.open(k3_study) as a, Store.open(data) as b:

        def pols(s: Store) -> list[tuple]:  # weights and metadata (but the git commit: others commit)
            out = []
            for p in s.list_policies():
                loaded = load_policy(s.load_policy_bytes(p["id"]))
                meta = {k: v for k, v in loaded.metadata.items() if k != "code_version"}
                out.append(
                    (
                        p["subject"],
                        p["meta"].get("policy_zero_candidate") or 0,
                        json.dumps(meta, sort_keys=True),
                        [t.numpy().tobytes() for t in loaded.actor.state_dict().values()],
                    )
                )
            return sorted(out, key=lambda r: r[:2])

        assert pols(a) == pols(b)  # the same policies, bit for bit, and no duplicate

        def used(s):
            return sorted(
                episodes_table(s, "tinyp")
                .query("condition == 'policy-zero'")  # noqa: E731
                .merge(
                    pd.DataFrame(
                        [(p["id"], p["subject"], p["version"]) for p in s.list_policies()],
                        columns=["policy_id", "owner", "version"],
                    )
                )[["subject", "owner", "version"]]
                .drop_duplicates()
                .itertuples(index=False)
            )

        assert used(a) == used(b)  # every subject met the same candidate


def test_fine_tuning_starts_from_the_subjects_own_candidate(tmp_path: Path) -> None:
    # init = "policy-zero" with K = 2: each subject fine-tunes the candidate they were assigned
    # (seed 6 gives S01 candidate 1 and S02 candidate 0), and the lineage says so
    text = tinyp(seed=6, k=2).replace("  test_every = 1\n", '  test_every = 1\n  init = "policy-zero"\n')
    data = make_study(tmp_path, text, 2)
    assert run_simulated_study(data)[0].complete
    protocol = parse_protocol(text)
    with Store.open(data) as store:
        candidates = {p["meta"]["policy_zero_candidate"]: p["id"] for p in store.list_policies("S00", study="tinyp")}
        parents = []
        for code, index in (("S01", 1), ("S02", 2)):
            (own,) = store.list_policies(code, study="tinyp")
            c = policy_zero_candidate(protocol, index, 6)
            assert [p["id"] for p in store.policy_lineage(own["id"])] == [own["id"], candidates[c]]
            parents.append(c)
        assert sorted(parents) == [0, 1]
