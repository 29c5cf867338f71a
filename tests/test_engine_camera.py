"""The study engine with the camera task source (`[task] source = "camera"`): the task code comes
from each episode's first camera frame through the frozen VGG16 and the dense task head, for
Subject 0 and for a subject who is assisted by policy-zero; the stored policy says so and is
refused by a study whose detector differs; a killed camera session resumes bit-identically."""

from __future__ import annotations

import io
import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from protocol_kit import KEY, crash, tiny_protocol

from tahsc.controller.policy_file import load_policy, policy_bytes
from tahsc.controller.task_detector import RandomFeaturesWarning, TaskDetector
from tahsc.controller.task_head import feature_statistics
from tahsc.controller.training import RLController, TrainConfig
from tahsc.protocol.camera import EngineCamera
from tahsc.protocol.engine import EngineError, SubjectEngine
from tahsc.protocol.schema import ProtocolError, parse_protocol
from tahsc.protocol.study import create_simulated_study, make_participant, run_simulated_study
from tahsc.rig.camera import load_task_image
from tahsc.subjects import Store
from tahsc.subjects.tables import episodes_table, samples_table

torch.set_num_threads(1)

CAMERA = (
    '[task]\nsource = "camera"\n[hyperparameters]\ntask_head_prefit_steps = 300\n'
    "[hyperparameters.ddpg]\nhidden = [64, 64]\nbatch_size = 32\nbuffer_size = 5000\n"
)
"""The tiny protocol with the camera task source; a short prefit of the task head, small networks
and a small replay buffer (518-wide observations: the default 200 000 would take 0.8 GB)."""


def camera_protocol(seed: int = 3) -> str:
    return tiny_protocol(seed).replace("[simulation]", CAMERA + "[simulation]", 1)


def new_study(tmp: Path, name: str, n_subjects: int, text: str | None = None) -> Path:
    tmp.mkdir(parents=True, exist_ok=True)
    proto = tmp / f"{name}.toml"
    proto.write_text((text or camera_protocol()).replace('name = "tiny"', f'name = "{name}"', 1))
    data = tmp / name
    create_simulated_study(data, proto, n_subjects)
    return data


_DETECTOR: list[TaskDetector] = []


def detector() -> TaskDetector:
    """A detector of our own (not the engine's), on the random weights of seed 0."""
    if not _DETECTOR:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RandomFeaturesWarning)
            _DETECTOR.append(TaskDetector(seed=0, num_threads=None))
    return _DETECTOR[0]


def episodes(data: Path):
    with Store.open(data) as store:
        e = episodes_table(store)
        e["frame"] = [store.get_episode(int(i))["first_frame_path"] for i in e.episode_id]
    assert list(e.task_image) == list(e.frame)  # the tidy table's column for the analysis
    return e


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Subject 0 (trains policy-zero through the camera) and S01 (pre-training tests with
    policy-zero, their own training, post-training tests with their own policy)."""
    data = new_study(tmp_path_factory.mktemp("camera"), "cam", n_subjects=1)
    (summary,) = run_simulated_study(data)
    assert summary.complete
    return data


# ---- the protocol field ----------------------------------------------------------------------
def test_the_task_source_field_is_validated_and_given_stays_the_default() -> None:
    assert parse_protocol(tiny_protocol(1)).task.source == "given"
    assert parse_protocol(tiny_protocol(1)).train_config().task_source == "given"
    p = parse_protocol(camera_protocol())
    assert (p.task.source, p.task.detector_seed, p.train_config().task_source) == ("camera", 0, "camera")
    bad = tiny_protocol(1).replace("[simulation]", '[task]\nsource = "webcam"\n[simulation]')
    with pytest.raises(ProtocolError) as e:
        parse_protocol(bad, "cam.toml")
    assert str(e.value) == "cam.toml: task.source: must be one of 'given' or 'camera', got 'webcam'"
    # the task source is the [task] table's, not a hyperparameter override the engine would ignore
    over = tiny_protocol(1).replace("[simulation]", '[hyperparameters]\ntask_source = "camera"\n[simulation]')
    with pytest.raises(ProtocolError, match=r"cam.toml: hyperparameters.task_source: set by the protocol itself"):
        parse_protocol(over, "cam.toml")
    # the feature statistics need two unassisted first frames before training
    few = camera_protocol().replace("epochs = 1\ndemos_per_direction", "epochs = 0\ndemos_per_direction", 1)
    few = few.replace("calibration_episodes = 2", "calibration_episodes = 1")
    with pytest.raises(
        ProtocolError,
        match=r"cam.toml: familiarization: the camera task source .* needs at least 2, this protocol has 1",
    ):
        parse_protocol(few, "cam.toml")


# ---- a camera study on the simulator -----------------------------------------------------------
def test_every_episode_stores_its_task_image_and_the_session_its_detector(study: Path) -> None:
    e = episodes(study)
    assert set(e.subject) == {"S00", "S01"} and len(e) > 20
    assert e.frame.notna().all()
    for d in (1, -1):  # the synthetic scene shows where the ball is: the two directions differ
        img = load_task_image(study / e[e.direction == d].frame.iloc[0])
        assert img.shape == (480, 640, 3) and img.dtype == np.uint8
    first = [load_task_image(study / f) for f in e.frame.iloc[:2]]
    assert not np.array_equal(first[0], first[1])
    with Store.open(study) as store:
        for s in store.list_sessions():
            cam = s["engine_state"]["camera"]
            assert {k: v for k, v in cam["detector"].items() if k != "kernels"} == {
                "mode": "first",
                "feature_dim": 512,
                "input_px": 160,
                "weights": {"source": "random", "seed": 0},
            }
            assert len(cam["detector"]["kernels"]) == 13
            # the statistics' and the auxiliary loss' episodes: 2 calibration + 2 familiarization
            assert [x["source"] for x in cam["calibration"] + cam["examples"]] == ["calibration"] * 2 + [
                "familiarization"
            ] * 2
            assert all((study / x["image"]).exists() for x in cam["calibration"] + cam["examples"])


def test_the_stored_policy_says_camera_and_carries_the_statistics_of_the_unassisted_frames(study: Path) -> None:
    with Store.open(study) as store:
        pz = store.policy_zero("cam")
        raw = store.load_policy_bytes(pz)
        (s0,) = store.list_sessions("S00")
        cam = s0["engine_state"]["camera"]
    payload = torch.load(io.BytesIO(raw), weights_only=True)  # tensors and strings only
    meta = json.loads(payload["metadata"])
    arch = meta["architecture"]
    assert (arch["task_source"], arch["obs_dim"], arch["feature_dim"], arch["task_dim"]) == ("camera", 518, 512, 1)
    assert meta["task_detector"]["weights"] == {"source": "random", "seed": 0}
    from tahsc.controller.vgg16 import VGG16Base

    assert meta["task_detector"]["kernels"] == VGG16Base("auto").layer_plan(160)  # provenance
    assert meta["feature_statistics"]["frames"] == 4 and meta["random_vgg_weights"] is True
    loaded = load_policy(raw)  # checksum verified
    # the standardisation in the policy file = the statistics of S00's calibration and
    # familiarization first frames, recomputed here from the stored task images
    det = detector()
    feats = np.array(
        [det.features(load_task_image(study / x["image"])) for x in cam["calibration"] + cam["examples"]],
        dtype=np.float64,
    )
    mean, std = feature_statistics(feats, "per-feature")
    ti = loaded.actor.task_input
    np.testing.assert_allclose(ti.feat_mean.numpy(), mean, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ti.feat_std.numpy(), std, rtol=1e-5, atol=1e-5)

    # the head was prefit (it starts at zero) and tells the directions apart on the
    # familiarization frames it was fitted on (the user went +1, then -1)
    def code(f):
        return float(
            ti.head(
                (
                    torch.from_numpy(det.features(load_task_image(study / f)))  # noqa: E731
                    - ti.feat_mean
                )
                / ti.feat_std
            ).detach()
        )

    fam = [code(x["image"]) for x in cam["examples"]]
    assert fam[0] > 0.5 and fam[1] < -0.5, fam


def test_policy_zero_assists_the_next_subject_through_the_camera_features(study: Path) -> None:
    """The force S01 felt in a policy-zero episode is policy-zero's action on that episode's own
    task image features (step 1: the observation is the positions of sample 0 + the features)."""
    e = episodes(study)
    with Store.open(study) as store:
        pz = store.policy_zero("cam")
        loaded = load_policy(store.load_policy_bytes(pz))
        own = [p for p in store.list_policies("S01")]
        rows = e[(e.subject == "S01") & (e.condition == "policy-zero") & (e.outcome != "failed")]
        assert len(rows) == 2 and set(rows.policy_id) == {pz}
        det = detector()
        for _, r in rows.iterrows():
            samples = samples_table(store, [int(r.episode_id)]).sort_values("step")
            feats = det.features(load_task_image(study / r.frame)).astype(np.float64)
            omega = 320.0
            p_m = samples[["manip_x_mm", "manip_y_mm", "manip_z_mm"]].to_numpy()[0]
            p_h = samples[["haptic_x_mm", "haptic_y_mm", "haptic_z_mm"]].to_numpy()[0]
            force = samples[["force_x_n", "force_y_n", "force_z_n"]].to_numpy()[1]
            act = loaded.snapshot()(np.concatenate([p_m / omega, p_h / omega, feats]))
            np.testing.assert_allclose(force, act, atol=2e-4)
            assert np.linalg.norm(force) > 1e-3  # the policy pushes: not a zero force
    assert len(own) == 1 and json.loads(json.dumps(own[0]["meta"]))["architecture"]["task_source"] == "camera"
    assert own[0]["parent_id"] is None  # trained from scratch (init = "scratch")


# ---- what is refused ---------------------------------------------------------------------------
def _policy_of(task_source: str, detector_seed: int = 0) -> bytes:
    config = TrainConfig()
    if task_source == "camera":
        ctrl = RLController(config, 0, obs_dim=518, feature_dim=512)
        meta = {
            "architecture": {"task_source": "camera", "task_dim": 1},
            "task_detector": {
                "mode": "first",
                "feature_dim": 512,
                "input_px": 160,
                "weights": {"source": "random", "seed": detector_seed},
            },
        }
    else:
        ctrl = RLController(config, 0)
        meta = {"architecture": {"task_source": "given", "task_dim": 1}}
    return policy_bytes(ctrl.agent.actor, {"omega_mm": 320.0, **meta})


@pytest.mark.parametrize(
    "study_source, policy, message",
    [
        ("camera", ("given", 0), r"trained with the given task source, but study 'refuse' uses the camera one"),
        ("given", ("camera", 0), r"trained with the camera task source, but study 'refuse' uses the given one"),
        (
            "camera",
            ("camera", 7),
            r"trained on the features of the task detector on random VGG16 weights "
            r"\(seed 7\).*this study's detector runs on random VGG16 weights \(seed 0\)",
        ),
    ],
)
def test_a_policy_zero_of_another_task_source_or_detector_is_refused_before_anything_is_written(
    tmp_path: Path, study_source: str, policy: tuple[str, int], message: str
) -> None:
    text = camera_protocol() if study_source == "camera" else tiny_protocol(3)
    data = new_study(tmp_path, "refuse", n_subjects=1, text=text)
    with Store.open(data) as store:
        pid = store.add_policy("S00", _policy_of(*policy), {"note": "imported"}, study="refuse")
        store.mark_policy_zero(pid)
        row = store.get_study("refuse")
        engine = SubjectEngine(
            store, "refuse", "S01", make_participant(parse_protocol(row["protocol_toml"]), row["seed"], "S01")
        )
        with pytest.raises(EngineError, match=message):
            engine.start()
        assert store.list_sessions("S01") == []  # refused before a session was opened
        assert not (data / "frames").exists()


def test_a_rig_without_a_camera_is_refused(tmp_path: Path) -> None:
    data = new_study(tmp_path, "nocam", n_subjects=0)
    with Store.open(data) as store:
        row = store.get_study("nocam")
        given = parse_protocol(tiny_protocol(3))  # a participant built for a given-task study
        engine = SubjectEngine(store, "nocam", "S00", make_participant(given, row["seed"], "S00"))
        with pytest.raises(EngineError, match=r"takes its task code from the camera .* has no camera"):
            engine.start()
        assert store.list_sessions("S00") == []


# ---- crash safety ------------------------------------------------------------------------------
def test_a_killed_camera_session_resumes_bit_identically(study: Path, tmp_path: Path) -> None:
    """Subject 0 alone, killed inside the first training episode (before any checkpoint: the
    resumed process rebuilds the statistics, the auxiliary examples and the prefit head from the
    stored task images), then between a checkpoint and its commit; resumed, the episodes and the
    policy are those of the uninterrupted run (the module's study, same seed)."""
    data = new_study(tmp_path, "cam", n_subjects=0)
    crash(data, "step", 250)
    with Store.open(data) as store:
        (s0,) = store.list_sessions("S00")
        assert s0["status"] == "running" and s0["engine_state"]["cursor"] == 2  # familiarization done
        assert store.load_checkpoint(s0["id"]) is None
    crash(data, "commit", 2)
    with Store.open(data) as store:
        (s0,) = store.list_sessions("S00")
        assert s0["engine_state"]["pending"] is not None  # the checkpoint carries the episode
    (summary,) = run_simulated_study(data)
    assert summary.complete

    def s00(path: Path) -> dict:
        e = episodes(path)
        e = e[(e.subject == "S00") & (e.outcome != "failed")]
        return {tuple(r[k] for k in KEY): (r.reward, r.duration_s, r.outcome) for _, r in e.iterrows()}

    expected, got = s00(study), s00(data)
    assert got.keys() == expected.keys()
    for key in expected:  # exact equality: same returns, same durations
        assert got[key] == expected[key], key
    with Store.open(study) as a, Store.open(data) as b:
        ref = load_policy(a.load_policy_bytes(a.policy_zero("cam"))).metadata["weights_sha256"]
        new = load_policy(b.load_policy_bytes(b.policy_zero("cam"))).metadata["weights_sha256"]
    assert new == ref  # head, statistics and networks bit-identical


def test_withdrawing_a_camera_subject_deletes_their_task_images(study: Path, tmp_path: Path) -> None:
    """The calibration's task images are named by no episode row; they go too."""
    data = tmp_path / "copy"
    shutil.copytree(study, data)
    assert any((data / "frames" / "S01").rglob("calibration-*.png"))
    with Store.open(data) as store:
        report = store.withdraw_subject("cam", "S01", reason="test")
    assert not (data / "frames" / "S01").exists()
    assert any(f.startswith("frames/S01/") and "calibration-" in f for f in report["files"])
    assert len(list((data / "frames" / "S00").rglob("*.png"))) == len(list((study / "frames" / "S00").rglob("*.png")))


def test_a_session_is_not_resumed_on_another_detector(tmp_path: Path) -> None:
    """A paused camera session whose recorded detector is not this computer's (here: the state
    says seed 7, as if it had started with other weights) is refused, and left as it was."""
    data = new_study(tmp_path, "other", n_subjects=0)
    with Store.open(data) as store:
        row = store.get_study("other")
        protocol = parse_protocol(row["protocol_toml"])
        engine = SubjectEngine(store, "other", "S00", make_participant(protocol, row["seed"], "S00"))
        assert engine.start() == "ready"  # calibrated, the calibration's task images stored
        (s,) = store.list_sessions("S00")
        state = s["engine_state"]
        assert len(state["camera"]["calibration"]) == 2
        state["camera"]["detector"]["weights"]["seed"] = 7
        store.set_engine_state(s["id"], state)
        engine.pause()
        again = SubjectEngine(store, "other", "S00", make_participant(protocol, row["seed"], "S00"))
        with pytest.raises(
            EngineError,
            match=r"started with the task detector on random VGG16 "
            r"weights \(seed 7\).*runs on random VGG16 weights \(seed 0\)",
        ):
            again.start()
        (s,) = store.list_sessions("S00")
        assert s["status"] == "paused" and s["engine_state"]["cursor"] == 0


def test_a_subject_fine_tuning_policy_zero_starts_from_its_head_and_statistics(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`init = "policy-zero"` with the camera: the subject's controller starts from policy-zero's
    actor and its task head and feature statistics (what its actor was trained on), not from
    statistics of the subject's own frames; the auxiliary examples are the subject's own
    unassisted episodes; the stored policy names policy-zero as its parent."""
    text = camera_protocol(5).replace("  train = true\n", '  train = true\n  init = "policy-zero"\n', 1)
    assert text.count('init = "policy-zero"') == 1
    data = new_study(tmp_path, "tune", n_subjects=1, text=text)
    seen: dict[str, dict] = {}
    real = EngineCamera.prepare_controller

    def spy(self, ctrl, from_policy_zero):
        real(self, ctrl, from_policy_zero)
        a = ctrl.agent
        seen[self.ctx.subject] = {
            "from_policy_zero": from_policy_zero,
            "mean": a.actor.task_input.feat_mean.clone(),
            "std": a.actor.task_input.feat_std.clone(),
            "critic_mean": a.critic.task_input.feat_mean.clone(),
            "examples": len(a._aux_feats),
            "own_examples": len(self.task_examples()),
            "actor_head": {k: v.clone() for k, v in a.actor.task_input.head.state_dict().items()},
        }

    monkeypatch.setattr(EngineCamera, "prepare_controller", spy)  # records, runs the real one
    summaries = run_simulated_study(data)
    assert all(s.complete for s in summaries)
    assert seen["S00"]["from_policy_zero"] is False and seen["S01"]["from_policy_zero"] is True
    with Store.open(data) as store:
        pz = store.policy_zero("tune")
        loaded = load_policy(store.load_policy_bytes(pz))
        (own,) = store.list_policies("S01")
    ti = loaded.actor.task_input
    # S01 started from policy-zero's statistics (S00's frames), not from statistics of their own
    assert torch.equal(seen["S01"]["mean"], ti.feat_mean) and torch.equal(seen["S01"]["std"], ti.feat_std)
    assert torch.equal(seen["S01"]["critic_mean"], ti.feat_mean)
    # the auxiliary loss's examples are the subject's own unassisted episodes (S01's frames)
    assert seen["S01"]["examples"] == seen["S01"]["own_examples"] >= 2
    # the head was prefitted on them: it moved from policy-zero's head
    moved = [float((seen["S01"]["actor_head"][k] - v).abs().max()) for k, v in ti.head.state_dict().items()]
    assert max(moved) > 0
    assert own["parent_id"] == pz
