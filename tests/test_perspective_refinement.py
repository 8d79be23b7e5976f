"""The symmetric refinement under perspective: a tilted board's features beyond a corner are not
point-symmetric about it in the picture, and the detector's second pass compares the picture
with the board's own reflection about the corner instead (:mod:`spherical_calib.vision.corners`).

The truth is the renderer's known pose projected by ``cv2.projectPoints``; the reflection is
checked against one computed through OpenCV's undistortion and projection.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from spherical_calib.kinematics.lie import make_pose, so3_exp
from spherical_calib.vision.camera import default_camera
from spherical_calib.vision.corners import refine_corners_symmetric, reflection_quadratics
from spherical_calib.vision.detect import PERSPECTIVE_TOL_PX, DetectionOptions, Detector
from spherical_calib.vision.render import render_target
from spherical_calib.vision.target import CharucoTarget

TARGET = CharucoTarget(8, 6, 0.004, 0.003, "DICT_5X5_100")
CAMERA = default_camera()


def tilted(tilt_deg: float, azimuth_deg: float, roll_deg: float, shift, distance=0.27):
    """T_cam_target: the board's centre near the optical axis, tilted by ``tilt_deg`` about the
    in-plane axis at ``azimuth_deg`` and rolled by ``roll_deg``."""
    a = math.radians(azimuth_deg)
    R = so3_exp(math.radians(tilt_deg) * np.array([math.cos(a), math.sin(a), 0.0]))
    R = R @ so3_exp(np.array([0.0, 0.0, math.radians(roll_deg)]))
    centre = np.array([TARGET.size[0] / 2, TARGET.size[1] / 2, 0.0])
    f = CAMERA.K[0, 0]
    t = np.array([shift[0] * distance / f, shift[1] * distance / f, distance])
    return make_pose(R, t - R @ centre)


def projected(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    uv, _ = cv2.projectPoints(p.reshape(-1, 1, 3), rvec, T[:3, 3], CAMERA.K, CAMERA.dist)
    return uv.reshape(-1, 2)


def opencv_reflection(T: np.ndarray, p: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The board's point reflection about p, of the pixels x, through OpenCV: undistorted
    (cv2.undistortPoints, iterated to 1e-15), met with the board's plane, mirrored about p,
    projected."""
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-15)
    xy = cv2.undistortPoints(x.reshape(-1, 1, 2), CAMERA.K, CAMERA.dist, None, None, None,
                             criteria).reshape(-1, 2)  # fmt: skip
    ray = np.column_stack([xy, np.ones(len(xy))])
    R, t = T[:3, :3], T[:3, 3]
    n = R[:, 2]
    X = ray * ((R @ p + t) @ n / (ray @ n))[:, None]
    on_board = (X - t) @ R
    return projected(T, 2 * p - on_board)


def test_the_reflection_quadratic_is_the_boards_reflection_seen_through_the_lens():
    """Q(j) against the exact reflection P(q + j) - (q - j), at offsets up to 10 px in every
    direction, for corners of a board tilted by 45 degrees near the edge of the picture (where
    the lens bends most): equal to within the cubic remainder, and that is < 1.3% of Q (0.9%
    here)."""
    T = tilted(45.0, 30.0, 10.0, (-400.0, 300.0), distance=0.3)
    p = TARGET.chessboard_corners[[0, 17, 34]]
    coef = reflection_quadratics(CAMERA, T, p)
    q = projected(T, p)
    rng = np.random.default_rng(3)
    worst, scale = 0.0, 0.0
    for k in range(len(p)):
        j = rng.normal(size=(40, 2))
        j *= rng.uniform(2.0, 10.0, (40, 1)) / np.linalg.norm(j, axis=1, keepdims=True)
        exact = opencv_reflection(T, p[k], q[k] + j) - (q[k] - j)
        monomials = np.column_stack([j[:, 0] ** 2, j[:, 0] * j[:, 1], j[:, 1] ** 2])
        model = monomials @ coef[k].T
        worst = max(worst, float(np.max(np.abs(model - exact))))
        scale = max(scale, float(np.max(np.abs(exact))))
    assert scale > 0.05  # the effect is there: a few hundredths of a pixel at 10 px
    assert worst < 0.013 * scale


@pytest.fixture(scope="module")
def tilt_errors():
    """Per picture, the mean corner error (detected - true) along the direction the tilt moves
    it, px, for the plain and the perspective refinement: 40 degrees about 4 in-plane axes, 2
    sub-pixel placements each, no pixel noise."""
    detectors = {p: Detector(TARGET, CAMERA, DetectionOptions(perspective=p)) for p in (0, 1)}
    rng = np.random.default_rng(11)
    out = {0: [], 1: []}
    for azimuth in (0.0, 90.0, 180.0, 270.0):
        a = math.radians(azimuth)
        along = np.array([math.sin(a), -math.cos(a)])
        for _ in range(2):
            T = tilted(40.0, azimuth, rng.uniform(3.0, 12.0), rng.uniform(-6.0, 6.0, 2))
            image = render_target(T, TARGET, CAMERA, noise_std=0.0, rng=rng)
            for p, detector in detectors.items():
                d = detector.detect(image)
                assert d.ok, d.reason
                e = d.corners_px - projected(T, TARGET.chessboard_corners[d.corner_ids])
                out[p].append(float(e.mean(axis=0) @ along))
    return {p: np.array(v) for p, v in out.items()}


def test_a_tilted_boards_coherent_corner_error_is_removed(tilt_errors):
    """Without the perspective pass every corner of a board tilted by 40 degrees moves by about
    0.0009 px along the tilt (benchmarks/pose_directions.py: a shift that follows the pose);
    with it the shift is gone, to within the phase-dependent scatter (~0.0003 px a picture)."""
    plain, perspective = tilt_errors[0], tilt_errors[1]
    assert plain.mean() > 6e-4 and np.all(plain > 3e-4)
    assert abs(perspective.mean()) < 2e-4  # -0.5e-4 here; the scatter's SE is 1e-4


def test_the_perspective_pass_stops_at_its_own_solution():
    """The pass starts a few 0.001 px from its solution and stops at a step below
    PERSPECTIVE_TOL_PX, after one Gauss-Newton step for most corners: it lands within 1e-4 px
    of the same pass iterated to 1e-9 px (2e-5 px on rendered pictures), on a board tilted by
    50 degrees with picture noise."""
    T = tilted(50.0, 30.0, 7.0, (2.0, -3.0))
    gray = render_target(T, TARGET, CAMERA, noise_std=2.0, rng=np.random.default_rng(3))
    assert gray.ndim == 2
    finder = TARGET.finder(DetectionOptions())
    first, ids, _, radius = finder.find_windows(gray)
    reflection = reflection_quadratics(CAMERA, T, TARGET.chessboard_corners[ids])
    solved, ok_solved = refine_corners_symmetric(
        gray, first, radius, reflection=reflection, tol_px=1e-9, max_iterations=50
    )
    stopped, ok = refine_corners_symmetric(
        gray, first, radius, reflection=reflection, tol_px=PERSPECTIVE_TOL_PX
    )
    assert ok.all() and ok_solved.all() and len(ids) > 20
    assert np.max(np.abs(solved - first)) > 1e-3  # the pass moves the corners
    assert np.max(np.abs(stopped - solved)) < 1e-4
