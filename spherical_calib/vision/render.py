"""A synthetic camera: unbiased pictures of the ChArUco board at a known pose.

The picture is the board's radiance (texture x uneven light) blurred by the lens' PSF (a
Gaussian), integrated over each pixel's area and sampled, in that physical order; then additive
Gaussian noise and 8-bit quantisation. The optics blur the scene *before* the pixels sample it,
so a pixel-aligned edge is not aliased more than the lens allows. (Blurring the already sampled
pixels instead, ``blur_stage="sampled"``, the renderer's former model, keeps the aliasing of the
bare pixel box: pictures of a board aligned with the pixel rows are then no longer samples of a
point-symmetric image about the true corner, and any corner detector is biased by up to 0.03 px
depending on the sub-pixel phase; see ``benchmarks/detector_bias.py``.)

Inverse mapping with supersampling: the board's bounding box is rendered on a grid B times finer
than the pixels (B = :func:`psf_oversample` of the blur, 3 for 0.7 px). Each fine cell (a
B x B part of a pixel; the pixel (u, v) covers [u - 1/2, u + 1/2] x [v - 1/2, v + 1/2], OpenCV's
convention) is averaged over the points of a lattice (:func:`sample_pattern`) shifted per cell
by an equidistributed offset (:func:`cell_shifts`, so the lattice's 1/n steps do not line up
along a pixel-aligned edge and move it); each sample is undistorted to a ray of {C}, intersected
with the board plane z = 0 of {T}, and the board's exact texture
(:class:`~spherical_calib.vision.board.BoardTexture`) is sampled there. The fine grid is lit,
blurred (sigma B cells: a well-sampled Gaussian) and averaged B x B into pixels (B fine box
filters side by side are the pixel's box filter).

The undistortion is exact (Newton) at the pixel corners and bilinearly interpolated inside a
pixel, an error below 1e-5 px for any sane lens; it is cached per camera. Only the board's
bounding box is rendered (the rest is the flat background), and within it only the pixels near
an edge are supersampled (``adaptive``; the others are uniform, cells included); a
1280 x 1024 picture takes ~0.3-0.5 s (board of the default scene) to ~1.5 s (board filling
it).
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from spherical_calib.kinematics.lie import pose_inverse
from spherical_calib.vision.board import BoardTexture
from spherical_calib.vision.camera import Camera
from spherical_calib.vision.target import CharucoTarget


@dataclass(frozen=True)
class RenderOptions:
    """How pictures are rendered (see :func:`render_target`).

    Attributes:
        supersample: S: S x S samples per pixel (on a lattice, see :func:`sample_pattern`).
        blur_sigma_px: Standard deviation of the Gaussian blur (optics), px; 0 for none.
        noise_std: Standard deviation of the additive Gaussian noise, grey levels (of 255).
        illumination: Strength of the uneven light: relative brightness change from the image
            centre to its edge (a random-direction gradient plus vignetting); 0 for uniform.
        black_level: Grey level of the black ink under uniform light.
        white_level: Grey level of the white paper under uniform light.
        background_level: Grey level of everything that is not the board or its margin.
        margin_squares: Width of the white paper margin around the board, in squares.
        adaptive: Supersample only near edges (see :func:`render_target`).
        blur_stage: ``"optical"`` (blur the scene before the pixels sample it, the physical
            order) or ``"sampled"`` (blur the sampled picture: the former, aliased model).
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


#: Fine-grid factor per unit of blur: B = ceil(PSF_SAMPLES_PER_SIGMA / blur_sigma_px), so the
#: Gaussian spans >= 2 fine cells per sigma: the profile of a straight edge is then the
#: continuous box x Gaussian one to 0.004 of the contrast (0.5 grey level; B = 2 leaves 0.01).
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
    target: CharucoTarget,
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
) -> np.ndarray:
    """Render a grayscale picture of the board seen by the camera.

    Args:
        T_cam_target: Pose of the target frame {T} in the camera frame {C}, m. Shape (4, 4).
        target: The board.
        camera: Intrinsics and distortion; the picture has ``camera.image_size``.
        supersample: S: S x S samples per pixel, on a rank-1 lattice (>= 1).
        blur_sigma_px: Gaussian blur sigma, px (0: none).
        noise_std: Additive Gaussian noise sigma, grey levels (0: none).
        illumination: Uneven-light strength (0: uniform); its direction is drawn from ``rng``.
        rng: Random generator for noise and light direction (a fresh unseeded one if None).
        black_level: Grey level of the ink; white_level: of the paper; background_level: of the
            surroundings (all under uniform light).
        margin_squares: White paper margin around the board, in squares.
        adaptive: Supersample only pixels near an edge (where the texture differs between
            the corners of the pixel or of a neighbour); exact as long as every texture feature
            spans >= 3 px, else (automatically) every pixel is supersampled.
        blur_stage: ``"optical"``: light, blur and pixel integration in the physical order on
            a fine grid (see the module doc), max(ceil(S^2 / B^2), 8) samples per fine cell
            (:data:`MIN_CELL_SAMPLES`). ``"sampled"``: the former model, each pixel averaged
            over its own S x S lattice, then light and blur applied to the sampled pixels.

    Returns:
        uint8 image. Shape (height, width).
    """
    if supersample < 1:
        raise ValueError("supersample must be >= 1")
    if blur_stage not in ("optical", "sampled"):
        raise ValueError(f"blur_stage must be 'optical' or 'sampled', got {blur_stage!r}")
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


def render_with_options(
    T_cam_target: np.ndarray,
    target: CharucoTarget,
    camera: Camera,
    options: RenderOptions,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """:func:`render_target` with its settings taken from a :class:`RenderOptions`."""
    return render_target(T_cam_target, target, camera, rng=rng, **asdict(options))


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
    u: np.ndarray, v: np.ndarray, w: int, h: int, strength: float, angle: float
) -> np.ndarray | float:
    """Smooth multiplicative light at pixel positions (u columns, v rows): a gradient in the
    direction ``angle`` and a vignetting. Shape (len(v), len(u)) (1.0 when strength is 0)."""
    if not strength:
        return 1.0
    x = (u - (w - 1) / 2) / (w / 2)
    y = (v - (h - 1) / 2) / (h / 2)
    # 1 + s (cos a X + sin a Y) / sqrt 2 - s (X^2 + Y^2) / 4: a sum of a row and a column term.
    fx = strength * (math.cos(angle) * x / math.sqrt(2) - 0.25 * x * x)
    fy = 1.0 + strength * (math.sin(angle) * y / math.sqrt(2) - 0.25 * y * y)
    return np.maximum(np.add.outer(fy, fx), 0.05)


def write_image(path: str, image: np.ndarray) -> None:
    """Write a rendered picture (any format OpenCV writes, by the name's ending) atomically:
    to ``path + ".part.png"`` first, then renamed; OSError when OpenCV cannot write it."""
    import os

    tmp = path + ".part.png"
    if not cv2.imwrite(tmp, image):
        raise OSError(f"could not write {path}")
    os.replace(tmp, path)
