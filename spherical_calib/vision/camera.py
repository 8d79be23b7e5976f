"""The pinhole camera with OpenCV's radial-tangential lens distortion (numpy only).

``camera.json`` (SPEC §2.2): ``{"image_size": [w, h], "K": [[fx, 0, cx], [0, fy, cy],
[0, 0, 1]], "dist": [k1, k2, p1, p2, k3]}`` in pixels (no skew: OpenCV's projection ignores it).
The camera frame {C} is OpenCV's (x right, y down, z forward). Pixel coordinates follow OpenCV:
the centre of the top-left pixel is (0, 0), the image spans [-0.5, w - 0.5] x [-0.5, h - 0.5].

The model, for a point p_cam = (X, Y, Z) in {C} with Z > 0::

    x, y = X / Z, Y / Z;  r2 = x^2 + y^2;  radial = 1 + k1 r2 + k2 r2^2 + k3 r2^3
    xd = x radial + 2 p1 x y + p2 (r2 + 2 x^2)
    yd = y radial + p1 (r2 + 2 y^2) + 2 p2 x y
    u = fx xd + cx,  v = fy yd + cy

identical to ``cv2.projectPoints`` (checked in the tests). This module has no cv2 so that the
corner-level factors can use :func:`pixel_from_camera_point` and its Jacobian.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from factors.camera import distort, intrinsics_vector
from factors.camera import pixel_from_camera_point as _project
from spherical_calib.exceptions import InputError
from spherical_calib.vision.jsonfile import read_json, write_json


@dataclass(frozen=True, eq=False)
class Camera:
    """Intrinsics of a pinhole camera with radial-tangential distortion.

    Attributes:
        image_size: (width, height) in pixels.
        K: Camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], pixels. Shape (3, 3).
        dist: Distortion coefficients [k1, k2, p1, p2, k3] (OpenCV order). Shape (5,).
    """

    image_size: tuple[int, int]
    K: np.ndarray
    dist: np.ndarray

    def __post_init__(self) -> None:
        K = np.array(self.K, dtype=float).reshape(3, 3)
        dist = np.array(self.dist, dtype=float).reshape(5)
        if K[0, 1] != 0 or K[1, 0] != 0 or not np.array_equal(K[2], [0.0, 0.0, 1.0]):
            raise ValueError("K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]")
        K.setflags(write=False)
        dist.setflags(write=False)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "image_size", (int(self.image_size[0]), int(self.image_size[1])))

    @property
    def width(self) -> int:
        """Image width, pixels."""
        return self.image_size[0]

    @property
    def height(self) -> int:
        """Image height, pixels."""
        return self.image_size[1]

    @property
    def key(self) -> tuple[float, ...]:
        """A hashable summary of every parameter (for caches keyed by camera)."""
        return (*self.image_size, *self.K.ravel().tolist(), *self.dist.tolist())

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Camera) and self.key == other.key

    def __hash__(self) -> int:
        return hash(self.key)

    # -- files ----------------------------------------------------------------------------------

    @staticmethod
    def from_dict(data: Mapping[str, Any], source: str | None = None) -> Camera:
        """Validate a ``camera.json`` mapping (SPEC §2.2). Extra keys are ignored.

        Raises:
            InputError: a missing key, a wrong shape, a non-finite value, a non-positive image
                size or focal length, a skew, or a last row of K other than [0, 0, 1].
        """
        if not isinstance(data, Mapping):
            raise InputError("camera description must be a JSON object", source)
        missing = [k for k in ("image_size", "K", "dist") if k not in data]
        if missing:
            raise InputError(f"camera lacks key(s) {', '.join(missing)}", source)
        size = data["image_size"]
        if (
            not isinstance(size, list | tuple)
            or len(size) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)
        ):
            raise InputError(f"image_size must be [width, height] in pixels, got {size!r}", source)
        K = _numeric_array(data["K"], "K", (3, 3), source)
        dist = _numeric_array(data["dist"], "dist", (5,), source)
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise InputError("K must have positive focal lengths fx, fy", source)
        if K[0, 1] != 0 or K[1, 0] != 0 or not np.array_equal(K[2], [0.0, 0.0, 1.0]):
            raise InputError(
                "K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (OpenCV model, no skew)", source
            )
        return Camera(image_size=(size[0], size[1]), K=K, dist=dist)

    def as_dict(self) -> dict[str, Any]:
        """The ``camera.json`` mapping (SPEC §2.2)."""
        return {
            "image_size": list(self.image_size),
            "K": self.K.tolist(),
            "dist": self.dist.tolist(),
        }

    # -- projection -----------------------------------------------------------------------------

    def pixel_from_camera_point(self, p_cam: np.ndarray) -> np.ndarray:
        """Project points of {C} to pixels. (..., 3) m -> (..., 2) px (see the module doc)."""
        return pixel_from_camera_point(self.K, self.dist, p_cam)[0]

    def pixel_from_normalized(self, xy: np.ndarray) -> np.ndarray:
        """Distort and scale normalised image coordinates (X/Z, Y/Z). (..., 2) -> (..., 2) px."""
        return _pixel_from_normalized(self.K, self.dist, np.asarray(xy, dtype=float))[0]

    def normalized_from_pixel(
        self, uv: np.ndarray, iterations: int = 20, tol: float = 1e-14
    ) -> np.ndarray:
        """Undistort pixels to normalised coordinates (X/Z, Y/Z) by Newton's method.

        Args:
            uv: Pixel coordinates. Shape (..., 2).
            iterations: Maximum Newton steps.
            tol: Stop when every update is below this (normalised units).

        Returns:
            Normalised undistorted coordinates. Shape (..., 2). Exact to ~1e-14 wherever the
            distortion is invertible (inside the image for a sane lens).
        """
        uv = np.asarray(uv, dtype=float)
        fx, cx = self.K[0, 0], self.K[0, 2]
        fy, cy = self.K[1, 1], self.K[1, 2]
        yd = (uv[..., 1] - cy) / fy
        xd = (uv[..., 0] - cx) / fx
        target = np.stack([xd, yd], axis=-1)
        xy = target.copy()
        for _ in range(iterations):
            d, J = distort(xy, self.dist)
            r = d - target
            # Solve the 2x2 systems J step = r in closed form.
            a, b, c, e = J[..., 0, 0], J[..., 0, 1], J[..., 1, 0], J[..., 1, 1]
            det = a * e - b * c
            step = np.stack(
                [(e * r[..., 0] - b * r[..., 1]) / det, (a * r[..., 1] - c * r[..., 0]) / det], -1
            )
            xy = xy - step
            if np.all(np.abs(step) < tol):
                break
        return xy


def pixel_from_camera_point(
    K: np.ndarray, dist: np.ndarray, p_cam: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Project points of {C} to pixels, with the Jacobian d pixel / d p_cam.

    The one implementation of the camera model is :func:`factors.camera.pixel_from_camera_point`
    (numpy only), shared with the corner-level factors.

    Args:
        K: Camera matrix (no skew). Shape (3, 3).
        dist: [k1, k2, p1, p2, k3]. Shape (5,).
        p_cam: Points in the camera frame {C}, m, Z > 0. Shape (..., 3).

    Returns:
        (pixels, pixel_D_p_cam): pixel coordinates, shape (..., 2), and their Jacobian with
        respect to the point, px/m, shape (..., 2, 3).
    """
    k = intrinsics_vector(np.asarray(K, float), np.asarray(dist, float))
    uv, D_p, _ = _project(np.asarray(p_cam, dtype=float), k, jacobians=True)
    return uv, D_p


def _pixel_from_normalized(
    K: np.ndarray, dist: np.ndarray, xy: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels from normalised coordinates and d pixel / d xy. (..., 2) -> (..., 2), (..., 2, 2)."""
    d, J = distort(xy, dist)
    A = K[:2, :2]
    return d @ A.T + K[:2, 2], A @ J


def _numeric_array(value: Any, name: str, shape: tuple[int, ...], source: str | None) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be numbers of shape {list(shape)}", source) from None
    if arr.shape != shape:
        raise InputError(f"{name} must have shape {list(shape)}, got {list(arr.shape)}", source)
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} has a non-finite value", source)
    return arr


def load_camera(path: str | os.PathLike) -> Camera:
    """Read and validate a ``camera.json`` file.

    Raises:
        InputError: missing or unreadable file, invalid JSON, or invalid intrinsics.
    """
    return Camera.from_dict(read_json(path), str(path))


def save_camera(camera: Camera, path: str | os.PathLike, **extra: Any) -> None:
    """Write ``camera.json`` atomically, with optional extra (ignored on reading) keys."""
    write_json({**camera.as_dict(), **extra}, path)


def default_camera() -> Camera:
    """The default scene's camera: 1280 x 1024 px, f = 2700 px, a mild barrel distortion."""
    return Camera(
        image_size=(1280, 1024),
        K=np.array([[2700.0, 0.0, 639.5], [0.0, 2700.0, 511.5], [0.0, 0.0, 1.0]]),
        dist=np.array([-0.12, 0.25, 2e-4, -1e-4, 0.0]),
    )
