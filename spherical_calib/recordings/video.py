"""``import-video``: a video file and a joint log to a DATASET (SPEC §10).

The video is read with OpenCV's ``VideoCapture`` (:class:`~spherical_calib.vision.frames.
VideoFrames`), each frame's time the video's own (its presentation time, s from the start).
``LOG.csv`` has the columns ``t,<the mechanism's joint names>``: t in seconds on the video's
clock, the readings in rad or m (for a known-poses mechanism ``bx..bqz``). Both streams then go
through :func:`~spherical_calib.recordings.importer.import_recording`.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from spherical_calib.exceptions import InputError
from spherical_calib.io.csvtable import read_csv_table
from spherical_calib.kinematics.mechanism import Mechanism
from spherical_calib.recordings.importer import (
    ImportOptions,
    ImportResult,
    check_import_output,
    import_recording,
)
from spherical_calib.recordings.still import JointStream, quaternion_column


def read_joints_log(path: str | os.PathLike, mechanism: Mechanism) -> JointStream:
    """``LOG.csv``: ``t,<joint names>``, sorted by t.

    Raises:
        InputError: a missing file or column, a non-number, fewer than two rows, a time that
            repeats, or a pose that is not a unit quaternion (naming the row).
    """
    names = tuple(mechanism.joint_names)
    columns = ("t", *names)
    table = read_csv_table(path, columns, ",".join(columns), "joint readings")
    values = table.floats(columns)
    if len(values) < 2:
        raise InputError(f"has {len(values)} rows, at least 2 needed", table.path)
    bad = np.flatnonzero(~np.all(np.isfinite(values), axis=1))
    if bad.size:
        raise InputError("not a finite number", table.path, int(bad[0]) + 1)
    c = quaternion_column(names)
    if c is not None:
        quat = slice(1 + c, 5 + c)  # after the t column
        norm = np.linalg.norm(values[:, quat], axis=1)
        off = np.flatnonzero(np.abs(norm - 1.0) > 1e-3)
        if off.size:
            raise InputError("bqw..bqz is not a unit quaternion", table.path, int(off[0]) + 1)
        values[:, quat] /= norm[:, None]
    order = np.argsort(values[:, 0], kind="stable")
    t = values[order, 0]
    same = np.flatnonzero(np.diff(t) <= 0)
    if same.size:
        raise InputError(f"time {t[same[0]]!r} s appears twice", table.path)
    return JointStream(t, values[order, 1:], names, c, str(table.path))


class _VideoSource:
    def __init__(self, path: Path) -> None:
        from spherical_calib.vision.frames import VideoFrames

        self.path = path
        self.description = str(path)
        with VideoFrames(path) as v:
            self.n_frames = v.n_frames

    def scan(self) -> Iterator[tuple[float, np.ndarray]]:
        from spherical_calib.vision.frames import VideoFrames

        with VideoFrames(self.path) as v:
            for _, t, gray in v.frames():
                yield t, gray

    def fetch(self, wanted: set[int]) -> Iterator[tuple[int, np.ndarray]]:
        from spherical_calib.vision.frames import VideoFrames

        with VideoFrames(self.path) as v:
            for k, _, gray in v.frames(wanted):
                yield k, gray


def import_video(
    video: str | os.PathLike,
    joints_log: str | os.PathLike,
    root: str | os.PathLike,
    *,
    camera,
    target,
    mechanism: Mechanism,
    options: ImportOptions | None = None,
    camera_file: str | os.PathLike | None = None,
    target_file: str | os.PathLike | None = None,
    progress: bool = True,
) -> ImportResult:
    """A DATASET from a video and its joint log (module docstring; the rest as
    :func:`~spherical_calib.recordings.importer.import_recording`).

    Raises:
        InputError: a missing or unreadable video or log, and the import's own errors.
    """
    check_import_output(root)
    stream = read_joints_log(joints_log, mechanism)
    source = _VideoSource(Path(video))
    info = {"video": str(video), "joints_log": str(joints_log)}
    return import_recording(
        source,
        stream,
        root,
        camera=camera,
        target=target,
        mechanism=mechanism,
        options=options,
        camera_file=camera_file,
        target_file=target_file,
        source=info,
        progress=progress,
    )
