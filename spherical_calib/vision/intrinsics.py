"""Intrinsic camera calibration from pictures of any target (``spherical-calib camera``).

Every picture of a folder is searched for the target's points (its ``finder``, no camera model
needed; for ChArUco ``CharucoDetector``, corners refined by point symmetry, :mod:`.corners`);
pictures with at least
``min_corners`` corners not on one line enter OpenCV's
``calibrateCameraExtended`` with the standard radial-tangential model [k1, k2, p1, p2, k3]. It
returns the RMS reprojection error, each picture's RMS, and the standard deviations of the
intrinsics (from the Jacobian and the residual variance). Pictures whose RMS exceeds
``outlier_factor`` times the median (and 0.5 px) are dropped, with their reason, and the
calibration is run once more without them. A target whose finder does not measure its points'
projections (the circle grids: the dots' area centroids) corrects them with each picture's pose
and the camera of a first calibration (``PlanarTarget.centred_points``), and the calibration is
run again until the points stop moving.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from spherical_calib.exceptions import InputError
from spherical_calib.kinematics.lie import make_pose, so3_exp
from spherical_calib.vision.camera import Camera
from spherical_calib.vision.detect import (
    collinear,
    format_rejections,
    read_gray,
)
from spherical_calib.vision.parallel import parallel_map
from spherical_calib.vision.target import PlanarTarget, TargetNotFound

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp")
INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")


@dataclass(frozen=True)
class PictureCalibration:
    """One picture's part in the calibration.

    Attributes:
        image: The picture's file name.
        used: Whether it entered the final calibration.
        reason: Why not, None if used.
        n_corners: The target's points found.
        rms_px: Its reprojection RMS in the final calibration, px (NaN if not used).
    """

    image: str
    used: bool
    reason: str | None
    n_corners: int
    rms_px: float = math.nan


@dataclass(frozen=True)
class IntrinsicsResult:
    """Outcome of an intrinsic calibration.

    Attributes:
        camera: The calibrated camera.
        rms_px: Overall reprojection RMS, px.
        std: Standard deviation of each intrinsic (fx, fy, cx, cy in px; k1, k2, p1, p2, k3).
        pictures: Every picture considered, in file-name order.
    """

    camera: Camera
    rms_px: float
    std: dict[str, float]
    pictures: tuple[PictureCalibration, ...]

    @property
    def n_used(self) -> int:
        """Number of pictures in the calibration."""
        return sum(p.used for p in self.pictures)

    def as_json(self) -> dict[str, Any]:
        """Machine-readable summary."""
        return {
            "rms_px": self.rms_px,
            "std": self.std,
            "camera": self.camera.as_dict(),
            "pictures": [
                {
                    "image": p.image,
                    "used": p.used,
                    "reason": p.reason,
                    "n_corners": p.n_corners,
                    "rms_px": p.rms_px if math.isfinite(p.rms_px) else None,
                }
                for p in self.pictures
            ],
        }

    def summary(self) -> str:
        """A readable report: intrinsics with their sigmas, per-picture errors, failures."""
        K, d = self.camera.K, self.camera.dist
        values = [K[0, 0], K[1, 1], K[0, 2], K[1, 2], *d]
        lines = [
            f"{self.n_used} of {len(self.pictures)} pictures used, RMS {self.rms_px:.4f} px",
            "  parameter        value        sigma",
        ]
        for name, v in zip(INTRINSIC_NAMES, values, strict=True):
            lines.append(f"  {name:<9} {v:>14.6g} {self.std[name]:>12.3g}")
        lines.append("  picture                          corners   RMS px")
        for p in self.pictures:
            if p.used:
                lines.append(f"  {p.image:<32} {p.n_corners:>7} {p.rms_px:>8.4f}")
        failed = [p for p in self.pictures if not p.used]
        if failed:
            lines.append(f"  not used ({len(failed)}):")
            lines += [f"    {p.image}: {p.reason}" for p in failed]
        return "\n".join(lines)


#: Most calibrations of the centring loop (for targets that correct their points by the pose).
CENTRING_ROUNDS = 4


def _finder(target: PlanarTarget) -> Any:
    """The target's point finder with the default options (a worker's setup)."""
    return target.finder(None)


def _find(finder: Any, path: str) -> tuple[str, np.ndarray, np.ndarray, tuple[int, int] | None]:
    gray = read_gray(path)
    if gray is None:
        return "unreadable image", np.zeros((0, 2)), np.zeros(0, int), None
    try:
        corners, ids, _ = finder.find(gray)
    except TargetNotFound as exc:
        return str(exc), np.zeros((0, 2)), np.zeros(0, int), (gray.shape[1], gray.shape[0])
    return "", corners, ids, (gray.shape[1], gray.shape[0])


def list_images(folder: str | os.PathLike) -> list[Path]:
    """Picture files of a folder (by extension), sorted by name.

    Raises:
        InputError: the folder does not exist or holds no picture.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError("picture folder not found", str(folder))
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise InputError(f"no pictures ({', '.join(IMAGE_SUFFIXES)}) in the folder", str(folder))
    return files


def calibrate_intrinsics(
    images: str | os.PathLike | list[str | os.PathLike],
    target: PlanarTarget,
    *,
    min_corners: int = 8,
    min_pictures: int = 3,
    flags: int = 0,
    fix_k3: bool = False,
    outlier_factor: float = 4.0,
    workers: int = 2,
    progress: bool = True,
) -> IntrinsicsResult:
    """Calibrate a camera's intrinsics from pictures of a target (any type).

    Args:
        images: A folder of pictures, or a list of picture files.
        target: The board in the pictures.
        min_corners: Fewest corners for a picture to be used.
        min_pictures: Fewest usable pictures.
        flags: Extra ``cv2.CALIB_*`` flags.
        fix_k3: Hold k3 at zero (``cv2.CALIB_FIX_K3``), for lenses with little distortion.
        outlier_factor: Drop pictures whose RMS exceeds this multiple of the median (and
            0.5 px), then calibrate again.
        workers: Parallel workers for the corner detection.
        progress: Show a progress bar on stderr when it is a terminal.

    Returns:
        An :class:`IntrinsicsResult`.

    Raises:
        InputError: no pictures, or fewer than ``min_pictures`` usable ones.
    """
    if fix_k3:
        flags |= cv2.CALIB_FIX_K3
    if isinstance(images, str | os.PathLike):
        source = str(images)
        files = list_images(images)
    else:
        files = [Path(p) for p in images]
        source = str(files[0].parent) if files else None
        if not files:
            raise InputError("no pictures given")
    found = parallel_map(
        _find,
        [str(p) for p in files],
        setup=_finder,
        setup_args=(target,),
        workers=workers,
        progress=progress,
        desc="corners",
    )
    sizes = [s for _, _, _, s in found if s is not None]
    image_size = max(set(sizes), key=sizes.count) if sizes else None
    status: dict[int, str | None] = {}
    for k, (why, _corners, ids, size) in enumerate(found):
        if why:
            status[k] = why
        elif size != image_size:
            status[k] = (
                f"picture is {size[0]}x{size[1]} px, the others {image_size[0]}x{image_size[1]} px"
            )
        elif len(ids) < min_corners:
            status[k] = f"only {len(ids)} {target.point_name} found (minimum {min_corners})"
        elif collinear(target.points_of(ids)[:, :2]):
            status[k] = "the corners found lie on one line"
        else:
            status[k] = None
    rms_by_picture: dict[int, float] = {}
    for attempt in range(2):
        used = [k for k in range(len(files)) if status[k] is None]
        if len(used) < min_pictures:
            reasons = format_rejections([(files[k].name, status[k]) for k in status if status[k]])
            raise InputError(
                f"only {len(used)} usable pictures (minimum {min_pictures})"
                + (f"; {reasons}" if reasons else ""),
                source,
            )
        obj = [target.points_of(found[k][2]).astype(np.float32) for k in used]
        points = [found[k][1] for k in used]
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        for _ in range(CENTRING_ROUNDS):
            img = [p.astype(np.float32).reshape(-1, 1, 2) for p in points]
            rms, K, dist, rvecs, tvecs, std_intr, _, per_view = cv2.calibrateCameraExtended(
                obj, img, image_size, None, None, flags=flags, criteria=criteria
            )
            # A target whose finder measures something else than its points' projections (a
            # circle grid's dots: the area centroids of their images) moves them with each
            # picture's pose and the camera; calibrate again until they stop moving.
            camera = Camera(image_size, K, np.asarray(dist, float).ravel()[:5])
            centred = [
                target.centred_points(camera, found[k][2], found[k][1],
                                      make_pose(so3_exp(np.ravel(r)), np.ravel(t)))[0]
                for k, r, t in zip(used, rvecs, tvecs, strict=True)
            ]  # fmt: skip
            pairs = zip(centred, points, strict=True)
            moved = max((float(np.max(np.abs(c - p))) for c, p in pairs), default=0.0)
            points = centred
            if moved < 1e-4:
                break
        per_view = np.asarray(per_view, dtype=float).ravel()
        rms_by_picture = dict(zip(used, per_view, strict=True))
        if attempt == 1:
            break
        limit = max(outlier_factor * float(np.median(per_view)), 0.5)
        outliers = [k for k, e in rms_by_picture.items() if e > limit]
        if not outliers:
            break
        for k in outliers:
            status[k] = (
                f"reprojection RMS {rms_by_picture[k]:.3f} px above {limit:.3f} px "
                f"({outlier_factor:g} x the median)"
            )
    std = np.asarray(std_intr, dtype=float).ravel()
    camera = Camera(image_size=image_size, K=K, dist=np.asarray(dist, float).ravel()[:5])
    pictures = tuple(
        PictureCalibration(
            image=files[k].name,
            used=status[k] is None,
            reason=status[k],
            n_corners=len(found[k][2]),
            rms_px=rms_by_picture.get(k, math.nan) if status[k] is None else math.nan,
        )
        for k in range(len(files))
    )
    return IntrinsicsResult(
        camera=camera,
        rms_px=float(rms),
        std={name: float(std[i]) for i, name in enumerate(INTRINSIC_NAMES)},
        pictures=pictures,
    )
