"""Taking pictures and checking each one at once: the camera side of acquisition (SPEC §8).

**A camera.** :class:`VideoCamera` reads frames from OpenCV's ``VideoCapture`` (a device index,
a stream URL, or anything else OpenCV opens, e.g. an image sequence ``frame_%03d.png``), with
the resolution and the exposure set when asked. A running camera buffers frames, so after a
move the first ``discard_frames`` frames are grabbed and thrown away: the one kept was exposed
after the device stopped. Failures (the source does not open, no frame) raise
:class:`~spherical_calib.exceptions.DeviceError`, which acquisition retries.

**The live check** (:class:`PictureChecker`): a picture is read (:func:`load_picture`: it must
decode and have ``camera.json``'s size, else DeviceError: a camera that delivers wrong
pictures is a failing camera), the target is detected and its pose solved exactly as
``spherical-calib detect`` does (:class:`~spherical_calib.vision.detect.Detector`), and the
picture is kept only if it passes each test below. Each test is there for a measured effect on
the calibration (``benchmarks/picture_check.py`` prints the figures quoted; the real ChArUco
photographs' camera and board, rendered pictures at a known pose, and the photographs). Only
the detection's generic fields are used (point ids and pixels, pose, covariance, sigma) and
the target's ``outline``, so the check holds for any target.

1. **A pose, from enough points spread out.** The detection must give a pose (at least
   ``min_corners`` points, not on one line, not ambiguous, a plausible pose, RMS below
   ``max_rms_px``). Then the pose must be determined by its points: ``outline_sigmas``, the
   largest standard deviation of the target's outline as the pose predicts it (J_o
   (J^T J)^-1 J_o^T over the outline's points, ``covariance / sigma_px**2``: the geometry of
   the points alone, the noise cancels), at most ``max_outline_sigmas`` = 3 corner-noise
   sigmas. A whole view gives 0.8-0.9 on the real photographs, a half board 2.2-2.6, four
   outer corners 1.4-1.6 (points spread out do well), two rows of the board 4.7-5.5 and a
   quarter 3.8-7.0. What passes keeps at least 0.24 of the whole board's pose information
   (trace of the covariance, translation over distance), what fails at most 0.09. A partial
   view is judged like any other: the target's edge may leave the image (``margin_px``, off
   by default, restores the former whole-target-inside test). The photographs cut by the
   image border keep 1.2-2.8 with 12-17 corners left (one with 12, at 3.0, fails), and fail
   at 3.3-9.3 with 6-9 left.
2. **Noise, against the camera's own.** The corner noise ``sigma_px`` (the PnP residual's,
   SPEC's sigma^2 = SSR / (2M - 6)) includes what the lens model leaves, so its scale is the
   camera's (0.57-0.74 px on the real photographs, whose distortion was not published). It is
   judged against the camera's corner noise: ``noise_sigma_px`` if given, else the median of
   the pictures this checker kept (from ``noise_reference_pictures`` = 3 on; the first
   pictures are not judged on noise), or, for ``detect --check``, of the whole data set's
   pictures that pass the other tests. The limit is ``max_noise_ratio`` = 2 (a picture twice
   as noisy carries a quarter of the information of the camera's usual one, and points to
   motion or vibration), raised for few points to the 99.9% quantile of the estimate's own
   scatter, sqrt(chi^2_dof / dof) (2.63 for 4 points; measured by Monte Carlo PnP: 2.51;
   false rejections <= 0.05%). The real photographs lie at 0.90-1.16 of their median.
3. **Sharp.** The edges' blur (:func:`edge_blur_px`) at most ``max_blur_px`` = 2.5 px. The
   corner noise grows about linearly with the blur (the refinement window is set by the
   target): rendered with 2 grey levels of noise it is 0.0035 px at 0.7 px, 0.0074 px at 2 px
   and 0.0081 px at 2.5 px, so a corner carries 0.22 and 0.18 of a sharp one's information;
   beyond 2.5 px the markers are lost (at 3 px none is read). Why not the noise test alone: on
   a real camera the lens model's residual (0.6 px) hides the corners' own noise (~0.01 px).
   The real photographs measure 1.0-1.7 px.
4. **Not clipped where it matters.** At most ``max_clipped_fraction`` = 0.5 of the pixels
   around the points (:func:`point_windows_mask`: where their sub-pixel positions are
   measured) at 0 or 255. A pixel-wise map of the grey levels, clipping included, keeps a
   point-symmetric corner point-symmetric, so clipping does not move a corner until the
   clipped plateaus squeeze its edges to a pixel: rendered sharp (0.7 px blur) with 30% uneven
   light and no noise, the corners' error against the truth is 0.0035-0.007 px RMS up to 47%
   clipped around them (0.0035 px unclipped), 0.017 px at 51% (white squares at 600 grey
   levels), 0.016-0.037 px at 95-98%; a blur of 1.5 px widens the edges, and 90% clipped
   still gives 0.004 px (the limit is the sharp picture's). The clipped share of the whole
   board (the former test, limit 1%) is no measure of it: the real photograph 0 has 24-30% of
   its board clipped (28-36% around its corners; JPEG copy and PNG original) and calibrates as
   well as the others.

The outcome is a :class:`PictureCheck` (the verdict, its reason and every figure), in
acquisition.json for ``acquire`` and in detections.json for ``detect --check`` (SPEC §9.2).

**Edge blur.** A straight edge of contrast C blurred by a Gaussian of standard deviation s has
the profile C Phi(x / s); its central difference over one pixel (Sobel's, scaled by 1/8) peaks
at g = C (2 Phi(1 / s) - 1) / 2. So ``s = 1 / Phi^-1(1/2 + g / C)``, and removing the pixel's own
box filter (variance 1/12 px^2) leaves the optics' blur, ``sqrt(s^2 - 1/12)``. C is taken as the
spread between the 1st and 99th percentiles of the grey levels on the board (ink and paper
where the light is brightest), g as the 99th percentile of the gradient magnitude there (the
steepest edges: where the light is brightest too, in focus, across the pixel grid). It is a
focus measure in pixels, independent of the lens model; it reads the renderer's blur
(``RenderOptions.blur_sigma_px``) from 0.7 to 3 px to within 20% (tested).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from statistics import NormalDist

import cv2
import numpy as np

from spherical_calib.exceptions import DeviceError
from spherical_calib.stats import chi2_quantile
from spherical_calib.vision.camera import Camera
from spherical_calib.vision.detect import (
    Detection,
    DetectionOptions,
    Detector,
    pixel_D_pose,
    read_gray,
)
from spherical_calib.vision.target import PlanarTarget

#: Variance of a pixel's box filter, px^2.
_PIXEL_BOX_VARIANCE = 1.0 / 12.0


@dataclass(frozen=True)
class PictureCheckOptions:
    """What a picture must satisfy to be kept (see the module docstring for each test's
    measured effect on the calibration).

    Attributes:
        min_corners: Fewest points; None: the detection's own ``min_corners``.
        max_outline_sigmas: Largest standard deviation of the target's outline as the
            picture's pose predicts it, in units of the corner noise (a whole view gives ~0.8,
            half a board ~2.4, a quarter ~4-7).
        margin_px: Smallest distance of the target's outer edge to the image border, px; None
            (the default): no such test, a partial view is judged by its points alone.
        noise_sigma_px: The camera's own corner noise, px per coordinate (the PnP residual's,
            lens-model error included); None: the median of the pictures kept so far (at least
            ``noise_reference_pictures`` of them), or of the whole data set for ``detect``.
        max_noise_ratio: Largest corner noise relative to the camera's own (raised for few
            points to the 99.9% quantile of the noise estimate's own scatter).
        noise_reference_pictures: Fewest kept pictures before their median is the reference.
        max_blur_px: Largest edge blur (Gaussian sigma of the optics), px.
        max_clipped_fraction: Largest fraction of the pixels around the points at 0 or 255.
        detection: Detection settings and rejection thresholds (as for ``detect``).
    """

    min_corners: int | None = None
    max_outline_sigmas: float = 3.0
    margin_px: float | None = None
    noise_sigma_px: float | None = None
    max_noise_ratio: float = 2.0
    noise_reference_pictures: int = 3
    max_blur_px: float = 2.5
    max_clipped_fraction: float = 0.5
    detection: DetectionOptions = field(default_factory=DetectionOptions)

    def __post_init__(self) -> None:
        if self.min_corners is not None and self.min_corners < 4:
            raise ValueError(f"min_corners must be at least 4, got {self.min_corners}")
        for name in ("max_outline_sigmas", "max_blur_px"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.noise_sigma_px is not None and not self.noise_sigma_px > 0:
            raise ValueError(f"noise_sigma_px must be positive, got {self.noise_sigma_px}")
        if not self.max_noise_ratio >= 1:
            raise ValueError(f"max_noise_ratio must be at least 1, got {self.max_noise_ratio}")
        if self.noise_reference_pictures < 1:
            raise ValueError(
                f"noise_reference_pictures must be at least 1, got {self.noise_reference_pictures}"
            )
        if self.margin_px is not None and not math.isfinite(self.margin_px):
            raise ValueError(f"margin_px must be finite, got {self.margin_px}")
        if not 0 <= self.max_clipped_fraction <= 1:
            raise ValueError(
                f"max_clipped_fraction must be in [0, 1], got {self.max_clipped_fraction}"
            )


@dataclass(frozen=True)
class PictureCheck:
    """The outcome of the live check of one picture.

    Attributes:
        ok: Whether the picture is kept.
        reason: Why it is not (None when kept).
        detection: The detection (points, pose, covariance).
        n_corners: Points used for the pose.
        sigma_px: Corner noise from the PnP residual, px (NaN without a pose).
        outline_sigmas: Largest standard deviation of the target's outline predicted by the
            pose, in units of the corner noise (NaN without a pose; inf for an outline point
            behind the camera).
        noise_reference_px: The camera's corner noise the picture was judged against, px (NaN:
            none yet, the noise was not judged).
        blur_px: Edge blur, px (NaN without a pose).
        clipped_fraction: Fraction of the pixels around the points at 0 or 255 (NaN without
            a pose).
        margin_px: Smallest distance of the target's outer edge to the image border, px
            (negative: partly outside; NaN without a pose).
    """

    ok: bool
    reason: str | None
    detection: Detection
    n_corners: int = 0
    sigma_px: float = math.nan
    outline_sigmas: float = math.nan
    noise_reference_px: float = math.nan
    blur_px: float = math.nan
    clipped_fraction: float = math.nan
    margin_px: float = math.nan

    def as_json(self) -> dict:
        """A JSON-ready summary (NaN and inf as None)."""

        def finite(v: float) -> float | None:
            return round(float(v), 6) if math.isfinite(v) else None

        return {
            "ok": self.ok,
            "reason": self.reason,
            "n_corners": int(self.n_corners),
            "sigma_px": finite(self.sigma_px),
            "outline_sigmas": finite(self.outline_sigmas),
            "noise_reference_px": finite(self.noise_reference_px),
            "blur_px": finite(self.blur_px),
            "clipped_fraction": finite(self.clipped_fraction),
            "margin_px": finite(self.margin_px),
        }


def load_picture(path: str | os.PathLike, camera: Camera) -> np.ndarray:
    """Read a picture as 8-bit grayscale and check its size against the camera's.

    Returns:
        The picture. Shape (height, width), uint8.

    Raises:
        DeviceError: no file, not a decodable picture, or not ``camera.image_size``.
    """
    path = Path(path)
    if not path.is_file():
        raise DeviceError(f"no picture was written at {path}")
    gray = read_gray(path)
    if gray is None:
        raise DeviceError(f"{path} is not a readable picture")
    h, w = gray.shape
    if (w, h) != camera.image_size:
        cw, ch = camera.image_size
        raise DeviceError(f"the picture is {w}x{h} px, camera.json says {cw}x{ch} px")
    return gray


def board_outline_px(
    camera: Camera, T_cam_target: np.ndarray, target: PlanarTarget, per_side: int = 8
) -> np.ndarray:
    """The board's outer edge in the picture (lens distortion included), px. Shape
    (4 per_side, 2); NaN where a point is behind the camera."""
    p = target.outline(per_side) @ T_cam_target[:3, :3].T + T_cam_target[:3, 3]
    uv = np.full((len(p), 2), np.nan)
    front = p[:, 2] > 1e-9
    uv[front] = camera.pixel_from_camera_point(p[front])
    return uv


def border_margin_px(uv: np.ndarray, image_size: tuple[int, int]) -> float:
    """Smallest distance of points (N, 2) to the image border, px (negative: outside; -inf
    for a NaN point). The picture spans [-0.5, w - 0.5] x [-0.5, h - 0.5] (OpenCV)."""
    w, h = image_size
    d = np.minimum.reduce([uv[:, 0] + 0.5, w - 0.5 - uv[:, 0], uv[:, 1] + 0.5, h - 0.5 - uv[:, 1]])
    d = np.where(np.isfinite(d), d, -np.inf)
    return float(np.min(d))


def region_mask(image_size: tuple[int, int], polygon_px: np.ndarray) -> np.ndarray:
    """Pixels inside a polygon (the board's outline). Shape (height, width), bool."""
    w, h = image_size
    mask = np.zeros((h, w), np.uint8)
    pts = np.round(polygon_px[np.all(np.isfinite(polygon_px), axis=1)]).astype(np.int32)
    if len(pts) >= 3:
        cv2.fillPoly(mask, [pts], 1)
    return mask.astype(bool)


def clipped_fraction(gray: np.ndarray, mask: np.ndarray) -> float:
    """Fraction of the masked pixels at 0 or 255 (NaN for an empty mask)."""
    values = gray[mask]
    if values.size == 0:
        return math.nan
    return float(np.count_nonzero((values == 0) | (values == 255)) / values.size)


def edge_blur_px(gray: np.ndarray, mask: np.ndarray, gradient_percentile: float = 99.0) -> float:
    """The optics' blur of the picture's edges inside the mask, Gaussian sigma in px (see the
    module docstring). NaN for an empty mask or no contrast; 0 for edges as steep as a
    pixel-sampled step or steeper.

    Args:
        gray: 8-bit picture. Shape (height, width).
        mask: Where to measure (the board). Shape (height, width), bool.
        gradient_percentile: Percentile of the gradient magnitude taken as the edges' peak.
    """
    rows, cols = np.nonzero(mask)
    if rows.size == 0:
        return math.nan
    r0, r1 = max(rows.min() - 1, 0), min(rows.max() + 2, gray.shape[0])
    c0, c1 = max(cols.min() - 1, 0), min(cols.max() + 2, gray.shape[1])
    crop = gray[r0:r1, c0:c1].astype(np.float32)
    inside = mask[r0:r1, c0:c1]
    gx = cv2.Sobel(crop, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(crop, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    magnitude = np.hypot(gx, gy)[inside]
    lo, hi = np.percentile(crop[inside], [1.0, 99.0])
    contrast = float(hi - lo)
    if contrast <= 0:
        return math.nan
    ratio = float(np.percentile(magnitude, gradient_percentile)) / contrast
    if ratio >= 0.5 * math.erf(1.0 / math.sqrt(2.0 * _PIXEL_BOX_VARIANCE)):
        return 0.0  # as steep as a sampled step (or noise): no blur measurable
    s = 1.0 / NormalDist().inv_cdf(0.5 + ratio)
    return math.sqrt(max(s * s - _PIXEL_BOX_VARIANCE, 0.0))


def outline_sigmas(camera: Camera, detection: Detection, outline: np.ndarray) -> float:
    """How well a picture's pose predicts the whole target: the largest standard deviation,
    over the outline's points and directions, of their projection under the pose's
    covariance, in units of the corner noise (see the module docstring).

    Only the detection's pose, covariance and ``sigma_px`` are used:
    ``covariance / sigma_px**2`` is the pose's covariance per unit corner noise,
    (J^T J)^-1 over the points found.

    Args:
        camera: The camera.
        detection: A detection with a pose.
        outline: The target's outer edge in {T}, m. Shape (K, 3).

    Returns:
        The largest standard deviation / sigma_px (inf when an outline point is behind the
        camera; NaN without a pose or without a positive sigma).
    """
    T, cov, sigma = detection.T_cam_target, detection.covariance, detection.sigma_px
    if T is None or cov is None or not sigma > 0:
        return math.nan
    if np.any(outline @ T[2, :3] + T[2, 3] <= 1e-9):
        return math.inf
    J = pixel_D_pose(camera, T, outline)  # (K, 2, 6)
    V = J @ (cov / sigma**2) @ J.transpose(0, 2, 1)  # (K, 2, 2)
    return float(math.sqrt(max(float(np.max(np.linalg.eigvalsh(V))), 0.0)))


def point_windows_mask(
    image_size: tuple[int, int], points_px: np.ndarray, spacing_fraction: float = 0.25
) -> np.ndarray:
    """The pixels around the points, where their sub-pixel positions are measured: a square
    of half-width ``spacing_fraction`` x the median distance between nearest points (at least
    2 px) around each. Shape (height, width), bool (all False without points)."""
    w, h = image_size
    mask = np.zeros((h, w), bool)
    pts = points_px[np.all(np.isfinite(points_px), axis=1)]
    if len(pts) == 0:
        return mask
    if len(pts) > 1:
        d = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=-1)
        np.fill_diagonal(d, np.inf)
        half = max(2, round(spacing_fraction * float(np.median(d.min(axis=1)))))
    else:
        half = 2
    for u, v in np.round(pts).astype(int):
        mask[max(v - half, 0) : max(v + half + 1, 0), max(u - half, 0) : max(u + half + 1, 0)] = 1
    return mask


def noise_ratio_limit(max_ratio: float, dof: int | None, quantile: float = 0.999) -> float:
    """Largest accepted ratio of a picture's corner noise to the camera's: ``max_ratio``, or
    the ``quantile`` of the estimate's own scatter, sqrt(chi^2_dof / dof), if that is larger
    (few points); inf without degrees of freedom."""
    if dof is None or dof < 1:
        return math.inf
    return max(float(max_ratio), math.sqrt(float(chi2_quantile(int(dof), quantile)) / dof))


def noise_reference_px(checks: Sequence[PictureCheck]) -> float:
    """The camera's corner noise from pictures that passed every other test: the median of
    their ``sigma_px`` (NaN if none)."""
    sigmas = [c.sigma_px for c in checks if c.ok and math.isfinite(c.sigma_px)]
    return float(np.median(sigmas)) if sigmas else math.nan


def judge_noise(
    check: PictureCheck, reference_px: float, options: PictureCheckOptions
) -> PictureCheck:
    """The noise test of a picture that passed the others: its corner noise against the
    camera's (``reference_px``; NaN: not judged, the picture keeps its verdict)."""
    if not check.ok or not math.isfinite(reference_px):
        return check
    judged = replace(check, noise_reference_px=float(reference_px))
    ratio = check.sigma_px / reference_px
    limit = noise_ratio_limit(options.max_noise_ratio, check.detection.dof)
    if ratio <= limit:
        return judged
    return replace(
        judged,
        ok=False,
        reason=(
            f"noisy corners: {check.sigma_px:.3f} px, {ratio:.2f}x the camera's "
            f"{reference_px:.3f} px (maximum {limit:.2f}x)"
        ),
    )


class PictureChecker:
    """The live check of pictures from one camera of one target (holds the detector and the
    camera's noise as seen so far).

    :meth:`check` judges a picture against the noise of the pictures this checker kept
    before (or ``options.noise_sigma_px``); :meth:`measure` runs every test but the noise
    one, for a whole data set judged against its own median (:func:`noise_reference_px`,
    :func:`judge_noise`; ``spherical-calib detect --check``).

    Args:
        target: The target.
        camera: The camera (its ``image_size`` is the pictures').
        options: The thresholds.
    """

    def __init__(
        self, target: PlanarTarget, camera: Camera, options: PictureCheckOptions | None = None
    ) -> None:
        self.target = target
        self.camera = camera
        self.options = options or PictureCheckOptions()
        self._detector = Detector(target, camera, self.options.detection)
        wanted = self.options.min_corners
        self.min_corners = int(max(wanted or 0, self.options.detection.min_corners))
        self._outline = np.asarray(target.outline(), dtype=np.float64)
        self._kept_sigmas: list[float] = []

    @property
    def noise_reference_px(self) -> float:
        """The camera's corner noise the next picture is judged against, px: the option, or
        the median of the kept pictures' (NaN while fewer than ``noise_reference_pictures``)."""
        if self.options.noise_sigma_px is not None:
            return float(self.options.noise_sigma_px)
        if len(self._kept_sigmas) < self.options.noise_reference_pictures:
            return math.nan
        return float(np.median(self._kept_sigmas))

    def remember(self, sigma_px: float) -> None:
        """Count a picture kept earlier (e.g. of a resumed session) in the camera's noise."""
        if math.isfinite(sigma_px) and sigma_px > 0:
            self._kept_sigmas.append(float(sigma_px))

    def check(self, gray: np.ndarray, name: str = "<picture>") -> PictureCheck:
        """Check one picture of the camera's size (see :func:`load_picture`); a kept
        picture's noise joins the camera's."""
        result = judge_noise(self.measure(gray, name), self.noise_reference_px, self.options)
        if result.ok:
            self.remember(result.sigma_px)
        return result

    def measure(
        self, gray: np.ndarray | str | os.PathLike, name: str = "<picture>"
    ) -> PictureCheck:
        """Every test but the noise one (see :func:`judge_noise`) on one picture: an 8-bit
        grayscale array or a file (an unreadable one, or one of another size, is rejected
        with the detector's reason)."""
        opts = self.options
        if not isinstance(gray, np.ndarray):
            path, gray = gray, read_gray(gray)
            h, w = (0, 0) if gray is None else gray.shape
            if (w, h) != self.camera.image_size:
                detection = self._detector.detect(path, name)  # the reason, as detect gives it
                return PictureCheck(False, detection.reason, detection)
        detection = self._detector.detect(gray, name)
        n = len(detection.corner_ids)
        if not detection.ok:
            return PictureCheck(False, detection.reason, detection, n)
        T = detection.T_cam_target
        outline_px = board_outline_px(self.camera, T, self.target)
        size = self.camera.image_size
        result = PictureCheck(
            ok=True,
            reason=None,
            detection=detection,
            n_corners=n,
            sigma_px=float(detection.sigma_px),
            outline_sigmas=outline_sigmas(self.camera, detection, self._outline),
            blur_px=edge_blur_px(gray, region_mask(size, outline_px)),
            clipped_fraction=clipped_fraction(gray, point_windows_mask(size, detection.corners_px)),
            margin_px=border_margin_px(outline_px, size),
        )
        reason = None
        if n < self.min_corners:
            reason = f"only {n} points found (minimum {self.min_corners})"
        elif not result.outline_sigmas <= opts.max_outline_sigmas:
            reason = (
                f"too few points for a pose: its {n} points predict the target's outline to "
                f"{result.outline_sigmas:.1f} corner-noise sigmas (maximum "
                f"{opts.max_outline_sigmas:g})"
            )
        elif opts.margin_px is not None and not result.margin_px >= opts.margin_px:
            reason = (
                f"the target is not inside the image: its edge is {result.margin_px:.1f} px "
                f"from the border (minimum {opts.margin_px:g} px)"
            )
        elif result.blur_px > opts.max_blur_px:
            reason = f"not sharp: edge blur {result.blur_px:.2f} px above {opts.max_blur_px:g} px"
        elif result.clipped_fraction > opts.max_clipped_fraction:
            reason = (
                f"clipped exposure: {100 * result.clipped_fraction:.0f}% of the pixels around "
                f"the points at 0 or 255 (maximum {100 * opts.max_clipped_fraction:g}%)"
            )
        if reason is None:
            return result
        return replace(result, ok=False, reason=reason)


class VideoCamera:
    """Pictures from OpenCV's ``VideoCapture`` (a camera index, a URL, a video or image
    sequence), as a camera source of acquisition: ``capture(path)`` writes one frame.

    Args:
        source: A device index (``"0"`` or 0) or anything ``cv2.VideoCapture`` opens.
        size: (width, height) to ask for, px (None: the source's own).
        exposure: ``CAP_PROP_EXPOSURE`` in the back end's units, with automatic exposure
            switched off (None: leave the source's setting).
        discard_frames: Frames grabbed and thrown away before each picture (those buffered
            while the device moved).
        timeout_s: Open and read timeout for back ends that support one (network streams).

    Raises:
        DeviceError: the source cannot be opened.
    """

    def __init__(
        self,
        source: str | int,
        size: tuple[int, int] | None = None,
        exposure: float | None = None,
        discard_frames: int = 5,
        timeout_s: float | None = None,
    ) -> None:
        if discard_frames < 0:
            raise ValueError(f"discard_frames must not be negative, got {discard_frames}")
        self.source = source
        self.discard_frames = int(discard_frames)
        src: str | int = int(source) if str(source).strip().isdigit() else str(source)
        params: list[int] = []
        if timeout_s is not None:
            ms = max(int(timeout_s * 1000), 1)
            params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, ms, cv2.CAP_PROP_READ_TIMEOUT_MSEC, ms]
        self._cap = cv2.VideoCapture(src, cv2.CAP_ANY, params)
        if not self._cap.isOpened():
            raise DeviceError(f"cannot open the video source {source!r}")
        self.settings_refused: list[str] = []
        if size is not None:
            self._set(cv2.CAP_PROP_FRAME_WIDTH, size[0], "width")
            self._set(cv2.CAP_PROP_FRAME_HEIGHT, size[1], "height")
        if exposure is not None:
            # V4L2 takes 1 for manual exposure; most other back ends follow OpenCV's old 0.25.
            manual = 1 if self._cap.getBackendName() == "V4L2" else 0.25
            self._set(cv2.CAP_PROP_AUTO_EXPOSURE, manual, "manual exposure")
            self._set(cv2.CAP_PROP_EXPOSURE, exposure, "exposure")

    def _set(self, prop: int, value: float, what: str) -> None:
        if not self._cap.set(prop, value):
            self.settings_refused.append(what)

    def capture(self, path: str | os.PathLike) -> None:
        """Write one fresh frame to ``path`` (the format from its ending).

        Raises:
            DeviceError: no frame, or the frame could not be written.
        """
        for _ in range(self.discard_frames):
            self._cap.grab()
        ok, frame = self._cap.read()
        if not ok or frame is None:
            raise DeviceError(f"no frame from the video source {self.source!r}")
        if not cv2.imwrite(str(path), frame):
            raise DeviceError(f"could not write the frame to {path}")

    def close(self) -> None:
        """Release the source."""
        self._cap.release()
