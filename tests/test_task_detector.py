"""The task detector: shapes, frozen base, per-episode caching, preprocessing, the no-weights warning,
and the task head."""

import warnings

import numpy as np
import pytest
import torch

from tahsc.controller.task_detector import (
    WEIGHTS_ENV_VAR,
    RandomFeaturesWarning,
    TaskDetector,
    preprocess,
)
from tahsc.controller.task_head import TaskHead
from tahsc.controller.vgg16 import CAFFE_MEAN_BGR, VGG16Base, nnpack_works


def make_detector(**kwargs) -> TaskDetector:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomFeaturesWarning)
        return TaskDetector(**kwargs)


@pytest.fixture(scope="module")
def frames():
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, (120, 160, 3), dtype=np.uint8) for _ in range(4)]


@pytest.fixture(autouse=True)
def no_weights_env(monkeypatch):
    monkeypatch.delenv(WEIGHTS_ENV_VAR, raising=False)


def test_features_have_the_papers_shape(frames):
    det = make_detector()
    f = det.features(frames[0])
    assert f.shape == (512,) and f.dtype == np.float32 and np.all(np.isfinite(f))
    assert det.feature_dim == 512
    assert np.all(f >= 0)  # GlobalAveragePooling of ReLU maps
    with torch.inference_mode():
        maps = det.base.feature_maps(preprocess(frames[0]))
    assert tuple(maps.shape) == (1, 512, 5, 5)  # paper: (None, 5, 5, 512) before the pooling


def test_base_is_frozen():
    base = VGG16Base()
    assert sum(p.numel() for p in base.parameters()) == 14_714_688  # VGG16's convolutional base
    assert not any(p.requires_grad for p in base.parameters())
    assert not base.training
    torch.nn.Sequential(base).train()
    assert not base.training
    convs = [m for m in base.features if isinstance(m, torch.nn.Conv2d)]
    pools = [m for m in base.features if isinstance(m, torch.nn.MaxPool2d)]
    assert [c.out_channels for c in convs] == [64, 64, 128, 128, 256, 256, 256, 512, 512, 512, 512, 512, 512]
    assert len(pools) == 5 and all(c.kernel_size == (3, 3) for c in convs)


def test_first_frame_features_are_computed_once_per_episode(frames):
    det = make_detector(cache_size=2)
    a = det.episode_features("ep-1", frames[0])
    assert det.forward_passes == 1
    b = det.episode_features("ep-1", frames[1])  # a later frame of the same episode: not used
    assert det.forward_passes == 1
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(det.episode_features("ep-1", None), a)
    det.episode_features("ep-2", frames[1])
    det.episode_features("ep-3", frames[2])  # evicts ep-1 (least recently used)
    assert det.forward_passes == 3
    det.episode_features("ep-2", None)
    with pytest.raises(ValueError, match="ep-1"):
        det.episode_features("ep-1", None)
    b[:] = 0  # the caller's copy; the cache is not touched
    assert np.any(det.episode_features("ep-2", None) != 0)


def test_first_plus_current_mode(frames):
    det = make_detector(mode="first+current")
    assert det.feature_dim == 1024
    f0 = det.episode_features(7, frames[0], current_frame=frames[0])
    assert f0.shape == (1024,)
    np.testing.assert_allclose(f0[:512], f0[512:], rtol=1e-6)
    f1 = det.episode_features(7, frames[0], current_frame=frames[1])
    np.testing.assert_array_equal(f1[:512], f0[:512])
    assert not np.allclose(f1[512:], f0[512:])
    assert det.forward_passes == 3  # first frame once, current frame every call
    with pytest.raises(ValueError, match="current_frame"):
        det.episode_features(7, frames[0])
    with pytest.raises(ValueError, match="mode"):
        TaskDetector(mode="current")


def test_no_weights_warns_and_random_weights_are_seeded(frames):
    with pytest.warns(RandomFeaturesWarning, match="RANDOM weights.*IMAGENET1K_V1"):
        det = TaskDetector(seed=3)
    assert det.weights_info["source"] == "random"
    np.testing.assert_array_equal(det.features(frames[0]), make_detector(seed=3).features(frames[0]))
    assert not np.allclose(det.features(frames[0]), make_detector(seed=4).features(frames[0]))


def test_weights_env_var_naming_no_file_is_an_error(monkeypatch, tmp_path):
    monkeypatch.setenv(WEIGHTS_ENV_VAR, str(tmp_path / "missing.pt"))
    with pytest.raises(FileNotFoundError, match=WEIGHTS_ENV_VAR):
        TaskDetector()


def test_preprocessing_is_keras_caffe_mode():
    frame = np.random.default_rng(1).integers(0, 256, (160, 160, 3), dtype=np.uint8)
    x = preprocess(frame)
    assert tuple(x.shape) == (1, 3, 160, 160) and x.dtype == torch.float32
    y, col = 37, 101
    b, g, r = (int(v) for v in frame[y, col])
    # BGR order kept, ImageNet mean (caffe, BGR) subtracted, no scaling
    assert x[0, 0, y, col].item() == pytest.approx(b - 103.939, abs=1e-4)
    assert x[0, 1, y, col].item() == pytest.approx(g - 116.779, abs=1e-4)
    assert x[0, 2, y, col].item() == pytest.approx(r - 123.68, abs=1e-4)
    # a 640x480 webcam frame is resized to 160x160 by area: a uniform 4x3 block maps to one pixel
    big = np.kron(frame, np.ones((3, 4, 1), np.uint8))
    assert big.shape == (480, 640, 3)
    xb = preprocess(big)
    assert xb[0, :, y, col].numpy() == pytest.approx(frame[y, col] - np.array(CAFFE_MEAN_BGR), abs=1e-3)
    with pytest.raises(ValueError, match="uint8"):
        preprocess(frame.astype(np.float32))


@pytest.mark.skipif(not nnpack_works(), reason="this torch build has no working NNPACK")
def test_conv_backends_agree(frames):
    fast = make_detector(conv_backend="nnpack").features(frames[0])
    plain = make_detector(conv_backend="mkldnn").features(frames[0])
    np.testing.assert_allclose(fast, plain, rtol=1e-4, atol=1e-4 * float(np.abs(plain).max()))


def test_task_head_gives_a_bounded_code_and_trains():
    torch.manual_seed(0)
    head = TaskHead(512)
    assert sum(p.numel() for p in head.parameters()) == 513
    feats = torch.rand(16, 512) * 5
    code = head(feats)
    assert code.shape == (16, 1) and torch.all(code.abs() <= 1)
    code.sum().backward()
    assert head.dense.weight.grad is not None
    assert TaskHead(1024, task_dim=2)(torch.zeros(3, 1024)).shape == (3, 2)
