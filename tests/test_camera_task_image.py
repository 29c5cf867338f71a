"""Task images on disk: the episode's first frame, stored losslessly."""

import numpy as np
import pytest

from tahsc.rig.camera import load_task_image, save_task_image


def test_round_trip_is_lossless(tmp_path):
    frame = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    path = save_task_image(frame, tmp_path / "sub-S01" / "ep-0001_task.png")
    assert path.is_file()
    np.testing.assert_array_equal(load_task_image(path), frame)
    assert [p.name for p in path.parent.iterdir()] == ["ep-0001_task.png"]  # no temporary left


def test_bad_input_is_refused(tmp_path):
    frame = np.zeros((8, 8, 3), np.uint8)
    with pytest.raises(ValueError, match="PNG"):
        save_task_image(frame, tmp_path / "task.jpg")
    with pytest.raises(ValueError, match="uint8"):
        save_task_image(frame.astype(np.float32), tmp_path / "task.png")
    with pytest.raises(FileNotFoundError):
        load_task_image(tmp_path / "missing.png")
