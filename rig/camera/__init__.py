"""The real scene camera (a USB webcam through OpenCV) and the task image files.

`tahsc.rig.camera.task_image` is plain file handling and loads no device code; the webcam names
(`WebcamCamera`, ...) are loaded from `tahsc.rig.camera.webcam` on first use (PEP 562), so
importing this package for the task images does not import the device module."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from tahsc.rig.camera.task_image import load_task_image, save_task_image

if TYPE_CHECKING:  # the webcam names' types for the checker; at run time __getattr__ loads them
    from tahsc.rig.camera.webcam import CameraResolutionWarning, TimestampedFrame, WebcamCamera, default_backend

_WEBCAM_NAMES = ("CameraResolutionWarning", "TimestampedFrame", "WebcamCamera", "default_backend")


def __getattr__(name: str) -> Any:
    if name in _WEBCAM_NAMES:
        from tahsc.rig.camera import webcam  # the device module, loaded when it is asked for

        return getattr(webcam, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [  # the webcam names spelled out (as in _WEBCAM_NAMES), so the checkers see them exported
    "CameraResolutionWarning",
    "TimestampedFrame",
    "WebcamCamera",
    "default_backend",
    "load_task_image",
    "save_task_image",
]
