"""A synthetic camera: unbiased pictures of a target (any type) at a known pose.

The picture is the board's radiance (texture x uneven light) blurred by the lens' PSF (a
Gaussian), integrated over each pixel's area and sampled, in that physical order; then additive
Gaussian noise and 8-bit quantisation. The optics blur the scene *before* the pixels sample it,
so a pixel-aligned edge is not aliased more than the lens allows. (Blurring the already sampled
pixels instead, ``blur_stage="sampled"``, the renderer's former model, keeps the aliasing of the
bare pixel box: pictures of a board aligned with the pixel rows are then no longer samples of a
point-symmetric image about the true corner, and any corner detector is biased by up to 0.03 px
depending on the sub-pixel phase; see ``benchmarks/detector_bias.py``.)

**The exact method** (``method="exact"``, the default) computes that model by forward
rasterisation with exact area coverage, in four steps.

1. *Polygons.* The board is the paper (board and margin, white) with the black regions on it
   (the target's ``black_outline``, :mod:`spherical_calib.vision.target`; for ChArUco
   :meth:`~spherical_calib.vision.board.BoardTexture.black_outline`: the edges between black
   and white squares and marker cells), as directed straight edges of the board plane z = 0,
   written in the board frame {B} (x right, y down seen from the front, z into the board; the
   target's ``T_board_target``, the identity for ChArUco) so that one orientation rule serves
   every target. The radiance is ``background + (white - background) cover(paper) + (black - white)
   cover(black)``: one weighted winding number, so the edges carry these weights.
2. *Projection.* (X, Y, Z) = [r1 r2 t] (x, y, 1) maps the board plane into {C}. The edges are
   first clipped (:func:`~spherical_calib.vision.raster.clip_edges`) to the half-planes of the
   board plane that see the image (10 % wider than the undistorted image border, Z > 0), so a
   board partly behind the camera or far outside the view is cut where it leaves it, and the
   distortion is only evaluated where it is invertible. A straight edge projects to a straight
   line before distortion; the distortion bends it, so each edge is cut into equal parts until
   every chord is within :data:`SAGITTA_PX` = 1e-4 px of the curve (:func:`_subdivide`; the
   chord polygon then moves an edge by at most 1e-4 px, 2/3 of it on average). Only the
   printed side is rendered: seen from behind (det [r1 r2 t] <= 0) the picture is background.
3. *Coverage.* On a grid of B x B cells per pixel (B = :func:`psf_oversample` of the blur: 3
   for 0.7 px, 1 without blur; the pixel (u, v) covers [u - 1/2, u + 1/2] x [v - 1/2, v + 1/2],
   OpenCV's convention) over the board's bounding box plus 2 + 4 sigma px, each cell's exact
   mean radiance is the integral of the winding number over it
   (:func:`~spherical_calib.vision.raster.edge_coverage`: the accumulation buffer of font
   rasterisers, exact to rounding; interior cells are exact constants, no sampling anywhere).
4. *Light, blur, pixel box.* Each cell is multiplied by the light at its centre, the fine grid
   is blurred by a sampled Gaussian of sigma B sigma cells (radius 4 sigma) and averaged B x B
   into pixels. The B cells' box filters side by side are the pixel's box filter, so a pixel
   is exactly ``sum_j g_j F(u - j / B)`` with F = radiance * pixel box: the comb (quadrature)
   rule, step 1 / B, for the convolution of F with the Gaussian. F has kinks at the ends of the
   pixel box, so the rule errs by O(1 / B^2), zero on average over an edge's sub-cell phase:
   across a straight edge at most 0.0036 of the contrast (0.52 grey level) at sigma 0.7 px and
   B = 3, 0.001 at B = 6 (``test_blurred_edge_is_the_analytic_profile``). It does not
   move corners measurably: the coherent corner error of a head-on board is the same at
   B = 3, 4, 6, 9 (0.0044-0.0046 px; the blur's physical aliasing, see
   ``benchmarks/detector_bias.py``). From the light on, the arithmetic is float32 (1e-5 grey
   level), the coverage float64.

The rest of the picture is the lit background; then the noise (float32 draws from the given
generator) and the rounding to 8 bits (half to even) in one pass. ``blur_stage="sampled"``
renders the exact coverage with B = 1 and lights and blurs the sampled pixels. A 1280 x 1024
picture of the default scene takes ~0.035 s on a 2-core machine, 8x less than the lattice
method; a board filling the picture 10x less, a strongly distorting lens 20x
(``benchmarks/render.py``).

**The lattice method** (``method="lattice"``, the former renderer, kept unchanged as an
independent reference: the same model by inverse mapping). Each fine cell is averaged over
the points of a lattice (:func:`sample_pattern`, >= :data:`MIN_CELL_SAMPLES` points per cell)
shifted per cell by an equidistributed offset (:func:`cell_shifts`, so the lattice's 1/n steps
do not line up along a pixel-aligned edge and move it); each sample is undistorted to a ray of
{C} (exactly, by Newton, at the pixel corners, bilinearly inside a pixel: < 1e-5 px),
intersected with the board plane, and the board's exact texture
(:class:`~spherical_calib.vision.board.BoardTexture`) is sampled there; only the pixels near an
edge are supersampled (``adaptive``). Its sampling error falls as the samples grow
(``supersample``); it converges to the exact method's pictures
(``test_exact_and_lattice_renderers_agree``).
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from spherical_calib.kinematics.lie import pose_inverse
from spherical_calib.vision.board import BoardTexture, board_frame_edges
from spherical_calib.vision.camera import Camera
from spherical_calib.vision.raster import clip_edges, edge_coverage, ragged_range
from spherical_calib.vision.target import CharucoTarget, PlanarTarget


@dataclass(frozen=True)
class RenderOptions:
    """How pictures are rendered (see :func:`render_target`).

    Attributes:
        supersample: Lattice method only: S x S samples per pixel (on a lattice, see
            :func:`sample_pattern`); the exact method needs no samples.
        blur_sigma_px: Standard deviation of the Gaussian blur (optics), px; 0 for none.
        noise_std: Standard deviation of the additive Gaussian noise, grey levels (of 255).
        illumination: Strength of the uneven light: relative brightness change from the image
            centre to its edge (a random-direction gradient plus vignetting); 0 for uniform.
        black_level: Grey level of the black ink under uniform light.
        white_level: Grey level of the white paper under uniform light.
        background_level: Grey level of everything that is not the board or its margin.
        margin_squares: Width of the white paper margin around the board, in the target's
            pitch (squares of a ChArUco board or a chessboard).
        adaptive: Lattice method only: supersample only near edges (see
            :func:`render_target`).
        blur_stage: ``"optical"`` (blur the scene before the pixels sample it, the physical
            order) or ``"sampled"`` (blur the sampled picture: the former, aliased model).
        method: ``"exact"`` (exact area coverage of the board's polygons, the default) or
            ``"lattice"`` (the former renderer by inverse mapping and lattice samples, kept as
            an independent reference).
    """

    supersample: int = 6
    blur_sigma_px: float = 0.7
    noise_std: float = 2.0
    illumination: float = 0.2
    black_level: float = 25.0
    white_level: float = 225.0
    background_level: float = 80.0
    margin_squares: float = 1.0
    adaptive: bool = True
    blur_stage: str = "optical"
    method: str = "exact"


#: Fine-grid factor per unit of blur: B = ceil(PSF_SAMPLES_PER_SIGMA / blur_sigma_px), so the
#: Gaussian spans >= 2 fine cells per sigma: the profile of a straight edge is then the
#: continuous box x Gaussian one to 0.0036 of the contrast at sigma 0.7 px (B = 3; B = 2 leaves
#: 0.008; the exact method, see the module doc).
PSF_SAMPLES_PER_SIGMA = 2.0
#: Fewest lattice points per fine cell: a rank-1 lattice of a few points lies on few lines (4 on
#: one), and an edge along them is sampled in coarse steps (0.03 px corner noise seen at 56 deg).
MIN_CELL_SAMPLES = 8
#: Largest fine-grid factor (a blur below 0.5 px is rendered with B = 4).
MAX_PSF_OVERSAMPLE = 4


def psf_oversample(blur_sigma_px: float) -> int:
    """Fine-grid factor B for a blur: 1 without blur, else ceil(2 / sigma) in [2, 4]."""
    if blur_sigma_px <= 0:
        return 1
    return int(min(max(math.ceil(PSF_SAMPLES_PER_SIGMA / blur_sigma_px), 2), MAX_PSF_OVERSAMPLE))


def render_target(
    T_cam_target: np.ndarray,
    target: PlanarTarget,
    camera: Camera,
    *,
    supersample: int = 6,
    blur_sigma_px: float = 0.7,
    noise_std: float = 2.0,
    illumination: float = 0.2,
    rng: np.random.Generator | None = None,
    black_level: float = 25.0,
    white_level: float = 225.0,
    background_level: float = 80.0,
    margin_squares: float = 1.0,
    adaptive: bool = True,
    blur_stage: str = "optical",
    method: str = "exact",
) -> np.ndarray:
    """Render a grayscale picture of the board seen by the camera.

    Args:
        T_cam_target: Pose of the target frame {T} in the camera frame {C}, m. Shape (4, 4).
        target: The board.
        camera: Intrinsics and distortion; the picture has ``camera.image_size``.
        supersample: Lattice method only: S x S samples per pixel, on a rank-1 lattice (>= 1).
        blur_sigma_px: Gaussian blur sigma, px (0: none).
        noise_std: Additive Gaussian noise sigma, grey levels (0: none).
        illumination: Uneven-light strength (0: uniform); its direction is drawn from ``rng``.
        rng: Random generator for noise and light direction (a fresh unseeded one if None).
        black_level: Grey level of the ink; white_level: of the paper; background_level: of the
            surroundings (all under uniform light).
        margin_squares: White paper margin around the board, in squares.
        adaptive: Lattice method only: supersample only pixels near an edge (where the texture
            differs between the corners of the pixel or of a neighbour); exact as long as every
            texture feature spans >= 3 px, else (automatically) every pixel is supersampled.
        blur_stage: ``"optical"``: light, blur and pixel integration in the physical order on
            a fine grid (see the module doc). ``"sampled"``: the former, aliased model: each
            pixel's box-filtered value, then light and blur applied to the sampled pixels.
        method: ``"exact"``: exact area coverage of the projected board polygons (see the
            module doc). ``"lattice"``: the former renderer, kept as an independent reference:
            max(ceil(S^2 / B^2), 8) lattice samples per fine cell (:data:`MIN_CELL_SAMPLES`) for
            ``"optical"``, S x S per pixel for ``"sampled"``.

    Returns:
        uint8 image. Shape (height, width).
    """
    if supersample < 1:
        raise ValueError("supersample must be >= 1")
    if blur_stage not in ("optical", "sampled"):
        raise ValueError(f"blur_stage must be 'optical' or 'sampled', got {blur_stage!r}")
    if method not in ("exact", "lattice"):
        raise ValueError(f"method must be 'exact' or 'lattice', got {method!r}")
    if method == "lattice":
        if not isinstance(target, CharucoTarget):
            raise ValueError("the lattice reference renderer draws ChArUco boards only")
        return _render_lattice(T_cam_target, target, camera, supersample, blur_sigma_px,
                               noise_std, illumination, rng, black_level, white_level,
                               background_level, margin_squares, adaptive, blur_stage)  # fmt: skip
    rng = np.random.default_rng() if rng is None else rng
    angle = rng.uniform(0.0, 2.0 * math.pi) if illumination else 0.0
    image = render_clean(T_cam_target, target, camera, blur_sigma_px=blur_sigma_px,
                         illumination=illumination, light_angle=angle, black_level=black_level,
                         white_level=white_level, background_level=background_level,
                         margin_squares=margin_squares, blur_stage=blur_stage)  # fmt: skip
    return add_noise_and_quantise(image, noise_std, rng)


def render_with_options(
    T_cam_target: np.ndarray,
    target: PlanarTarget,
    camera: Camera,
    options: RenderOptions,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """:func:`render_target` with its settings taken from a :class:`RenderOptions`."""
    return render_target(T_cam_target, target, camera, rng=rng, **asdict(options))


def render_clean(
    T_cam_target: np.ndarray,
    target: PlanarTarget,
    camera: Camera,
    *,
    blur_sigma_px: float = 0.7,
    illumination: float = 0.2,
    light_angle: float = 0.0,
    black_level: float = 25.0,
    white_level: float = 225.0,
    background_level: float = 80.0,
    margin_squares: float = 1.0,
    blur_stage: str = "optical",
) -> np.ndarray:
    """The exact method's picture before noise and rounding (:func:`render_target` adds them
    with :func:`add_noise_and_quantise`), grey levels.

    Args:
        light_angle: Direction of the light's gradient, rad (:func:`render_target` draws it).
        The others: as :func:`render_target`.

    Returns:
        float32 image. Shape (height, width).
    """
    if blur_stage not in ("optical", "sampled"):
        raise ValueError(f"blur_stage must be 'optical' or 'sampled', got {blur_stage!r}")
    w, h = camera.image_size
    optical = blur_stage == "optical"
    factor = psf_oversample(blur_sigma_px) if optical else 1
    light = _light(_centres(0, w, 1), _centres(0, h, 1), w, h, illumination, light_angle,
                   np.float32, background_level if optical else 1.0)  # fmt: skip
    if optical and illumination:
        image = light  # the background, lit
    else:
        image = np.full((h, w), background_level, dtype=np.float32)
    pad = 2 + int(math.ceil(KERNEL_RADIUS_SIGMAS * blur_sigma_px))
    levels = (black_level, white_level, background_level)
    cells = _coverage_cells(T_cam_target, target, camera, levels, margin_squares, factor, pad)
    if cells is not None:
        (u0, u1, v0, v1), fine = cells
        fine = fine.astype(np.float32)
        if optical:
            if illumination:
                fine *= _light(_centres(u0, u1, factor), _centres(v0, v1, factor), w, h,
                               illumination, light_angle, np.float32)  # fmt: skip
            if blur_sigma_px > 0:
                fine = _gaussian_blur(fine, factor * blur_sigma_px)
            if factor > 1:  # the B x B mean (exact for an integer factor)
                fine = cv2.resize(fine, (u1 - u0, v1 - v0), interpolation=cv2.INTER_AREA)
        image[v0:v1, u0:u1] = fine
    if not optical:
        image *= light
        if blur_sigma_px > 0:
            image = cv2.GaussianBlur(image, (0, 0), blur_sigma_px, borderType=cv2.BORDER_REFLECT)
    return image


def add_noise_and_quantise(
    image: np.ndarray, noise_std: float, rng: np.random.Generator
) -> np.ndarray:
    """Additive Gaussian noise (sigma ``noise_std`` grey levels, float32 draws) and rounding to
    8 bits (half to even, clipped to 0..255). (h, w) float -> (h, w) uint8."""
    image = np.asarray(image, dtype=np.float32)
    if noise_std > 0:
        noise = rng.standard_normal(image.shape, dtype=np.float32)
    else:
        noise = np.zeros_like(image)
    # One pass: saturate_cast<uchar>(noise_std noise + image), rounding half to even.
    return cv2.addWeighted(noise, float(noise_std), image, 1.0, 0.0, dtype=cv2.CV_8U)


#: Half-width of the blur kernel in sigmas, rounded up to whole cells (OpenCV's own choice for
#: float images): the truncated tails hold < 6.4e-5 of its weight, < 0.01 grey level.
KERNEL_RADIUS_SIGMAS = 4.0
#: Largest sagitta of a chord of a distorted board edge, px: the edges are subdivided until
#: the chords are within this of the curve.
SAGITTA_PX = 1e-4


def _gaussian_blur(image: np.ndarray, sigma: float) -> np.ndarray:
    """Separable sampled Gaussian (normalised, radius ceil(4 sigma)), reflected borders."""
    size = 2 * int(math.ceil(KERNEL_RADIUS_SIGMAS * sigma)) + 1
    return cv2.GaussianBlur(image, (size, size), sigma, borderType=cv2.BORDER_REFLECT)


@functools.lru_cache(maxsize=16)
def _board_edges(target: PlanarTarget, margin_squares: float) -> tuple[np.ndarray, np.ndarray]:
    """The board's polygons as directed edges in the board frame {B}: the paper (pattern and
    margin, ``margin_squares`` pitches wide) and the black regions, positive orientation.
    ((E, 4) [x0, y0, x1, y1] m, (E,) True for paper)."""
    m = margin_squares * target.pitch
    width, height = target.size
    x0, y0, x1, y1 = -m, -m, width + m, height + m
    paper = np.array([[x0, y0, x1, y0], [x1, y0, x1, y1], [x1, y1, x0, y1], [x0, y1, x0, y0]])
    black = board_frame_edges(target)
    edges = np.concatenate([paper, black])
    is_paper = np.arange(len(edges)) < 4
    edges.setflags(write=False)
    is_paper.setflags(write=False)
    return edges, is_paper


@functools.lru_cache(maxsize=8)
def _view_planes(camera: Camera) -> np.ndarray:
    """Half-spaces a X + b Y + c Z >= 0 of {C} around the image's field of view (10 % wider
    than the undistorted image border, in front of the camera). Shape (5, 3)."""
    w, h = camera.image_size
    u = np.linspace(-0.5, w - 0.5, max(w // 8, 2))
    v = np.linspace(-0.5, h - 0.5, max(h // 8, 2))
    border = np.concatenate([
        np.stack([u, np.full_like(u, -0.5)], -1), np.stack([u, np.full_like(u, h - 0.5)], -1),
        np.stack([np.full_like(v, -0.5), v], -1), np.stack([np.full_like(v, w - 0.5), v], -1),
    ])  # fmt: skip
    xy = camera.normalized_from_pixel(border)
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    lo, hi = lo - 0.1 * (hi - lo), hi + 0.1 * (hi - lo)
    planes = np.array([
        [1.0, 0.0, -lo[0]], [-1.0, 0.0, hi[0]], [0.0, 1.0, -lo[1]], [0.0, -1.0, hi[1]],
        [0.0, 0.0, 1.0],
    ])  # fmt: skip
    planes.setflags(write=False)
    return planes


def _coverage_cells(
    T_cam_target: np.ndarray,
    target: PlanarTarget,
    camera: Camera,
    levels: tuple[float, float, float],
    margin_squares: float,
    factor: int,
    pad: int,
) -> tuple[tuple[int, int, int, int], np.ndarray] | None:
    """The unlit radiance of the board's region of the picture on a grid of factor x factor
    cells per pixel: each cell's exact mean over its area (see the module doc).

    Returns:
        ((u0, u1, v0, v1), cells): the pixel box [u0, u1) x [v0, v1) and the cells' grey
        levels, float64 of shape (factor (v1 - v0), factor (u1 - u0)); None when the board is
        not seen (behind the camera, out of view, or its back facing the camera).
    """
    T = np.asarray(T_cam_target, dtype=float) @ pose_inverse(target.T_board_target)  # T_cam_board
    black, white, background = levels
    # (X, Y, Z) = H (x, y, 1) maps the board plane z = 0 of {B} to {C}; det H = -(camera
    # centre in {B})_z > 0 when the printed side faces the camera, and then the projection
    # keeps the edges' orientation.
    H = np.column_stack([T[:3, 0], T[:3, 1], T[:3, 3]])
    if np.linalg.det(H) <= 0:
        return None
    edges, is_paper = _board_edges(target, margin_squares)
    weight = np.where(is_paper, white - background, black - white)
    planes = _view_planes(camera) @ H  # half-planes of the board plane
    planes[4, 2] -= 1e-9  # Z >= 1 nm
    p0, p1, weight = clip_edges(edges[:, :2], edges[:, 2:], weight, planes)
    if len(p0) == 0:
        return None
    pts, n = _subdivide(p0, p1, H, camera)
    w, h = camera.image_size
    u0 = max(int(math.floor(pts[:, 0].min())) - pad, 0)
    u1 = min(int(math.ceil(pts[:, 0].max())) + pad + 1, w)
    v0 = max(int(math.floor(pts[:, 1].min())) - pad, 0)
    v1 = min(int(math.ceil(pts[:, 1].max())) + pad + 1, h)
    if u0 >= u1 or v0 >= v1:
        return None
    # Cell coordinates: the left side of pixel u0 (u0 - 1/2 px) is x = 0.
    x = factor * (pts[:, 0] - (u0 - 0.5))
    y = factor * (pts[:, 1] - (v0 - 0.5))
    owner, k = ragged_range(n)
    a = owner + np.cumsum(n)[owner] - n[owner] + k  # segment k of an edge starts at point a
    shape = (factor * (v1 - v0), factor * (u1 - u0))
    cells = edge_coverage(x[a], y[a], x[a + 1], y[a + 1], weight[owner], shape, background)
    return (u0, u1, v0, v1), cells


def _subdivide(
    p0: np.ndarray, p1: np.ndarray, H: np.ndarray, camera: Camera
) -> tuple[np.ndarray, np.ndarray]:
    """Project board-plane edges into the picture as polylines whose chords are within
    :data:`SAGITTA_PX` of the distorted curve.

    The projection of a straight edge is straight before distortion, so a chord's sagitta
    comes from the distortion alone and falls as the square of the chord's length. Each edge
    is cut into n equal parts (in the board plane), n first from the sagittas of its two
    halves (the deviation of the projected 1/4 and 3/4 points from the halves' chords), then
    raised where the projected midpoint of a part deviates from its chord by more than 0.8
    :data:`SAGITTA_PX` (for a short arc the midpoint's deviation is its sagitta to a few %),
    until none does.

    Args:
        p0, p1: Edge ends in the board plane, m. Shape (N, 2).
        H: [r1 r2 t] of T_cam_target. Shape (3, 3).

    Returns:
        (points (M, 2) px, n (N,)): the polylines' points, edge after edge, n_i + 1 of edge i
        (its ends included), and the number n_i of its chords.
    """
    t = np.array([0.0, 0.25, 0.5, 0.75, 1.0])
    probe = _project(p0[:, None] * (1.0 - t[:, None]) + p1[:, None] * t[:, None], H, camera)
    half = np.maximum(_deviation(probe[:, 0], probe[:, 2], probe[:, 1]),
                      _deviation(probe[:, 2], probe[:, 4], probe[:, 3]))  # fmt: skip
    n = np.maximum(np.ceil(np.sqrt(4.0 * half / SAGITTA_PX)), 1.0).astype(np.intp)
    while True:
        owner, k = ragged_range(2 * n + 1)
        s = (k / (2.0 * n[owner]))[:, None]
        pts = _project(p0[owner] * (1.0 - s) + p1[owner] * s, H, camera)
        even = k % 2 == 0
        ends = pts[even]  # the polyline, with the parts' midpoints in between
        start = np.flatnonzero(even & (k < 2 * n[owner]))
        worst = np.zeros(len(n))
        np.maximum.at(worst, owner[start], _deviation(pts[start], pts[start + 2], pts[start + 1]))
        bad = worst > 0.8 * SAGITTA_PX
        if not bad.any():
            return ends, n
        n = np.where(bad, np.ceil(n * np.sqrt(worst / (0.5 * SAGITTA_PX))), n).astype(np.intp)


def _deviation(a: np.ndarray, b: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Distance of points m from the lines through a and b (0 where a = b). (N, 2) -> (N,)."""
    d = b - a
    cross = np.abs(d[:, 0] * (m[:, 1] - a[:, 1]) - d[:, 1] * (m[:, 0] - a[:, 0]))
    return cross / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-300)


def _project(xy: np.ndarray, H: np.ndarray, camera: Camera) -> np.ndarray:
    """Pixels of board-plane points (in front of the camera). (..., 2) m -> (..., 2) px."""
    x, y = xy[..., 0], xy[..., 1]
    X = H[0, 0] * x + H[0, 1] * y + H[0, 2]
    Y = H[1, 0] * x + H[1, 1] * y + H[1, 2]
    Z = H[2, 0] * x + H[2, 1] * y + H[2, 2]
    return camera.pixel_from_normalized(np.stack([X / Z, Y / Z], axis=-1))


def _render_lattice(
    T_cam_target: np.ndarray,
    target: CharucoTarget,
    camera: Camera,
    supersample: int,
    blur_sigma_px: float,
    noise_std: float,
    illumination: float,
    rng: np.random.Generator | None,
    black_level: float,
    white_level: float,
    background_level: float,
    margin_squares: float,
    adaptive: bool,
    blur_stage: str,
) -> np.ndarray:
    """The former renderer (``method="lattice"``), unchanged: see :func:`render_target`."""
    rng = np.random.default_rng() if rng is None else rng
    w, h = camera.image_size
    T = np.asarray(T_cam_target, dtype=float)
    optical = blur_stage == "optical"
    angle = rng.uniform(0.0, 2.0 * math.pi) if illumination else 0.0
    light = _light(_centres(0, w, 1), _centres(0, h, 1), w, h, illumination, angle)
    image = np.full((h, w), background_level, dtype=np.float64)
    if optical:
        image *= light

    texture = BoardTexture.of(target)
    margin = margin_squares * target.square_length
    width_m, height_m = target.size
    lo = np.array([-margin, -margin])
    hi = np.array([width_m + margin, height_m + margin])

    centre_in_target = pose_inverse(T)[:3, 3]
    if centre_in_target[2] < 0:  # the camera faces the printed side
        roi = _board_roi(T, camera, lo, hi, pad=2 + int(math.ceil(4 * blur_sigma_px)))
        if roi is not None:
            u0, u1, v0, v1 = roi
            grid = _pixel_corner_rays(camera)[v0 : v1 + 1, u0 : u1 + 1]
            # (X, Y, 1) ~ G (x, y, 1) with G = [r1 r2 t]^-1 maps a ray to the board plane.
            G = np.linalg.inv(np.column_stack([T[:3, 0], T[:3, 1], T[:3, 3]]))
            g = grid @ G[:, :2].T + G[:, 2]
            levels = (black_level, white_level, background_level)
            feature_px = _smallest_feature_px(T, target, camera)
            if not optical:
                image[v0:v1, u0:u1] = _supersample(texture, g, lo, hi, levels,
                                                   sample_pattern(supersample**2),
                                                   adaptive and feature_px >= 3.0)  # fmt: skip
            else:
                B = psf_oversample(blur_sigma_px)
                n = max(MIN_CELL_SAMPLES, math.ceil(supersample**2 / B**2))
                fine = _supersample(texture, g, lo, hi, levels, sample_pattern(n),
                                    adaptive and feature_px >= 3.0, factor=B,
                                    shift_origin=(B * v0, B * u0))  # fmt: skip
                fine *= _light(_centres(u0, u1, B), _centres(v0, v1, B), w, h, illumination,
                               angle)  # fmt: skip
                if blur_sigma_px > 0:
                    fine = cv2.GaussianBlur(fine, (0, 0), B * blur_sigma_px,
                                            borderType=cv2.BORDER_REFLECT)  # fmt: skip
                image[v0:v1, u0:u1] = fine.reshape(v1 - v0, B, u1 - u0, B).mean(axis=(1, 3))

    if not optical:
        image *= light
        if blur_sigma_px > 0:
            image = cv2.GaussianBlur(image, (0, 0), blur_sigma_px, borderType=cv2.BORDER_REFLECT)
    if noise_std > 0:
        image += rng.normal(0.0, noise_std, size=image.shape)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def _supersample(
    texture: BoardTexture,
    g: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    levels: tuple[float, float, float],
    pattern: np.ndarray,
    adaptive: bool,
    factor: int = 1,
    shift_origin: tuple[int, int] | None = None,
) -> np.ndarray:
    """Box-filtered grey levels of the pixels whose corners have homogeneous board points g,
    each pixel divided into factor x factor cells.

    Args:
        g: Board-plane points (homogeneous) of the pixel corners. Shape (h + 1, w + 1, 3).
        pattern: Sample positions in a cell, in [0, 1)^2 (x, y). Shape (n, 2).
        adaptive: Supersample only pixels near an edge (the others are uniform).
        factor: Cells per pixel and axis, F.
        shift_origin: (row, col) of cell (0, 0) on the whole cell grid: the pattern is shifted
            per cell by :func:`cell_shifts` of its grid position (None: no shift).

    Returns:
        Grey level of every cell. Shape (F h, F w).
    """
    h, w = g.shape[0] - 1, g.shape[1] - 1
    if adaptive:
        corner = _sample(texture, g, lo, hi, *levels)
        c00 = corner[:-1, :-1]
        edge = (c00 != corner[:-1, 1:]) | (c00 != corner[1:, :-1]) | (c00 != corner[1:, 1:])
        edge = cv2.dilate(edge.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        out = np.repeat(np.repeat(c00, factor, axis=0), factor, axis=1)
        rows, cols = np.nonzero(edge)
    else:
        out = np.empty((factor * h, factor * w))
        rows, cols = (a.ravel() for a in np.indices((h, w)))
    g00, g01 = g[rows, cols], g[rows, cols + 1]
    down0, down1 = g[rows + 1, cols] - g00, g[rows + 1, cols + 1] - g01
    for p in range(factor):  # cell row in the pixel
        for k in range(factor):  # cell column in the pixel
            cell_rows, cell_cols = factor * rows + p, factor * cols + k
            if shift_origin is None:
                shift = np.zeros((len(rows), 2))
            else:
                shift = cell_shifts(cell_rows + shift_origin[0], cell_cols + shift_origin[1])
            acc = np.zeros(len(rows))
            for a0, b0 in pattern:
                a = ((a0 + shift[:, 0, None]) % 1.0 + k) / factor  # in the pixel, x
                b = ((b0 + shift[:, 1, None]) % 1.0 + p) / factor  # in the pixel, y
                left = g00 + b * down0
                right = g01 + b * down1
                right -= left
                right *= a
                right += left
                acc += _sample(texture, right, lo, hi, *levels)
            out[cell_rows, cell_cols] = acc / len(pattern)
    return out


def cell_shifts(rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Per-cell offsets of the sample lattice (a Cranley-Patterson rotation), in [0, 1)^2.

    A Kronecker sequence in the cell's column and in its row (irrational steps), so along any
    row or column of cells the offsets are equidistributed in both axes: the lattice's 1/n
    steps do not line up along a pixel-aligned edge (which would move it by up to 1/(2n)
    cell), and the box filter is unbiased on average along the edge. Shape (..., 2).
    """
    rows = np.asarray(rows, dtype=np.float64)
    cols = np.asarray(cols, dtype=np.float64)
    x = (cols * _KRONECKER[0] + rows * _KRONECKER[2]) % 1.0
    y = (cols * _KRONECKER[1] + rows * _KRONECKER[3]) % 1.0
    return np.stack([x, y], axis=-1)


#: Kronecker steps: the R2 sequence's (1 / p, 1 / p^2), p the plastic number, along a row of
#: cells, and (sqrt 2 - 1, sqrt 3 - 1) along a column.
_KRONECKER = (0.7548776662466927, 0.5698402909980532, math.sqrt(2) - 1, math.sqrt(3) - 1)


def _centres(a: int, b: int, factor: int) -> np.ndarray:
    """Centres of the cells of pixels a .. b - 1 divided ``factor`` times, px. Shape
    ((b - a) factor,)."""
    return a - 0.5 + (np.arange((b - a) * factor) + 0.5) / factor


@functools.lru_cache(maxsize=8)
def sample_pattern(n: int) -> np.ndarray:
    """Sub-pixel sample positions in [0, 1)^2: a rank-1 (Korobov) lattice of n points.

    ``((k + 1/2) / n, ((g k) mod n + 1/2) / n)`` with the generator g that spreads the points
    best. Every point has its own x and its own y, so an edge parallel to a pixel axis is
    located to 1/n px (a square S x S grid: only 1/S), and the pattern is centred on the pixel
    centre (no half-pixel bias). Shape (n, 2).
    """
    k = np.arange(n)
    best, best_g = -1.0, 1
    for g in range(1, max(n, 2)):
        if math.gcd(g, n) != 1:
            continue
        pts = np.stack([(k + 0.5) / n, ((g * k) % n + 0.5) / n], -1)
        d = np.abs(pts[:, None] - pts[None])
        d = np.minimum(d, 1 - d)
        dist = np.hypot(d[..., 0], d[..., 1]) + np.eye(n) * 9
        if dist.min() > best + 1e-12:
            best, best_g = float(dist.min()), g
    pattern = np.stack([(k + 0.5) / n, ((best_g * k) % n + 0.5) / n], -1)
    pattern.setflags(write=False)
    return pattern


def _smallest_feature_px(T_cam_target: np.ndarray, target: CharucoTarget, camera: Camera) -> float:
    """A lower bound-ish of the smallest texture feature (a marker cell) in the image, px."""
    cell = target.marker_length / (BoardTexture.of(target).marker_cells.shape[1])
    width, height = target.size
    base = np.array([[0, 0], [width, 0], [0, height], [width, height]], dtype=float)
    pts = np.concatenate([base, base + [cell, 0], base + [0, cell]])
    p_cam = np.column_stack([pts, np.zeros(len(pts))]) @ T_cam_target[:3, :3].T
    p_cam += T_cam_target[:3, 3]
    if np.any(p_cam[:, 2] <= 0):
        return 0.0
    uv = camera.pixel_from_normalized(p_cam[:, :2] / p_cam[:, 2:])
    steps = np.concatenate([uv[4:8] - uv[:4], uv[8:] - uv[:4]])
    return float(np.min(np.linalg.norm(steps, axis=-1)))


def _sample(
    texture: BoardTexture,
    g: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    black: float,
    white: float,
    background: float,
) -> np.ndarray:
    """Grey level at homogeneous board points g (..., 3) (w = g[..., 2] > 0 in front)."""
    wz = g[..., 2]
    front = wz > 0
    safe = np.where(front, wz, 1.0)
    x = g[..., 0] / safe
    y = g[..., 1] / safe
    refl = texture.reflectance(x, y)
    on_paper = front & (x >= lo[0]) & (x < hi[0]) & (y >= lo[1]) & (y < hi[1])
    refl = np.where(np.isnan(refl), 1.0, refl)  # the margin is white paper
    level = black + (white - black) * refl
    return np.where(on_paper, level, background)


def _board_roi(
    T_cam_target: np.ndarray, camera: Camera, lo: np.ndarray, hi: np.ndarray, pad: int
) -> tuple[int, int, int, int] | None:
    """Pixel box [u0, u1) x [v0, v1) holding the board and margin, None if not in view."""
    n = 64
    t = np.linspace(0.0, 1.0, n)
    edges = [
        np.stack([lo[0] + t * (hi[0] - lo[0]), np.full(n, lo[1])], -1),
        np.stack([lo[0] + t * (hi[0] - lo[0]), np.full(n, hi[1])], -1),
        np.stack([np.full(n, lo[0]), lo[1] + t * (hi[1] - lo[1])], -1),
        np.stack([np.full(n, hi[0]), lo[1] + t * (hi[1] - lo[1])], -1),
    ]
    xy = np.concatenate(edges)
    p_target = np.column_stack([xy, np.zeros(len(xy))])
    p_cam = p_target @ T_cam_target[:3, :3].T + T_cam_target[:3, 3]
    w, h = camera.image_size
    if np.any(p_cam[:, 2] <= 1e-6):
        return 0, w, 0, h
    normalized = p_cam[:, :2] / p_cam[:, 2:]
    if np.max(np.abs(normalized)) > 3.0:  # far outside any sane field of view
        return 0, w, 0, h
    uv = camera.pixel_from_normalized(normalized)
    u0 = max(int(math.floor(uv[:, 0].min())) - pad, 0)
    u1 = min(int(math.ceil(uv[:, 0].max())) + pad + 1, w)
    v0 = max(int(math.floor(uv[:, 1].min())) - pad, 0)
    v1 = min(int(math.ceil(uv[:, 1].max())) + pad + 1, h)
    if u0 >= u1 or v0 >= v1:
        return None
    return u0, u1, v0, v1


@functools.lru_cache(maxsize=4)
def _pixel_corner_rays(camera: Camera) -> np.ndarray:
    """Undistorted normalised coordinates of every pixel corner. Shape (h + 1, w + 1, 2)."""
    w, h = camera.image_size
    u, v = np.meshgrid(np.arange(w + 1) - 0.5, np.arange(h + 1) - 0.5)
    xy = camera.normalized_from_pixel(np.stack([u, v], axis=-1))
    xy.setflags(write=False)
    return xy


def _light(
    u: np.ndarray,
    v: np.ndarray,
    w: int,
    h: int,
    strength: float,
    angle: float,
    dtype: type = np.float64,
    scale: float = 1.0,
) -> np.ndarray | float:
    """Smooth multiplicative light at pixel positions (u columns, v rows): a gradient in the
    direction ``angle`` and a vignetting, times ``scale``. Shape (len(v), len(u)) (``scale``
    when strength is 0)."""
    if not strength:
        return scale
    x = (u - (w - 1) / 2) / (w / 2)
    y = (v - (h - 1) / 2) / (h / 2)
    # 1 + s (cos a X + sin a Y) / sqrt 2 - s (X^2 + Y^2) / 4: a sum of a row and a column term.
    fx = strength * (math.cos(angle) * x / math.sqrt(2) - 0.25 * x * x)
    fy = 1.0 + strength * (math.sin(angle) * y / math.sqrt(2) - 0.25 * y * y)
    if scale == 1.0 and dtype is np.float64:  # the former renderer's arithmetic
        return np.maximum(np.add.outer(fy, fx), 0.05)
    light = np.add.outer((scale * fy).astype(dtype), (scale * fx).astype(dtype))
    if fy.min() + fx.min() < 0.05:
        np.maximum(light, dtype(0.05 * scale), out=light)
    return light


def write_image(path: str, image: np.ndarray) -> None:
    """Write a rendered picture (any format OpenCV writes, by the name's ending) atomically:
    to ``path + ".part.png"`` first, then renamed; OSError when OpenCV cannot write it."""
    import os

    tmp = path + ".part.png"
    if not cv2.imwrite(tmp, image):
        raise OSError(f"could not write {path}")
    os.replace(tmp, path)
