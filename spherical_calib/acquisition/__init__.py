"""Acquisition: drive the device through a plan, take and check the pictures, write a DATASET
(SPEC §8; ``spherical-calib acquire``).

- :mod:`.session`: the session (move, settle, read, capture, live check, retries, atomic rows,
  resume, summary);
- :mod:`.devices`: the :class:`~.devices.Device` protocol, command templates, entry points,
  manual mode; :mod:`.cameras`: the :class:`~.cameras.CameraSource` protocol and
  ``--capture-cmd`` (OpenCV's VideoCapture is :class:`spherical_calib.vision.capture.VideoCamera`);
- :mod:`.commands`: running the external commands (no shell, a timeout);
- :mod:`.simulated`: a simulated device and camera (``--simulate``).
"""

from spherical_calib.acquisition.session import (
    AcquisitionFailed,
    AcquisitionInterrupted,
    AcquisitionOptions,
    AcquisitionResult,
    acquire,
    read_plan,
)

__all__ = [
    "AcquisitionFailed",
    "AcquisitionInterrupted",
    "AcquisitionOptions",
    "AcquisitionResult",
    "acquire",
    "read_plan",
]
