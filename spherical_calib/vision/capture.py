"""Taking pictures and checking each one at once: the camera side of acquisition (SPEC §8).

**A camera.** :class:`VideoCamera` reads frames from OpenCV's ``VideoCapture`` (a device index,
a stream URL, or anything else OpenCV opens, e.g. an image sequence ``frame_%03d.png``), with
the resolution and the exposure set when asked. A running camera buffers frames, so after a
move the first ``discard_frames`` frames are grabbed and thrown away: the one kept was exposed
after the device stopped. Failures (the source does not open, no frame) raise
:class:`~spherical_calib.exceptions.DeviceError`, which acquisition retries.

**The live check** (:class:`PictureChecker`): a picture is read (:func:`load_picture`: it must
decode and have ``camera.json``'s size, else DeviceError: a camera that delivers wrong
pictures is a failing camera), the board is detected and its pose solved exactly as
``spherical-calib detect`` does (:class:`~spherical_calib.vision.detect.Detector`), and the
picture is kept only if

1. the detection gives a pose, with at least ``min_corners`` ChArUco corners;
2. the whole board lies inside the image: its outer edge, projected with the PnP pose and the
   lens model, is at least ``margin_px`` from the border (a board cut by the border loses
   corners, and the plan said it would be inside);
3. it is sharp: the corners' own noise (``sigma_px``, from the PnP residual, SPEC's
   sigma^2 = SSR / (2M - 6)) is at most ``max_sigma_px``, and the edges' blur
   (:func:`edge_blur_px`) is at most ``max_blur_px``;
4. the exposure is not clipped: at most ``max_clipped_fraction`` of the pixels on the board are
   at 0 or 255 (a clipped edge profile moves the sub-pixel corner).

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
from dataclasses import dataclass, field, replace
from pathlib import Path
from statistics import NormalDist

import cv2
import numpy as np

from spherical_calib.exceptions import DeviceError
from spherical_calib.vision.camera import Camera
from spherical_calib.vision.detect import Detection, DetectionOptions, Detector, read_gray
from spherical_calib.vision.target import PlanarTarget

#: Variance of a pixel's box filter, px^2.
_PIXEL_BOX_VARIANCE = 1.0 / 12.0


@dataclass(frozen=True)
class PictureCheckOptions:
    """What a picture must satisfy to be kept (see the module docstring).

    Attributes:
        min_corners: Fewest ChArUco corners; None: half of the board's corners (at least the
            detection's own ``min_corners``).
        margin_px: Smallest distance of the board's outer edge to the image border, px.
        max_sigma_px: Largest corner noise from the PnP residual, px per coordinate.
        max_blur_px: Largest edge blur (Gaussian sigma of the optics), px.
        max_clipped_fraction: Largest fraction of the board's pixels at 0 or 255.
        detection: Detection settings and rejection thresholds (as for ``detect``).
    """

    min_corners: int | None = None
    margin_px: float = 5.0
    max_sigma_px: float = 0.5
    max_blur_px: float = 2.5
    max_clipped_fraction: float = 0.01
    detection: DetectionOptions = field(default_factory=DetectionOptions)

    def __post_init__(self) -> None:
        if self.min_corners is not None and self.min_corners < 4:
            raise ValueError(f"min_corners must be at least 4, got {self.min_corners}")
        for name in ("max_sigma_px", "max_blur_px"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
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
        detection: The detection (corners, pose, covariance).
        n_corners: ChArUco corners used for the pose.
        sigma_px: Corner noise from the PnP residual, px (NaN without a pose).
        blur_px: Edge blur, px (NaN without a pose).
        clipped_fraction: Fraction of the board's pixels at 0 or 255 (NaN without a pose).
        margin_px: Smallest distance of the board's outer edge to the image border, px
            (negative: outside; NaN without a pose).
    """

    ok: bool
    reason: str | None
    detection: Detection
    n_corners: int = 0
    sigma_px: float = math.nan
    blur_px: float = math.nan
    clipped_fraction: float = math.nan
    margin_px: float = math.nan

    def as_json(self) -> dict:
        """A JSON-ready summary (NaN as None)."""

        def finite(v: float) -> float | None:
            return round(float(v), 6) if math.isfinite(v) else None

        return {
            "ok": self.ok,
            "reason": self.reason,
            "n_corners": int(self.n_corners),
            "sigma_px": finite(self.sigma_px),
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


class PictureChecker:
    """The live check of pictures from one camera of one board (holds the detector).

    Args:
        target: The board.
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
        if wanted is None:
            wanted = max(self.options.detection.min_corners, math.ceil(target.n_points / 2))
        self.min_corners = int(wanted)

    def check(self, gray: np.ndarray, name: str = "<picture>") -> PictureCheck:
        """Check one picture of the camera's size (see :func:`load_picture`)."""
        opts = self.options
        detection = self._detector.detect(gray, name)
        n = len(detection.corner_ids)
        if not detection.ok:
            return PictureCheck(False, detection.reason, detection, n)
        T = detection.T_cam_target
        outline = board_outline_px(self.camera, T, self.target)
        mask = region_mask(self.camera.image_size, outline)
        result = PictureCheck(
            ok=True,
            reason=None,
            detection=detection,
            n_corners=n,
            sigma_px=float(detection.sigma_px),
            blur_px=edge_blur_px(gray, mask),
            clipped_fraction=clipped_fraction(gray, mask),
            margin_px=border_margin_px(outline, self.camera.image_size),
        )
        reason = None
        if n < self.min_corners:
            reason = f"only {n} of the board's {self.target.n_points} corners found "
            reason += f"(minimum {self.min_corners})"
        elif not result.margin_px >= opts.margin_px:
            reason = (
                f"the board is not inside the image: its edge is {result.margin_px:.1f} px from "
                f"the border (minimum {opts.margin_px:g} px)"
            )
        elif not result.sigma_px <= opts.max_sigma_px:
            reason = (
                f"not sharp: corner noise {result.sigma_px:.3f} px above {opts.max_sigma_px:g} px"
            )
        elif result.blur_px > opts.max_blur_px:
            reason = f"not sharp: edge blur {result.blur_px:.2f} px above {opts.max_blur_px:g} px"
        elif result.clipped_fraction > opts.max_clipped_fraction:
            reason = (
                f"clipped exposure: {100 * result.clipped_fraction:.1f}% of the board's pixels "
                f"at 0 or 255 (maximum {100 * opts.max_clipped_fraction:g}%)"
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
