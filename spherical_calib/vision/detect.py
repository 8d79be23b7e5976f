"""Target detection and board pose (PnP) with its covariance, for one picture.

Pipeline (:class:`Detector`), the same for every target type (the target's ``finder`` gives the
points, :mod:`spherical_calib.vision.target`):

1. Read the picture as 8-bit grayscale; reject it if unreadable or not the camera's size.
2. The target's points; for ChArUco (:class:`CornerFinder`),
   ``cv2.aruco.CharucoDetector.detectBoard`` finds the markers and interpolates the corners,
   refined by ``cornerSubPix`` with OpenCV's per-corner window (limited by the distance to the
   nearest marker corner). OpenCV 5 returns the corners as (M, 2) float32 and
   the ids as (M,) int32 (OpenCV 4 used (M, 1, 2) and (M, 1)); both are accepted. Then (by
   default) each corner is refined again to the picture's centre of point symmetry
   (:mod:`spherical_calib.vision.corners`, cardinal-spline interpolation), about 4x more
   accurate than ``cornerSubPix`` and unbiased for boards aligned with the pixel rows.
3. At least ``min_corners`` corners (default 6), not all on one line.
4. PnP: ``solvePnPGeneric(SOLVEPNP_IPPE)`` gives the two planar solutions, each refined by
   ``solvePnPRefineLM`` with the lens distortion; the one with the smaller residual is kept.
   If OpenCV fails on either (IPPE or the LM refinement) the picture is rejected: a pose left
   unrefined would be used, and its covariance computed, at the wrong place.
   Corners far off that pose (``outlier_sigmas`` robust sigmas, at least ``outlier_min_px``)
   are dropped and the pose solved again.
5. Rejections: *ambiguous* when the other solution fits almost as well (RMS ratio below
   ``ambiguity_ratio``) while being a genuinely different pose (more than
   ``ambiguity_sigmas`` standard deviations apart in rotation); *implausible* when the target
   is behind the camera, seen from its back, or at a distance outside ``distance_range``; a
   *high reprojection error* when the RMS exceeds ``max_rms_px`` or one corner's error exceeds
   ``max_corner_error_px``.
6. Covariance of the pose, 6 x 6 over [t (3), r (3)] in the camera frame, with the SPEC's
   convention ``t_meas = t + n_t``, ``R_meas = Exp(n_r) R``: the Gauss-Newton estimate
   ``Sigma = sigma^2 (J^T J)^-1`` with J the 2M x 6 Jacobian of the corner pixels with respect
   to (dt, dr), d pixel/d t = d pixel/d p_cam and d pixel/d r = -d pixel/d p_cam [R p_target]x,
   and ``sigma^2 = SSR / (2M - 6)`` (the residual variance per pixel coordinate) or, when
   ``corner_sigma_px`` is given, that fixed value squared.

Failures: :meth:`Detector.detect` turns only the expected ones into a rejected
:class:`Detection` with its reason: an unreadable picture, an OpenCV error (``cv2.error``), a
degenerate detection (too few corners, collinear corners, a singular pose information matrix).
Anything else is a programming error and propagates.
"""

from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from spherical_calib.kinematics.lie import make_pose, pose_inverse, skew, so3_exp, so3_log
from spherical_calib.vision.board import charuco_board
from spherical_calib.vision.camera import Camera, pixel_from_camera_point
from spherical_calib.vision.corners import (
    INTERPOLATIONS,
    refine_corners_symmetric,
    reflection_quadratics,
    symmetric_radius,
)
from spherical_calib.vision.target import CharucoTarget, PlanarTarget, TargetNotFound

STATUS_OK = "ok"
STATUS_REJECTED = "rejected"


#: The perspective pass stops a corner when its last Gauss-Newton step is below this (px). It
#: starts at the first pass's corner, a few 0.001 px from its own solution, where the method
#: converges quadratically: a step of s px leaves an error of order s^2 / (1 px), and on
#: rendered pictures the pass then lands within 2e-5 px of its solution iterated to 1e-7 px,
#: after one step for most corners, at about half the cost of iterating to 1e-4 px.
PERSPECTIVE_TOL_PX = 5e-3


@dataclass(frozen=True)
class DetectionOptions:
    """Detection settings and rejection thresholds.

    Attributes:
        min_corners: Fewest ChArUco corners for a pose (>= 4 for PnP; 6 leaves >= 6 degrees of
            freedom for the residual variance).
        max_rms_px: Largest accepted reprojection RMS over the 2M residual coordinates, px.
            Rendered pictures give ~0.05 px; real ones with an unmodelled lens ~1 px.
        max_corner_error_px: Largest accepted reprojection error of a single corner, px.
        ambiguity_ratio: The pose is ambiguous if the second IPPE solution's RMS is below this
            multiple of the best one's ...
        ambiguity_sigmas: ... and the two rotations differ by more than this many standard
            deviations (of the best solution's rotation covariance).
        distance_range: Accepted distance from the camera centre to the target origin, m.
        corner_sigma_px: Fixed corner noise (px) for the covariance; None estimates it from the
            residuals, sigma^2 = SSR / (2M - 6).
        min_markers: Markers next to a corner needed to interpolate it (2, OpenCV's default:
            a corner guessed from one marker alone can be off by pixels).
        aruco3: Use OpenCV's faster "ArUco 3" marker search (downscaled thresholding).
        refinement: ``"symmetric"`` (point-symmetry refinement after OpenCV's) or ``"opencv"``
            (OpenCV's ``cornerSubPix`` only).
        interpolation: Interpolant of the symmetric refinement: ``"spline"`` (cardinal cubic
            spline) or ``"bilinear"`` (the former one, biased by up to ~0.013 px for a board
            aligned with the pixel rows; see :mod:`spherical_calib.vision.corners`).
        fast_threshold_window: Try the marker search with this single threshold window first
            (px; None: always OpenCV's full sweep). See :class:`CornerFinder`.
        perspective: With the symmetric refinement, refine the corners a second time after the
            first PnP, comparing the picture with the board's point reflection about each corner
            as that pose and the lens show it (:func:`~spherical_calib.vision.corners.\
reflection_quadratics`), then solve again; False: point symmetry in the picture, which a
            tilted board's features beyond the corner break (a coherent ~0.001 px at 40 degrees;
            see :mod:`spherical_calib.vision.corners`).
        outlier_sigmas, outlier_min_px: After a first PnP, corners whose reprojection error
            exceeds max(outlier_min_px, outlier_sigmas x the robust residual sigma) are dropped
            (kept in ``Detection.outlier_ids``) and the pose solved again, provided at least
            ``min_corners`` remain.
    """

    min_corners: int = 6
    max_rms_px: float = 2.0
    max_corner_error_px: float = 6.0
    ambiguity_ratio: float = 1.5
    ambiguity_sigmas: float = 5.0
    distance_range: tuple[float, float] = (0.01, 20.0)
    corner_sigma_px: float | None = None
    min_markers: int = 2
    aruco3: bool = False
    refinement: str = "symmetric"
    interpolation: str = "spline"
    fast_threshold_window: int | None = 13
    perspective: bool = True
    outlier_sigmas: float = 6.0
    outlier_min_px: float = 1.0

    def __post_init__(self) -> None:
        if self.min_corners < 4:
            raise ValueError("min_corners must be at least 4 (PnP)")
        if self.refinement not in ("symmetric", "opencv"):
            raise ValueError(f"refinement must be 'symmetric' or 'opencv', got {self.refinement!r}")
        if self.interpolation not in INTERPOLATIONS:
            raise ValueError(
                f"interpolation must be one of {INTERPOLATIONS}, got {self.interpolation!r}"
            )


@dataclass(frozen=True)
class Detection:
    """The result of detecting the board in one picture.

    Attributes:
        image: Name of the picture (as given, e.g. relative to the data set).
        status: ``"ok"`` or ``"rejected"``.
        reason: Why the picture was rejected, None if ok.
        corner_ids: The target's point ids found (``PlanarTarget.point_ids``; for ChArUco the
            corner ids, indices into ``CharucoTarget.chessboard_corners``).
            Shape (M,).
        corners_px: Their pixel positions (OpenCV convention). Shape (M, 2).
        n_markers: Number of markers found (for a target without markers, of grids: 0 or 1).
        T_cam_target: Pose of {T} in {C}, m (None when no pose was computed). Shape (4, 4).
        covariance: Pose covariance over [t, r] in {C} (m^2, m rad, rad^2; see module doc).
            Shape (6, 6). None when no pose.
        rms_px: Reprojection RMS over the 2M coordinates, px (NaN when no pose).
        sigma_px: The corner noise used for the covariance, px (NaN when no pose).
        residuals_px: Reprojection residuals (projected - detected), px. Shape (M, 2), or None.
        second_rms_px: RMS of the other IPPE solution after refinement, px (NaN if none).
        outlier_ids: Corners found but dropped as outliers after a first PnP. Shape (K,).

    ``dof`` (a property) is the residual's degrees of freedom, 2M - 6, for a per-picture noise
    model (``rms_px**2 * 2M / dof`` is the unbiased residual variance per coordinate).
    """

    image: str
    status: str
    reason: str | None = None
    corner_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    corners_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    n_markers: int = 0
    T_cam_target: np.ndarray | None = None
    covariance: np.ndarray | None = None
    rms_px: float = math.nan
    sigma_px: float = math.nan
    residuals_px: np.ndarray | None = None
    second_rms_px: float = math.nan
    outlier_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))

    @property
    def ok(self) -> bool:
        """Whether the picture gave a usable pose."""
        return self.status == STATUS_OK

    @property
    def dof(self) -> int | None:
        """Degrees of freedom of the reprojection residual, 2M - 6 over the M corners used
        (None when no pose was computed)."""
        if self.T_cam_target is None:
            return None
        return 2 * len(self.corner_ids) - 6

    def as_json(self) -> dict[str, Any]:
        """A JSON-ready summary (the per-picture entry of ``detections.json``)."""

        def finite(v: float) -> float | None:
            return float(v) if math.isfinite(v) else None

        return {
            "image": self.image,
            "status": self.status,
            "reason": self.reason,
            "n_markers": int(self.n_markers),
            "corner_ids": [int(i) for i in self.corner_ids],
            "corners_px": np.asarray(self.corners_px, float).round(6).tolist(),
            "rms_px": finite(self.rms_px),
            "dof": self.dof,
            "sigma_px": finite(self.sigma_px),
            "second_rms_px": finite(self.second_rms_px),
            "outlier_ids": [int(i) for i in self.outlier_ids],
            "T_cam_target": None if self.T_cam_target is None else self.T_cam_target.tolist(),
            "covariance": None if self.covariance is None else self.covariance.tolist(),
        }


class Detector:
    """Detects the board and its pose in pictures from one camera (holds the OpenCV objects).

    Args:
        target: The board.
        camera: The camera's intrinsics and distortion.
        options: Settings and thresholds.
    """

    def __init__(
        self, target: PlanarTarget, camera: Camera, options: DetectionOptions | None = None
    ) -> None:
        self.target = target
        self.camera = camera
        self.options = options or DetectionOptions()
        self._finder = target.finder(self.options)
        self._K = np.ascontiguousarray(camera.K, dtype=np.float64)
        self._dist = np.ascontiguousarray(camera.dist, dtype=np.float64)

    def detect(self, image: str | os.PathLike | np.ndarray, name: str | None = None) -> Detection:
        """Detect the board and its pose in one picture; never raises on a bad picture.

        Args:
            image: A file path or an already loaded grayscale/BGR uint8 image.
            name: The name to report (default: the path, or ``"<array>"``).

        Returns:
            A :class:`Detection`, ok or rejected with its reason: the picture unreadable, an
            OpenCV error, or a degenerate detection (see the module doc).

        Raises:
            Any other exception: a programming error, not a bad picture.
        """
        if isinstance(image, np.ndarray):
            name = "<array>" if name is None else name
            gray = _as_gray(image)
            if gray is None:
                return Detection(name, STATUS_REJECTED, "not an 8-bit grayscale or BGR image")
        else:
            name = str(image) if name is None else name
            gray = read_gray(image)
            if gray is None:
                return Detection(name, STATUS_REJECTED, "unreadable image")
        h, w = gray.shape
        if (w, h) != self.camera.image_size:
            cw, ch = self.camera.image_size
            return Detection(
                name, STATUS_REJECTED, f"image is {w}x{h} px, the camera's is {cw}x{ch} px"
            )
        try:
            return self.detect_gray(gray, name)
        except cv2.error as exc:
            return Detection(name, STATUS_REJECTED, f"OpenCV error: {_cv_message(exc)}")
        except np.linalg.LinAlgError as exc:
            return Detection(name, STATUS_REJECTED, f"degenerate detection: {exc}")
        except TargetNotFound as exc:
            return Detection(name, STATUS_REJECTED, str(exc))

    def detect_gray(self, gray: np.ndarray, name: str) -> Detection:
        """Detect in an 8-bit grayscale image of the camera's size (see :meth:`detect`).

        Raises:
            cv2.error: OpenCV failed in the marker search; np.linalg.LinAlgError: a singular
                pose information matrix (:meth:`detect` turns both into rejections).
        """
        opts = self.options
        found = self._finder.find_windows(gray) if hasattr(self._finder, "find_windows") else None
        corners, ids, n_markers, radius = found or (*self._finder.find(gray), None)
        base = Detection(
            name, STATUS_REJECTED, corner_ids=ids, corners_px=corners, n_markers=n_markers
        )
        if n_markers == 0:
            return replace(base, reason=self.target.not_found)
        if len(ids) < opts.min_corners:
            return replace(
                base,
                reason=f"only {len(ids)} {self.target.point_name} found "
                f"(minimum {opts.min_corners})",
            )
        p_target = self.target.points_of(ids)
        if collinear(p_target[:, :2]):
            return replace(base, reason="the corners found lie on one line")
        solutions = self._pnp(p_target, corners)
        if isinstance(solutions, str):
            return replace(base, reason=solutions)
        outliers = _outliers(solutions[0][1], opts)
        if outliers.any() and np.count_nonzero(~outliers) >= opts.min_corners:
            base = replace(base, outlier_ids=ids[outliers], corner_ids=ids[~outliers],
                           corners_px=corners[~outliers])  # fmt: skip
            ids, corners, p_target = ids[~outliers], corners[~outliers], p_target[~outliers]
            radius = None if radius is None else radius[~outliers]
            solutions = self._pnp(p_target, corners)
            if isinstance(solutions, str):
                return replace(base, reason=solutions)
        if radius is not None and opts.perspective and opts.refinement == "symmetric":
            reflection = reflection_quadratics(self.camera, solutions[0][0], p_target)
            corners, _ = refine_corners_symmetric(gray, corners, radius, reflection=reflection,
                                                  tol_px=PERSPECTIVE_TOL_PX,
                                                  interpolation=opts.interpolation)  # fmt: skip
            base = replace(base, corners_px=corners)
            solutions = self._pnp(p_target, corners)
            if isinstance(solutions, str):
                return replace(base, reason=solutions)
        centred, _ = self.target.centred_points(self.camera, ids, corners, solutions[0][0])
        if centred is not corners:  # the finder's points were not the projections: solve again
            corners = centred
            base = replace(base, corners_px=corners)
            solutions = self._pnp(p_target, corners)
            if isinstance(solutions, str):
                return replace(base, reason=solutions)
        T, residuals, ssr = solutions[0]
        dof = 2 * len(ids) - 6
        rms = math.sqrt(ssr / (2 * len(ids)))
        if opts.corner_sigma_px is not None:
            sigma = float(opts.corner_sigma_px)
        else:
            sigma = math.sqrt(ssr / dof) if dof > 0 else math.nan
        covariance = pose_covariance(self.camera, T, p_target, sigma)
        second_rms = math.nan
        result = replace(
            base,
            T_cam_target=T,
            covariance=covariance,
            rms_px=rms,
            sigma_px=sigma,
            residuals_px=residuals,
        )
        if len(solutions) > 1:
            T2, _, ssr2 = solutions[1]
            second_rms = math.sqrt(ssr2 / (2 * len(ids)))
            result = replace(result, second_rms_px=second_rms)
            if (
                _plausible(T2, opts, self.target.front_z) is None
                and second_rms < opts.ambiguity_ratio * rms
            ):
                dr = so3_log(T2[:3, :3] @ T[:3, :3].T)
                cov_r = covariance[3:, 3:]
                try:
                    d2 = float(dr @ np.linalg.solve(cov_r, dr))
                except np.linalg.LinAlgError:
                    d2 = math.inf
                if d2 > opts.ambiguity_sigmas**2:
                    return replace(
                        result,
                        reason=(
                            f"ambiguous pose: the other IPPE solution fits almost as well "
                            f"(RMS {second_rms:.3f} px vs {rms:.3f} px) "
                            f"{math.degrees(float(np.linalg.norm(dr))):.2f} deg away"
                        ),
                    )
        why = _plausible(T, opts, self.target.front_z)
        if why is not None:
            return replace(result, reason=f"implausible pose: {why}")
        if not rms <= opts.max_rms_px:
            return replace(
                result,
                reason=f"reprojection RMS {rms:.3f} px above the {opts.max_rms_px} px limit",
            )
        worst = float(np.max(np.linalg.norm(residuals, axis=-1)))
        if worst > opts.max_corner_error_px:
            return replace(
                result,
                reason=f"a corner's reprojection error {worst:.2f} px is above the "
                f"{opts.max_corner_error_px} px limit",
            )
        return replace(result, status=STATUS_OK)

    def _pnp(
        self, p_target: np.ndarray, corners: np.ndarray
    ) -> list[tuple[np.ndarray, np.ndarray, float]] | str:
        """IPPE's solutions refined by LM, sorted by residual: [(T_cam_target, residuals, SSR)],
        or why there is no pose (OpenCV failed, or no solution in front of the camera)."""
        obj = np.ascontiguousarray(p_target, dtype=np.float64)
        img = np.ascontiguousarray(corners, dtype=np.float64)
        try:
            n, rvecs, tvecs, _ = cv2.solvePnPGeneric(
                obj, img, self._K, self._dist, flags=cv2.SOLVEPNP_IPPE
            )
        except cv2.error as exc:
            return f"PnP failed (IPPE: {_cv_message(exc)})"
        criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-12)
        out = []
        for k in range(int(n)):
            rvec, tvec = rvecs[k].astype(np.float64), tvecs[k].astype(np.float64)
            try:
                rvec, tvec = cv2.solvePnPRefineLM(
                    obj, img, self._K, self._dist, rvec, tvec, criteria
                )
            except cv2.error as exc:
                # Never keep an unrefined pose: its residual, the ambiguity test and the
                # covariance would all be evaluated at the wrong place.
                return f"PnP failed (LM refinement of IPPE solution {k + 1}: {_cv_message(exc)})"
            T = make_pose(so3_exp(rvec.ravel()), tvec.ravel())
            if not np.all(np.isfinite(T)):
                continue
            p_cam = obj @ T[:3, :3].T + T[:3, 3]
            if np.any(p_cam[:, 2] <= 0):
                residuals = np.full_like(img, np.inf)
                ssr = math.inf
            else:
                residuals = self.camera.pixel_from_camera_point(p_cam) - img
                ssr = float(np.sum(residuals**2))
            out.append((T, residuals, ssr))
        out.sort(key=lambda s: s[2])
        out = [s for s in out if math.isfinite(s[2])]
        return out if out else "PnP failed (no solution in front of the camera)"


def _cv_message(exc: cv2.error) -> str:
    """The useful part of an OpenCV error message (its last non-empty line)."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return lines[-1] if lines else type(exc).__name__


def pose_covariance(
    camera: Camera, T_cam_target: np.ndarray, p_target: np.ndarray, sigma_px: float
) -> np.ndarray:
    """Gauss-Newton covariance of a PnP pose, over [t, r] in {C} (see the module doc).

    Args:
        camera: Intrinsics and distortion.
        T_cam_target: The pose, m. Shape (4, 4).
        p_target: The corners used, in {T}, m. Shape (M, 3).
        sigma_px: Corner noise per pixel coordinate, px.

    Returns:
        Covariance, m^2 / m rad / rad^2. Shape (6, 6).
    """
    J = pixel_D_pose(camera, T_cam_target, p_target).reshape(-1, 6)
    info = J.T @ J
    return sigma_px**2 * np.linalg.inv(info)


def pixel_D_pose(camera: Camera, T_cam_target: np.ndarray, p_target: np.ndarray) -> np.ndarray:
    """Jacobian of the corner pixels with respect to the pose perturbation [dt, dr] in {C}.

    With ``t' = t + dt`` and ``R' = Exp(dr) R``: p_cam' = p_cam + dt - [R p_target]x dr.

    Args:
        camera: Intrinsics and distortion.
        T_cam_target: The pose, m. Shape (4, 4).
        p_target: Points in {T}, m. Shape (M, 3).

    Returns:
        d pixel / d [dt, dr], px/m and px/rad. Shape (M, 2, 6).
    """
    R, t = T_cam_target[:3, :3], T_cam_target[:3, 3]
    rotated = p_target @ R.T
    _, uv_D_p = pixel_from_camera_point(camera.K, camera.dist, rotated + t)
    J = np.empty((len(p_target), 2, 6))
    J[:, :, :3] = uv_D_p
    J[:, :, 3:] = -uv_D_p @ skew(rotated)
    return J


def make_charuco_detector(
    target: CharucoTarget,
    options: DetectionOptions | None = None,
    threshold_window: int | None = None,
) -> cv2.aruco.CharucoDetector:
    """An OpenCV ChArUco detector for the target (local-homography corner interpolation).

    Args:
        target: The board.
        options: Detection settings (``min_markers``, ``aruco3``).
        threshold_window: One adaptive-threshold window (px) instead of OpenCV's sweep
            (3, 13, 23 px); None keeps the sweep.
    """
    options = options or DetectionOptions()
    detector_params = cv2.aruco.DetectorParameters()
    detector_params.useAruco3Detection = bool(options.aruco3)
    if threshold_window is not None:
        detector_params.adaptiveThreshWinSizeMin = int(threshold_window)
        detector_params.adaptiveThreshWinSizeMax = int(threshold_window)
    charuco_params = cv2.aruco.CharucoParameters()
    charuco_params.minMarkers = int(options.min_markers)
    return cv2.aruco.CharucoDetector(charuco_board(target), charuco_params, detector_params)


def detect_charuco_corners(
    detector: cv2.aruco.CharucoDetector, gray: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Run ``detectBoard`` and normalise OpenCV 4/5 shapes.

    Returns:
        (corners, ids, marker_corners, marker_ids): ChArUco corners sorted by id, px, float64,
        shape (M, 2); their ids, shape (M,); all detected marker corners, px, shape (K, 4, 2);
        the marker ids, shape (K,).
    """
    corners, ids, marker_corners, marker_ids = detector.detectBoard(gray)
    marker_ids = np.zeros(0, int) if marker_ids is None else np.asarray(marker_ids).ravel()
    if marker_corners is None or len(marker_corners) == 0:
        marker_xy = np.zeros((0, 4, 2))
    else:
        marker_xy = np.concatenate(
            [np.asarray(m, dtype=np.float64).reshape(-1, 4, 2) for m in marker_corners]
        )
    if ids is None or corners is None or len(ids) == 0:
        return np.zeros((0, 2)), np.zeros(0, dtype=int), marker_xy, marker_ids.astype(int)
    ids = np.asarray(ids).reshape(-1).astype(int)
    corners = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    order = np.argsort(ids, kind="stable")
    return corners[order], ids[order], marker_xy, marker_ids.astype(int)


class CornerFinder:
    """Finds the ChArUco corners of pictures of one board (holds the OpenCV detectors).

    Marker search first uses a single adaptive-threshold window (``fast_threshold_window``,
    about 3x faster than OpenCV's sweep of three windows); if that does not give every corner
    of the board, the full sweep runs too and the result with more corners is kept, so the
    shortcut never loses a corner. Then the chosen sub-pixel refinement.

    Args:
        target: The board.
        options: Detection settings.
    """

    def __init__(self, target: CharucoTarget, options: DetectionOptions | None = None) -> None:
        self.target = target
        self.options = options or DetectionOptions()
        window = self.options.fast_threshold_window
        self._fast = None if window is None else make_charuco_detector(target, self.options, window)
        self._full = make_charuco_detector(target, self.options)

    def find(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        """Corners of an 8-bit grayscale picture.

        Returns:
            (corners, ids, n_markers): corners sorted by id, px, shape (M, 2); ids, shape (M,);
            the number of markers found.
        """
        return self.find_windows(gray)[:3]

    def find_windows(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, Any]:
        """:meth:`find`, and the symmetric refinement's window radius per corner (px, shape
        (M,); None without that refinement), for the detector's second, perspective pass."""
        found = None
        if self._fast is not None:
            found = detect_charuco_corners(self._fast, gray)
        if found is None or len(found[1]) < self.target.n_corners:
            full = detect_charuco_corners(self._full, gray)
            if found is None or len(full[1]) > len(found[1]):
                found = full
        corners, ids, marker_xy, marker_ids = found
        radius = None
        if self.options.refinement == "symmetric" and len(ids):
            zone = _symmetric_zone(self.target)
            radius = symmetric_radius(corners, marker_xy.reshape(-1, 2), zone)
            corners, _ = refine_corners_symmetric(
                gray, corners, radius, interpolation=self.options.interpolation
            )
        return corners, ids, len(marker_ids), radius


@functools.lru_cache(maxsize=16)
def _symmetric_zone(target: CharucoTarget) -> float:
    """(gap + cell) / gap: marker gap to the square edge and marker cell (border included)."""
    cells = charuco_board(target).getDictionary().markerSize + 2
    gap = (target.square_length - target.marker_length) / 2
    return 1.0 + (target.marker_length / cells) / gap


def format_rejections(rejected: list[tuple[str, str]], limit: int = 3) -> str:
    """One line listing the first ``limit`` (image, reason) pairs and how many more there are."""
    shown = "; ".join(f"{image}: {reason}" for image, reason in rejected[:limit])
    more = len(rejected) - limit
    return shown + (f"; and {more} more" if more > 0 else "")


def read_gray(path: str | os.PathLike) -> np.ndarray | None:
    """Read a picture as 8-bit grayscale, or None when it cannot be read or decoded."""
    path = Path(path)
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except (OSError, ValueError):
        return None
    if data.size == 0:
        return None
    try:
        gray = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE)
    except cv2.error:
        return None
    if gray is None or gray.ndim != 2 or gray.size == 0:
        return None
    return gray


def detect_image(
    image: str | os.PathLike | np.ndarray,
    target: PlanarTarget,
    camera: Camera,
    options: DetectionOptions | None = None,
    *,
    name: str | None = None,
) -> Detection:
    """Detect the board and its pose in one picture (see the module doc for the pipeline).

    Args:
        image: A file path or a loaded uint8 image (grayscale or BGR).
        target: The board.
        camera: Intrinsics and distortion (the picture must have ``camera.image_size``).
        options: Settings and thresholds (defaults: :class:`DetectionOptions`).
        name: Name to report for the picture.

    Returns:
        A :class:`Detection` (ok, or rejected with a reason; never raises on a bad picture).
    """
    return _cached_detector(target, camera, options or DetectionOptions()).detect(image, name)


@functools.lru_cache(maxsize=8)
def _cached_detector(target: PlanarTarget, camera: Camera, options: DetectionOptions) -> Detector:
    return Detector(target, camera, options)


def _as_gray(image: np.ndarray) -> np.ndarray | None:
    if image.dtype != np.uint8:
        return None
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim == 3 and image.shape[2] == 1:
        return image[:, :, 0]
    return None


def collinear(xy: np.ndarray, tol: float = 1e-6) -> bool:
    centred = xy - xy.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    return bool(s[1] <= tol * max(s[0], 1e-12))


def _outliers(residuals: np.ndarray, options: DetectionOptions) -> np.ndarray:
    """Corners whose reprojection error exceeds max(outlier_min_px, outlier_sigmas x the
    robust sigma, median |e| / 1.177 for 2-D Gaussian errors). Shape (M,) bool."""
    e = np.linalg.norm(residuals, axis=-1)
    sigma = float(np.median(e)) / math.sqrt(2.0 * math.log(2.0))
    return e > max(options.outlier_min_px, options.outlier_sigmas * sigma)


def _plausible(T_cam_target: np.ndarray, options: DetectionOptions, front_z: int) -> str | None:
    """None if the pose is physically plausible, else why not (``front_z``: the sign of z in
    {T} on the target's printed side)."""
    t = T_cam_target[:3, 3]
    if t[2] <= 0:
        return "target behind the camera"
    distance = float(np.linalg.norm(t))
    lo, hi = options.distance_range
    if not lo <= distance <= hi:
        return f"distance {distance:.4g} m outside [{lo}, {hi}] m"
    if front_z * pose_inverse(T_cam_target)[2, 3] <= 0:
        return "target seen from its back"
    return None
