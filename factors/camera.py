"""Pinhole camera with OpenCV's radial-tangential distortion, and its Jacobians (numpy).

Intrinsics vector (9,): [fx, fy, cx, cy, k1, k2, p1, p2, k3] (pixels; distortion unitless).
For a point p = (X, Y, Z) in the camera frame {C} (OpenCV: x right, y down, z forward):

    x = X / Z, y = Y / Z, r2 = x^2 + y^2, radial = 1 + k1 r2 + k2 r2^2 + k3 r2^3
    xd = x radial + 2 p1 x y + p2 (r2 + 2 x^2),  yd = y radial + p1 (r2 + 2 y^2) + 2 p2 x y
    u = fx xd + cx,  v = fy yd + cy

Pixel centres sit at integer coordinates (OpenCV's convention).
"""

from __future__ import annotations

import numpy as np

INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")


def intrinsics_vector(K: np.ndarray, dist) -> np.ndarray:
    """[fx, fy, cx, cy, k1, k2, p1, p2, k3] from a 3x3 K and OpenCV distortion (up to 5)."""
    d = np.zeros(5)
    dist = np.asarray(dist, dtype=float).ravel()[:5]
    d[: dist.size] = dist
    return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], *d], dtype=float)


def distort(xy: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's radial-tangential distortion of normalised coordinates, and its Jacobian.

    Args:
        xy: Normalised undistorted coordinates (X/Z, Y/Z). Shape (..., 2).
        dist: [k1, k2, p1, p2, k3]. Shape (5,).

    Returns:
        (xd (..., 2), d xd / d xy (..., 2, 2)).
    """
    k1, k2, p1, p2, k3 = dist
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    c = 2.0 * (k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2))  # 2 d radial / d r2
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    J = np.empty(xy.shape[:-1] + (2, 2))
    J[..., 0, 0] = radial + c * x * x + 2.0 * p1 * y + 6.0 * p2 * x
    J[..., 0, 1] = c * x * y + 2.0 * p1 * x + 2.0 * p2 * y
    J[..., 1, 0] = J[..., 0, 1]
    J[..., 1, 1] = radial + c * y * y + 6.0 * p1 * y + 2.0 * p2 * x
    return np.stack([xd, yd], axis=-1), J


def pixel_from_camera_point(p_cam: np.ndarray, intrinsics: np.ndarray, jacobians: bool = False):
    """Project camera-frame points (..., 3) to pixels (..., 2).

    Args:
        p_cam: Points in {C}, m, Z > 0. Shape (..., 3).
        intrinsics: (9,) vector, see the module docstring.
        jacobians: Also return d pixel / d p_cam (..., 2, 3) and d pixel / d intrinsics
            (..., 2, 9).
    """
    fx, fy, cx, cy = intrinsics[:4]
    iz = 1.0 / p_cam[..., 2]
    x, y = p_cam[..., 0] * iz, p_cam[..., 1] * iz
    xy = np.stack([x, y], axis=-1)
    d, D_xy = distort(xy, intrinsics[4:])
    uv = np.stack([fx * d[..., 0] + cx, fy * d[..., 1] + cy], axis=-1)
    if not jacobians:
        return uv
    # d(x, y) / d(X, Y, Z) = [[1/Z, 0, -x/Z], [0, 1/Z, -y/Z]]
    xy_D_p = np.zeros(p_cam.shape[:-1] + (2, 3))
    xy_D_p[..., 0, 0] = iz
    xy_D_p[..., 1, 1] = iz
    xy_D_p[..., :, 2] = -xy * iz[..., None]
    D_p = (D_xy @ xy_D_p) * np.array([fx, fy])[:, None]
    r2 = x * x + y * y
    D_k = np.zeros(p_cam.shape[:-1] + (2, 9))
    D_k[..., 0, 0] = d[..., 0]
    D_k[..., 1, 1] = d[..., 1]
    D_k[..., 0, 2] = 1.0
    D_k[..., 1, 3] = 1.0
    for col, power in ((4, 1), (5, 2), (8, 3)):
        D_k[..., 0, col] = fx * x * r2**power
        D_k[..., 1, col] = fy * y * r2**power
    D_k[..., 0, 6] = fx * 2 * x * y
    D_k[..., 1, 6] = fy * (r2 + 2 * y * y)
    D_k[..., 0, 7] = fx * (r2 + 2 * x * x)
    D_k[..., 1, 7] = fy * 2 * x * y
    return uv, D_p, D_k
