"""Sub-pixel refinement of chessboard corners by point symmetry.

Around a chessboard corner the picture is point-symmetric: two straight edges cross there and
opposite sectors have the same colour, and this survives perspective, blur (a symmetric PSF)
and pixel integration. In a ChArUco board the two markers next to a corner sit in the two
white squares, point-symmetric about the corner too, so the symmetry holds out to the first
marker cells inside their black border. The refined corner q minimises

    sum_j w(|j|) [I(q + j) - I(q - j)]^2      over the integer offsets j of a disc of radius r

by Gauss-Newton, with I an interpolant of the picture. This is the symmetry criterion of
Schöps et al., "Why having 10,000 parameters in your camera model is better than twelve"
(CVPR 2020), here in a compact form.

The interpolant matters. All the points q + j and q - j share the fractional phase t of q, so
an interpolation error that is even under the point reflection cancels in the difference, but
an odd one does not: bilinear interpolation's error has a third-order term
t (1 - t) (1 - 2 t) I'''(x) / 6, and I''' is odd about the corner. Where a board's edges run
along the pixel rows or columns, every pixel along an edge has the same phase, the term is
coherent along the whole edge, and bilinear interpolation moves the corner by up to ~0.013 px
(for a 0.7 px blur), the same for every corner of a fronto-parallel board (it vanishes at
t = 0 and 1/2, and averages out along a tilted edge). The default interpolant is therefore the
cardinal cubic spline (``interpolation="spline"``: the cubic B-spline through the pixel
values; it reproduces cubics, so the third-order term is gone; its kernel is truncated to
2 x 6 taps, where it has decayed below 1e-3), which leaves ~0.003 px: the aliasing that the
lens' blur lets through. ``"bilinear"`` keeps the former interpolant
(``benchmarks/detector_bias.py`` compares them).

The radius r is set per corner from the distance d to the nearest detected marker corner (the
marker corner next to the chessboard corner, at gap * sqrt(2) on the board): the symmetric
zone reaches the marker's inner cells at (gap + cell) * sqrt(2), i.e. d (1 + cell / gap).

**Perspective.** Point symmetry about the corner in the picture holds only where the board's
map to the picture is affine. The two edges through the corner stay straight lines through it
under any projection, but the features farther out (a ChArUco marker's black border, a
chessboard's next squares, an AprilGrid tag's border) are mapped by the perspective (and the
lens) to places that are no longer point-symmetric: the board's reflection about the corner,
seen in the picture, is ``P(q + j) = q - j + Q(j)`` with ``Q`` quadratic in the offset j to
leading order (``Q(j) = B[A^-1 j, A^-1 j]`` for the map's Jacobian A and second derivative B at
the corner). Left out, Q moves the corner along the tilt: ~0.001 px for the default board at
40 degrees, the same for every corner of the picture, and so a smooth function of the pose
that a kinematic fit absorbs (``benchmarks/pose_directions.py``). Given Q (from a pose: see
:func:`reflection_quadratics`; the detector computes it after its first PnP and refines
again), the criterion compares ``I(q + j)`` with ``I(q - j + Q(j))``, to first order in Q
``I(q - j) + grad I(q - j) . Q(j)``: the gradient at the reflected point is already computed.
"""

from __future__ import annotations

import math

import numpy as np

#: Interpolants of :func:`refine_corners_symmetric`.
INTERPOLATIONS = ("spline", "bilinear")
#: Half-width of the truncated cardinal-spline kernel, taps.
SPLINE_HALF_WIDTH = 6
_Z = math.sqrt(3.0) - 2.0  # pole of the cubic B-spline's interpolation filter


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


def _bspline3(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cubic B-spline and its derivative at x."""
    a = np.abs(x)
    inner = a < 1
    outer = (a >= 1) & (a < 2)
    value = np.where(inner, 2 / 3 - a**2 + a**3 / 2, np.where(outer, (2 - a) ** 3 / 6, 0.0))
    slope = np.where(inner, -2 * a + 1.5 * a**2, np.where(outer, -((2 - a) ** 2) / 2, 0.0))
    return value, np.sign(x) * slope


def interpolation_weights(frac: np.ndarray, method: str) -> tuple[np.ndarray, np.ndarray, int]:
    """1-D interpolation weights of the pixels around positions with fractional part ``frac``.

    The value at ``base + frac`` (base an integer) is ``sum_k w[k] I[base + k - L + 1]`` over
    k = 0 .. 2L - 1; its derivative the same with ``dw``.

    Args:
        frac: Fractional parts, in [0, 1). Shape (M,).
        method: ``"spline"`` (cardinal cubic spline, L = :data:`SPLINE_HALF_WIDTH`) or
            ``"bilinear"`` (L = 1).

    Returns:
        (w, dw, L): weights and derivative weights (per px), shape (M, 2L); the half-width L.
    """
    frac = np.asarray(frac, dtype=np.float64).reshape(-1)
    if method == "bilinear":
        w = np.stack([1.0 - frac, frac], axis=-1)
        dw = np.broadcast_to(np.array([-1.0, 1.0]), w.shape).copy()
        return w, dw, 1
    if method != "spline":
        raise ValueError(f"interpolation must be one of {INTERPOLATIONS}, got {method!r}")
    L = SPLINE_HALF_WIDTH
    # eta(t - o) = sum_k c_k beta3(t - o - k), c_k = sqrt(3) z^|k| (the inverse of the
    # B-spline's [1, 4, 1] / 6 sampling); for t in [0, 1) only a = o + k in -1 .. 2 count.
    a = np.arange(-1, 3)
    b, db = _bspline3(frac[:, None] - a[None, :])  # (M, 4)
    taps = np.arange(-L + 1, L + 1)
    c = math.sqrt(3.0) * _Z ** np.abs(a[:, None] - taps[None, :])  # (4, 2L)
    w, dw = b @ c, db @ c
    # Renormalise the truncated kernel: constants exactly, slopes of a ramp exactly.
    return w / w.sum(-1, keepdims=True), dw - dw.mean(-1, keepdims=True), L


def refine_corners_symmetric(
    gray: np.ndarray,
    corners_px: np.ndarray,
    radius_px: np.ndarray | float,
    max_iterations: int = 12,
    tol_px: float = 1e-4,
    interpolation: str = "spline",
    reflection: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Refine corners to the centre of point symmetry of the picture (see the module doc).

    Args:
        gray: The picture, grayscale. Shape (H, W).
        corners_px: Initial corners (within ~1 px), OpenCV pixel convention. Shape (M, 2).
        radius_px: Window radius per corner (or one for all), px. Shape (M,) or ().
        max_iterations: Gauss-Newton iterations at most.
        tol_px: Converged when the last step is below this, px.
        interpolation: ``"spline"`` (cardinal cubic spline) or ``"bilinear"`` (the former
            interpolant, biased by up to ~0.013 px for edges along the pixel rows; see the
            module doc).
        reflection: The board's point reflection about each corner in the picture, as the
            quadratic Q(j) = (a jx^2 + b jx jy + c jy^2) per image axis by which it departs
            from j -> -j (:func:`reflection_quadratics`); None: point symmetry in the picture
            (exact for an affine view). Shape (M, 2, 3): [corner, axis, (a, b, c)], per px.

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
    if interpolation not in INTERPOLATIONS:
        raise ValueError(f"interpolation must be one of {INTERPOLATIONS}, got {interpolation!r}")
    if m == 0:
        return q, np.zeros(0, dtype=bool)
    radius = np.broadcast_to(np.asarray(radius_px, dtype=float), (m,))
    R = int(np.ceil(radius.max()))
    jx, jy = np.meshgrid(np.arange(-R, R + 1), np.arange(-R, R + 1))
    rho = np.hypot(jx, jy)
    taper = np.clip(1.0 - (rho[None] / radius[:, None, None]) ** 2, 0.0, None)
    flip = (slice(None), slice(None, None, -1), slice(None, None, -1))
    quad = None
    if reflection is not None:
        coef = np.asarray(reflection, dtype=np.float64).reshape(m, 2, 3)
        monomials = np.stack([jx * jx, jx * jy, jy * jy]).astype(np.float64)  # (3, 2R+1, 2R+1)
        quad = np.einsum("mak,kyx->mayx", coef, monomials)  # Q(j): (M, 2, 2R+1, 2R+1)
    window = np.lib.stride_tricks.sliding_window_view
    conditioned = np.ones(m, dtype=bool)
    last_step = np.full(m, np.inf)
    active = np.ones(m, dtype=bool)
    for _ in range(max_iterations):
        base = np.floor(q).astype(np.intp)
        wx, dwx, L = interpolation_weights(q[:, 0] - base[:, 0], interpolation)
        wy, dwy, _ = interpolation_weights(q[:, 1] - base[:, 1], interpolation)
        offsets = np.arange(-R - L + 1, R + L + 1)  # patch rows/cols relative to base
        cols = base[:, 0, None] + offsets[None]
        rows = base[:, 1, None] + offsets[None]
        # A sample is valid when its whole stencil lies inside the picture.
        row_in = window((rows >= 0) & (rows < h), 2 * L, axis=1).all(-1)  # (M, 2R + 1)
        col_in = window((cols >= 0) & (cols < w), 2 * L, axis=1).all(-1)
        valid = row_in[:, :, None] & col_in[:, None, :]
        patch = img[np.clip(rows, 0, h - 1)[:, :, None], np.clip(cols, 0, w - 1)[:, None, :]]
        # Separable: along y with (w, dw), then along x with (w, dw); matmul over the taps.
        stencil = window(patch.astype(np.float64), 2 * L, axis=1)  # (M, 2R+1, 2R+2L, 2L)
        along_y = stencil @ np.stack([wy, dwy], axis=-1)[:, None]  # (M, y, x, [I, dI/dy])
        along_y = np.ascontiguousarray(along_y.transpose(0, 3, 2, 1))  # (M, 2, x, y)
        both = window(along_y, 2 * L, axis=2) @ np.stack([wx, dwx], axis=-1)[:, None, None]
        value = both[:, 0, :, :, 0].transpose(0, 2, 1)  # I(q + j), shape (M, 2R+1, 2R+1)
        gx = both[:, 0, :, :, 1].transpose(0, 2, 1)  # dI/dx at q + j
        gy = both[:, 1, :, :, 0].transpose(0, 2, 1)  # dI/dy at q + j
        weight = taper * (valid & valid[flip])
        r = value - value[flip]
        if quad is not None:  # compare with I(q - j + Q(j)), to first order in Q
            r -= gx[flip] * quad[:, 0] + gy[flip] * quad[:, 1]
        Jx = gx - gx[flip]
        Jy = gy - gy[flip]
        wJx, wJy = weight * Jx, weight * Jy
        a = np.sum(wJx * Jx, axis=(1, 2))
        b = np.sum(wJx * Jy, axis=(1, 2))
        c = np.sum(wJy * Jy, axis=(1, 2))
        ux = np.sum(wJx * r, axis=(1, 2))
        uy = np.sum(wJy * r, axis=(1, 2))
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


def reflection_quadratics(
    camera, T_cam_target: np.ndarray, p_target: np.ndarray, step_px: float = 4.0
) -> np.ndarray:
    """The board's point reflection about each of its points, seen in the picture through a
    pose and a camera: the quadratic Q of ``P(q + j) = q - j + Q(j)`` (module doc), for the
    ``reflection`` of :func:`refine_corners_symmetric`.

    ``P`` is computed exactly (the pixel back-projected onto the board's plane, reflected about
    the point on the board, projected again, lens included) at offsets of ``step_px`` along x,
    y and the diagonal, and its even part fitted by the three coefficients per axis (the odd,
    cubic part cancels between j and -j).

    Args:
        camera: A :class:`~spherical_calib.vision.camera.Camera` (``pixel_from_camera_point``,
            ``normalized_from_pixel``).
        T_cam_target: The board's pose in the camera. Shape (4, 4).
        p_target: The points in {T} (on the board's plane, z constant in {T}), m. Shape (M, 3).
        step_px: The offsets' length, px.

    Returns:
        (a, b, c) per point and image axis, per px: Q(j) = a jx^2 + b jx jy + c jy^2.
        Shape (M, 2, 3).
    """
    T = np.asarray(T_cam_target, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    p = np.asarray(p_target, dtype=np.float64).reshape(-1, 3)
    p_cam = p @ R.T + t
    q = camera.pixel_from_camera_point(p_cam)  # (M, 2)
    s = float(step_px)
    steps = s * np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    offsets = np.concatenate([steps, -steps])  # (6, 2)
    x = q[:, None, :] + offsets[None]  # (M, 6, 2)
    ray = np.concatenate([camera.normalized_from_pixel(x), np.ones(x.shape[:-1] + (1,))], -1)
    normal = R[:, 2]  # the board's plane through each point, in {C}
    X = ray * ((p_cam @ normal)[:, None] / (ray @ normal))[..., None]  # (M, 6, 3) on it
    mirrored = 2.0 * p[:, None, :] - (X - t) @ R  # reflected about the point, in {T}
    back = camera.pixel_from_camera_point(mirrored @ R.T + t)  # P(q + j)
    Q = back - q[:, None, :] + offsets[None]  # (M, 6, 2)
    even = 0.5 * (Q[:, :3] + Q[:, 3:]) / (s * s)  # Q(j) / s^2 at (1, 0), (0, 1), (1, 1)
    a, c = even[:, 0], even[:, 1]
    b = even[:, 2] - a - c
    return np.stack([a, b, c], axis=-1)  # (M, 2, 3)
