"""No coherent corner bias for a board aligned with the pixel rows (issue 8, part 2).

The truth is the renderer's known pose projected by ``cv2.projectPoints`` (independent of the
detector), or an analytic picture. At 0.27 m the default board's squares are 40 px apart, so
every corner of a fronto-parallel board has nearly the same sub-pixel phase: a phase-dependent
error does not average out over the board, the worst case.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scipy.special import erf

from spherical_calib.kinematics.lie import make_pose
from spherical_calib.vision.camera import Camera, default_camera
from spherical_calib.vision.corners import refine_corners_symmetric
from spherical_calib.vision.detect import DetectionOptions, Detector
from spherical_calib.vision.render import render_target
from spherical_calib.vision.target import CharucoTarget

TARGET = CharucoTarget(8, 6, 0.004, 0.003, "DICT_5X5_100")
CAMERA = default_camera()


def head_on(shift_px: tuple[float, float], distance: float = 0.27) -> np.ndarray:
    """Fronto-parallel board, centre on the optical axis moved by shift_px (px)."""
    f = CAMERA.K[0, 0]
    centre = np.array([TARGET.size[0] / 2, TARGET.size[1] / 2, 0.0])
    t = np.array([shift_px[0] * distance / f, shift_px[1] * distance / f, distance])
    return make_pose(np.eye(3), t - centre)


def coherent_error(detector: Detector, image: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Mean corner error vector (detected - true), px. Shape (2,)."""
    d = detector.detect(image)
    assert d.ok, d.reason
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    truth, _ = cv2.projectPoints(TARGET.chessboard_corners[d.corner_ids], rvec, T[:3, 3],
                                 CAMERA.K, CAMERA.dist)  # fmt: skip
    return (d.corners_px - truth.reshape(-1, 2)).mean(axis=0)


# Shifts that put the corners' phase at (-0.25, -0.125), (0.25, -0.375), (-0.375, 0.25): away
# from 0 and 1/2, where point symmetry on the pixel grid makes any detector exact.
SHIFTS = [(0.25, 0.375), (0.75, 0.125), (0.125, 0.75)]


def test_head_on_board_has_no_coherent_corner_bias():
    """No pixel noise: the mean corner error of a fronto-parallel board stays below 0.008 px.

    The bound: the blur (0.7 px) lets 6 % of the contrast through at the Nyquist frequency, and
    that aliasing alone moves a pixel-aligned corner by ~0.003-0.005 px with any interpolant
    (benchmarks/detector_bias.py: 0.0044 px at worst over 8 shifts with the exact renderer,
    against 0.0011 px for a board tilted by 25 deg and rolled by 10 deg); 0.008 px leaves room
    for the 8-bit quantisation and stays well under the 0.01 px target. The former renderer and
    interpolation gave 0.02-0.03 px here, and each fix alone still ~0.015-0.025 px: both are
    checked to fail the bound, so the test does see the bias it guards against.
    """
    new = Detector(TARGET, CAMERA)
    old = Detector(TARGET, CAMERA, DetectionOptions(interpolation="bilinear"))
    worst_old = 0.0
    for shift in SHIFTS:
        T = head_on(shift)
        image = render_target(T, TARGET, CAMERA, noise_std=0, illumination=0)
        e = coherent_error(new, image, T)
        assert np.linalg.norm(e) < 0.008, (shift, e)
        legacy = render_target(T, TARGET, CAMERA, noise_std=0, illumination=0,
                               blur_stage="sampled", method="lattice")  # fmt: skip
        worst_old = max(worst_old, float(np.linalg.norm(coherent_error(old, legacy, T))))
    assert worst_old > 0.015  # the bias the fix removes (0.02-0.03 px)


def blurred_step(x: np.ndarray, sigma: float) -> np.ndarray:
    """A sign function blurred by a Gaussian (sigma px) and integrated over a 1 px pixel:
    the exact pixel values of an edge at 0, in [-1, 1]."""
    a = 1.0 / (math.sqrt(2.0) * sigma)

    def antiderivative(u: np.ndarray) -> np.ndarray:  # of erf(a u)
        return u * erf(a * u) + np.exp(-((a * u) ** 2)) / (a * math.sqrt(math.pi))

    return antiderivative(x + 0.5) - antiderivative(x - 0.5)


@pytest.mark.parametrize("phase", [0.1, 0.25, 0.4])
def test_spline_refinement_is_unbiased_on_an_analytic_aligned_corner(phase):
    """The detector alone, on exact pixel values of a pixel-aligned corner
    I = 125 + 100 S(x - x0) S(y - y0) (optics blur 1 px before the pixel box: practically no
    aliasing): the cardinal spline finds the corner to < 0.001 px at any phase; bilinear
    interpolation's odd third-order error moves it by several thousandths."""
    v, u = np.indices((41, 41), dtype=float)
    x0, y0 = 20.0 + phase, 20.0 + 0.5 * phase
    image = 125.0 + 100.0 * blurred_step(u - x0, 1.0) * blurred_step(v - y0, 1.0)
    start = np.array([[x0 + 0.3, y0 - 0.2]])
    spline, ok = refine_corners_symmetric(image, start, 8.0)
    assert ok.all()
    assert np.abs(spline[0] - [x0, y0]).max() < 1e-3
    bilinear, ok = refine_corners_symmetric(image, start, 8.0, interpolation="bilinear")
    assert ok.all()
    assert np.abs(bilinear[0] - [x0, y0]).max() > 2e-3


@pytest.mark.parametrize("method", ["exact", "lattice"])
def test_optical_blur_gives_the_exact_edge_profile(method):
    """The renderer blurs before the pixels sample (the lens' PSF, then the pixel box): across a
    long horizontal edge (the board's white margin against the background) the picture is the
    analytic box x Gaussian profile: averaged along the edge to the 8-bit quantisation (0.5
    grey level) plus 0.1, per pixel to 1.2 (the lattice method adds the sampling noise of its
    per-cell shifted lattice, 8 points per cell; the exact method's own error, before
    rounding, is tested in tests/test_vision_render.py). The former model (blurring the
    sampled pixels) is off by ~2-3 grey levels along the whole edge."""
    f = 2700.0
    camera = Camera((480, 400), np.array([[f, 0, 239.5], [0, f, 199.5], [0, 0, 1]]), np.zeros(5))
    sigma, bg, white = 0.7, 80.0, 225.0
    rows = np.arange(90, 111)
    for phase in (0.0, 0.1, 0.25, 0.4):
        v_edge = 100.0 + phase  # image row of the margin's outer edge (board y = -1 square)
        ty = (v_edge - 199.5) * 0.25 / f + TARGET.square_length
        T = make_pose(np.eye(3), np.array([-TARGET.size[0] / 2, ty, 0.25]))
        model = bg + (white - bg) * (1.0 + blurred_step(rows - v_edge, sigma)) / 2.0
        errors = {}
        for stage in ("optical", "sampled"):
            image = render_target(T, TARGET, camera, noise_std=0, illumination=0,
                                  blur_sigma_px=sigma, blur_stage=stage,
                                  method=method)  # fmt: skip
            profile = image[90:111, 200:280].astype(float)  # columns inside the board
            errors[stage] = (np.abs(profile.mean(axis=1) - model).max(),
                             np.abs(profile - model[:, None]).max())  # fmt: skip
        assert errors["optical"][0] < 0.6, (phase, errors)
        assert errors["optical"][1] < 1.2, (phase, errors)
        assert errors["sampled"][0] > 1.5, (phase, errors)
