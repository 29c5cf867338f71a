"""`tahsc sim train` end to end on a tiny run, and the camera task source's training."""

import json
import subprocess
import sys
import warnings
from dataclasses import replace

import pandas as pd
import pytest
import torch

import tahsc.simstudy.training as simtraining
from tahsc.controller.policy_file import load_policy
from tahsc.controller.task_detector import TaskDetector
from tahsc.controller.training import TrainConfig
from tahsc.simstudy.config import RunConfig
from tahsc.simstudy.reproduction import SimSetup, make_sim_rig
from tahsc.simstudy.training import train_run


def test_sim_train_writes_every_output(tmp_path):
    out = tmp_path / "run"
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "tahsc.study.cli",
            "sim",
            "train",
            "--seeds",
            "1",
            "--epochs",
            "5",
            "--out",
            str(out),
            "--processes",
            "1",
            "--quiet",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert p.returncode == 0, p.stderr
    curves = pd.read_csv(out / "curves.csv")
    assert list(curves.columns) == [
        "seed",
        "epoch",
        "phase",
        "reward",
        "time_s",
        "mean_speed",
        "mean_force",
        "timeouts",
    ]
    assert len(curves[curves.phase == "train"]) == 5 and list(curves[curves.phase == "test"].epoch) == [5]
    assert (curves.reward < 0).all() and (curves.time_s > 1.0).all()
    summary = json.loads((out / "summary.json").read_text())
    assert 2.0 < summary["unassisted_epoch_time_s"] < 8.0 and summary["x_mm_s"] > 50
    assert (out / "learning_curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    pol = load_policy(out / "policies" / "seed-0.pt")
    assert pol.metadata["x_mm_s"] == pytest.approx(summary["x_mm_s"])
    assert pol.metadata["hyperparameters"]["epochs"] == 5


def test_sim_train_refuses_bad_arguments(tmp_path):
    p = subprocess.run(
        [sys.executable, "-m", "tahsc.study.cli", "sim", "train", "--seeds", "0", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
    )
    assert p.returncode == 2 and "at least 1" in p.stderr
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "tahsc.study.cli",
            "sim",
            "train",
            "--demos",
            str(tmp_path / "nope.npz"),
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
    )
    assert p.returncode == 2 and "does not exist" in p.stderr


def test_camera_task_head_is_trained_by_ddpg_and_the_base_stays_frozen(tmp_path):
    torch.set_num_threads(1)
    config = RunConfig(
        replace(TrainConfig(), epochs=2, task_source="camera", calibration_episodes=2), baseline_epochs=1
    )
    rig = make_sim_rig(SimSetup(camera=True), seed=0)
    captured = {}
    original = simtraining.RLController.__init__

    def spy(self, *a, **k):  # keep the initial head weights to compare against
        original(self, *a, **k)
        captured["head0"] = self.agent.actor.task_input.head.dense.weight.detach().clone()
        captured["critic_head0"] = self.agent.critic.task_input.head.dense.weight.detach().clone()

    simtraining.RLController.__init__ = spy
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            run = train_run(rig, config, 0, frame_dir=tmp_path / "frames")
        summary, ctrl = run.summary, run.ctrl
    finally:
        simtraining.RLController.__init__ = original
    actor_head = ctrl.agent.actor.task_input.head.dense.weight
    critic_head = ctrl.agent.critic.task_input.head.dense.weight
    assert not torch.equal(actor_head, captured["head0"]), "the actor's task head did not learn"
    assert not torch.equal(critic_head, captured["critic_head0"]), "the critic's task head did not learn"
    # the frozen VGG16 base is exactly what a fresh detector with the same seed starts from
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fresh = TaskDetector(seed=0)
    used = run.camera_task.detector
    for (k, a), (_, b) in zip(used.base.state_dict().items(), fresh.base.state_dict().items()):
        assert torch.equal(a, b), f"frozen base weight {k} changed"
    assert not any(p.requires_grad for p in used.base.parameters())
    # the critic's loss trains the head (its optimizer holds it); the actor uses a copy of it
    head_opt = {id(p) for g in ctrl.agent.head_opt.param_groups for p in g["params"]}
    assert id(critic_head) in head_opt
    torch.testing.assert_close(actor_head, critic_head)
    frames = sorted((tmp_path / "frames").glob("*.png"))
    assert len(frames) == summary["task_frames"] >= 8  # calibration + baseline + training + testing episodes
    assert len(summary["task_detector_kernels"]) == 13  # the kernel of each convolution, for provenance
    assert ctrl.agent.obs_dim == 6 + 512
