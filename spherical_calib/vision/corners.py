"""Sub-pixel refinement of chessboard corners by point symmetry.

Around a chessboard corner the picture is point-symmetric: two straight edges cross there and
opposite sectors have the same colour, and this survives perspective, blur (a symmetric PSF)
and pixel integration. In a ChArUco board the two markers next to a corner sit in the two
white squares, point-symmetric about the corner too, so the symmetry holds out to the first
marker cells inside their black border. The refined corner q minimises

    sum_j w(|j|) [I(q + j) - I(q - j)]^2      over the integer offsets j of a disc of radius r

by Gauss-Newton, with I the bilinear interpolant of the picture (its fractional phase is the
same at q + j and q - j, so interpolation adds no bias). This is the symmetry criterion of
Schöps et al., "Why having 10,000 parameters in your camera model is better than twelve"
(CVPR 2020), here in a compact form. On rendered pictures it locates corners with ~0.01 px
RMS where ``cornerSubPix`` (OpenCV's ChArUco refinement) gives ~0.04 px (tests/benchmark).

The radius r is set per corner from the distance d to the nearest detected marker corner (the
marker corner next to the chessboard corner, at gap * sqrt(2) on the board): the symmetric
zone reaches the marker's inner cells at (gap + cell) * sqrt(2), i.e. d (1 + cell / gap).
"""

from __future__ import annotations

import numpy as np


def symmetric_radius(
    corners_px: np.ndarray,
    marker_corners_px: np.ndarray,
    zone_ratio: float,
    factor: float = 0.85,
    margin_px: float = 1.5,
    limits: tuple[float, float] = (3.0, 20.0),
) -> np.ndarray:
    """Window radius per corner for :func:`refine_corners_symmetric`.

    Args:
        corners_px: Chessboard corners, px. Shape (M, 2).
        marker_corners_px: All detected marker corners, px. Shape (K, 2).
        zone_ratio: (gap + cell) / gap of the board: how much farther than the nearest marker
            corner the symmetric zone reaches.
        factor: Safety factor (< 1).
        margin_px: Subtracted for blur.
        limits: (min, max) radius, px.

    Returns:
        Radius per corner, px. Shape (M,).
    """
    corners_px = np.asarray(corners_px, float).reshape(-1, 2)
    marker_corners_px = np.asarray(marker_corners_px, float).reshape(-1, 2)
    if len(marker_corners_px) == 0:
        return np.full(len(corners_px), limits[0])
    d = np.linalg.norm(corners_px[:, None, :] - marker_corners_px[None, :, :], axis=-1).min(1)
    return np.clip(factor * zone_ratio * d - margin_px, *limits)


def refine_corners_symmetric(
    gray: np.ndarray,
    corners_px: np.ndarray,
    radius_px: np.ndarray | float,
    max_iterations: int = 12,
    tol_px: float = 1e-4,
) -> tuple[np.ndarray, np.ndarray]:
    """Refine corners to the centre of point symmetry of the picture (see the module doc).

    Args:
        gray: The picture, grayscale. Shape (H, W).
        corners_px: Initial corners (within ~1 px), OpenCV pixel convention. Shape (M, 2).
        radius_px: Window radius per corner (or one for all), px. Shape (M,) or ().
        max_iterations: Gauss-Newton iterations at most.
        tol_px: Converged when the last step is below this, px.

    Returns:
        (refined, ok): refined corners, shape (M, 2), and whether each converged (last step
        below 0.01 px, a well-conditioned system, moved less than max(1, 0.3 r) px); where
        not, the corner is left where it was. Shape (M,).
    """
    img = np.asarray(gray)  # gathered patch by patch: no full-image conversion
    h, w = img.shape
    q = np.array(corners_px, dtype=np.float64).reshape(-1, 2)
    start = q.copy()
    m = len(q)
    if m == 0:
        return q, np.zeros(0, dtype=bool)
    radius = np.broadcast_to(np.asarray(radius_px, dtype=float), (m,))
    R = int(np.ceil(radius.max()))
    offsets = np.arange(-R, R + 2)  # patch rows/cols relative to floor(q)
    jx, jy = np.meshgrid(np.arange(-R, R + 1), np.arange(-R, R + 1))
    rho = np.hypot(jx, jy)
    taper = np.clip(1.0 - (rho[None] / radius[:, None, None]) ** 2, 0.0, None)
    flip = (slice(None), slice(None, None, -1), slice(None, None, -1))
    conditioned = np.ones(m, dtype=bool)
    last_step = np.full(m, np.inf)
    active = np.ones(m, dtype=bool)
    for _ in range(max_iterations):
        base = np.floor(q).astype(np.intp)
        frac = q - base
        cols = base[:, 0, None] + offsets[None]
        rows = base[:, 1, None] + offsets[None]
        inside = ((rows >= 0) & (rows < h))[:, :, None] & ((cols >= 0) & (cols < w))[:, None, :]
        patch = img[np.clip(rows, 0, h - 1)[:, :, None], np.clip(cols, 0, w - 1)[:, None, :]]
        patch = patch.astype(np.float64)
        valid = inside[:, :-1, :-1] & inside[:, 1:, :-1] & inside[:, :-1, 1:] & inside[:, 1:, 1:]
        fx = frac[:, 0, None, None]
        fy = frac[:, 1, None, None]
        p00, p01 = patch[:, :-1, :-1], patch[:, :-1, 1:]
        p10, p11 = patch[:, 1:, :-1], patch[:, 1:, 1:]
        top = p00 + fx * (p01 - p00)
        bottom = p10 + fx * (p11 - p10)
        value = top + fy * (bottom - top)  # I(q + j)
        gx = (1.0 - fy) * (p01 - p00) + fy * (p11 - p10)  # dI/dx at q + j
        gy = bottom - top
        weight = taper * (valid & valid[flip])
        r = value - value[flip]
        Jx = gx - gx[flip]
        Jy = gy - gy[flip]
        a = np.einsum("mij,mij,mij->m", weight, Jx, Jx)
        b = np.einsum("mij,mij,mij->m", weight, Jx, Jy)
        c = np.einsum("mij,mij,mij->m", weight, Jy, Jy)
        ux = np.einsum("mij,mij,mij->m", weight, Jx, r)
        uy = np.einsum("mij,mij,mij->m", weight, Jy, r)
        det = a * c - b * b
        good = det > 1e-9 * (a + c) ** 2
        safe = np.where(good, det, 1.0)
        step = -np.stack([(c * ux - b * uy) / safe, (a * uy - b * ux) / safe], axis=-1)
        step = np.where((good & active)[:, None], np.clip(step, -0.5, 0.5), 0.0)
        q += step
        size = np.max(np.abs(step), axis=1)
        conditioned &= good | ~active
        last_step = np.where(active, size, last_step)
        active &= good & (size >= tol_px)
        if not np.any(active):
            break
    moved = np.linalg.norm(q - start, axis=1)
    ok = conditioned & (last_step < 1e-2) & (moved < np.maximum(1.0, 0.3 * radius))
    q[~ok] = start[~ok]
    return q, ok
