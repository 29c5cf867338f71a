"""The task image on disk: the episode's first frame, stored as a PNG next to the episode's data so
the task features can be recomputed (or audited) later."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from tahsc.files import atomic_write


def save_task_image(frame: np.ndarray, path: str | os.PathLike[str]) -> Path:
    """Write `frame` (HxWx3 uint8 BGR) as a lossless PNG at `path` (parents created). The file
    appears whole or not at all (`tahsc.files.atomic_write`), so a crash leaves no half image."""
    image = np.asarray(frame)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"task image must be HxWx3 uint8 BGR, got shape {image.shape} dtype {image.dtype}")
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"task images are stored as PNG; {str(path)!r} should end in .png")
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise OSError(f"OpenCV could not encode the task image for {str(path)!r}")
    atomic_write(path, encoded.tobytes())
    return path


def load_task_image(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a task image written by `save_task_image`: HxWx3 uint8 BGR."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FileNotFoundError(f"no readable image at {str(path)!r}")
    return image
