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


def pixel_from_camera_point(p_cam: np.ndarray, intrinsics: np.ndarray, jacobians: bool = False):
    """Project camera-frame points (..., 3) to pixels (..., 2).

    Args:
        p_cam: Points in {C}, m, Z > 0. Shape (..., 3).
        intrinsics: (9,) vector, see the module docstring.
        jacobians: Also return d pixel / d p_cam (..., 2, 3) and d pixel / d intrinsics
            (..., 2, 9).
    """
    fx, fy, cx, cy, k1, k2, p1, p2, k3 = intrinsics
    X, Y, Z = p_cam[..., 0], p_cam[..., 1], p_cam[..., 2]
    iz = 1.0 / Z
    x, y = X * iz, Y * iz
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    uv = np.stack([fx * xd + cx, fy * yd + cy], axis=-1)
    if not jacobians:
        return uv
    dradial_dr2 = k1 + r2 * (2 * k2 + 3 * k3 * r2)
    # d(xd, yd) / d(x, y)
    dxd_dx = radial + 2 * x * x * dradial_dr2 + 2 * p1 * y + 6 * p2 * x
    dxd_dy = 2 * x * y * dradial_dr2 + 2 * p1 * x + 2 * p2 * y
    dyd_dx = 2 * x * y * dradial_dr2 + 2 * p1 * x + 2 * p2 * y
    dyd_dy = radial + 2 * y * y * dradial_dr2 + 6 * p1 * y + 2 * p2 * x
    # d(x, y) / d(X, Y, Z) = [[1/Z, 0, -x/Z], [0, 1/Z, -y/Z]]
    D_p = np.zeros(p_cam.shape[:-1] + (2, 3))
    D_p[..., 0, 0] = fx * dxd_dx * iz
    D_p[..., 0, 1] = fx * dxd_dy * iz
    D_p[..., 0, 2] = -fx * (dxd_dx * x + dxd_dy * y) * iz
    D_p[..., 1, 0] = fy * dyd_dx * iz
    D_p[..., 1, 1] = fy * dyd_dy * iz
    D_p[..., 1, 2] = -fy * (dyd_dx * x + dyd_dy * y) * iz
    D_k = np.zeros(p_cam.shape[:-1] + (2, 9))
    D_k[..., 0, 0] = xd
    D_k[..., 1, 1] = yd
    D_k[..., 0, 2] = 1.0
    D_k[..., 1, 3] = 1.0
    for col, (ax, ay) in zip(
        (4, 5, 8), ((x * r2, y * r2), (x * r2**2, y * r2**2), (x * r2**3, y * r2**3)), strict=True
    ):
        D_k[..., 0, col] = fx * ax
        D_k[..., 1, col] = fy * ay
    D_k[..., 0, 6] = fx * 2 * x * y
    D_k[..., 1, 6] = fy * (r2 + 2 * y * y)
    D_k[..., 0, 7] = fx * (r2 + 2 * x * x)
    D_k[..., 1, 7] = fy * 2 * x * y
    return uv, D_p, D_k
