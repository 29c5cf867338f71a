"""`tahsc sim check`: a stored policy on fresh simulator scenes, through the command line."""

import io
import json
import zipfile

import pytest
import torch

from tahsc.controller.ddpg import DDPG
from tahsc.controller.networks import Actor
from tahsc.controller.policy_file import policy_bytes
from tahsc.study.cli import main

META = {"omega_mm": 320.0, "f_max_n": 1.0, "x_mm_s": 150.0, "hyperparameters": {}}


def _task_push_policy(path, sign: float) -> str:
    """A hand-set actor: force sign * 0.76 N along x times the given task code (+1 runs to +x), so
    sign = +1 pushes the way the task goes in both directions and -1 against it."""
    actor = Actor(7)
    with torch.no_grad():
        for layer in (actor.l1, actor.l2, actor.l3):
            layer.weight.zero_()
            layer.bias.zero_()
        actor.l1.weight[0, 6], actor.l1.weight[1, 6] = 1.0, -1.0  # relu(task), relu(-task)
        actor.l2.weight[0, 0], actor.l2.weight[1, 1] = 1.0, 1.0
        actor.l3.weight[0, 0], actor.l3.weight[0, 1] = sign, -sign  # u_x = sign * task
    path.write_bytes(policy_bytes(actor, {**META, "architecture": {"task_source": "given"}}))
    return str(path)


def _check(capsys, *argv) -> tuple[int, str, str]:
    code = main(["sim", "check", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_check_tells_a_helping_policy_from_an_opposing_one(tmp_path, capsys):
    figs = {}
    for name, sign in (("along", 1.0), ("against", -1.0)):
        policy = _task_push_policy(tmp_path / f"{name}.pt", sign)
        code, out, _ = _check(
            capsys, policy, "--episodes", "3", "--epochs", "2", "--json", str(tmp_path / f"{name}.json")
        )
        assert code == 0 and "push along the path" in out and "direction +1" in out
        figs[name] = json.loads((tmp_path / f"{name}.json").read_text())
    along, against = figs["along"], figs["against"]
    assert along["task_source"] == "given" and along["simulator_seed"] == 1000 and along["epochs"] == 2
    assert along["push_along_path_n"]["+1"] > 0.3 and along["push_along_path_n"]["-1"] > 0.3
    assert along["push_along_path_n"]["episodes_positive"] == {"+1": 1.0, "-1": 1.0}
    assert against["push_along_path_n"]["+1"] < -0.3 and against["push_along_path_n"]["-1"] < -0.3
    # the same simulated user, unassisted, is the baseline of both: helping is faster, opposing slower
    assert along["unassisted_epoch_time_s"] == pytest.approx(against["unassisted_epoch_time_s"])
    assert along["assisted_epoch_time_s"] < along["unassisted_epoch_time_s"] < against["assisted_epoch_time_s"]
    assert along["reduction_vs_unassisted"] > 0 > against["reduction_vs_unassisted"]


def test_check_refuses_a_tampered_file_a_missing_one_and_bad_arguments(tmp_path, capsys):
    good = _task_push_policy(tmp_path / "p.pt", 1.0)
    payload = torch.load(good, weights_only=True)
    payload["actor"]["l3.bias"][1] += 0.5
    buf = io.BytesIO()
    torch.save(payload, buf)
    (tmp_path / "bad.pt").write_bytes(buf.getvalue())
    code, _, err = _check(capsys, str(tmp_path / "bad.pt"))
    assert code == 2 and "bad.pt" in err and "checksum mismatch" in err
    code, _, err = _check(capsys, str(tmp_path / "none.pt"))
    assert code == 2 and "none.pt" in err and "does not exist" in err
    code, _, err = _check(capsys, good, "--episodes", "0")
    assert code == 2 and "--episodes and --epochs must be at least 1" in err


def _camera_policy(path, detector_seed: int) -> str:
    agent = DDPG(6 + 512, feature_dim=512, seed=0)
    meta = {
        **META,
        "architecture": {
            "task_source": "camera",
            "task_dim": 1,
            "detector": {"weights": "random", "seed": detector_seed, "mode": "first", "input_px": 160},
        },
    }
    path.write_bytes(policy_bytes(agent.actor, meta))
    return str(path)


def test_check_of_a_camera_policy_rebuilds_its_detector_from_the_metadata(tmp_path, capsys):
    policy = _camera_policy(tmp_path / "cam.pt", detector_seed=7)
    code, out, _ = _check(capsys, policy, "--episodes", "1", "--epochs", "1", "--json", str(tmp_path / "c.json"))
    assert code == 0 and "camera task source" in out
    figs = json.loads((tmp_path / "c.json").read_text())
    # every episode's first frame went through the detector: 1 unassisted + 1 assisted epoch, 1 push episode each way
    assert figs["task_frames"] == 6 and figs["detector_seed"] == 7 and figs["task_source"] == "camera"


def test_check_of_a_random_weights_camera_policy_refuses_a_weights_file(tmp_path, capsys, monkeypatch):
    policy = _camera_policy(tmp_path / "cam.pt", detector_seed=3)
    weights = tmp_path / "vgg16.pt"
    weights.write_bytes(b"not needed: refused before it is read")
    monkeypatch.setenv("TAHSC_VGG16_WEIGHTS", str(weights))
    code, _, err = _check(capsys, policy)
    assert code == 2 and "RANDOM VGG16 weights (seed 3)" in err and "unset it" in err


def test_check_reads_a_study_policy_export_and_refuses_a_flipped_one(tmp_path, capsys):
    from tahsc.subjects import Store

    policy = _task_push_policy(tmp_path / "p.pt", 1.0)
    store = Store.open(tmp_path / "lab")
    try:
        store.add_study("pilot", "", seed=1)
        store.add_subject("pilot", "S01")
        pid = store.add_policy("S01", open(policy, "rb").read(), {"hyperparameters": {}})
        export = store.export_policy(pid, tmp_path / "S01-policy.zip")
    finally:
        store.close()
    code, out, _ = _check(capsys, str(export), "--episodes", "2", "--epochs", "1", "--json", str(tmp_path / "e.json"))
    assert code == 0 and "S01-policy.zip" in out
    figs = json.loads((tmp_path / "e.json").read_text())
    assert figs["push_along_path_n"]["+1"] > 0.3 and figs["push_along_path_n"]["-1"] > 0.3

    # the same export with another policy.pt (an opposing one) under the genuine metadata
    other = open(_task_push_policy(tmp_path / "other.pt", -1.0), "rb").read()
    with zipfile.ZipFile(export) as src, zipfile.ZipFile(tmp_path / "swapped.zip", "w") as dst:
        dst.writestr("metadata.json", src.read("metadata.json"))
        dst.writestr("policy.pt", other)
    code, _, err = _check(capsys, str(tmp_path / "swapped.zip"))
    assert code == 2 and "swapped.zip" in err and "does not match its metadata" in err


def test_detector_seed_for_a_policy_trained_on_a_weights_file(tmp_path, monkeypatch):
    from tahsc.controller.task_detector import detector_seed_for_policy
    from tahsc.controller.vgg16 import file_sha256

    weights, other = tmp_path / "vgg16.pt", tmp_path / "other.pt"
    weights.write_bytes(b"the weights the policy was trained on")
    other.write_bytes(b"some other weights")
    meta = {"task_detector": {"mode": "first", "weights": {"source": "file", "sha256": file_sha256(weights)}}}
    monkeypatch.delenv("TAHSC_VGG16_WEIGHTS", raising=False)
    with pytest.raises(ValueError, match="set \\$TAHSC_VGG16_WEIGHTS to that file"):
        detector_seed_for_policy(meta, "p.pt")
    monkeypatch.setenv("TAHSC_VGG16_WEIGHTS", str(other))
    with pytest.raises(ValueError, match="names another"):
        detector_seed_for_policy(meta, "p.pt")
    monkeypatch.setenv("TAHSC_VGG16_WEIGHTS", str(weights))
    assert detector_seed_for_policy(meta, "p.pt") == 0
    with pytest.raises(ValueError, match="mode 'first' only"):
        detector_seed_for_policy({"task_detector": {**meta["task_detector"], "mode": "first+current"}}, "p.pt")
    monkeypatch.delenv("TAHSC_VGG16_WEIGHTS")
    study_random = {"task_detector": {"mode": "first", "weights": {"source": "random", "seed": 11}}}
    assert detector_seed_for_policy(study_random, "p.pt") == 11
    with pytest.raises(ValueError, match="without a recorded task detector"):
        detector_seed_for_policy({"architecture": {"task_source": "camera"}}, "p.pt")
