"""Camera sources of acquisition: the :class:`CameraSource` protocol and ``--capture-cmd``.

A camera source writes one picture to a path. Besides :class:`CommandCamera` (a template with
``{path}``, for cameras with their own tools: ``gphoto2 --capture-image-and-download
--filename {path}``), OpenCV's ``VideoCapture`` is
:class:`spherical_calib.vision.capture.VideoCamera` (``--video``) and the renderer is
:class:`spherical_calib.acquisition.simulated.SimulatedCamera` (``--simulate``).
"""

from __future__ import annotations

import os
from typing import Protocol, runtime_checkable

from spherical_calib.acquisition.commands import CommandTemplate, run_command


@runtime_checkable
class CameraSource(Protocol):
    """What acquisition needs of a camera."""

    def capture(self, path: str | os.PathLike) -> None:
        """Write one picture, taken now, to ``path`` (its ending names the format).

        Raises:
            DeviceError: no picture.
        """
        ...


class CommandCamera:
    """A camera whose tool writes one picture to ``{path}`` (exit status 0 is success).

    Args:
        template: The ``--capture-cmd`` template (placeholder ``{path}``).
        timeout_s: Longest run, s.
    """

    def __init__(self, template: CommandTemplate, timeout_s: float) -> None:
        self.template = template
        self.timeout_s = float(timeout_s)

    def capture(self, path: str | os.PathLike) -> None:
        args = self.template.format({"path": os.fspath(path)})
        run_command(args, self.timeout_s, "the capture command")
