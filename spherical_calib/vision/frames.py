"""Frames of a recording: decoding image messages, reading a video, measuring image change
(SPEC §10; the cv2 side of :mod:`spherical_calib.recordings`).

- :func:`gray_from_raw` turns a ``sensor_msgs/Image`` buffer (``mono8``, ``bgr8``, ``rgb8``, any
  row ``step``) into an 8-bit grayscale picture; :func:`gray_from_encoded` decodes a
  ``sensor_msgs/CompressedImage`` (PNG, JPEG, anything ``cv2.imdecode`` reads).
- :class:`VideoFrames` reads a video file with OpenCV's ``VideoCapture``, each frame with its
  time from the video (``CAP_PROP_POS_MSEC``, the frame's presentation time; where the back
  end gives none, the frame's index over the video's frame rate), one at a time: a recording
  is streamed, never held in memory.
- :func:`reduced` and :func:`image_change` measure how much the picture changed between two
  frames: the mean absolute difference of the frames' ``REDUCTION`` x ``REDUCTION`` block means,
  in grey levels. Block means cut the pixel noise by ``REDUCTION`` (a still frame's change is a
  fraction of a grey level) while a board that moves by a few pixels changes the blocks on its
  edges by tens of grey levels.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from spherical_calib.exceptions import InputError

#: Encodings of ``sensor_msgs/Image`` that are read (SPEC §10).
RAW_ENCODINGS = ("mono8", "bgr8", "rgb8")
#: Side of the blocks averaged before frames are compared, px.
REDUCTION = 4


def gray_from_raw(encoding: str, width: int, height: int, step: int, data) -> np.ndarray:
    """A ``sensor_msgs/Image`` as 8-bit grayscale.

    Args:
        encoding: ``mono8``, ``bgr8`` or ``rgb8``.
        width, height: Size, px. step: Bytes per row (at least width x channels).
        data: The pixel bytes (height x step).

    Returns:
        The picture. Shape (height, width), uint8.

    Raises:
        ValueError: another encoding, or a buffer that does not hold the picture.
    """
    channels = {"mono8": 1, "bgr8": 3, "rgb8": 3}.get(encoding)
    if channels is None:
        raise ValueError(f"encoding {encoding!r} is not read (only {', '.join(RAW_ENCODINGS)})")
    buf = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data
    buf = buf.reshape(-1)
    if width < 1 or height < 1 or step < width * channels or buf.size < height * step:
        raise ValueError(
            f"a {width}x{height} {encoding} picture with step {step} does not fit in "
            f"{buf.size} bytes"
        )
    rows = buf[: height * step].reshape(height, step)[:, : width * channels]
    if channels == 1:
        return np.ascontiguousarray(rows)
    code = cv2.COLOR_BGR2GRAY if encoding == "bgr8" else cv2.COLOR_RGB2GRAY
    return cv2.cvtColor(np.ascontiguousarray(rows).reshape(height, width, 3), code)


def gray_from_encoded(data) -> np.ndarray:
    """A compressed picture (PNG, JPEG, ...) as 8-bit grayscale.

    Raises:
        ValueError: the bytes do not decode to a picture.
    """
    buf = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data
    gray = None
    if buf.size:
        try:
            gray = cv2.imdecode(buf.reshape(-1), cv2.IMREAD_GRAYSCALE)
        except cv2.error:
            gray = None
    if gray is None or gray.ndim != 2 or gray.size == 0:
        raise ValueError("the compressed picture does not decode")
    return gray


def encode_picture(gray: np.ndarray, ext: str = ".png", quality: int = 95) -> bytes:
    """A picture encoded as ``ext`` (``.png`` lossless; ``.jpg`` at ``quality``)."""
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if ext in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(ext, gray, params)
    if not ok:
        raise ValueError(f"cannot encode a picture as {ext}")
    return buf.tobytes()


def reduced(gray: np.ndarray) -> np.ndarray:
    """The picture's ``REDUCTION`` x ``REDUCTION`` block means (the edge rows and columns that
    do not fill a block are dropped). Shape (height // R, width // R), float32."""
    h, w = gray.shape
    r = REDUCTION
    h, w = h // r * r, w // r * r
    return cv2.resize(gray[:h, :w], (w // r, h // r), interpolation=cv2.INTER_AREA).astype(
        np.float32
    )


def image_change(a: np.ndarray, b: np.ndarray) -> float:
    """Mean absolute difference of two :func:`reduced` frames, grey levels."""
    return float(cv2.norm(a, b, cv2.NORM_L1) / a.size)


class VideoFrames:
    """A video file's frames, read one at a time with their times (OpenCV ``VideoCapture``).

    Args:
        path: The video file.

    Raises:
        InputError: the file is missing or OpenCV cannot open it.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise InputError("video file not found", str(self.path))
        self._cap = cv2.VideoCapture(str(self.path))
        if not self._cap.isOpened():
            raise InputError("OpenCV cannot open this video", str(self.path))
        n = self._cap.get(cv2.CAP_PROP_FRAME_COUNT)
        #: Frames the container announces (None when it does not say).
        self.n_frames: int | None = int(n) if n and n > 0 else None

    def __enter__(self) -> VideoFrames:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Release the video."""
        self._cap.release()

    def frames(self, wanted: set[int] | None = None) -> Iterator[tuple[int, float, np.ndarray]]:
        """(index, time s, 8-bit grayscale picture) of each frame in order; with ``wanted``
        only those frames are decoded (the others are only grabbed) and yielded."""
        k = 0
        fps = self._cap.get(cv2.CAP_PROP_FPS)
        by_rate = False  # a back end that gives no frame times: k / fps, the video's own rate
        while True:
            if wanted is not None and k > max(wanted, default=-1):
                return
            if not self._cap.grab():
                return
            t = self._cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
            if k == 1 and t <= 0.0 and fps > 0:
                by_rate = True
            if by_rate:
                t = k / fps
            if wanted is None or k in wanted:
                ok, frame = self._cap.retrieve()
                if not ok or frame is None:
                    raise InputError(f"frame {k} does not decode", str(self.path))
                if frame.ndim == 3:
                    frame = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
                yield k, t, frame
            k += 1


def write_video(path: str | os.PathLike, frames, fps: float, size: tuple[int, int]) -> None:
    """Write 8-bit grayscale frames (an iterable of (height, width) arrays) to a lossless FFV1
    video (``.avi`` or ``.mkv``) at ``fps`` frames per second.

    Raises:
        ValueError: OpenCV cannot write such a video here.
    """
    writer = cv2.VideoWriter(
        str(path), cv2.VideoWriter_fourcc(*"FFV1"), float(fps), size, isColor=False
    )
    if not writer.isOpened():
        raise ValueError(f"OpenCV cannot write an FFV1 video at {path}")
    try:
        for frame in frames:
            writer.write(frame)
    finally:
        writer.release()
