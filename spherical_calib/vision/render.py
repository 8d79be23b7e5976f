"""A synthetic camera: unbiased pictures of the ChArUco board at a known pose.

Inverse mapping with supersampling: each output pixel (centre at integer (u, v), area [u - 1/2,
u + 1/2] x [v - 1/2, v + 1/2], OpenCV's convention) is sampled at S^2 points of a lattice
centred on the pixel (:func:`sample_pattern`); each sample is undistorted to a ray of {C},
intersected with the board plane z = 0 of {T}, and the board's exact texture
(:class:`~spherical_calib.vision.board.BoardTexture`) is sampled there; the samples are averaged
(box filter = the pixel's area). Then uneven light (a smooth multiplicative field), a Gaussian
blur (the lens' PSF), additive Gaussian noise and 8-bit quantisation.

The undistortion is exact (Newton) at the pixel corners and bilinearly interpolated inside a
pixel, an error below 1e-5 px for any sane lens; it is cached per camera. Only the board's
bounding box is rendered (the rest is the flat background), and within it only the pixels near
an edge are supersampled (``adaptive``); a 1280 x 1024 picture takes ~0.1 s (board of the
default scene) to ~0.3 s (board filling the picture).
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

    Returns:
        uint8 image. Shape (height, width).
    """
    if supersample < 1:
        raise ValueError("supersample must be >= 1")
    rng = np.random.default_rng() if rng is None else rng
    w, h = camera.image_size
    T = np.asarray(T_cam_target, dtype=float)
    image = np.full((h, w), background_level, dtype=np.float64)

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
            image[v0:v1, u0:u1] = _supersample(
                texture,
                g,
                lo,
                hi,
                levels,
                supersample,
                adaptive and _smallest_feature_px(T, target, camera) >= 3.0,
            )

    if illumination:
        image *= _light_field(w, h, illumination, rng)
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
    n: int,
    adaptive: bool,
) -> np.ndarray:
    """Box-filtered grey levels of the pixels whose corners have homogeneous board points g.

    Args:
        g: Board-plane points (homogeneous) of the pixel corners. Shape (h + 1, w + 1, 3).
        n: Sub-pixels per axis.
        adaptive: Supersample only pixels near an edge.

    Returns:
        Grey levels. Shape (h, w).
    """
    h, w = g.shape[0] - 1, g.shape[1] - 1
    if adaptive:
        corner = _sample(texture, g, lo, hi, *levels)
        c00 = corner[:-1, :-1]
        edge = (c00 != corner[:-1, 1:]) | (c00 != corner[1:, :-1]) | (c00 != corner[1:, 1:])
        edge = cv2.dilate(edge.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        out = c00.copy()
        rows, cols = np.nonzero(edge)
    else:
        out = np.empty((h, w))
        rows, cols = (a.ravel() for a in np.indices((h, w)))
    g00, g01 = g[rows, cols], g[rows, cols + 1]
    g10, g11 = g[rows + 1, cols], g[rows + 1, cols + 1]
    acc = np.zeros(len(rows))
    pattern = sample_pattern(n * n)
    for a, b in pattern:
        left = g00 + b * (g10 - g00)
        right = g01 + b * (g11 - g01)
        acc += _sample(texture, left + a * (right - left), lo, hi, *levels)
    out[rows, cols] = acc / len(pattern)
    return out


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


def _light_field(w: int, h: int, strength: float, rng: np.random.Generator) -> np.ndarray:
    """Smooth multiplicative light: a gradient in a random direction and a vignetting."""
    angle = rng.uniform(0.0, 2.0 * math.pi)
    x = (np.arange(w) - (w - 1) / 2) / (w / 2)
    y = (np.arange(h) - (h - 1) / 2) / (h / 2)
    X, Y = np.meshgrid(x, y)
    field = 1.0 + strength * (math.cos(angle) * X + math.sin(angle) * Y) / math.sqrt(2)
    field -= 0.5 * strength * (X * X + Y * Y) / 2
    return np.maximum(field, 0.05)
