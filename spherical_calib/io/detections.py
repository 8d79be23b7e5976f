"""A DATASET's ``detections.json``: the detected corners, read into plain arrays.

The calibration layer takes :class:`~spherical_calib.measurements.CornerData`; this module
reads it from the file ``spherical-calib detect`` writes, in the rows of the observations.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from factors.camera import intrinsics_vector
from spherical_calib.exceptions import InputError
from spherical_calib.measurements import CornerData, Observations
from spherical_calib.vision.camera import Camera
from spherical_calib.vision.target import target_from_dict


def read_corner_data(dataset: str | Path, observations: Observations) -> CornerData:
    """The corners of every observation row from ``DATASET/detections.json``.

    Raises:
        InputError: missing/malformed detections file, or a row whose picture it lacks.
    """
    path = Path(dataset) / "detections.json"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        camera = Camera.from_dict(data["camera"], str(path))
        target = target_from_dict(data["target"], str(path))
        by_image = {p["image"]: p for p in data["pictures"] if p["status"] == "ok"}
    except FileNotFoundError:
        raise InputError("not found; run 'spherical-calib detect' first", str(path)) from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"malformed detections ({type(exc).__name__}: {exc})", str(path)) from None
    if observations.image is None:
        raise InputError("observations have no image column to match the detections", str(path))
    pic, pts, px, ssr = [], [], [], []
    for k, image in enumerate(observations.image):
        entry = by_image.get(image)
        if entry is None:
            raise InputError("no usable detection for this picture", str(path), image=image)
        try:
            ids = np.asarray(entry["corner_ids"], dtype=int)
            pixels = np.asarray(entry["corners_px"], dtype=float).reshape(-1, 2)
            rms = entry.get("rms_px")
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"malformed detection ({exc})", str(path), image=image) from None
        try:
            if ids.size != len(pixels):
                raise ValueError("as many ids as pixels")
            points = target.points_of(ids)
        except ValueError:
            raise InputError("corner ids and pixels do not match the board", str(path),
                             image=image) from None  # fmt: skip
        pic.append(np.full(ids.size, k))
        pts.append(points)
        px.append(pixels)
        ssr.append(float(rms) ** 2 * 2 * ids.size if rms is not None else math.nan)
    return CornerData(
        picture=np.concatenate(pic),
        points_target=np.concatenate(pts),
        pixels=np.concatenate(px),
        intrinsics=intrinsics_vector(camera.K, camera.dist),
        image_size=(int(camera.width), int(camera.height)),
        pnp_ssr_px2=np.array(ssr),
        n_rows=len(observations.image),
        source=str(path),
    )
