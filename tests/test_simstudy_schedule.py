"""Algorithm 1's schedule in one place (controller.algorithm1): the simulation study's epochs
follow it, the study engine's plan slots agree with it, and the harness's settings write the
files' `config` as they always have (baseline_epochs among the training settings)."""

from __future__ import annotations

import typing
from dataclasses import replace

import pytest
from protocol_kit import tiny_protocol

from tahsc.controller.algorithm1 import DIRECTIONS, Phase, epoch_phases, schedule
from tahsc.controller.policy_file import PolicyFileError, policy_task_source
from tahsc.controller.training import TrainConfig
from tahsc.protocol.plan import ROLE_POLICY_ZERO, plan_slots, subject_plan
from tahsc.protocol.schema import TASK_SOURCES, Task, parse_protocol
from tahsc.simstudy.config import RunConfig
from tahsc.vocabulary import TaskSource


def test_testing_epochs_fall_after_every_test_every_th_training_epoch() -> None:
    assert schedule(5, 5) == [
        (1, Phase.TRAIN),
        (2, Phase.TRAIN),
        (3, Phase.TRAIN),
        (4, Phase.TRAIN),
        (5, Phase.TRAIN),
        (5, Phase.TEST),
    ]
    assert [e for e, p in schedule(25, 5) if p == Phase.TEST] == [5, 10, 15, 20, 25]
    assert [e for e, p in schedule(7, 3) if p == Phase.TEST] == [3, 6]
    assert schedule(3, 0) == [(1, Phase.TRAIN), (2, Phase.TRAIN), (3, Phase.TRAIN)]  # never tested
    assert schedule(2, 1, train=False) == [(1, Phase.TEST), (2, Phase.TEST)]
    assert epoch_phases(4, train=True, test_every=2) == (Phase.TRAIN, Phase.TEST)
    assert DIRECTIONS == (1, -1)


def test_the_engine_plan_follows_the_same_schedule() -> None:
    text = tiny_protocol(3).replace("epochs = 2\n  test_every = 2", "epochs = 5\n  test_every = 2")
    protocol = parse_protocol(text)
    plan = subject_plan(protocol, ROLE_POLICY_ZERO, 0, 3)
    slots = plan_slots(plan)
    for si, stage in enumerate(plan):
        for bi, block in enumerate(stage["blocks"]):
            got = [(s.epoch, s.phase, s.episode, s.direction) for s in slots if s.stage_index == si and s.block == bi]
            want = [
                (e, p.value, k, d)
                for e, p in schedule(block["epochs"], block["test_every"], train=block["train"])
                for k, d in enumerate(DIRECTIONS)
            ]
            assert got == want, (stage["stage"], bi)
    assert any(s.phase == "test" and s.train_block for s in slots)  # the training block's tests


def test_the_run_config_writes_the_files_config_as_before() -> None:
    train = replace(TrainConfig(), epochs=7)
    d = RunConfig(train, baseline_epochs=3).to_dict()
    # summary.json's `config` and a seed policy's hyperparameters: these keys in this order
    assert list(d)[:9] == [
        "epochs",
        "test_every",
        "ar_order",
        "ar_alpha",
        "max_repeats",
        "calibration_episodes",
        "baseline_epochs",
        "task_source",
        "task_dim",
    ]
    assert d["baseline_epochs"] == 3 and d["epochs"] == 7
    assert {k: v for k, v in d.items() if k != "baseline_epochs"} == train.to_dict()
    assert "baseline_epochs" not in TrainConfig().to_dict()  # the controller's settings do not carry it


def test_one_task_source_detection() -> None:
    assert policy_task_source({"architecture": {"task_source": "camera", "feature_dim": 512}}) == TaskSource.CAMERA
    assert policy_task_source({"architecture": {"task_source": "given"}}) == TaskSource.GIVEN
    # files written before the task source was recorded: camera features mean the camera
    assert policy_task_source({"architecture": {"feature_dim": 512}}) == TaskSource.CAMERA
    assert policy_task_source({"architecture": {"feature_dim": 0}}) == TaskSource.GIVEN
    assert policy_task_source({}) == TaskSource.GIVEN
    with pytest.raises(PolicyFileError, match="architecture.task_source must be one of given, camera, got 'webcam'"):
        policy_task_source({"architecture": {"task_source": "webcam"}})


def test_the_protocol_takes_the_vocabulary_s_task_sources() -> None:
    assert TASK_SOURCES == ("given", "camera") == tuple(TaskSource)
    assert typing.get_args(Task.model_fields["source"].annotation) == TASK_SOURCES
