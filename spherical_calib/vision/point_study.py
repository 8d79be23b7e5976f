"""How accurately are a target's points found? Rendered pictures against a plain OpenCV loop.

Each draw is an independent placement: a new pose of the board (tilted by up to ~35 degrees
about a random axis, turned by any angle in its plane, shifted across the view, at 0.22 to
0.28 m by default), so every point falls at a new sub-pixel position, rendered with fresh
noise and a new light direction (:func:`~spherical_calib.vision.render.render_with_options`).
On the same picture the target's own finder (the package's detection) and a plain OpenCV loop
(:data:`BASELINES`) give points that are compared with the renderer's truth, the projection of
each point at the true pose (lens distortion included):

- ``charuco``: ``CharucoDetector.detectBoard`` (OpenCV's interpolation and ``cornerSubPix``);
- ``chessboard``: ``findChessboardCornersSB`` with no flags, then ``cornerSubPix`` with the
  OpenCV tutorial's settings (11 x 11 window, 30 iterations, eps 0.001);
- ``aprilgrid``: ``ArucoDetector`` with Kalibr's 2-bit border and OpenCV's default settings
  (no corner refinement); ``"aprilgrid-subpix"``: the same with ``CORNER_REFINE_SUBPIX``, the
  usual choice; ``"aprilgrid-kalibr"``: the default corners then ``cornerSubPix`` with Kalibr's
  2 x 2 window (``GridCalibrationTargetAprilgrid::computeObservation``);
- ``circles``, ``modified-circle-grid``: ``findCirclesGrid`` with its defaults (for the
  modified grid its points are paired with the package's by position). The package's dots are
  corrected to the images of their centres at their own PnP pose, as the detector does
  (``PlanarTarget.centred_points``; the corner targets' points do not move).

Scores: the RMS point error (the norm of the 2-D error, px) of each method over the points
both found, and the package's per-axis noise (RMS / sqrt 2), the figure a target type states
as its ``nominal_sigma_px``. A picture where either method's median error exceeds
:data:`GROSS_PX` (a wrong grid or order: ``findChessboardCornersSB`` has been seen to return a
grid with a column repeated) is counted as that method's gross failure and left out of both
RMS figures. ``benchmarks/targets.py`` prints them; a test gates them small.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import cv2
import numpy as np

from spherical_calib.kinematics.lie import make_pose, so3_exp
from spherical_calib.vision.camera import Camera
from spherical_calib.vision.circle_finder import solve_pnp
from spherical_calib.vision.render import RenderOptions, render_with_options
from spherical_calib.vision.target import PlanarTarget, TargetNotFound

#: A picture whose median point error exceeds this is a gross failure (px).
GROSS_PX = 10.0


def _charuco(target, gray):
    from spherical_calib.vision.board import charuco_board

    corners, ids, _, _ = cv2.aruco.CharucoDetector(charuco_board(target)).detectBoard(gray)
    if ids is None:
        return np.zeros((0, 2)), np.zeros(0, int)
    return np.asarray(corners, float).reshape(-1, 2), np.asarray(ids).ravel().astype(int)


def _chessboard(target, gray):
    found, corners = cv2.findChessboardCornersSB(gray, (target.inner_x, target.inner_y))
    if not found:
        return np.zeros((0, 2)), np.zeros(0, int)
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001)
    corners = cv2.cornerSubPix(gray, corners, (11, 11), (-1, -1), criteria)
    return np.asarray(corners, float).reshape(-1, 2), np.arange(target.n_points)


def _aprilgrid(target, gray, subpix=False, kalibr=False):
    from spherical_calib.vision.aprilgrid import KALIBR_FROM_OPENCV
    from spherical_calib.vision.finders import detect_tags, make_aprilgrid_detector

    tags, xy = detect_tags(make_aprilgrid_detector(target, subpix), gray, target.n_tags)
    ids = (4 * tags[:, None] + KALIBR_FROM_OPENCV[None]).ravel()
    xy = xy.reshape(-1, 2)
    if kalibr and len(xy):
        criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 30, 0.1)
        start = xy.astype(np.float32).reshape(-1, 1, 2)
        xy = cv2.cornerSubPix(gray, start, (2, 2), (-1, -1), criteria).reshape(-1, 2)
    return np.asarray(xy, float), ids


def _circles(target, gray):
    """``findCirclesGrid`` with its defaults, in OpenCV's order (the ids of ``circles``; for
    the modified grid, whose ids OpenCV does not know, the caller pairs by position)."""
    flags = cv2.CALIB_CB_ASYMMETRIC_GRID if getattr(target, "asymmetric", False) else \
        cv2.CALIB_CB_SYMMETRIC_GRID  # fmt: skip
    ok, centres = cv2.findCirclesGrid(gray, (target.cols, target.rows), flags=flags)
    if not ok:
        return np.zeros((0, 2)), np.zeros(0, int)
    return np.asarray(centres, float).reshape(-1, 2), np.arange(target.n_points)


#: Plain OpenCV loops by name: (target, gray) -> (points_px (M, 2), ids (M,)).
BASELINES = {
    "charuco": _charuco,
    "chessboard": _chessboard,
    "aprilgrid": _aprilgrid,
    "aprilgrid-subpix": lambda target, gray: _aprilgrid(target, gray, subpix=True),
    "aprilgrid-kalibr": lambda target, gray: _aprilgrid(target, gray, kalibr=True),
    "circles": _circles,
    "modified-circle-grid": _circles,
}


@dataclass(frozen=True)
class PointStudy:
    """Errors of the package's points and a baseline's, on independent rendered placements.

    Attributes:
        target: The target. baseline: the name of the plain loop (:data:`BASELINES`).
        ours: The package's point errors (found - truth), px, the points both found. (M, 2).
        plain: The baseline's errors at the same points, px. (M, 2).
        found_ours, found_plain: Placements where each found at least one point. (D,) bool.
        gross_ours, gross_plain: Placements where each was grossly wrong (not compared).
        seconds_ours, seconds_plain: Time per picture of each, s.
    """

    target: PlanarTarget
    baseline: str
    ours: np.ndarray
    plain: np.ndarray
    found_ours: np.ndarray
    found_plain: np.ndarray
    gross_ours: int
    gross_plain: int
    seconds_ours: float
    seconds_plain: float

    @property
    def rms_ours_px(self) -> float:
        return float(np.sqrt(np.mean(np.sum(self.ours**2, axis=1))))

    @property
    def rms_plain_px(self) -> float:
        return float(np.sqrt(np.mean(np.sum(self.plain**2, axis=1))))

    @property
    def ratio(self) -> float:
        """The package's RMS point error over the baseline's."""
        return self.rms_ours_px / self.rms_plain_px

    @property
    def sigma_px(self) -> float:
        """The package's point noise per image axis, px (RMS over both axes)."""
        return self.rms_ours_px / math.sqrt(2.0)


def random_placement(target: PlanarTarget, rng: np.random.Generator,
                     distance_m: tuple[float, float] = (0.22, 0.28),
                     tilt_rad: float = 0.6, shift_m: float = 0.01) -> np.ndarray:  # fmt: skip
    """T_C_T: the printed face towards the camera, tilted by a rotation vector of up to
    ``tilt_rad`` (uniform components), turned uniformly in its plane, its centre shifted
    N(0, shift_m) across the view at a uniform distance. (4, 4)."""
    spin = so3_exp(np.array([0.0, 0.0, rng.uniform(-math.pi, math.pi)]))
    R = so3_exp(np.r_[rng.uniform(-tilt_rad, tilt_rad, 2), 0.0]) @ spin
    R = R @ np.linalg.inv(target.T_board_target)[:3, :3]  # {B}'s z into the board, away
    centre = np.r_[rng.normal(0.0, shift_m, 2), rng.uniform(*distance_m)]
    return make_pose(R, centre - R @ target.centre)


def point_study(
    target: PlanarTarget,
    camera: Camera,
    n_draws: int = 30,
    seed: int = 0,
    baseline: str | None = None,
    render: RenderOptions | None = None,
    **placement,
) -> PointStudy:
    """Run the study (module doc) over ``n_draws`` independent placements.

    Args:
        target: Any target type with a baseline (default ``BASELINES[target.type]``).
        camera: The camera (its lens is the renderer's and the truth's).
        n_draws: Independent placements. seed: seeds them all.
        baseline: A name of :data:`BASELINES`.
        render: Rendering settings (default :class:`RenderOptions`).
        placement: Keywords of :func:`random_placement`.
    """
    baseline = baseline or target.type
    plain_loop = BASELINES[baseline]
    finder = target.finder(None)
    render = render or RenderOptions()
    ours, plain, found_ours, found_plain = [], [], [], []
    gross = np.zeros(2, dtype=int)
    t_ours = t_plain = 0.0
    for d in range(n_draws):
        rng = np.random.default_rng([seed, d])
        T = random_placement(target, rng, **placement)
        gray = render_with_options(T, target, camera, render, rng)
        truth = camera.pixel_from_camera_point(target.points @ T[:3, :3].T + T[:3, 3])
        t0 = time.perf_counter()
        try:
            p_ours, id_ours, _ = finder.find(gray)
        except TargetNotFound:
            p_ours, id_ours = np.zeros((0, 2)), np.zeros(0, int)
        if len(id_ours) >= 4:  # a circle grid's dots to the images of their centres
            xy = target.points_of(id_ours)[:, :2]
            T_pnp = solve_pnp(xy, p_ours, camera.K, camera.dist)
            p_ours, _ = target.centred_points(camera, id_ours, p_ours, T_pnp)
        t1 = time.perf_counter()
        p_plain, id_plain = plain_loop(target, gray)
        if baseline == "modified-circle-grid" and len(id_plain) and len(id_ours):
            # OpenCV does not know the large dot: pair its points with ours by position
            d = np.linalg.norm(p_plain[:, None] - p_ours[None], axis=-1)
            id_plain = id_ours[np.argmin(d, axis=1)]
        t2 = time.perf_counter()
        t_ours, t_plain = t_ours + t1 - t0, t_plain + t2 - t1
        found_ours.append(len(id_ours) > 0)
        found_plain.append(len(id_plain) > 0)
        both, i_ours, i_plain = np.intersect1d(id_ours, id_plain, return_indices=True)
        index = np.searchsorted(target.point_ids, both)
        e_ours, e_plain = p_ours[i_ours] - truth[index], p_plain[i_plain] - truth[index]
        bad = [len(e) and np.median(np.linalg.norm(e, axis=1)) > GROSS_PX
               for e in (e_ours, e_plain)]  # fmt: skip
        gross += bad
        if not any(bad):
            ours.append(e_ours)
            plain.append(e_plain)
    return PointStudy(target, baseline, np.concatenate(ours), np.concatenate(plain),
                      np.array(found_ours), np.array(found_plain), int(gross[0]), int(gross[1]),
                      t_ours / n_draws, t_plain / n_draws)  # fmt: skip
