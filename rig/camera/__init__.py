"""The real scene camera (a USB webcam through OpenCV) and the task image files."""

from tahsc.rig.camera.task_image import load_task_image, save_task_image
from tahsc.rig.camera.webcam import CameraResolutionWarning, TimestampedFrame, WebcamCamera, default_backend

__all__ = [
    "CameraResolutionWarning",
    "TimestampedFrame",
    "WebcamCamera",
    "default_backend",
    "load_task_image",
    "save_task_image",
]
