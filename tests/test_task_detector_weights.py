"""VGG16 weights files: torchvision key layout, round trips, the folding of torchvision's input
normalisation, refusal of wrong state dicts, and the Keras h5 converter."""

import warnings

import cv2
import numpy as np
import pytest
import torch

from tahsc.controller.task_detector import WEIGHTS_ENV_VAR, RandomFeaturesWarning, TaskDetector, preprocess
from tahsc.controller.vgg16 import (
    KERAS_CONV_NAMES,
    TORCHVISION_MEAN_RGB,
    TORCHVISION_STD_RGB,
    VGG16Base,
    VGG16WeightsError,
    conv_indices,
    expected_shapes,
    load_vgg16_weights,
    save_vgg16_weights,
    validate_state_dict,
)


@pytest.fixture(scope="module")
def frame():
    return np.random.default_rng(2).integers(0, 256, (240, 320, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def reference():
    """A VGG16 base with its own random weights, and its state dict in torchvision's layout."""
    base = VGG16Base(conv_backend="mkldnn", seed=11)
    sd = {k: v.clone().contiguous() for k, v in base.features.state_dict().items()}
    return base, sd


@pytest.fixture(autouse=True)
def no_weights_env(monkeypatch):
    monkeypatch.delenv(WEIGHTS_ENV_VAR, raising=False)


def test_layout_is_torchvisions():
    assert conv_indices() == (0, 2, 5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28)
    shapes = expected_shapes()
    assert shapes["0.weight"] == (64, 3, 3, 3) and shapes["28.bias"] == (512,) and len(shapes) == 26


def _features(base, frame):
    with torch.inference_mode():
        return base(preprocess(frame))[0].numpy()


def test_state_dict_round_trip(tmp_path, reference, frame):
    base, sd = reference
    expected = _features(base, frame)
    # vgg16().features.state_dict() keys ("0.weight") and vgg16().state_dict() keys ("features.0.weight")
    plain = tmp_path / "features.pt"
    torch.save(sd, plain)
    prefixed = tmp_path / "full.pt"
    full = {f"features.{k}": v for k, v in sd.items()} | {"classifier.0.weight": torch.zeros(2, 2)}
    torch.save(full, prefixed)
    for path in (plain, prefixed):
        det = TaskDetector(path, input_convention="caffe", conv_backend="mkldnn")
        np.testing.assert_allclose(det.features(frame), expected, rtol=1e-5, atol=1e-6)
        assert det.weights_info["source"] == "file" and len(det.weights_info["sha256"]) == 64
    tagged = save_vgg16_weights(sd, tmp_path / "tagged.pt", input_convention="caffe")
    got = TaskDetector(tagged, conv_backend="mkldnn").features(frame)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)


def test_weights_from_the_env_var(tmp_path, reference, frame, monkeypatch):
    base, sd = reference
    path = save_vgg16_weights(sd, tmp_path / "w.pt", input_convention="caffe")
    monkeypatch.setenv(WEIGHTS_ENV_VAR, str(path))
    with warnings.catch_warnings():
        warnings.simplefilter("error", RandomFeaturesWarning)  # no random-weights warning now
        det = TaskDetector(conv_backend="mkldnn")
    assert det.weights_info["path"] == str(path.resolve())
    np.testing.assert_allclose(det.features(frame), _features(base, frame), rtol=1e-5, atol=1e-6)


def test_torchvision_weights_are_folded_to_caffe_input(tmp_path, reference, frame):
    """A plain state dict is torchvision's: the detector's caffe-mode input must give the features
    torchvision's own preprocessing (RGB, /255, mean/std) gives with the unmodified weights."""
    base, sd = reference
    path = tmp_path / "tv.pt"
    torch.save(sd, path)
    got = TaskDetector(path, conv_backend="mkldnn").features(frame)
    rgb = cv2.resize(frame, (160, 160), interpolation=cv2.INTER_AREA)[:, :, ::-1].astype(np.float32) / 255.0
    x = (rgb - np.array(TORCHVISION_MEAN_RGB, np.float32)) / np.array(TORCHVISION_STD_RGB, np.float32)
    with torch.inference_mode():
        want = base(torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))[None])[0].numpy()
    np.testing.assert_allclose(got, want, rtol=1e-3, atol=1e-3 * float(np.abs(want).max()))


@pytest.mark.parametrize(
    "change, key",
    [
        (lambda sd: sd.pop("28.bias"), "28.bias"),
        (lambda sd: sd.__setitem__("5.weight", torch.zeros(128, 64, 5, 5)), "5.weight"),
        (lambda sd: sd.__setitem__("31.weight", torch.zeros(1)), "31.weight"),
        (lambda sd: sd.__setitem__("0.bias", torch.full((64,), float("nan"))), "0.bias"),
    ],
    ids=["missing", "shape", "unexpected", "non-finite"],
)
def test_a_bad_state_dict_is_refused_naming_the_key(tmp_path, reference, change, key):
    sd = dict(reference[1])
    change(sd)
    with pytest.raises(VGG16WeightsError, match=key.replace(".", r"\.")):
        validate_state_dict(sd)
    path = tmp_path / "bad.pt"
    torch.save(sd, path)
    with pytest.raises(VGG16WeightsError, match=key.replace(".", r"\.")):
        TaskDetector(path)


def test_a_file_that_is_not_a_state_dict_is_refused(tmp_path):
    path = tmp_path / "junk.pt"
    path.write_bytes(b"not a torch file")
    with pytest.raises(VGG16WeightsError, match="weights_only"):
        load_vgg16_weights(path)
    with pytest.raises(FileNotFoundError):
        load_vgg16_weights(tmp_path / "none.pt")


def test_keras_h5_converter(tmp_path, reference, frame):
    h5py = pytest.importorskip("h5py")
    base, sd = reference
    path = tmp_path / "vgg16_weights_tf_dim_ordering_tf_kernels_notop.h5"
    with h5py.File(path, "w") as f:  # the layout Keras writes: group per layer, kernel (3, 3, in, out)
        for index, name in zip(conv_indices(), KERAS_CONV_NAMES):
            g = f.create_group(name).create_group(name)
            g.create_dataset("kernel:0", data=sd[f"{index}.weight"].numpy().transpose(2, 3, 1, 0))
            g.create_dataset("bias:0", data=sd[f"{index}.bias"].numpy())
    det = TaskDetector(path, conv_backend="mkldnn")
    np.testing.assert_allclose(det.features(frame), _features(base, frame), rtol=1e-5, atol=1e-6)
