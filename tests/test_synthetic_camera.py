"""The synthetic camera: frame format, seeded jitter, determinism, and that the two directions can
be told apart from the first frame."""

import cv2
import numpy as np
import pytest

from tahsc.rig.interface import Camera
from tahsc.rig.synthetic_camera import CameraJitter, SyntheticCamera, clean_appearance, render_scene


def test_frames_are_hxwx3_uint8_and_a_camera():
    cam = SyntheticCamera(seed=0, width=320, height=240)
    f = cam.frame()
    assert isinstance(cam, Camera)
    assert f.shape == (240, 320, 3) and f.dtype == np.uint8
    assert f.std() > 20  # a scene, not a flat picture


def test_same_seed_same_frames_and_different_seeds_differ():
    def run(seed):
        cam = SyntheticCamera(seed=seed, width=320, height=240)
        frames = [cam.frame()]
        cam.set_scene(-1, 0.0, new_episode=True)
        frames.append(cam.frame())
        cam.set_scene(-1, 0.4)
        frames.append(cam.frame())
        return frames

    a, b, c = run(7), run(7), run(8)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    for x, z in zip(a, c):
        assert np.abs(x.astype(int) - z.astype(int)).mean() > 3.0  # jitter, not only noise


def test_noise_is_fresh_per_frame_and_appearance_held_within_an_episode():
    cam = SyntheticCamera(seed=1, width=320, height=240)
    a, b = cam.frame(), cam.frame()
    diff = np.abs(a.astype(int) - b.astype(int)).mean()
    assert 0.5 < diff < 8.0  # sensor noise only
    appearance = cam.appearance
    cam.set_scene(1, 0.5)
    assert cam.appearance == appearance  # progress does not redraw lighting or viewpoint
    cam.set_scene(1, 0.0, new_episode=True)
    assert cam.appearance != appearance
    appearance = cam.appearance
    cam.set_scene(-1, 0.0)  # a direction change is a new episode
    assert cam.appearance != appearance


def test_no_jitter_gives_identical_frames():
    cam = SyntheticCamera(seed=1, width=320, height=240, jitter=0.0)
    np.testing.assert_array_equal(cam.frame(), cam.frame())
    np.testing.assert_array_equal(cam.frame(), render_scene(1, 0.0, clean_appearance(320, 240), 320, 240))
    other = SyntheticCamera(seed=2, width=320, height=240, jitter=CameraJitter.none())
    assert other.appearance == cam.appearance


def test_ball_position_follows_direction_and_progress():
    w, h = 320, 240
    app = clean_appearance(w, h)

    def red(img):
        return (img[..., 2] > 150) & (img[..., 1] < 90) & (img[..., 0] < 90)  # the ball

    xs = {}
    for d in (1, -1):
        for p in (0.0, 0.5, 1.0):
            ys_, xs_ = np.nonzero(red(render_scene(d, p, app, w, h)))
            assert len(xs_) > 20
            xs[d, p] = (xs_.mean(), ys_.mean())
    assert xs[1, 0.0][0] < 0.4 * w and xs[1, 1.0][0] > 0.6 * w  # +1: from platform A (left) to B
    assert xs[-1, 0.0][0] > 0.6 * w and xs[-1, 1.0][0] < 0.4 * w
    assert xs[1, 0.5][1] < min(xs[1, 0.0][1], xs[1, 1.0][1]) - 0.1 * h  # lifted over the obstacle


def test_render_leaves_the_camera_alone_and_is_seeded():
    cam = SyntheticCamera(seed=3, width=320, height=240)
    before = cam.frame()
    a = cam.render(-1, 0.2, np.random.default_rng(11))
    b = cam.render(-1, 0.2, np.random.default_rng(11))
    np.testing.assert_array_equal(a, b)
    assert cam.direction == 1 and cam.progress == 0.0
    assert np.abs(cam.frame().astype(int) - before.astype(int)).mean() < 8.0


def test_bad_scene_arguments_are_refused():
    cam = SyntheticCamera(seed=0, width=64, height=48)
    with pytest.raises(ValueError, match="direction"):
        cam.set_scene(0)
    with pytest.raises(ValueError, match="progress"):
        cam.set_scene(1, 1.5)
    with pytest.raises(ValueError, match="jitter factor"):
        SyntheticCamera(seed=0, jitter=-1.0)


def _dataset(cam, n, seed):
    rng = np.random.default_rng(seed)
    directions = np.where(np.arange(n) % 2 == 0, 1, -1)
    rng.shuffle(directions)
    frames = [cam.render(int(d), 0.0, rng) for d in directions]
    return frames, directions.astype(float)


def ridge_classifier_accuracy(x_train, y_train, x_test, y_test, lam=10.0):
    """Least-squares linear classifier on standardised inputs: the 'trivial classifier'."""
    mu, sd = x_train.mean(0), x_train.std(0) + 1e-6
    a, b = (x_train - mu) / sd, (x_test - mu) / sd
    w = np.linalg.solve(a.T @ a + lam * np.eye(a.shape[1]), a.T @ (y_train - y_train.mean()))
    return float((np.sign(b @ w + y_train.mean()) == y_test).mean())


def test_directions_are_separable_from_downsampled_pixels():
    cam = SyntheticCamera(seed=5, width=320, height=240)
    train, y_train = _dataset(cam, 40, seed=1)
    test, y_test = _dataset(cam, 60, seed=2)

    def small(fs):
        return np.array([cv2.resize(f, (16, 12), interpolation=cv2.INTER_AREA).ravel() / 255.0 for f in fs])

    acc = ridge_classifier_accuracy(small(train), y_train, small(test), y_test)
    assert acc > 0.9, acc
