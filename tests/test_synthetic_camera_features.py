"""The full vision pipeline in simulation: synthetic first frames -> task detector features ->
a trivial linear classifier tells the direction (even with random VGG16 weights)."""

import warnings

import numpy as np

from tahsc.controller.task_detector import RandomFeaturesWarning, TaskDetector
from tahsc.rig.synthetic_camera import SyntheticCamera


def _dataset(cam, n, seed):
    rng = np.random.default_rng(seed)
    directions = np.where(np.arange(n) % 2 == 0, 1, -1)
    rng.shuffle(directions)
    return [cam.render(int(d), 0.0, rng) for d in directions], directions.astype(float)


def _ridge_accuracy(x_train, y_train, x_test, y_test, lam):
    mu, sd = x_train.mean(0), x_train.std(0) + 1e-6
    a, b = (x_train - mu) / sd, (x_test - mu) / sd
    w = np.linalg.solve(a.T @ a + lam * np.eye(a.shape[1]), a.T @ (y_train - y_train.mean()))
    return float((np.sign(b @ w + y_train.mean()) == y_test).mean())


def test_directions_are_separable_from_random_vgg16_features():
    cam = SyntheticCamera(seed=5, width=320, height=240)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomFeaturesWarning)
        detector = TaskDetector(seed=0)
    train, y_train = _dataset(cam, 30, seed=1)
    test, y_test = _dataset(cam, 30, seed=2)

    def feats(fs):
        return np.array([detector.features(f) for f in fs])

    acc = _ridge_accuracy(feats(train), y_train, feats(test), y_test, lam=100.0)
    assert acc > 0.9, acc
