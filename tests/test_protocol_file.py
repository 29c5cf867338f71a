"""The protocol file: the shipped paper/quick protocols, every error naming file + field +
problem, counterbalancing, and the plan of episode slots."""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from tahsc.controller.training import TrainConfig
from tahsc.protocol.plan import (
    ROLE_POLICY_ZERO,
    ROLE_SUBJECT,
    condition_order,
    counterbalance_row,
    plan_slots,
    subject_plan,
    training_end,
    williams_rows,
)
from tahsc.protocol.schema import ProtocolError, load_protocol, parse_protocol, shipped_protocol

ROOT = Path(__file__).resolve().parents[1]
TAHSC = Path(sys.executable).with_name("tahsc")

GOOD = """
name = "t"
[familiarization]
epochs = 1
[[stages]]
name = "pre"
order = "counterbalanced"
  [[stages.blocks]]
  condition = "none"
  epochs = 2
  [[stages.blocks]]
  condition = "policy-zero"
  epochs = 2
[[stages]]
name = "training"
  [[stages.blocks]]
  condition = "own"
  train = true
  epochs = 4
  test_every = 2
[[stages]]
name = "post"
  [[stages.blocks]]
  condition = "own"
  epochs = 2
"""


def test_paper_protocol_is_the_papers_study() -> None:
    p = load_protocol(shipped_protocol("paper"))
    assert [s.name for s in p.stages] == ["pre", "training", "post"]
    pre, training, post = p.stages
    assert [b.condition for b in pre.blocks] == ["none", "policy-zero"]
    assert [b.condition for b in post.blocks] == ["none", "own"]  # same structure, own policy
    assert [b.epochs for b in pre.blocks] == [b.epochs for b in post.blocks]
    (train,) = training.blocks
    assert (train.train, train.epochs, train.test_every, train.init) == (True, 25, 5, "scratch")
    assert pre.order == post.order == "counterbalanced"
    assert p.familiarization.epochs >= 1 and p.familiarization.demos_per_direction >= 1
    # no hyperparameter is hard-coded: the controller's defaults pass through untouched
    assert p.train_config() == replace(TrainConfig(), calibration_episodes=p.familiarization.calibration_episodes)


def test_quick_protocol_has_the_papers_structure_with_fewer_epochs() -> None:
    paper, quick = load_protocol(shipped_protocol("paper")), load_protocol(shipped_protocol("quick"))
    shape = lambda p: [(s.name, s.order, [(b.condition, b.train) for b in s.blocks]) for s in p.stages]  # noqa: E731
    assert shape(quick) == shape(paper)
    slots = lambda p: len(plan_slots(subject_plan(p, ROLE_SUBJECT, 1, 0)))  # noqa: E731
    assert slots(quick) < slots(paper) / 2


def test_paper_plan_slots_for_a_subject_and_for_subject_zero() -> None:
    p = load_protocol(shipped_protocol("paper"))
    slots = plan_slots(subject_plan(p, ROLE_SUBJECT, 1, 0))
    fam = p.familiarization.epochs
    # familiarization, pre 5+5 epochs, training 25 train + 5 testing epochs, post 5+5
    assert len(slots) == 2 * (fam + 10 + 25 + 5 + 10)
    assert len({s.key for s in slots}) == len(slots)
    tests = sorted({s.epoch for s in slots if s.stage == "training" and s.phase == "test"})
    assert tests == [5, 10, 15, 20, 25]
    assert [s.direction for s in slots[:2]] == [1, -1]
    zero = subject_plan(p, ROLE_POLICY_ZERO, 0, 0)
    assert [s["stage"] for s in zero] == ["familiarization", "training"]
    assert training_end(zero) == len(plan_slots(zero)) - 1


def test_williams_rows_are_latin_squares_balanced_for_carry_over() -> None:
    for k in (2, 3, 4, 5):
        rows = williams_rows(k)
        assert all(sorted(r) == list(range(k)) for r in rows)
        for col in range(k):  # each condition equally often in each position
            counts = [sum(r[col] == c for r in rows) for c in range(k)]
            assert len(set(counts)) == 1
        pairs = [(r[i], r[i + 1]) for r in rows for i in range(k - 1)]
        counts = [pairs.count(pq) for pq in itertools.permutations(range(k), 2)]
        assert len(set(counts)) == 1, (k, counts)


def test_counterbalancing_alternates_across_subjects_and_is_consistent_within_one() -> None:
    p = parse_protocol(
        GOOD.replace('name = "post"', 'name = "post"\norder = "counterbalanced"').replace(
            'condition = "own"\n  epochs = 2',
            'condition = "own"\n  epochs = 2\n  [[stages.blocks]]\n  condition = "none"\n  epochs = 2',
        )
    )
    orders = [condition_order(subject_plan(p, ROLE_SUBJECT, i, seed=0)) for i in (1, 2, 3, 4)]
    assert orders[0] == orders[2] and orders[1] == orders[3] and orders[0] != orders[1]
    assert {o[0] for o in orders} == {"none", "policy-zero"}
    for o in orders:  # the subject who starts pre without assistance also starts post without
        assert (o[0] == "none") == (o[2] == "own")
    shifted = [condition_order(subject_plan(p, ROLE_SUBJECT, i, seed=1)) for i in (1, 2)]
    assert shifted == [orders[1], orders[0]]  # the seed picks the starting row
    assert counterbalance_row(3, 1, 0) != counterbalance_row(3, 2, 0)


BAD = [
    ("syntax", GOOD.replace('name = "t"', 'name = "t'), "invalid TOML"),
    (
        "unknown-field",
        GOOD.replace("epochs = 4", "epochs = 4\n  epoch = 3"),
        "stages[1].blocks[0].epoch: unknown field",
    ),
    ("unknown-top", "subjcts = 3\n" + GOOD, "quick.toml: subjcts: unknown field"),
    (
        "wrong-type",
        GOOD.replace("epochs = 4", 'epochs = "4"'),
        "stages[1].blocks[0].epochs: must be a valid integer, got str '4'",
    ),
    (
        "negative",
        GOOD.replace('condition = "own"\n  epochs = 2', 'condition = "own"\n  epochs = -1'),
        "stages[2].blocks[0].epochs: must be >= 1, got -1",
    ),
    ("zero", GOOD.replace("epochs = 4", "epochs = 0"), "stages[1].blocks[0].epochs: must be >= 1, got 0"),
    (
        "condition",
        GOOD.replace('"policy-zero"', '"assisted"'),
        "stages[0].blocks[1].condition: must be one of 'none', 'policy-zero' or 'own', got 'assisted'",
    ),
    ("stage", GOOD.replace('name = "post"', 'name = "after"'), "stages[2].name: must be one of"),
    (
        "own-in-pre",
        GOOD.replace('"policy-zero"', '"own"'),
        "stages[0].blocks[1].condition: 'own' before the training stage",
    ),
    (
        "train-in-pre",
        GOOD.replace('condition = "none"\n  epochs = 2', 'condition = "none"\n  epochs = 2\n  train = true'),
        "stages[0].blocks[0].train: only the training stage trains",
    ),
    (
        "order",
        GOOD.replace('name = "pre"', 'name = "post_tmp"')
        .replace('name = "post"', 'name = "pre"')
        .replace('name = "post_tmp"', 'name = "post"'),
        "stages: stages must run in the order",
    ),
    (
        "hyper-unknown",
        GOOD + "\n[hyperparameters.ddpg]\nbatch_sise = 32\n",
        "hyperparameters.ddpg.batch_sise: unknown field of DDPGConfig",
    ),
    (
        "hyper-type",
        GOOD + '\n[hyperparameters]\nar_order = "three"\n',
        "hyperparameters.ar_order: must be int, got str 'three'",
    ),
    ("hyper-owned", GOOD + "\n[hyperparameters]\nepochs = 3\n", "hyperparameters.epochs: set by the protocol"),
    ("trait", GOOD + "\n[simulation.sim]\nk_u = 3.0\n", "simulation.sim.k_u: is a simulated subject's trait"),
    (
        "subject-code",
        GOOD + '\n[policy_zero]\nsubject = "../S 00"\n',
        "policy_zero.subject: '../S 00' is not a subject code",
    ),
    ("no-training", GOOD.split('[[stages]]\nname = "training"')[0], "stages: a 'training' stage is required"),
]


@pytest.mark.parametrize("text,expected", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_malformed_protocols_are_refused_naming_file_field_and_problem(
    tmp_path: Path, text: str, expected: str
) -> None:
    path = tmp_path / "quick.toml"
    path.write_text(text)
    with pytest.raises(ProtocolError) as e:
        load_protocol(path)
    assert str(e.value).startswith("quick.toml: "), str(e.value)
    assert expected in str(e.value), str(e.value)


def test_good_protocol_loads(tmp_path: Path) -> None:
    path = tmp_path / "good.toml"
    path.write_text(GOOD + "\n[hyperparameters.ddpg]\nbatch_size = 32\nhidden = [64, 64]\n")
    p = load_protocol(path)
    assert p.train_config().ddpg.batch_size == 32
    assert p.train_config().ddpg.hidden == (64, 64)
    assert p.train_config().ddpg.gamma == TrainConfig().ddpg.gamma


def test_cli_refuses_a_bad_protocol_and_writes_nothing(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(GOOD.replace("epochs = 4", "epochs = 0"))
    data = tmp_path / "data"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run(
        [
            str(TAHSC),
            "study",
            "run",
            "--simulated",
            "--subjects",
            "1",
            "--data",
            str(data),
            "--protocol",
            str(bad),
            "--quiet",
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        timeout=120,
    )
    assert r.returncode == 2
    assert "bad.toml: stages[1].blocks[0].epochs: must be >= 1, got 0" in r.stderr
    assert not data.exists()
    r = subprocess.run(
        [str(TAHSC), "study", "run", "--subjects", "1", "--data", str(data)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        timeout=120,
    )
    assert r.returncode == 2 and "only simulated studies can run for now" in r.stderr
    assert not data.exists()
