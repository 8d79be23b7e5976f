"""Image data sets: the DATASET folder of SPEC §2.2.

    DATASET/joints.csv     image,q1,q5        (image path relative to DATASET; rad; for another
                                               mechanism its joint columns, SPEC §5)
    DATASET/camera.json    intrinsics (see spherical_calib.vision.camera)
    DATASET/target.json    the ChArUco board (see spherical_calib.vision.target)
    DATASET/images/...     the pictures

Reading validates the three description files (raising :class:`InputError` naming the file and
row); the pictures themselves are only opened by the detector, which skips a missing or
unreadable one with its reason instead of failing. This module needs no cv2.
"""

from __future__ import annotations

import csv
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spherical_calib.exceptions import InputError
from spherical_calib.io.csvtable import read_csv_table
from spherical_calib.measurements import FIVE_BAR_JOINTS
from spherical_calib.outputs import atomic_open
from spherical_calib.vision.camera import Camera, load_camera, save_camera
from spherical_calib.vision.target import PlanarTarget, load_target, save_target

JOINTS_FILE = "joints.csv"
CAMERA_FILE = "camera.json"
TARGET_FILE = "target.json"
#: What ``detect`` writes into a DATASET (``calibrate`` reads them).
OBSERVATIONS_FILE = "observations.csv"
DETECTIONS_FILE = "detections.json"
IMAGES_DIR = "images"
JOINT_COLUMNS = ("image",) + FIVE_BAR_JOINTS


@dataclass(frozen=True)
class Dataset:
    """A validated DATASET folder.

    Attributes:
        root: The folder.
        images: Picture paths relative to ``root``, in ``joints.csv`` order. Length N.
        q: Joint readings in the columns ``joint_names`` (the five-bar's q1, q5 in rad).
            Shape (N, J).
        camera: The camera (``camera.json``).
        target: The board (``target.json``).
        joint_names: The mechanism's joint columns.
    """

    root: Path
    images: tuple[str, ...]
    q: np.ndarray
    camera: Camera
    target: PlanarTarget
    joint_names: tuple[str, ...] = FIVE_BAR_JOINTS

    def __len__(self) -> int:
        return len(self.images)

    def image_path(self, i: int) -> Path:
        """Absolute path of picture ``i``."""
        return self.root / self.images[i]

    @property
    def joints_path(self) -> Path:
        """``root / joints.csv``."""
        return self.root / JOINTS_FILE


def read_dataset(path: str | os.PathLike, joint_names: Sequence[str] = FIVE_BAR_JOINTS) -> Dataset:
    """Read and validate a DATASET folder (SPEC §2.2), joints in the columns ``joint_names``.

    Raises:
        InputError: the folder or one of joints.csv, camera.json, target.json is missing or
            invalid (naming the file, and the 1-based data row for joints.csv).
    """
    root = Path(path)
    if not root.exists():
        raise InputError("data set folder not found", str(root))
    if not root.is_dir():
        raise InputError("is not a folder (expected a DATASET folder with joints.csv)", str(root))
    camera = load_camera(root / CAMERA_FILE)
    target = load_target(root / TARGET_FILE)
    images, q = read_joints(root / JOINTS_FILE, joint_names)
    return Dataset(root=root, images=images, q=q, camera=camera, target=target,
                   joint_names=tuple(joint_names))  # fmt: skip


def read_joints(
    path: str | os.PathLike, joint_names: Sequence[str] = FIVE_BAR_JOINTS
) -> tuple[tuple[str, ...], np.ndarray]:
    """Read ``joints.csv`` (``image,q1,q5``, or the mechanism's joint columns; extra columns
    are ignored).

    Returns:
        (images, q): the picture paths, and the joint readings, shape (N, J).

    Raises:
        InputError: missing or unreadable file, wrong header, no rows, a short row, an empty
            image name, a repeated image, a non-number or non-finite joint value.
    """
    columns = ("image",) + tuple(joint_names)
    table = read_csv_table(path, columns, ",".join(columns), "pictures")
    images = table.column("image")
    seen: dict[str, int] = {}
    for r, name in enumerate(images, start=1):
        if not name:
            raise InputError("column 'image' is empty", table.path, r)
        if name in seen:
            raise InputError(f"image {name!r} is already listed in row {seen[name]}", table.path, r)
        seen[name] = r
    q = table.floats(tuple(joint_names))
    return tuple(images), q


def write_joints(
    path: str | os.PathLike,
    images: Sequence[str],
    q: np.ndarray,
    joint_names: Sequence[str] = FIVE_BAR_JOINTS,
) -> None:
    """Write ``joints.csv`` atomically (``image,q1,q5`` or the given joint columns): a
    temporary file, flushed to disk, then moved over ``path`` (:mod:`spherical_calib.outputs`),
    so a reader or a crash sees the old file or the new one, never a part."""
    q = np.asarray(q, dtype=float).reshape(-1, len(joint_names))
    if len(images) != len(q):
        raise ValueError("need one joint row per image")
    with atomic_open(path, "the joint readings", newline="") as f:
        w = csv.writer(f)
        w.writerow(("image",) + tuple(joint_names))
        for name, row in zip(images, q, strict=True):
            w.writerow([name, *(repr(float(v)) for v in row)])


def write_dataset_files(
    root: str | os.PathLike,
    images: Sequence[str],
    q: np.ndarray,
    camera: Camera,
    target: PlanarTarget,
    joint_names: Sequence[str] = FIVE_BAR_JOINTS,
) -> None:
    """Write camera.json, target.json and (last) joints.csv into an existing folder."""
    root = Path(root)
    save_camera(camera, root / CAMERA_FILE)
    save_target(target, root / TARGET_FILE)
    write_joints(root / JOINTS_FILE, images, q, joint_names)
